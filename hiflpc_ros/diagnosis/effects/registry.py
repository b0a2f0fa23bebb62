"""The registry of effects: built-ins, `register_effect`, plugins and entry points, and the
(effect, sensor) candidates the diagnosis tries."""
from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ...core.channels import SENSOR_NAMES
from ...core.config import ConfigError
from .base import DIAGNOSED_SENSORS, Effect
from .plant import plant_library
from .sensor import SensorDeadVolume, SensorGain, SensorLag, SensorOffsetJump

# --- registry ---------------------------------------------------------------------------------

_REGISTRY: dict[str, Effect] = {}
_ENTRY_POINTS_LOADED = False
ENTRY_POINT_GROUP = "hiflpc_ros.effects"


def register_effect(effect: Effect, replace: bool = False) -> Effect:
    """Add an effect to the library (the extension point)."""
    if not isinstance(effect, Effect):
        raise TypeError(f"register_effect needs an Effect, got {type(effect).__name__}")
    if not effect.id or not isinstance(effect.id, str):
        raise ValueError("an effect needs a non-empty string id")
    if effect.kind not in ("plant", "sensor"):
        raise ValueError(f"effect '{effect.id}': kind must be 'plant' or 'sensor'")
    bad = [s for s in effect.sensors if s not in SENSOR_NAMES]
    if bad:
        raise ValueError(f"effect '{effect.id}': unknown sensor {bad[0]!r}")
    if effect.id in _REGISTRY and not replace:
        raise ValueError(f"effect '{effect.id}' is already registered")
    _REGISTRY[effect.id] = effect
    return effect


def unregister_effect(effect_id: str) -> None:
    _REGISTRY.pop(effect_id, None)


for _e in [SensorOffsetJump(), SensorGain(), SensorLag(), SensorDeadVolume()] + plant_library():
    register_effect(_e)
BUILTIN_IDS = tuple(_REGISTRY)


def _accept(obj) -> None:
    if isinstance(obj, Effect):
        if obj.id not in _REGISTRY:
            register_effect(obj)
    elif isinstance(obj, (list, tuple)):
        for o in obj:
            _accept(o)
    elif callable(obj):
        _accept(obj())


def load_entry_points() -> list[str]:
    """Effects published by installed distributions (group `hiflpc_ros.effects`)."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return []
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points
    names = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()
        if not isinstance(obj, type(sys)):
            _accept(obj)
        names.append(ep.name)
    return names


def load_plugin(spec: str) -> None:
    """Import a plugin (a dotted module name or a .py path) that registers effects."""
    if spec.endswith(".py") or "/" in spec or Path(spec).is_file():
        path = Path(spec)
        if not path.exists():
            raise ConfigError(f"--plugin {spec}: no such file")
        if path.suffix != ".py" or not path.is_file():
            raise ConfigError(f"--plugin {spec}: not a Python module (a .py file or a dotted "
                              "module name that registers effects)")
        name = f"hiflpc_plugin_{path.stem}"
        mod_spec = importlib.util.spec_from_file_location(name, path)
        if mod_spec is None or mod_spec.loader is None:
            raise ConfigError(f"--plugin {spec}: cannot be loaded as a Python module")
        mod = importlib.util.module_from_spec(mod_spec)
        sys.modules[name] = mod
        try:
            mod_spec.loader.exec_module(mod)
        except Exception as exc:  # noqa: BLE001 - a user's plugin: report, do not crash
            sys.modules.pop(name, None)
            raise ConfigError(f"--plugin {spec}: {type(exc).__name__}: {exc}") from exc
        return
    try:
        importlib.import_module(spec)
    except ImportError as exc:
        raise ConfigError(f"--plugin {spec}: cannot import: {exc}") from exc


def library() -> dict[str, Effect]:
    """All registered effects, built-ins first."""
    load_entry_points()
    return dict(_REGISTRY)


def get_effect(effect_id: str) -> Effect:
    lib = library()
    if effect_id not in lib:
        raise ConfigError(f"unknown effect '{effect_id}' (known: {', '.join(lib)})")
    return lib[effect_id]


@dataclass
class Candidate:
    """An effect bound to one sensor (sensor effects) or to the plant."""
    effect: Effect
    sensor: str | None = None

    @property
    def label(self) -> str:
        return self.effect.id + (f":{self.sensor}" if self.sensor else "")


def candidates(effect_ids: Iterable[str] | None = None) -> list[Candidate]:
    """Every (effect, sensor) pair of the library, or of the listed effect ids."""
    lib = library()
    ids = list(lib) if effect_ids is None else list(effect_ids)
    out = []
    for i in ids:
        e = get_effect(i)
        if e.kind == "sensor":
            out += [Candidate(e, s) for s in e.sensors if s in DIAGNOSED_SENSORS]
        else:
            out.append(Candidate(e))
    return out

