"""The effect classes: Param, Effect, PlantEffect, ConfigEffect, SensorEffect."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable

import numpy as np

from ...core.channels import PRESSURE_SENSORS, SAMPLE_DT_S
from ...core.config import Config, ConfigError

# Reference pressure of each sensor, for the bounds of offset-like parameters: the working
# level it reads on the rig (seed ch. 6: ~2 MPa combustion peaks, ~1 MPa compression peaks,
# ~0.6 MPa reservoir, ~0.23 MPa buffer).
REFERENCE_PA = {"combustion": 2.0e6, "compression": 1.0e6, "reservoir": 6.0e5, "buffer": 2.3e5}
DIAGNOSED_SENSORS = PRESSURE_SENSORS  # the sensors the diagnosis compares


@dataclass(frozen=True)
class Param:
    """One effect parameter: bounds for the fit; `draw_lo`/`draw_hi` (default lo/hi) and
    `log` for the harness's random magnitude; `step` > 0 for a quantised parameter; `phase`
    for a time the cycle's phase moves alike (an ignition delay): where the phase is inferred
    from the pressures, a value within the phase's resolution cannot be told from an error in
    it (selection.unresolved)."""
    name: str
    lo: float
    hi: float
    unit: str = ""
    doc: str = ""
    draw_lo: float | None = None
    draw_hi: float | None = None
    log: bool = False
    step: float = 0.0
    phase: bool = False

    def clip(self, v: float) -> float:
        v = min(max(float(v), self.lo), self.hi)
        if self.step > 0:
            v = self.lo + round((v - self.lo) / self.step) * self.step
        return v


class Effect:
    """Base of all candidate effects. Subclass PlantEffect or SensorEffect."""
    id: str = ""
    kind: str = ""
    params: tuple[Param, ...] = ()
    sensors: tuple[str, ...] = ()   # sensor effects: the sensors it may apply to
    description: str = ""
    source: str = ""                # where the seed motivates it

    def param_specs(self, cfg: Config, sensor: str | None = None) -> tuple[Param, ...]:
        """Parameters with their bounds for this config (and sensor)."""
        return self.params

    def nominal(self, cfg: Config, sensor: str | None = None) -> dict[str, float]:
        """The parameter values at which the augmented model is the nominal model."""
        raise NotImplementedError

    def draw(self, rng: np.random.Generator, cfg: Config, sensor: str | None = None) -> dict:
        """A random magnitude for the withheld-effect study (within the bounds)."""
        out = {}
        for p in self.param_specs(cfg, sensor):
            lo = p.lo if p.draw_lo is None else p.draw_lo
            hi = p.hi if p.draw_hi is None else p.draw_hi
            v = math.exp(rng.uniform(math.log(lo), math.log(hi))) if p.log else rng.uniform(lo, hi)
            out[p.name] = p.clip(v)
        return out

    def check(self, values: dict, cfg: Config, sensor: str | None = None) -> dict[str, float]:
        """Complete and validate a parameter dict (missing names take their nominal value)."""
        specs = {p.name: p for p in self.param_specs(cfg, sensor)}
        unknown = set(values) - set(specs)
        if unknown:
            raise ConfigError(f"effect '{self.id}': unknown parameter {sorted(unknown)[0]!r} "
                              f"(known: {', '.join(specs)})")
        out = dict(self.nominal(cfg, sensor))
        for k, v in values.items():
            p = specs[k]
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"effect '{self.id}': {k} = {v!r} is not a number") from None
            if not (math.isfinite(v) and p.lo <= v <= p.hi):
                raise ConfigError(f"effect '{self.id}': {k} = {v:g} is outside its bounds "
                                  f"[{p.lo:g}, {p.hi:g}] {p.unit}")
            out[k] = p.clip(v)
        return out

    def describe(self) -> dict:
        return {"id": self.id, "kind": self.kind, "sensors": list(self.sensors),
                "params": [{"name": p.name, "lo": p.lo, "hi": p.hi, "unit": p.unit}
                           for p in self.params],
                "description": self.description, "source": self.source}


class PlantEffect(Effect):
    """An effect inside the model: `overrides` returns config values (dotted keys)."""
    kind = "plant"

    def overrides(self, values: dict, cfg: Config) -> dict[str, float]:
        raise NotImplementedError

    def config_values(self, values: dict, cfg: Config, sensor=None):
        """(config keys and values that switch this effect on at `values`, a note): what
        `hiflpc diagnose --emit-config` writes."""
        return self.overrides(values, cfg), ""


class ConfigEffect(PlantEffect):
    """A plant effect whose parameters are config values, one key each (or several keys set
    to the same value). Nominal = the config's own values; bounds are clipped to the config's
    allowed ranges."""

    def __init__(self, id: str, keys: dict[str, str | tuple[str, ...]], params: Iterable[Param],
                 description: str = "", source: str = "", draw_fn=None):
        self.id = id
        self.keys = {k: (v,) if isinstance(v, str) else tuple(v) for k, v in keys.items()}
        self.params = tuple(params)
        self.description = description
        self.source = source
        self._draw_fn = draw_fn

    def param_specs(self, cfg, sensor=None):
        out = []
        for p in self.params:
            spec = cfg.specs[self.keys[p.name][0]]
            lo, hi = max(p.lo, spec.min), min(p.hi, spec.max)
            nom = cfg[self.keys[p.name][0]]
            lo, hi = min(lo, nom), max(hi, nom)
            out.append(replace(p, lo=lo, hi=hi))
        return tuple(out)

    def nominal(self, cfg, sensor=None):
        return {p.name: float(cfg[self.keys[p.name][0]]) for p in self.params}

    def overrides(self, values, cfg):
        return {key: float(values[name]) for name, keys in self.keys.items() for key in keys}

    def draw(self, rng, cfg, sensor=None):
        if self._draw_fn is not None:
            out = self._draw_fn(rng, self.nominal(cfg))
            specs = {p.name: p for p in self.param_specs(cfg)}
            return {k: specs[k].clip(v) for k, v in out.items()}
        return super().draw(rng, cfg, sensor)


class SensorEffect(Effect):
    """An effect on one sensor's reading. `transform(values, cfg, x, true, commands, t_s,
    state)` maps the model's reading x of this sensor (after its configured bandwidth) over a
    block of samples to what the augmented sensor reports; `state` persists across blocks."""
    kind = "sensor"
    sensors = DIAGNOSED_SENSORS
    # where along a sensor's chain the effect acts (core.sensors.STAGE_ORDER); several effects
    # on one sensor are applied in this order; a plugin's effect acts after the built-in ones
    order = 99

    def transform(self, values, cfg, x, true, commands, t_s, state):
        raise NotImplementedError

    def config_values(self, values, cfg, sensor):
        """(the `sensors.*` config keys and values that reproduce this effect, a note), or None
        when no config key can (an effect of one's own: it lives in its plugin)."""
        return None

    def initial_level(self, values, cfg, x: float, commands=None, samples: int = 0) -> float:
        """The pressure this sensor reads as x on a steady signal: the mean of its first
        `samples` readings (0: its reading at sample 0) of a run driven by `commands` (the
        inverse of the transform there). The replay takes the run's initial reservoir pressure
        from the reservoir sensor, so a reservoir sensor effect changes that initial state too
        (identity by default)."""
        return x

    def apply(self, values, cfg, x, true, commands, t_s=None) -> np.ndarray:
        """The transform over a whole run at once (a fresh state)."""
        if t_s is None:
            t_s = np.arange(x.shape[0]) * SAMPLE_DT_S
        return self.transform(values, cfg, np.ascontiguousarray(x, dtype=float), true, commands,
                              t_s, {})

