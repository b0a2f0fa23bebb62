"""The model's right-hand side integrated by CVODE (SUNDIALS, through scikit-sundae): the
library reference the hand-written integrator (core/kernel.advance) is held against.

Same right-hand side (kernel.rhs), same commands at the same sample instants
(kernel.apply_event), same end stops with the same restitution (located as CVODE roots instead
of secant-shortened steps), same absolute tolerances per state (kernel.ATOL). CVODE's BDF with
its dense difference-quotient Jacobian; the samples at 10 kHz come from its dense output, as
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
    acc, rej, _ = (int(x) for x in sim.stats)
    return out, wall, {"steps": acc, "rejected": rej}


def run_cvode(cfg: Config, cycles: int, rtol: float) -> tuple[np.ndarray, float, dict]:
    """CVODE on the same problem: (outputs per sample, wall s, stats).

    End stops: a root where the piston or the check valve reaches a stop lands it there
    (kernel.project_stops' restitution); while the net force holds it on the stop (the same
    condition as kernel.rhs) that root is switched off and another one watches the force, which
    releases it. CVODE restarts after every command and every stop event.
    """
    from sksundae.cvode import CVODE
    p = pack_params(cfg)
    y = initial_state(cfg, p)
    u = np.zeros(K.N_INPUTS)
    u[K.U_ESCALE] = 1.0
    n = cycles * CycleTiming.from_config(cfg).period
    dg = np.zeros(K.N_STATES)
    ybuf = np.empty(K.N_STATES)
    vmin, vmax = p[K.V_COMB_MIN], p[K.V_SUM] - p[K.V_COMP_MIN]
    xmax = p[K.CK_XMAX]
    resting = np.zeros(4, dtype=bool)  # on: piston min, piston max, valve seat, valve lift stop

    def rhs(t, yy, yp):
        ybuf[:] = yy
        K.rhs(ybuf, u, p, yp, dg)

    def events(t, yy, g):
        f, fk = _forces(yy, p)
        g[0] = 1.0 if resting[0] else yy[K.VC] - vmin
        g[1] = 1.0 if resting[1] else vmax - yy[K.VC]
        g[2] = 1.0 if resting[2] else yy[K.XK]
        g[3] = 1.0 if resting[3] else xmax - yy[K.XK]
        g[4] = -f if resting[0] else 1.0   # released when the net force turns
        g[5] = f if resting[1] else 1.0
        g[6] = -fk if resting[2] else 1.0
        g[7] = fk if resting[3] else 1.0
    events.terminal = [True] * 8
    events.direction = [-1] * 8

    def settle_flags():
        f, fk = _forces(y, p)
        resting[0] = y[K.VC] <= vmin and f <= 0.0
        resting[1] = y[K.VC] >= vmax and f >= 0.0
        resting[2] = y[K.XK] <= 0.0 and fk <= 0.0
        resting[3] = y[K.XK] >= xmax and fk >= 0.0

    atol = np.where(K.ATOL > 0, K.ATOL, 1.0)  # accumulators: not error-controlled, as in the kernel
    solver = CVODE(rhs, rtol=rtol, atol=atol, eventsfn=events, num_events=8,
                   max_step=p[K.H_MAX], max_num_steps=500000)
    ev = schedule(cfg, cycles)
    out = np.empty((n, N_OUTPUTS))
    row = np.empty(N_OUTPUTS)
    stats = {"nfev": 0, "restarts": 0, "stop_events": 0}
    t0 = time.perf_counter()
    e = 0
    j = 0
    with _quiet_stderr():
        while j < n:
            K.outputs(y, p, row)  # the state at this instant, before its commands (as the kernel)
            out[j] = row
            while e < len(ev) and ev[e][0] == j:
                K.apply_event(y, u, ev[e][1], ev[e][2], p)
                e += 1
            k_next = ev[e][0] if e < len(ev) else n
            t_stop = k_next * SAMPLE_DT_S
            settle_flags()
            solver.init_step(j * SAMPLE_DT_S, y)
            stats["restarts"] += 1
            jj = j + 1
            nfev_seg = 0
            while jj <= k_next:
                r = solver.step(jj * SAMPLE_DT_S, tstop=t_stop)
                nfev_seg = int(r.nfev or 0)
                if r.status < 0:
                    raise RuntimeError(f"CVODE failed at t = {r.t:.6f} s: {r.message}")
                y[:] = r.y
                if r.status == 2:
                    hit = np.asarray(r.i_events).reshape(-1, 8)[-1] != 0  # the latest event
                    _land(y, hit[:4], p)
                    settle_flags()
                    stats["nfev"] += nfev_seg
                    nfev_seg = 0
                    stats["stop_events"] += 1
                    solver.init_step(r.t, y)
                    stats["restarts"] += 1
                    continue
                if jj < k_next:
                    K.outputs(y, p, row)
                    out[jj] = row
                jj += 1
            stats["nfev"] += nfev_seg
            j = k_next
    wall = time.perf_counter() - t0
    return out, wall, stats


def _forces(y, p):
    """The net forces of kernel.rhs on the piston [Pa] and on the check valve [N]."""
    q = y[K.Q]
    f = (y[K.PC] - y[K.PP] - K.diaphragm_pressure(y[K.VC] - p[K.V_COMB_MIN], p)
         - p[K.FRIC] * abs(q) * q - p[K.DIA_DAMP] * q)
    fk = ((y[K.PP] - y[K.PR]) * p[K.CK_A] - p[K.CK_K] * (y[K.XK] + p[K.CK_X0])
          - p[K.CK_B] * y[K.VK])
    return f, fk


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
        y[K.VC] = p[K.V_COMB_MIN] if which[0] else p[K.V_SUM] - p[K.V_COMP_MIN]
        q0 = y[K.Q]
        if (which[0] and q0 < 0.0) or (which[1] and q0 > 0.0):
            y[K.Q] = -p[K.RESTI] * q0
    if which[2] or which[3]:
        y[K.XK] = 0.0 if which[2] else p[K.CK_XMAX]
        v0 = y[K.VK]
        if (which[2] and v0 < 0.0) or (which[3] and v0 > 0.0):
            y[K.VK] = -p[K.CK_E] * v0
