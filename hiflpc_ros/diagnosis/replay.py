"""The model driven by a recorded run's own commands and initial state.

- Commands: every change of spark, air injector, propane injector and exhaust in the record is
  pushed at its sample (the record's first row is sample 0 of the replay; the run is assumed to
  start from rest, as `hiflpc simulate` and the rig's runs do).
- Reservoir and buffer: the replay starts them at the record's own initial pressures: the mean
  of the samples before the valve that drains the tank first opens (air injector, propane
  injector), or, when it opens at once (the propane injector at t = 0), the intercept of a
  quadratic through the first 2 ms.
- Buffer regulating valve: recorded in a bag of the graph, not in the CSV. Without it, the
  replay runs the controller's own on/off rule (`controller.buf_on_pa` / `buf_off_pa`, decided
  at each controller period from the last recorded buffer sample of the previous period),
  which is exactly what the RTW controller saw and did; recorded buffer rises that the rule does
  not explain are listed in `warnings`. Below 10 kHz that reading is not in the record (put back
  on the grid it can land on the other side of the threshold): where the record rises although
  the rule kept the valve shut, and the reading before the rise lies within NEAR_ON of the
  hysteresis band above `buf_on_pa`, the valve is opened at that period start and the rule run
  on from there (`describe()['buf_valve']` says where). The valve is a second-order lag (`valves.bfv_wn_rad_s`,
  `valves.zeta`): after the rule shuts it, propane still flows until it has closed (~16 ms on
  the default config), so a rise during that time is explained.
- Draw: recorded in a bag; zero otherwise.
- Sensors: the model's sensor prediction is the noise-free SensorBank output (the configured
  bandwidth, no noise), so noise never enters the model side of a residual.
"""
from __future__ import annotations

import numpy as np

from ..core.channels import C, SAMPLE_DT_S, SENSOR_INDEX, SENSOR_NAMES, sample_index
from ..core.config import Config
from ..core.controller import BufferRegulator
from ..core.model import SampleBlock, Simulator
from ..core.sensors import static_inverse
from .data import RunData

_BUF = SENSOR_INDEX["buffer"]
_RES = SENSOR_INDEX["reservoir"]
_LOGGED = ("spark", "air_inj", "fuel_inj", "exhaust")


def command_events(cmds: np.ndarray, channels) -> list[tuple[int, str, float]]:
    """(sample, channel, value) for every change of the given command columns (and any
    non-zero level at sample 0)."""
    ev = []
    for ch in channels:
        x = cmds[:, C[ch]]
        if x[0] != 0.0:
            ev.append((0, ch, float(x[0])))
        for k in np.flatnonzero(np.diff(x) != 0.0) + 1:
            ev.append((int(k), ch, float(x[k])))
    return ev


def reconstruct_buffer_valve(p_buf: np.ndarray, cfg: Config,
                             force_open: frozenset = frozenset()) -> list[tuple[int, str, float]]:
    """The regulator's decisions on the recorded buffer pressure, as the controller made them;
    at the period starts in `force_open` a shut valve is opened whatever the reading (the data
    shows the rise that opening gave: Replay)."""
    reg = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
    period = max(1, sample_index(cfg["controller.period_s"]))
    ev = []
    for k in range(period, p_buf.shape[0], period):
        v = reg.decide(-np.inf if k in force_open and not reg.open else float(p_buf[k - 1]))
        if v is not None:
            ev.append((k, "buf_valve", v))
    return ev


def valve_close_samples(wn_rad_s: float, zeta: float, below: float = 0.01) -> int:
    """Samples a valve modelled as the kernel's second-order lag (x'' = wn^2 (u - x) -
    2 zeta wn x') takes, once commanded shut from fully open, until its opening stays below
    `below` of full."""
    dt = 1e-5
    t_end = min(2.0, 20.0 / (max(zeta, 0.05) * wn_rad_s))
    n = int(t_end / dt) + 1
    x, v = 1.0, 0.0
    last = 0
    for i in range(n):
        a = -wn_rad_s * wn_rad_s * x - 2.0 * zeta * wn_rad_s * v
        v += a * dt
        x += v * dt
        if abs(x) >= below:
            last = i
    return int(np.ceil((last + 1) * dt / SAMPLE_DT_S))


def unexplained_buffer_rises(p_buf: np.ndarray, valve_open: np.ndarray, rise_pa: float = 3000.0,
                             window: int = 200, closing: int = 0) -> list[int]:
    """Samples where the recorded buffer pressure rose by more than `rise_pa` within `window`
    samples although the (reconstructed) valve was shut for the whole window before.
    `closing`: samples the valve takes to close once commanded shut (valve_close_samples);
    it counts as open until then."""
    if p_buf.shape[0] <= window:
        return []
    valve_open = np.asarray(valve_open, bool)
    if closing > 0 and valve_open.any():
        opening = valve_open.copy()
        for k in np.flatnonzero(valve_open[:-1] & ~valve_open[1:]) + 1:  # commanded shut at k
            opening[k:k + closing] = True
        valve_open = opening
    rise = p_buf[window:] - p_buf[:-window]
    cand = np.flatnonzero(rise > rise_pa)
    out = []
    for i in cand:
        if not valve_open[i:i + window + 1].any() and (not out or i - out[-1] > window):
            out.append(int(i))
    return out


NEAR_ON = 0.05   # Replay: a reading this far into the band above buf_on may hide an opening


def _valve_level(events, n: int) -> np.ndarray:
    """The reconstructed valve's command level (open: True) at every sample."""
    level = np.zeros(n, bool)
    state, last = 0.0, 0
    for k, _, v in events:
        level[last:k] = state > 0
        state, last = v, k
    level[last:] = state > 0
    return level


def _opening_before(p_buf: np.ndarray, i: int, cfg: Config, window: int = 200) -> int:
    """The period start at which the valve most likely opened for a rise found at sample i
    (unexplained_buffer_rises: the rise lies within `window` samples after i): of the period
    starts from one period before i to the end of the window, the one whose deciding reading
    (the sample before it) is lowest."""
    period = max(1, sample_index(cfg["controller.period_s"]))
    ks = [k for k in range((max(i - period, period) // period) * period, i + window + 1, period)
          if 1 <= k < p_buf.shape[0]]
    return min(ks, key=lambda k: (float(p_buf[k - 1]), k)) if ks else period


def quiet_samples(draining: np.ndarray, most: int, n: int) -> int:
    """How many first samples initial_level averages: those before the draining valve first
    opens, at most `most`; 0 when it opens within 5 samples (the intercept at sample 0)."""
    opens = np.flatnonzero(draining > 0)
    n_quiet = int(opens[0]) if opens.size else n
    return min(n_quiet, most) if n_quiet >= 5 else 0


def initial_level(x: np.ndarray, draining: np.ndarray, most: int) -> float:
    """A tank's pressure at sample 0: the mean of its samples before the valve that drains it
    first opens (at most `most` of them: quiet_samples), or, if it opens at once, the intercept
    at sample 0 of a quadratic through the first 2 ms (the valve opens as a second-order lag,
    so the drain starts quadratically)."""
    k = quiet_samples(draining, most, x.shape[0])
    if k:
        return float(np.mean(x[:k]))
    m = min(20, x.shape[0])
    if m < 4:
        return float(x[0])
    return float(np.polyval(np.polyfit(np.arange(m, dtype=float), x[:m], 2), 0.0))


# the tank sensors the initial state is read from: (the valve that first drains the tank, how
# many first readings at most its level is the mean of)
_START = {"reservoir": ("air_inj", 100, "initial.p_res_pa"),
          "buffer": ("fuel_inj", 50, "initial.p_buf_pa")}


def start_reading(run: RunData, sensor: str) -> tuple[float, int]:
    """A tank sensor's reading at sample 0 (initial_level) and how many first readings it is
    the mean of (quiet_samples)."""
    valve, most, _ = _START[sensor]
    d = run.commands[:, C[valve]]
    return (initial_level(run.measured[:, SENSOR_INDEX[sensor]], d, most),
            quiet_samples(d, most, run.n))


def start_pressure(run: RunData, cfg: Config, sensor: str) -> float:
    """The tank's pressure at sample 0: what a sensor configured as in `cfg` reads as
    start_reading (core.sensors.static_inverse: identity on the default config; the offset steps
    of an injector opening within the averaged readings undone with the level: the fuel injector
    opens at sample 0 of a run from rest), within its initial.* range."""
    level, k = start_reading(run, sensor)
    spec = cfg.specs[_START[sensor][2]]
    return min(max(static_inverse(cfg, sensor, level, run.commands, k), spec.min), spec.max)


class Replay:
    """A recorded run's commands and initial state, ready to drive the model many times."""

    def __init__(self, run: RunData, cfg: Config):
        self.run = run
        self.n = run.n
        # the reservoir's reading at the start (and how many first readings it is the mean of:
        # a reservoir sensor effect's initial_level reads it back) and the tanks' pressures
        self.level_res0, self.res0_samples = start_reading(run, "reservoir")
        self.p_res0 = start_pressure(run, cfg, "reservoir")
        quiet = {f"sensors.{s}_noise_pa": 0.0 for s in SENSOR_NAMES}
        quiet["initial.p_buf_pa"] = start_pressure(run, cfg, "buffer")
        quiet["initial.p_res_pa"] = self.p_res0
        self.cfg = cfg.with_values(quiet)
        self.warnings: list[str] = []
        ev = command_events(run.commands, _LOGGED)
        if run.has_draw:
            ev += command_events(run.commands, ("draw_kg_s",))
        if run.has_buf_valve:
            ev += command_events(run.commands, ("buf_valve",))
            self.buf_valve_source = "recorded"
        else:
            p_buf = run.measured[:, _BUF]
            closing = valve_close_samples(self.cfg["valves.bfv_wn_rad_s"], self.cfg["valves.zeta"])
            bv = reconstruct_buffer_valve(p_buf, self.cfg)
            odd = unexplained_buffer_rises(p_buf, _valve_level(bv, run.n), closing=closing)
            self.buf_valve_source = "reconstructed (controller on/off rule on the recorded buffer)"
            if odd:
                # The rule kept the valve shut where the buffer then rose: the reading it was
                # decided on lay near the threshold and is not in the record as the controller
                # read it (a DAQ below 10 kHz logs every other sample, interpolated between; the
                # reading's noise decides). The rise is the opening's own trace: open it at the
                # period start before the rise whose reading is lowest, and re-run the rule;
                # only where that reading lies within NEAR_ON of the hysteresis band above the
                # threshold (measured at 5 kHz: the reading put back on the grid lay 120-200 Pa
                # above the one the controller had, 1 % of the band); further up the valve
                # cannot have opened there, and the warning stands.
                on, off = self.cfg["controller.buf_on_pa"], self.cfg["controller.buf_off_pa"]
                near = on + NEAR_ON * (off - on)
                ks = [_opening_before(p_buf, i, self.cfg) for i in odd]
                forced = frozenset(k for k in ks if p_buf[k - 1] <= near)
                bv2 = reconstruct_buffer_valve(p_buf, self.cfg, forced)
                odd2 = unexplained_buffer_rises(p_buf, _valve_level(bv2, run.n), closing=closing)
                if forced and len(odd2) < len(odd):
                    self.buf_valve_source += (
                        "; opened where the record rises although the reading was above the "
                        "threshold, at t = " + ", ".join(f"{run.t_s[k]:.3f}" for k in sorted(forced))
                        + " s")
                    bv, odd = bv2, odd2
            ev += bv
            if odd:
                self.warnings.append(
                    f"the recorded buffer pressure rises at t = "
                    f"{', '.join(f'{run.t_s[i]:.3f}' for i in odd[:5])} s where the controller's "
                    f"rule keeps the regulating valve shut: the replay's propane supply may differ")
        self.events = sorted(ev, key=lambda e: e[0])

    def simulator(self, overrides: dict | None = None, p_res0: float | None = None) -> Simulator:
        cfg = self.cfg.with_values(overrides) if overrides else self.cfg
        sim = Simulator(cfg, seed=0, p_res0=self.p_res0 if p_res0 is None else p_res0)
        for e in self.events:
            sim.push(*e)
        return sim

    def simulate(self, overrides: dict | None = None, p_res0: float | None = None) -> SampleBlock:
        """The whole run through the model (with config overrides: a plant effect; with
        another initial reservoir pressure: a reservoir sensor effect's reading of it)."""
        return self.simulator(overrides, p_res0).advance(self.n)

    def describe(self) -> dict:
        return {"p_res0_pa": self.p_res0, "p_buf0_pa": self.cfg["initial.p_buf_pa"],
                "buf_valve": self.buf_valve_source, "events": len(self.events),
                "warnings": list(self.warnings)}
