"""The controller: the seed's Real-Time Workshop diagram (App. C, Fig 6-9) and a closed loop.

Each cycle is the same set of timed pulses, measured from the cycle's start:
  Propane Injector: on at fuel_start, for fuel_dur
  Air Injector:     on at air_start, for air_dur
  Spark:            spark_delay after the later injector closes, for spark_dur
  Exhaust:          exhaust_delay after the spark, for exhaust_dur
plus the propane buffer tank's on/off regulating valve (Fig 6-8), decided once per controller
period from the buffer pressure sensor. `plan` returns the commands for one period in time
order, stamped with the sample at which each takes effect; the plant applies them exactly there.

`Controller` is the one controller: `open_loop` fires the RTW schedule at its fixed frequency
(from t = 0, or on demand with `fire`), `closed_loop` (beyond the seed) holds a reservoir
pressure setpoint by choosing, every controller period, whether to start a cycle and scaling the
injection durations with the error. `hiflpc_ros.lockstep.ControllerLogic` adds the lockstep's
side (answers to the plant's requests, the guarded look-ahead) on top of it.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from .channels import SAMPLE_DT_S, sample_index as _k
from .config import Config, ConfigError
from .protocol import Event, Guard


@dataclass(frozen=True)
class CycleTiming:
    """One cycle's pulses, in samples from the cycle start."""
    period: int
    fuel_on: int
    fuel_off: int
    air_on: int
    air_off: int
    spark_on: int
    spark_off: int
    exh_on: int
    exh_off: int

    @classmethod
    def from_config(cls, cfg: Config) -> "CycleTiming":
        c = cfg.section("controller")
        period = _k(1.0 / c["freq_hz"])
        fuel_on, air_on = _k(c["fuel_start_s"]), _k(c["air_start_s"])
        fuel_off, air_off = fuel_on + _k(c["fuel_dur_s"]), air_on + _k(c["air_dur_s"])
        spark_on = max(fuel_off, air_off) + _k(c["spark_delay_s"])
        spark_off = spark_on + max(1, _k(c["spark_dur_s"]))
        exh_on = spark_on + _k(c["exhaust_delay_s"])
        exh_off = exh_on + _k(c["exhaust_dur_s"])
        if exh_off >= period or spark_off >= period:
            raise ConfigError(
                f"controller timing does not fit one cycle: the exhaust closes at "
                f"{exh_off * SAMPLE_DT_S * 1e3:.1f} ms but a {c['freq_hz']:g} Hz cycle lasts "
                f"{period * SAMPLE_DT_S * 1e3:.1f} ms (shorten controller.exhaust_dur_s)",
                "controller.exhaust_dur_s")
        return cls(period, fuel_on, fuel_off, air_on, air_off, spark_on, spark_off, exh_on, exh_off)

    @property
    def lead_injector(self) -> str:
        """The channel of the injector that opens first in the cycle, at its start (an injector
        with no duration never opens): its opening, and no other, starts a cycle."""
        fuel = self.fuel_off > self.fuel_on
        air = self.air_off > self.air_on
        return "fuel_inj" if fuel and (not air or self.fuel_on <= self.air_on) else "air_inj"

    def events(self, k0: int) -> list[Event]:
        """The pulses of a cycle starting at sample k0, sorted by time (stable)."""
        ev = []
        if self.fuel_off > self.fuel_on:
            ev += [(k0 + self.fuel_on, "fuel_inj", 1.0), (k0 + self.fuel_off, "fuel_inj", 0.0)]
        if self.air_off > self.air_on:
            ev += [(k0 + self.air_on, "air_inj", 1.0), (k0 + self.air_off, "air_inj", 0.0)]
        ev += [(k0 + self.spark_on, "spark", 1.0), (k0 + self.spark_off, "spark", 0.0)]
        if self.exh_off > self.exh_on:
            ev += [(k0 + self.exh_on, "exhaust", 1.0), (k0 + self.exh_off, "exhaust", 0.0)]
        return sorted(ev, key=lambda e: e[0])


class BufferRegulator:
    """On/off propane buffer regulation with hysteresis (Parker Series 9 solenoid)."""

    def __init__(self, p_on_pa: float, p_off_pa: float):
        if p_off_pa <= p_on_pa:
            raise ConfigError("'controller.buf_off_pa' must be above 'controller.buf_on_pa'",
                              "controller.buf_off_pa")
        self.p_on, self.p_off = p_on_pa, p_off_pa
        self.open = False

    def decide(self, p_buf_pa: float) -> float | None:
        """New valve command, or None to leave it as it is."""
        if not self.open and p_buf_pa < self.p_on:
            self.open = True
            return 1.0
        if self.open and p_buf_pa > self.p_off:
            self.open = False
            return 0.0
        return None


MODES = ("open_loop", "closed_loop")


@dataclass(frozen=True)
class ClosedLoopSettings:
    """Closed-loop firing: fire when the reservoir reads below the setpoint and the previous
    cycle is over; injection durations x clip(1 + gain * error / setpoint, min, max), where
    max is lowered (with the cycle timing) as far as needed for the cycle to fit its period."""
    setpoint_pa: float = 5.0e5
    gain: float = 4.0
    scale_min: float = 0.8
    scale_max: float = 1.5

    def check(self) -> None:
        if not 1e5 <= self.setpoint_pa <= 1.5e6:
            raise ConfigError(f"'setpoint_pa' = {self.setpoint_pa} is outside its allowed range "
                              "[100000, 1.5e+06]", "setpoint_pa")
        if not 0.0 <= self.gain <= 100.0:
            raise ConfigError(f"'injection_gain' = {self.gain} is outside [0, 100]", "injection_gain")
        if not 0.1 <= self.scale_min <= self.scale_max <= 3.0:
            raise ConfigError("need 0.1 <= injection_scale_min <= injection_scale_max <= 3",
                              "injection_scale_max")


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ConfigError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}", "mode")


class DecisionLog:
    """The closed loop's decisions, (k0, reservoir reading, injection scale) a cycle: all of
    them (`keep`, for in-process runs and their checks), or their number and the latest LAST
    only (a node closing the loop for hours: a tuple a cycle would grow it ~1.4 MB an hour)."""

    LAST = 100

    def __init__(self, keep: bool = True):
        self.items: list | deque = [] if keep else deque(maxlen=self.LAST)
        self.n = 0

    def append(self, decision: tuple) -> None:
        self.items.append(decision)
        self.n += 1

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        return iter(self.items)

    def truncate(self, n: int) -> None:
        """Back to the first n decisions (a look-ahead's plans undone)."""
        for _ in range(min(self.n - n, len(self.items))):
            self.items.pop()
        self.n = min(n, self.n)


class Controller:
    """Plans the commands of each controller period: the RTW cycle schedule (open loop) or the
    setpoint rule (closed loop), started and stopped on demand, plus the buffer regulator."""

    def __init__(self, cfg: Config, *, mode: str = "open_loop", cycles: int | None = None,
                 autostart: bool = True, closed: ClosedLoopSettings | None = None,
                 keep_decisions: bool = True):
        _check_mode(mode)
        self._keep_decisions = keep_decisions
        self.mode = mode
        self.closed = closed or ClosedLoopSettings()
        self.closed.check()
        self._initial = (cycles, autostart)
        self.set_config(cfg)
        self.reset(0)

    # configuration ----------------------------------------------------------------------------
    def set_config(self, cfg: Config) -> None:
        """New controller timings for cycles that start from now on (ConfigError if invalid)."""
        timing = CycleTiming.from_config(cfg)
        reg = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
        cap = self._scale_cap(cfg, self.closed)
        old = getattr(self, "regulator", None)
        if old is not None:
            reg.open = old.open
        self.cfg, self.timing, self.regulator = cfg, timing, reg
        self.scale_cap = cap
        self._scaled: dict[float, CycleTiming] = {}

    def set_mode(self, mode: str, closed: ClosedLoopSettings | None = None) -> None:
        _check_mode(mode)
        closed = closed or self.closed
        closed.check()
        self.scale_cap = self._scale_cap(self.cfg, closed)
        self.mode, self.closed = mode, closed
        self._scaled = {}

    def _scale_cap(self, cfg: Config, closed: ClosedLoopSettings) -> float:
        """The largest injection scale <= scale_max whose cycle still fits the period."""
        hi = closed.scale_max
        while hi > 1.0:
            try:
                self._timing_for(cfg, hi)
                return hi
            except ConfigError:
                hi = round(hi - 0.05, 2)
        return 1.0

    @staticmethod
    def _timing_for(cfg: Config, scale: float) -> CycleTiming:
        if scale == 1.0:
            return CycleTiming.from_config(cfg)
        return CycleTiming.from_config(cfg.with_values({
            "controller.fuel_dur_s": min(cfg.specs["controller.fuel_dur_s"].max,
                                         cfg["controller.fuel_dur_s"] * scale),
            "controller.air_dur_s": min(cfg.specs["controller.air_dur_s"].max,
                                        cfg["controller.air_dur_s"] * scale)}))

    def reset(self, k: int) -> None:
        """Back to the start-up state, the plant being at sample k."""
        cycles, autostart = self._initial
        self.regulator.open = False
        self.remaining = cycles if cycles else None   # None: unlimited
        self.next_slot: int | None = k if autostart else None
        self.busy_until = k            # the running cycle's slot ends here
        self.pending: list[Event] = []
        self._fire: list[int] = []
        self.fired = 0
        self.decisions = DecisionLog(self._keep_decisions)   # (k0, p_res, scale) a cycle

    # requests from the robot -------------------------------------------------------------------
    def fire(self, n: int) -> None:
        """n > 0: fire n cycles; 0: stop (the cycle under way completes); n < 0: fire until
        stopped (from the next period planned)."""
        self._fire.append(int(n))

    # planning ------------------------------------------------------------------------------------
    def plan(self, k_from: int, k_to: int, p_buf: float | None,
             p_res: float | None = None) -> list[Event]:
        """Commands taking effect in [k_from, k_to), in time order, from the buffer and
        reservoir readings at sample k_from - 1 (None: no reading yet)."""
        return self._plan(k_from, k_to, p_buf, p_res, speculative=False)[0]

    def _plan(self, k_from: int, k_to: int, p_buf: float | None, p_res: float | None,
              speculative: bool) -> tuple[list[Event], list[Guard]]:
        """One period. Speculative: as planned without the readings at k_from, plus the
        guards under which the decisions with them would be the same."""
        ev: list[Event] = []
        guards: list[Guard] = []
        if speculative:  # the regulator leaves the valve as it is iff ...
            r = self.regulator
            guards.append((k_from, "buffer", -math.inf, r.p_off) if r.open
                          else (k_from, "buffer", r.p_on, math.inf))
        elif p_buf is not None:
            v = self.regulator.decide(p_buf)
            if v is not None:
                ev.append((k_from, "buf_valve", v))
        for n in self._fire:
            if n == 0:
                self.next_slot = None
            else:
                self.remaining = n if n > 0 else None
                if self.next_slot is None:
                    self.next_slot = max(k_from, self.busy_until)
        self._fire = []
        if self.mode == "open_loop":
            self._slots_open_loop(k_to)
        else:
            g = self._slot_closed_loop(k_from, k_to, p_res, speculative)
            if g is not None:
                guards.append(g)
        ev += [e for e in self.pending if k_from <= e[0] < k_to]
        self.pending = [e for e in self.pending if e[0] >= k_to]
        return sorted(ev, key=lambda e: e[0]), guards

    def _start_cycle(self, k0: int, timing: CycleTiming) -> None:
        self.pending += timing.events(k0)
        self.fired += 1
        self.busy_until = k0 + timing.period
        if self.remaining is not None:
            self.remaining -= 1

    def _slots_open_loop(self, k_to: int) -> None:
        while self.next_slot is not None and self.next_slot < k_to:
            if self.remaining is not None and self.remaining <= 0:
                self.next_slot = None
                break
            k0 = self.next_slot
            self._start_cycle(k0, self.timing)
            self.next_slot = k0 + self.timing.period

    def _slot_closed_loop(self, k_from: int, k_to: int, p_res: float | None,
                          speculative: bool) -> Guard | None:
        """Fire a cycle in this period if the reservoir reads below the setpoint. Speculative:
        no cycle, guarded by the reservoir staying at or above the setpoint."""
        if self.next_slot is None:
            return None
        if self.remaining is not None and self.remaining <= 0:
            self.next_slot = None
            return None
        k0 = max(self.next_slot, k_from)
        if k0 >= k_to:
            return None
        sp = self.closed.setpoint_pa
        if speculative:
            return (k_from, "reservoir", sp, math.inf)
        if p_res is not None and p_res >= sp:
            return None  # above the setpoint: no cycle this period; look again next period
        if p_res is None:
            scale = 1.0
        else:
            s = self.closed
            hi = self.scale_cap
            scale = min(hi, max(min(s.scale_min, hi), 1.0 + s.gain * (sp - p_res) / sp))
            scale = round(scale, 2)
        timing = self._scaled.get(scale)
        if timing is None:
            timing = self._scaled[scale] = self._timing_for(self.cfg, scale)
        self.decisions.append((k0, p_res, scale))
        self._start_cycle(k0, timing)
        self.next_slot = k0 + timing.period
        return None
