"""Switching an effect on: `hiflpc simulate --effect`, synthetic data."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...core.channels import SENSOR_INDEX
from ...core.config import Config, ConfigError
from .base import Effect
from .registry import get_effect

@dataclass
class ActiveEffect:
    """An effect with its parameter values, ready to switch on in a Simulator."""
    effect: Effect
    values: dict
    sensor: str | None = None

    def overrides(self, cfg: Config) -> dict:
        return self.effect.overrides(self.values, cfg) if self.effect.kind == "plant" else {}

    def install(self, sim) -> None:
        """Append this sensor effect to a Simulator's SensorBank (core transform hook)."""
        if self.effect.kind != "sensor":
            return
        idx = SENSOR_INDEX[self.sensor]
        state: dict = {}
        eff, vals, cfg = self.effect, self.values, sim.cfg

        def fn(i, t_s, true, commands, x):
            if i != idx:
                return x
            return eff.transform(vals, cfg, np.ascontiguousarray(x, dtype=float), true, commands,
                                 t_s, state)
        sim.sensors.add_transform(fn)


def parse_effect_arg(text: str, cfg: Config) -> ActiveEffect:
    """`ID[:SENSOR]=NAME=VALUE,NAME=VALUE` (or `ID[:SENSOR]` alone: nominal values)."""
    head, _, rest = text.partition("=")
    eid, _, sensor = head.strip().partition(":")
    eff = get_effect(eid.strip())
    sensor = sensor.strip() or None
    if eff.kind == "sensor":
        if sensor is None:
            if len(eff.sensors) == 1:
                sensor = eff.sensors[0]
            else:
                raise ConfigError(f"--effect {text}: '{eff.id}' is a sensor effect: name the "
                                  f"sensor ({eff.id}:{'|'.join(eff.sensors)})")
        if sensor not in eff.sensors:
            raise ConfigError(f"--effect {text}: '{eff.id}' applies to {', '.join(eff.sensors)}, "
                              f"not {sensor!r}")
    elif sensor is not None:
        raise ConfigError(f"--effect {text}: '{eff.id}' is a plant effect; it names no sensor")
    values = {}
    if rest.strip():
        for item in rest.split(","):
            k, eq, v = item.partition("=")
            if not eq:
                raise ConfigError(f"--effect {text}: expected NAME=VALUE, got {item!r}")
            values[k.strip()] = v.strip()
    return ActiveEffect(eff, eff.check(values, cfg, sensor), sensor)
