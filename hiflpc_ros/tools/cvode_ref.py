"""The model's right-hand side integrated by CVODE (SUNDIALS, through scikit-sundae): the
library reference the hand-written integrator (core/kernel.advance) is held against.

Same right-hand side (kernel.rhs), same commands at the same sample instants
(kernel.apply_event), same end stops with the same restitution (located as CVODE roots instead
of secant-shortened steps), the kernel's error scale per state (kernel.ERR_SCALE). CVODE's BDF
with its dense difference-quotient Jacobian; the samples at 10 kHz come from its dense output, as
the kernel's come from its Hermite interpolation. Used by the bench only.
"""
from __future__ import annotations

import time

import numpy as np

from ..core import kernel as K
from ..core.channels import N_OUTPUTS, SAMPLE_DT_S
from ..core.config import Config
from ..core.controller import CycleTiming
from ..core.model import Simulator, initial_state, pack_params, sample_index


def schedule(cfg: Config, cycles: int) -> list[tuple[int, int, float]]:
    """The open-loop commands of `cycles` cycles as (sample, kernel input, value), the ignition
    after each spark's rising edge included, in the order Simulator.push would apply them."""
    from ..core.channels import C
    timing = CycleTiming.from_config(cfg)
    delay = sample_index(cfg["combustion.ignition_delay_s"])
    ev = []
    for c in range(cycles):
        for k, ch, v in timing.events(c * timing.period):
            ev.append((k, C[ch], v))
            if ch == "spark" and v > 0:
                ev.append((k + delay, K.U_IGNITE, 1.0))
    return sorted(ev, key=lambda e: e[0])


def run_kernel(cfg: Config, cycles: int) -> tuple[np.ndarray, float, dict]:
    """The hand-written integrator on the same schedule: (outputs per sample, wall s, stats)."""
    from ..core.channels import COMMAND_NAMES
    sim = Simulator(cfg)
    n = cycles * CycleTiming.from_config(cfg).period
    names = {i: c for i, c in enumerate(COMMAND_NAMES)}
    t0 = time.perf_counter()
    for k, ch, v in schedule(cfg, cycles):
        if ch != K.U_IGNITE:  # the Simulator schedules the ignition itself
            sim.push(k, names[ch], v)
    out = sim.advance(n).true
    wall = time.perf_counter() - t0
    return out, wall, {"steps": int(sim.stats[0]), "rejected": int(sim.stats[1])}


def run_cvode(cfg: Config, cycles: int, rtol: float) -> tuple[np.ndarray, float, dict]:
    """CVODE on the same problem: (outputs per sample, wall s, stats).

    Each state's absolute tolerance is rtol x its error scale in the kernel (kernel.ERR_SCALE:
    the kernel holds each state's error below rtol x (scale + magnitude)); the accumulators are
    not error-controlled, as in the kernel. The outputs of a sample are taken before its
    commands apply (as the kernel's); CVODE restarts after every command (`_integrate_leg`).
    """
    from sksundae.cvode import CVODE
    K.jit_compile()  # the compiled right-hand side, as the kernel's
    model = _StopModel(cfg)
    n = cycles * CycleTiming.from_config(cfg).period
    atol = np.where(K.ERR_SCALE > 0, rtol * K.ERR_SCALE, 1.0)
    solver = CVODE(model.rhs, rtol=rtol, atol=atol, eventsfn=model.events, num_events=8,
                   max_step=model.p[K.H_MAX_S], max_num_steps=500000)
    ev = schedule(cfg, cycles)
    out = np.empty((n, N_OUTPUTS))
    stats = {"nfev": 0, "restarts": 0, "stop_events": 0}
    t0 = time.perf_counter()
    e = 0
    j = 0
    with _quiet_stderr():
        while j < n:
            model.output(out[j])  # the state at this instant, before its commands
            while e < len(ev) and ev[e][0] == j:
                K.apply_event(model.y, model.u, ev[e][1], ev[e][2], model.p)
                e += 1
            k_next = ev[e][0] if e < len(ev) else n
            _integrate_leg(solver, model, j, k_next, out, stats)
            j = k_next
    wall = time.perf_counter() - t0
    return out, wall, stats


def _integrate_leg(solver, model: "_StopModel", j: int, k_next: int, out: np.ndarray,
                   stats: dict) -> None:
    """Samples j + 1 .. k_next - 1 into `out` and the state at sample k_next into model.y,
    restarting CVODE at sample j and at every stop it reaches on the way."""
    t_stop = k_next * SAMPLE_DT_S
    model.settle()
    solver.init_step(j * SAMPLE_DT_S, model.y)
    stats["restarts"] += 1
    jj = j + 1
    nfev_seg = 0
    while jj <= k_next:
        r = solver.step(jj * SAMPLE_DT_S, tstop=t_stop)
        nfev_seg = int(r.nfev or 0)
        if r.status < 0:
            raise RuntimeError(f"CVODE failed at t = {r.t:.6f} s: {r.message}")
        model.y[:] = r.y
        if r.status == 2:  # a stop event: land there, restart
            hit = np.asarray(r.i_events).reshape(-1, 8)[-1] != 0  # the latest event
            _land(model.y, hit[:4], model.p)
            model.settle()
            stats["nfev"] += nfev_seg
            nfev_seg = 0
            stats["stop_events"] += 1
            solver.init_step(r.t, model.y)
            stats["restarts"] += 1
            continue
        if jj < k_next:
            model.output(out[jj])
        jj += 1
    stats["nfev"] += nfev_seg


class _StopModel:
    """The kernel's model for CVODE: its right-hand side, and the end stops as roots.

    A root where the piston or the check valve reaches a stop lands it there
    (kernel.project_stops' restitution, `_land`); while the net force holds it on the stop
    (the same condition as kernel.rhs) that root is switched off and another one watches the
    force, which releases it."""

    def __init__(self, cfg: Config):
        self.p = p = pack_params(cfg)
        self.y = initial_state(cfg, p)
        self.u = np.zeros(K.N_INPUTS)
        self.u[K.U_ESCALE] = 1.0
        self.vmin, self.vmax = p[K.V_COMB_MIN_M3], p[K.V_SUM_M3] - p[K.V_COMP_MIN_M3]
        self.xmax = p[K.CK_X_MAX_M]
        self.resting = np.zeros(4, dtype=bool)  # piston min, piston max, valve seat, lift stop
        self._ybuf = np.empty(K.N_STATES)
        self._dg = np.zeros(K.N_STATES)
        self._wl = np.zeros((K.N_STATES, 3))
        self._row = np.empty(N_OUTPUTS)
        self.events = self._roots()

    def rhs(self, t, yy, yp):
        self._ybuf[:] = yy
        K.rhs(self._ybuf, self.u, self.p, yp, self._dg, self._wl, False)
        # A body resting on a stop and still pressed onto it stays there: the kernel's rhs
        # holds it only while its speed is not into the stop, and CVODE's corrector leaves a
        # speed of ~1e-12 m/s of either sign on a resting poppet, which at rtol 1e-10 and below
        # switched its acceleration between 0 and ~60 m/s^2 from one iterate to the next (the
        # error test then failed down to the minimum step at the first pump stroke, t = 0.0574
        # s). Once the force lets go, the kernel's rhs moves it (a release root CVODE misses,
        # one that is zero at a restart, cannot keep it on the stop).
        rest = self.resting
        if rest.any():
            f, fk = _forces(self._ybuf, self.p)
            if (rest[0] and f <= 0.0) or (rest[1] and f >= 0.0):
                yp[K.VC] = 0.0
                yp[K.Q] = 0.0
            if (rest[2] and fk <= 0.0) or (rest[3] and fk >= 0.0):
                yp[K.XK] = 0.0
                yp[K.VK] = 0.0

    def _roots(self):
        """The root function: a stop reached (position), or a resting body released (force)."""
        p, rest, vmin, vmax, xmax = self.p, self.resting, self.vmin, self.vmax, self.xmax

        def events(t, yy, g):
            f, fk = _forces(yy, p)
            g[0] = 1.0 if rest[0] else yy[K.VC] - vmin
            g[1] = 1.0 if rest[1] else vmax - yy[K.VC]
            g[2] = 1.0 if rest[2] else yy[K.XK]
            g[3] = 1.0 if rest[3] else xmax - yy[K.XK]
            g[4] = -f if rest[0] else 1.0   # released when the net force turns
            g[5] = f if rest[1] else 1.0
            g[6] = -fk if rest[2] else 1.0
            g[7] = fk if rest[3] else 1.0
        events.terminal = [True] * 8   # CVODE stops at every root,
        events.direction = [-1] * 8    # each crossed downwards
        return events

    def settle(self) -> None:
        """Which stops the state rests on (at a stop, pressed onto it)."""
        y = self.y
        f, fk = _forces(y, self.p)
        self.resting[0] = y[K.VC] <= self.vmin and f <= 0.0
        self.resting[1] = y[K.VC] >= self.vmax and f >= 0.0
        self.resting[2] = y[K.XK] <= 0.0 and fk <= 0.0
        self.resting[3] = y[K.XK] >= self.xmax and fk >= 0.0

    def output(self, dest: np.ndarray) -> None:
        K.outputs(self.y, self.p, self._row)
        dest[:] = self._row


def _forces(y, p):
    """The net forces of kernel.rhs on the piston [Pa] and on the check valve [N]."""
    return K.piston_net_pressure(y, p), K.check_valve_force(y, p)


class _quiet_stderr:
    """SUNDIALS prints its warnings (roots identically zero at a restart on a stop) on the C
    level stdout/stderr; keep them out of the bench's output."""

    def __enter__(self):
        import os
        import sys
        sys.stdout.flush()
        sys.stderr.flush()
        self.saved = [os.dup(1), os.dup(2)]
        self.null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self.null, 1)
        os.dup2(self.null, 2)

    def __exit__(self, *exc):
        import os
        for fd, saved in zip((1, 2), self.saved):
            os.dup2(saved, fd)
            os.close(saved)
        os.close(self.null)


def _land(y: np.ndarray, which: np.ndarray, p: np.ndarray) -> None:
    """kernel.project_stops for a stop reached exactly (a CVODE root)."""
    if which[0] or which[1]:
        y[K.VC] = p[K.V_COMB_MIN_M3] if which[0] else p[K.V_SUM_M3] - p[K.V_COMP_MIN_M3]
        q0 = y[K.Q]
        if (which[0] and q0 < 0.0) or (which[1] and q0 > 0.0):
            y[K.Q] = -p[K.RESTITUTION] * q0
    if which[2] or which[3]:
        y[K.XK] = 0.0 if which[2] else p[K.CK_X_MAX_M]
        v0 = y[K.VK]
        if (which[2] and v0 < 0.0) or (which[3] and v0 > 0.0):
            y[K.VK] = -p[K.CK_RESTITUTION] * v0
