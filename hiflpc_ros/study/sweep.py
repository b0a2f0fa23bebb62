"""The sweep: which config values each study point gets, and the parameters derived from them.

`KEY=START:STOP:N` sweeps one config key over N evenly spaced values (START and STOP included);
several sweeps form their Cartesian product. Presets are the seed's three studies (ch. 6.6),
defined relative to the base config's prototype values so that they follow a re-calibration:
- fig6-14: piston.a2_m2 from 100 to 2500 mm^2 (the seed's axis 0-2500 mm^2; the friction of a
  vanishing bore diverges, so the first point is 100 mm^2);
- fig6-15: piston.l2_m from 250 to 6000 mm (the seed's 0-6000 mm);
- fig6-16: diaphragm.stiffness_scale from 0.1 to 1.8 x the prototype's (the seed's 0-1.8; a
  diaphragm of no stiffness never returns the piston).

Derived per point (unless the sweep sets them itself):
- piston.inertance_kg_m4 = I_ends + rho L2 / A2, where I_ends = I - rho L2 / A2 of the base
  config (the hemispherical ends' share, ch. 5 Eq 17: rho (L1/A1 + L3/A3));
- device mass = the prototype's as tested (2.6 kg, ch. 6.3) - rho A2 L2 (base) + rho A2 L2
  (point): the piston liquid of the point in place of the prototype's.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..core.config import Config, ConfigError, parse_value


@dataclass(frozen=True)
class Sweep:
    key: str
    values: tuple[float, ...]


@dataclass(frozen=True)
class Preset:
    name: str
    key: str
    start: float          # relative to the base config's value unless absolute
    stop: float
    n: int
    absolute: bool        # start/stop in the key's own unit
    axis: str             # x-axis label (the seed's)
    scale: float          # plot unit per SI unit (the seed's mm, mm^2 or x prototype)
    seed: str             # the seed's finding, for the report


PRESETS = {
    "fig6-14": Preset("fig6-14", "piston.a2_m2", 100e-6, 2500e-6, 25, True,
                      "inertance tube cross-sectional area A2 [mm^2]", 1e6,
                      "power density and efficiency peak together near 559 mm^2 (about 2x the "
                      "prototype's 285 mm^2); small A2 loses to piston friction, large A2 to the "
                      "check valve closing late (backflow)"),
    "fig6-15": Preset("fig6-15", "piston.l2_m", 0.25, 6.0, 24, True,
                      "inertance tube length L2 [mm]", 1e3,
                      "both fall for short tubes (check valve too slow); power density falls for "
                      "long tubes; lengthening the prototype's tube does not help"),
    "fig6-16": Preset("fig6-16", "diaphragm.stiffness_scale", 0.1, 1.8, 18, False,
                      "diaphragm stiffness (normalized to the prototype's)", None,
                      "efficiency falls as stiffness rises; power density rises up to about the "
                      "prototype's stiffness and falls beyond, where full pumping is no longer "
                      "reached"),
}


def parse_sweep(text: str, base: Config) -> Sweep:
    """`KEY=START:STOP:N` into a Sweep; every value range-checked against the config."""
    if "=" not in text:
        raise ConfigError(f"--sweep '{text}': expected KEY=START:STOP:N")
    key, spec = (s.strip() for s in text.split("=", 1))
    parts = spec.split(":")
    if len(parts) != 3:
        raise ConfigError(f"--sweep '{text}': expected KEY=START:STOP:N (three fields after '=')", key)
    start, stop = parse_value(key, parts[0]), parse_value(key, parts[1])
    try:
        n = int(parts[2])
    except ValueError:
        raise ConfigError(f"--sweep '{text}': N = '{parts[2]}' is not a whole number", key) from None
    if n < 1:
        raise ConfigError(f"--sweep '{text}': N must be at least 1", key)
    if n == 1 and start != stop:
        raise ConfigError(f"--sweep '{text}': one point needs START = STOP", key)
    values = tuple(float(v) for v in np.linspace(start, stop, n)) if n > 1 else (float(start),)
    for v in values:
        base.check(key, v)  # unknown key or out of range: ConfigError naming both
    return Sweep(key, values)


def preset_sweep(name: str, base: Config, n: int | None = None) -> Sweep:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    p = PRESETS[name]
    ref = 1.0 if p.absolute else base[p.key]
    n = p.n if n is None else n
    if n < 2:
        raise ConfigError(f"--points: a preset needs at least 2 points, not {n}")
    values = tuple(float(v) * ref for v in np.linspace(p.start, p.stop, n))
    for v in values:
        base.check(p.key, v)
    return Sweep(p.key, values)


def derived(base: Config, values: dict[str, float]) -> dict[str, float]:
    """The config overrides of one point: its swept values and the inertance they imply."""
    ov = dict(values)
    if ({"piston.a2_m2", "piston.l2_m"} & set(values)) and "piston.inertance_kg_m4" not in values:
        rho = values.get("piston.rho_kg_m3", base["piston.rho_kg_m3"])
        a2 = values.get("piston.a2_m2", base["piston.a2_m2"])
        l2 = values.get("piston.l2_m", base["piston.l2_m"])
        ends = base["piston.inertance_kg_m4"] - base["piston.rho_kg_m3"] * base["piston.l2_m"] / base["piston.a2_m2"]
        ov["piston.inertance_kg_m4"] = ends + rho * l2 / a2
    return ov


def device_mass(base: Config, cfg: Config, mass_as_tested_kg: float) -> float:
    """The device's mass with the point's piston liquid in place of the prototype's."""
    liquid = lambda c: c["piston.rho_kg_m3"] * c["piston.a2_m2"] * c["piston.l2_m"]  # noqa: E731
    return mass_as_tested_kg - liquid(base) + liquid(cfg)


def grid(sweeps: list[Sweep]) -> list[dict[str, float]]:
    """The Cartesian product of the sweeps, the first key varying slowest."""
    keys = [s.key for s in sweeps]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"a key is swept twice: {', '.join(keys)}")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(s.values for s in sweeps))]
