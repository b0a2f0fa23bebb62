"""Parameters: load `config/*.yaml`, validate ranges, apply dotted-key overrides.

A config file is a two-level mapping `section: {key: {value, min, max, source}}`. The flat key is
`section.key` (the same name as the ROS parameter). A file given by the user may hold only
`section: {key: value}` pairs; they override the packaged defaults and are range-checked against
them. Values are floats; units are in the key names.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import yaml


class ConfigError(ValueError):
    """A parameter is unknown, malformed or outside its allowed range."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class Spec:
    """What the packaged config says about one parameter."""
    key: str
    default: float
    min: float
    max: float
    source: str


def default_config_path() -> Path:
    """The packaged config: the repository's `config/` or the install space's share dir."""
    env = os.environ.get("HIFLPC_CONFIG")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for base in (here.parents[2] / "config", ):
        if (base / "hiflpc.yaml").exists():
            return base / "hiflpc.yaml"
    try:  # installed by colcon: <prefix>/share/hiflpc_ros/config/hiflpc.yaml
        from ament_index_python.packages import get_package_share_directory
        p = Path(get_package_share_directory("hiflpc_ros")) / "config" / "hiflpc.yaml"
        if p.exists():
            return p
    except Exception:  # noqa: BLE001 - ament index absent outside a ROS install
        pass
    raise ConfigError("cannot find the packaged config/hiflpc.yaml (set HIFLPC_CONFIG)")


def _read_yaml(path: Path) -> Mapping:
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: a config must be a mapping of sections")
    return data


def load_specs(path: Path | None = None) -> dict[str, Spec]:
    """The parameter specifications (defaults, ranges, sources) of the packaged config."""
    path = Path(path) if path else default_config_path()
    specs: dict[str, Spec] = {}
    for section, entries in _read_yaml(path).items():
        if not isinstance(entries, Mapping):
            raise ConfigError(f"{path}: section '{section}' must be a mapping")
        for key, entry in entries.items():
            flat = f"{section}.{key}"
            if not isinstance(entry, Mapping) or not {"value", "min", "max"} <= set(entry):
                raise ConfigError(f"{path}: '{flat}' needs value, min and max", flat)
            spec = Spec(flat, float(entry["value"]), float(entry["min"]), float(entry["max"]),
                        str(entry.get("source", "")))
            if not spec.min <= spec.default <= spec.max:
                raise ConfigError(f"{path}: default of '{flat}' is outside [{spec.min}, {spec.max}]", flat)
            specs[flat] = spec
    return specs


def parse_value(key: str, text) -> float:
    """A float from a command-line or YAML value, with the key named on failure."""
    if isinstance(text, bool):
        return float(text)
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ConfigError(f"'{key}': '{text}' is not a number", key) from None
    return value


class Config(Mapping):
    """An immutable, validated set of parameter values keyed by dotted names."""

    def __init__(self, specs: Mapping[str, Spec], values: Mapping[str, float] | None = None):
        self.specs = dict(specs)
        self._values = {k: s.default for k, s in self.specs.items()}
        for key, value in (values or {}).items():
            self._values[key] = self.check(key, value)

    # Mapping interface
    def __getitem__(self, key):
        return self._values[key]

    def __iter__(self):
        return iter(self._values)

    def __len__(self):
        return len(self._values)

    def check(self, key: str, value) -> float:
        """Validate one value; returns it as float or raises ConfigError naming key and range."""
        spec = self.specs.get(key)
        if spec is None:
            close = [k for k in self.specs if k.split(".")[-1] == key.split(".")[-1]]
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"unknown parameter '{key}'{hint}", key)
        v = parse_value(key, value)
        if not math.isfinite(v) or not spec.min <= v <= spec.max:
            raise ConfigError(f"'{key}' = {value} is outside its allowed range "
                              f"[{spec.min:g}, {spec.max:g}]", key)
        return v

    def with_values(self, values: Mapping[str, object]) -> "Config":
        """A new Config with some values replaced (each validated)."""
        merged = dict(self._values)
        for k, v in values.items():
            merged[k] = self.check(k, v)
        return Config(self.specs, merged)

    def section(self, name: str) -> dict[str, float]:
        """{key: value} of one section, without the section prefix."""
        pre = name + "."
        return {k[len(pre):]: v for k, v in self._values.items() if k.startswith(pre)}

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)


def parse_set_args(items: Iterable[str]) -> dict[str, str]:
    """`KEY=VALUE` strings from the command line into a dict (values still text)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set '{item}': expected KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, object] | None = None,
                specs_path: str | Path | None = None) -> Config:
    """Packaged defaults, then a user's YAML file (flat or two-level), then overrides."""
    cfg = Config(load_specs(specs_path))
    if path:
        data = _read_yaml(Path(path))
        flat: dict[str, object] = {}
        for section, entries in data.items():
            if isinstance(entries, Mapping):
                for key, entry in entries.items():
                    value = entry.get("value") if isinstance(entry, Mapping) else entry
                    flat[f"{section}.{key}"] = value
            else:
                flat[str(section)] = entries
        try:
            cfg = cfg.with_values(flat)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}", exc.key) from None
    if overrides:
        cfg = cfg.with_values(overrides)
    return cfg
