"""The model driven by a recorded run's own commands and initial state.

- Commands: every change of spark, air injector, propane injector and exhaust in the record is
  pushed at its sample (the record's first row is sample 0 of the replay; the run is assumed to
  start from rest, as `hiflpc simulate` and the rig's runs do, unless pre-rolled: below).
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
- Pre-roll (`preroll=True`: a run picked up mid-operation, chosen by replay_for): the model
  first runs one cycle of the run's own first-cycle commands from rest, then its tanks are set
  back to the recorded initial pressures (Simulator.set_tanks: the reservoir gas keeps the
  temperature the cycle left it at) and the run's commands follow. A running rig's chambers
  hold the last cycle's products and its reservoir warm air, which a start from rest does not:
  measured on a noise-free nominal run cut at a cycle start (docs/diagnosis.md), the first
  cycle then misses by 0.7-3 noise widths RMS (combustion, 10 kPa) and 0.8-5 (compression,
  5 kPa) from rest, 0.02-0.27 and 0.03-0.43 after the pre-roll; the next cycle by 0.2-0.3 from
  rest and 0.00-0.03 after it. Which start a cut run gets: replay_for.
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
from .data import AT_REST, MID_OPERATION, RunData
from .gap import ANCHOR_SAMPLES, GAP_SENSORS
from .phases import cycle_starts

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

    def __init__(self, run: RunData, cfg: Config, preroll: bool = False):
        self.run = run
        self.n = run.n
        self.preroll = bool(preroll)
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
        self.preroll_samples = first_cycle_samples(run.commands, self.cfg) if self.preroll else 0
        self.start_misfit: dict | None = None   # replay_for: each start's first-cycle misfit

    def start_simulator(self, overrides: dict | None = None,
                        p_res0: float | None = None) -> Simulator:
        """The model at the record's sample 0, none of the record's commands pushed yet: from
        rest, or with the pre-roll integrated (the record's sample k is then the simulator's
        k + `preroll_samples`)."""
        cfg = self.cfg.with_values(overrides) if overrides else self.cfg
        p0 = self.p_res0 if p_res0 is None else p_res0
        sim = Simulator(cfg, seed=0, p_res0=p0)
        k0 = self.preroll_samples
        if k0:
            for e in self.events:
                if e[0] < k0:
                    sim.push(*e)
            sim.advance(k0)
            sim.set_tanks(p0, cfg["initial.p_buf_pa"])
        return sim

    def simulator(self, overrides: dict | None = None, p_res0: float | None = None) -> Simulator:
        """The model ready to run the record from its sample 0 (start_simulator), the record's
        commands pushed."""
        sim = self.start_simulator(overrides, p_res0)
        for k, ch, v in self.events:
            sim.push(k + self.preroll_samples, ch, v)
        return sim

    def simulate(self, overrides: dict | None = None, p_res0: float | None = None) -> SampleBlock:
        """The whole run through the model (with config overrides: a plant effect; with
        another initial reservoir pressure: a reservoir sensor effect's reading of it); the
        block's sample 0 is the record's."""
        b = self.simulator(overrides, p_res0).advance(self.n)
        return SampleBlock(0, b.true, b.measured, b.commands) if b.k0 else b

    def describe(self) -> dict:
        return {"p_res0_pa": self.p_res0, "p_buf0_pa": self.cfg["initial.p_buf_pa"],
                "start": (f"a one-cycle model pre-roll ({self.preroll_samples * SAMPLE_DT_S:.4g} s "
                          f"of the first cycle's commands), then the recorded tank pressures"
                          if self.preroll else "from rest"),
                **({"start_misfit": self.start_misfit} if self.start_misfit else {}),
                "buf_valve": self.buf_valve_source, "events": len(self.events),
                "warnings": list(self.warnings)}


def _cycle_residual(r: np.ndarray, a: int, n: int, sensor: str) -> np.ndarray:
    """r[a:a + n], the reservoir's taken relative to its first 5 ms (gap.ANCHOR_SAMPLES)."""
    x = r[a:a + n]
    return x - x[:ANCHOR_SAMPLES].mean() if sensor == "reservoir" else x


def first_cycle_misfit(run: RunData, block: SampleBlock, n: int) -> float:
    """How far the model's first cycle (its first n samples) misses the record beyond what the
    second misses: the residual measured - model of the first cycle less that of the second,
    aligned on their starts, as a mean square over the square of the recorded swing, summed
    over the three chamber sensors (each cycle's reservoir residual taken relative to its first
    5 ms, as the gap map does). An unmodelled effect repeats from cycle to cycle and cancels;
    what a wrong start leaves is in the first cycle alone (by the second both starts have
    nearly settled: module docstring). A run shorter than
    two cycles: the first cycle's residual itself."""
    two = run.n >= 2 * n
    total = 0.0
    for s in GAP_SENSORS:
        i = SENSOR_INDEX[s]
        r = run.measured[:2 * n, i] - block.measured[:2 * n, i]
        d = _cycle_residual(r, 0, n, s)
        if two:
            d = d - _cycle_residual(r, n, n, s)
        swing = float(np.ptp(run.measured[:n, i])) or 1.0
        total += float(np.mean(d * d)) / swing ** 2
    return total


# A cut run whose commands cannot tell whether the rig ran before the cut (see replay_for) is
# pre-rolled only if that halves its first cycle's misfit (first_cycle_misfit) against a start
# from rest. The risks are not alike: a run from rest pre-rolled would compare a first cycle
# replayed from the wrong state, while a running rig started from rest only spends its first
# cycle as the warm-up, as before the pre-roll. Measured on the 24 forms picked up mid-operation
# of seeds 3307 and 6373 (without command channels, 16 of them): the pre-roll's misfit is 1/3 to
# 1/60 of the start from rest's in 14, 2/3 in one (an out-of-library intake restriction, whose
# misfit is 300 times a null run's either way) and above it in another; on a run from rest with
# quiet samples first the start from rest's is below 1/100 of the pre-roll's. On the 70 runs
# from rest of a harness plan (seed 77, 16 cycles, the same data as each with quiet samples
# first) the pre-roll's misfit was 1.3 to 95 times the start from rest's in 69, and 0.35 in one
# (a pump valve discharge coefficient of 0.081): such a run is pre-rolled unless it was quiet for
# longer than daq.QUIET_CYCLES cycles before its first (AT_REST), as a DAQ started before the
# controller has it.
PREROLL_GAIN = 0.5


def replay_for(run: RunData, cfg: Config) -> tuple[Replay, SampleBlock]:
    """The replay of `run` and its nominal model run. A run cut at its first cycle start
    (daq.start_at_first_cycle put 'trimmed' in its meta):
    - whose recorded commands ran before the cut ('the run starts mid-operation'): pre-rolled;
    - whose first cycle starts later than a running rig's would (AT_REST: quiet for longer than
      daq.QUIET_CYCLES configured cycles): from rest;
    - otherwise (quiet samples first, or a run picked up mid-operation whose commands were
      inferred: the two look alike in the commands) replayed both from rest and pre-rolled,
      pre-rolled only if its first cycle misses the record by less than PREROLL_GAIN of the
      start from rest's (first_cycle_misfit; both in describe()['start_misfit']).
    Any other run starts from rest."""
    trimmed = run.meta.get("trimmed")
    if not trimmed or trimmed.get("why") == AT_REST:
        rest = Replay(run, cfg)
        return rest, rest.simulate()
    pre = Replay(run, cfg, preroll=True)
    pre_nominal = pre.simulate()
    if trimmed.get("why") == MID_OPERATION:
        return pre, pre_nominal
    rest = Replay(run, cfg)
    nominal = rest.simulate()
    n = min(pre.preroll_samples, run.n)
    m = {"from_rest": first_cycle_misfit(run, nominal, n),
         "pre_roll": first_cycle_misfit(run, pre_nominal, n)}
    best, block = ((pre, pre_nominal) if m["pre_roll"] < PREROLL_GAIN * m["from_rest"]
                   else (rest, nominal))
    best.start_misfit = {k: float(f"{v:.4g}") for k, v in m.items()}
    return best, block


def first_cycle_samples(commands, cfg: Config) -> int:
    """The length of a run's first cycle, which starts at sample 0: up to the next cycle start
    (phases.cycle_starts: the first injector opening after a spark), or the configured period (controller.freq_hz) if the run holds no second
    cycle start; rounded to the controller's period grid."""
    starts = cycle_starts(commands)          # starts[0] is sample 0
    k = starts[1] if len(starts) > 1 else sample_index(1.0 / cfg["controller.freq_hz"])
    period = max(1, sample_index(cfg["controller.period_s"]))
    return max(period, int(round(k / period)) * period)   # the tanks are reset between periods
