"""The Real-Time Workshop controller (seed App. C, Fig 6-9) as a ROS-free planner.

Each cycle is the same set of timed pulses, measured from the cycle's start:
  Propane Injector: on at fuel_start, for fuel_dur
  Air Injector:     on at air_start, for air_dur
  Spark:            spark_delay after the later injector closes, for spark_dur
  Exhaust:          exhaust_delay after the spark, for exhaust_dur
plus the propane buffer tank's on/off regulating valve (Fig 6-8), decided once per controller
period from the buffer pressure sensor. `plan` returns the commands for one period in time
order, stamped with the sample at which each takes effect; the plant applies them exactly there.
"""
from __future__ import annotations

from dataclasses import dataclass

from .channels import SAMPLE_DT_S
from .config import Config, ConfigError

Event = tuple[int, str, float]  # (sample index, command channel, value)


def _k(t_s: float) -> int:
    return int(round(t_s / SAMPLE_DT_S))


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


class RtwController:
    """Open-loop firing at a fixed frequency, started and stopped on demand."""

    def __init__(self, cfg: Config, cycles: int | None = None, start_k: int = 0):
        self.timing = CycleTiming.from_config(cfg)
        self.period = max(1, _k(cfg["controller.period_s"]))
        self.regulator = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
        self.cycles = cycles            # None: fire until stopped
        self.start_k: int | None = start_k
        self.stop_k: int | None = None
        self._draw: list[Event] = []

    def start(self, k: int) -> None:
        """Fire cycles from sample k on (the next cycle boundary if already running)."""
        if self.start_k is None or (self.stop_k is not None and k >= self.stop_k):
            self.start_k, self.stop_k = k, None

    def stop(self, k: int) -> None:
        """No cycle starts at or after sample k; a cycle already started completes."""
        self.stop_k = k

    def set_draw(self, k: int, kg_s: float) -> None:
        self._draw.append((k, "draw_kg_s", float(kg_s)))

    def cycle_starts(self, k_from: int, k_to: int) -> list[int]:
        """Start samples of the cycles whose pulses overlap [k_from, k_to)."""
        if self.start_k is None:
            return []
        T = self.timing.period
        first = max(0, (k_from - self.start_k) // T)
        out = []
        c = first
        while self.start_k + c * T < k_to:
            k0 = self.start_k + c * T
            if (self.cycles is not None and c >= self.cycles) or (
                    self.stop_k is not None and k0 >= self.stop_k):
                break
            out.append(k0)
            c += 1
        return out

    def plan(self, k_from: int, k_to: int, p_buf_pa: float | None) -> list[Event]:
        """Commands taking effect in [k_from, k_to), in time order."""
        ev: list[Event] = []
        if p_buf_pa is not None:
            v = self.regulator.decide(p_buf_pa)
            if v is not None:
                ev.append((k_from, "buf_valve", v))
        ev += [e for e in self._draw if k_from <= e[0] < k_to]
        self._draw = [e for e in self._draw if e[0] >= k_to]
        for k0 in self.cycle_starts(k_from, k_to):
            ev += [e for e in self.timing.events(k0) if k_from <= e[0] < k_to]
        return sorted(ev, key=lambda e: e[0])
