"""The library of candidate unmodelled effects, and the extension point for one's own.

An effect is an augmentation of the model (a *plant* effect: config values that switch on a
mechanism the nominal model leaves out) or of one sensor (a *sensor* effect: a transform of the
sensor's reading). Each has named parameters with bounds; the nominal model is one point of its
parameter space (`nominal`), so "how much of the gap does it close" is always measured from the
same baseline. `draw` gives the magnitudes the withheld-effect study uses (harness.py): random,
within the bounds, and large enough to matter on a rig.

Extension point (no package edit needed)
----------------------------------------
Define an Effect and register it, in a module that `hiflpc diagnose --plugin MODULE` imports
(a dotted module name or a path to a .py file), or that a distribution exposes as an entry point
in the group `hiflpc_ros.effects` (the entry point may name an Effect, a list of them, a
function returning them, or a module that registers them on import):

    from hiflpc_ros.diagnosis.effects import ConfigEffect, SensorEffect, Param, register_effect

    register_effect(ConfigEffect(
        "exhaust_restriction", {"area_m2": "valves.exh_area_m2"},
        [Param("area_m2", 1e-5, 7.854e-5, "m^2")], "exhaust valve smaller than drawn"))

    class Hysteresis(SensorEffect):          # or a sensor effect: transform one sensor column
        id, sensors = "sensor_hysteresis", ("compression",)
        params = (Param("band_pa", 0.0, 2e4, "Pa"),)
        def transform(self, v, cfg, x, true, commands, t_s, state): ...
    register_effect(Hysteresis())

`transform` receives consecutive blocks of one run in order (state: a dict that persists from
block to block), so the same code serves the vectorised whole-run fit and `hiflpc simulate
--effect` (core SensorBank transform hook).
"""
from __future__ import annotations

import importlib
import importlib.util
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from numba import njit

from ..core.channels import C, O, SAMPLE_DT_S, SENSOR_NAMES
from ..core.config import Config, ConfigError
from ..core.sensors import lowpass

# Reference pressure of each sensor, for the bounds of offset-like parameters: the working
# level it reads on the rig (seed ch. 6: ~2 MPa combustion peaks, ~1 MPa compression peaks,
# ~0.6 MPa reservoir, ~0.23 MPa buffer).
REFERENCE_PA = {"combustion": 2.0e6, "compression": 1.0e6, "reservoir": 6.0e5, "buffer": 2.3e5}
DIAGNOSED_SENSORS = ("combustion", "compression", "reservoir")


@dataclass(frozen=True)
class Param:
    """One effect parameter: bounds for the fit; `draw_lo`/`draw_hi` (default lo/hi) and
    `log` for the harness's random magnitude; `step` > 0 for a quantised parameter."""
    name: str
    lo: float
    hi: float
    unit: str = ""
    doc: str = ""
    draw_lo: float | None = None
    draw_hi: float | None = None
    log: bool = False
    step: float = 0.0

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
            out.append(Param(p.name, lo, hi, p.unit, p.doc, p.draw_lo, p.draw_hi, p.log, p.step))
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

    def transform(self, values, cfg, x, true, commands, t_s, state):
        raise NotImplementedError

    def initial_level(self, values, cfg, x: float) -> float:
        """The pressure this sensor reads as x on a steady signal before any event (the
        inverse of the transform there). The replay takes the run's initial reservoir
        pressure from the reservoir sensor, so a reservoir sensor effect changes that initial
        state too (identity by default)."""
        return x

    def apply(self, values, cfg, x, true, commands, t_s=None) -> np.ndarray:
        """The transform over a whole run at once (a fresh state)."""
        if t_s is None:
            t_s = np.arange(x.shape[0]) * SAMPLE_DT_S
        return self.transform(values, cfg, np.ascontiguousarray(x, dtype=float), true, commands,
                              t_s, {})


# --- compiled helpers for the sensor effects --------------------------------------------------

@njit(cache=True)
def _decaying_steps(w, a, z):
    """o[i] = a o[i-1] + w[i]: a sum of steps w[i] that decay by a per sample; z carries o."""
    o = np.empty_like(w)
    s = z[0]
    for i in range(w.shape[0]):
        s = a * s + w[i]
        o[i] = s
    z[0] = s
    return o


@njit(cache=True)
def _dead_volume(x, v, v_seal, s, gam, st):
    """The recessed sensor (see SensorDeadVolume). st = [sealed, p_seal]."""
    out = np.empty_like(x)
    sealed, p_seal = st[0], st[1]
    for i in range(x.shape[0]):
        if v[i] < v_seal:
            if sealed == 0.0:
                sealed, p_seal = 1.0, x[i]
            r = 1.0 - s * (v_seal - v[i])
            if r < 0.1:
                r = 0.1
            out[i] = p_seal * r ** (-gam)
        else:
            sealed = 0.0
            out[i] = x[i]
    st[0], st[1] = sealed, p_seal
    return out


def _edges(cmd: np.ndarray, prev: float) -> np.ndarray:
    on = cmd > 0
    before = np.concatenate([[prev > 0], on[:-1]])
    return (on & ~before).astype(float)


class SensorOffsetJump(SensorEffect):
    id = "sensor_offset_jump"
    description = ("DC offset steps at the spark and at each injector opening (coil currents "
                   "coupling into the transducer), each decaying with time constant tau_s")
    source = "ch. 7.1 (large DC offset jumps on the Optrand sensor), Fig 6-11 spark noise"
    params = (Param("spark_step_pa", -1.0, 1.0, "Pa"), Param("inj_step_pa", -1.0, 1.0, "Pa"),
              Param("tau_s", 2e-3, 2.0, "s", log=True))

    def param_specs(self, cfg, sensor=None):
        r = REFERENCE_PA[sensor or "combustion"]
        return (Param("spark_step_pa", -0.03 * r, 0.03 * r, "Pa", "offset step at the spark"),
                Param("inj_step_pa", -0.03 * r, 0.03 * r, "Pa", "offset step at an injector opening"),
                Param("tau_s", 2e-3, 2.0, "s", "decay time constant", log=True))

    def nominal(self, cfg, sensor=None):
        return {"spark_step_pa": 0.0, "inj_step_pa": 0.0, "tau_s": 0.1}

    def draw(self, rng, cfg, sensor=None):
        r = REFERENCE_PA[sensor or "combustion"]
        sgn = rng.choice([-1.0, 1.0])
        return {"spark_step_pa": sgn * rng.uniform(0.008, 0.025) * r,
                "inj_step_pa": rng.choice([0.0, 1.0]) * rng.uniform(-0.01, 0.01) * r,
                "tau_s": math.exp(rng.uniform(math.log(0.1), math.log(2.0)))}

    def transform(self, v, cfg, x, true, commands, t_s, state):
        if v["spark_step_pa"] == 0.0 and v["inj_step_pa"] == 0.0:
            return x
        prev = state.setdefault("prev", np.zeros(3))
        z = state.setdefault("z", np.zeros(1))
        w = v["spark_step_pa"] * _edges(commands[:, C["spark"]], prev[0])
        w += v["inj_step_pa"] * (_edges(commands[:, C["air_inj"]], prev[1])
                                 + _edges(commands[:, C["fuel_inj"]], prev[2]))
        prev[:] = commands[-1, [C["spark"], C["air_inj"], C["fuel_inj"]]]
        a = math.exp(-SAMPLE_DT_S / v["tau_s"])
        return x + _decaying_steps(np.ascontiguousarray(w), a, z)


class SensorGain(SensorEffect):
    id = "sensor_gain"
    description = "calibration error: reading = gain x pressure + offset"
    source = "ch. 6 transducer calibration (Optrand, Kulite, Festo)"

    def param_specs(self, cfg, sensor=None):
        r = REFERENCE_PA[sensor or "combustion"]
        return (Param("gain", 0.8, 1.2, "", "calibration gain"),
                Param("offset_pa", -0.03 * r, 0.03 * r, "Pa", "calibration offset"))

    params = (Param("gain", 0.8, 1.2), Param("offset_pa", -1.0, 1.0, "Pa"))

    def nominal(self, cfg, sensor=None):
        return {"gain": 1.0, "offset_pa": 0.0}

    def draw(self, rng, cfg, sensor=None):
        r = REFERENCE_PA[sensor or "combustion"]
        return {"gain": 1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.04, 0.12),
                "offset_pa": rng.uniform(-0.01, 0.01) * r}

    def transform(self, v, cfg, x, true, commands, t_s, state):
        return v["gain"] * x + v["offset_pa"]

    def initial_level(self, v, cfg, x):
        return (x - v["offset_pa"]) / v["gain"]


class SensorLag(SensorEffect):
    id = "sensor_lag"
    description = "transducer dynamics: a first-order lag of time constant tau_s"
    source = "ch. 6 (recessed mounting, transducer and DAQ filtering)"
    params = (Param("tau_s", 0.0, 5e-3, "s", "time constant", draw_lo=2e-4, draw_hi=3e-3, log=True),)

    def param_specs(self, cfg, sensor=None):
        if sensor == "reservoir":  # a slow, strain-gauge transducer on a slow signal
            return (Param("tau_s", 0.0, 0.05, "s", "time constant", draw_lo=3e-3, draw_hi=3e-2,
                          log=True),)
        if sensor == "compression":  # a smooth trace: only a slower lag shows
            return (Param("tau_s", 0.0, 0.01, "s", "time constant", draw_lo=6e-4, draw_hi=5e-3,
                          log=True),)
        return self.params

    def nominal(self, cfg, sensor=None):
        return {"tau_s": 0.0}

    def transform(self, v, cfg, x, true, commands, t_s, state):
        if v["tau_s"] <= 0.0:
            return x
        z = state.get("z")
        if z is None:
            z = state["z"] = np.array([x[0]])
        return lowpass(x, math.exp(-SAMPLE_DT_S / v["tau_s"]), z)


class SensorDeadVolume(SensorEffect):
    """The compression sensor's recess (seed ch. 6.5).

    The transducer sits in a small pocket of volume V_p in the chamber head. Late in the pump
    stroke the diaphragm reaches the head around the pocket: when the chamber volume falls below
    the seal volume V_seal, the pocket is cut off at the pressure it then reads, p_seal. From
    there on the diaphragm bulges into it, displacing a volume proportional to the chamber's
    further decrease, beta (V_seal - V_comp); the trapped gas is compressed adiabatically (the
    event lasts milliseconds):

        p_sensor = p_seal (V_p / (V_p - beta (V_seal - V_comp)))^gamma
                 = p_seal (1 - s (V_seal - V_comp))^-gamma,      s = beta / V_p  [1/m^3]

    (the pocket's volume ratio is floored at 0.1). When V_comp rises above V_seal again the pocket
    reopens and reads the chamber. Parameters: V_seal and s, given per mL of chamber volume
    (squeeze_per_ml = s x 1e-6: the fraction of the pocket displaced per mL of stroke).
    """
    id = "sensor_dead_volume"
    sensors = ("compression",)
    description = ("the compression sensor's recess, sealed by the diaphragm when the chamber "
                   "volume falls below v_seal_m3 late in the pump stroke and then compressed "
                   "adiabatically")
    source = "ch. 6.5 (large late-stroke spike in the compression chamber pressure)"
    params = (Param("v_seal_m3", 1e-6, 1.5e-5, "m^3", "chamber volume at which the recess seals",
                    draw_lo=6e-6, draw_hi=1.2e-5),
              Param("squeeze_per_ml", 0.0, 0.25, "1/mL", "pocket fraction displaced per mL of stroke",
                    draw_lo=0.05, draw_hi=0.2))

    V_MIN_TYPICAL = 4e-6   # m^3: the nominal model's smallest compression volume in a cycle

    def nominal(self, cfg, sensor=None):
        return {"v_seal_m3": 1e-6, "squeeze_per_ml": 0.0}

    def draw(self, rng, cfg, sensor=None):
        """A seal volume in [6, 12] mL and a squeeze that displaces 15-50 % of the pocket at
        the stroke's end: a spike of 1.25-2.6 x the pressure at sealing (the seed's measured
        compression peaks are 1-1.4 MPa against the model's ~0.9 MPa)."""
        v_seal = rng.uniform(6e-6, 1.2e-5)
        frac = rng.uniform(0.15, 0.5)
        return {"v_seal_m3": v_seal,
                "squeeze_per_ml": min(frac / ((v_seal - self.V_MIN_TYPICAL) * 1e6), 0.25)}

    def transform(self, v, cfg, x, true, commands, t_s, state):
        if v["squeeze_per_ml"] <= 0.0:
            return x
        st = state.setdefault("st", np.zeros(2))
        gam = cfg["gas.cp_air_j_kg_k"] / cfg["gas.cv_air_j_kg_k"]
        return _dead_volume(x, np.ascontiguousarray(true[:, O["v_comp_m3"]]), v["v_seal_m3"],
                            v["squeeze_per_ml"] * 1e6, gam, st)


def _rel(lo, hi, both=True):
    """Draw a relative change of magnitude in [lo, hi], either sign (or only +)."""
    def draw(rng, nom):
        name, val = next(iter(nom.items()))
        sgn = rng.choice([-1.0, 1.0]) if both else 1.0
        return {name: val * math.exp(sgn * rng.uniform(math.log(1 + lo), math.log(1 + hi)))}
    return draw


def _plant_library() -> list[Effect]:
    P = Param
    return [
        ConfigEffect("residual_piston_motion", {"flow_m3_s": "piston.residual_flow_m3_s"},
                     [P("flow_m3_s", 0.0, 1e-3, "m^3/s", "piston flow left when injection starts",
                        draw_lo=5e-5, draw_hi=3e-4, log=True)],
                     "the liquid piston is still moving when a cycle's injection starts",
                     "ch. 6.5: the model sets an initial position, not a velocity"),
        ConfigEffect("diaphragm_damping", {"damping_pa_s_m3": "piston.diaphragm_damping_pa_s_m3"},
                     [P("damping_pa_s_m3", 0.0, 3e8, "Pa s/m^3", "linear damping of the diaphragms",
                        draw_lo=3e7, draw_hi=2e8)],
                     "viscous damping in the diaphragms (rubber hysteresis)", "ch. 5 Eq 33 (elastic only)"),
        ConfigEffect("ignition_delay", {"delay_s": "combustion.ignition_delay_s"},
                     [P("delay_s", 0.0, 5e-3, "s", "spark to start of heat release",
                        draw_lo=5e-4, draw_hi=4e-3, step=SAMPLE_DT_S)],
                     "delay between the spark and the start of heat release", "ch. 5 Eq 22-29"),
        ConfigEffect("combustion_energy", {"c_hr": "combustion.c_hr"},
                     [P("c_hr", 0.5, 1.2, "", "fraction of the fuel's heating value released")],
                     "combustion efficiency C_Hr differs", "ch. 5 Eq 22, Table 6-2",
                     draw_fn=_rel(0.06, 0.2)),
        ConfigEffect("wall_heat_loss", {"h_w_per_k": "combustion.wall_h_w_per_k"},
                     [P("h_w_per_k", 0.05, 10.0, "W/K", "combustion chamber wall conductance",
                        draw_lo=0.5, draw_hi=5.0, log=True)],
                     "more heat loss through the combustion chamber wall than the model's "
                     "0.05 W/K quench", "not in the seed (App. B has 0; README: quench)"),
        ConfigEffect("reservoir_heat_loss", {"h_w_per_k": "reservoir.heat_loss_w_per_k"},
                     [P("h_w_per_k", 0.0, 3000.0, "W/K", "reservoir wall conductance H_res A_res")],
                     "reservoir heat loss differs from App. B's 200 W/K", "ch. 6 Eq 20",
                     draw_fn=_rel(1.0, 4.0)),
        ConfigEffect("reservoir_leak", {"area_m2": "reservoir.leak_area_m2"},
                     [P("area_m2", 0.0, 3e-7, "m^2", "leak orifice to atmosphere",
                        draw_lo=3e-8, draw_hi=1.5e-7, log=True)],
                     "the reservoir leaks to atmosphere", "not in the seed"),
        ConfigEffect("check_valve_leak", {"area_m2": "check_valve.leak_area_m2"},
                     [P("area_m2", 0.0, 3e-7, "m^2", "leak past the seated pump check valve",
                        draw_lo=4e-8, draw_hi=1.5e-7, log=True)],
                     "the pump check valve leaks back from the reservoir when seated", "ch. 6.5 (backflow)"),
        ConfigEffect("friction_factor", {"f": "piston.friction_factor"},
                     [P("f", 0.02, 0.4, "", "Darcy friction factor of the inertance tube")],
                     "inertance tube friction differs", "Table 5-2 (0.15), ch. 2-4 (0.02-0.025)",
                     draw_fn=_rel(0.3, 1.0)),
        ConfigEffect("diaphragm_stiffness", {"scale": "diaphragm.stiffness_scale"},
                     [P("scale", 0.1, 0.8, "", "scale on Eq 33's stiffness")],
                     "diaphragm stiffness differs from the Eq 33 fit", "ch. 5 Eq 33, Fig 5-8",
                     draw_fn=_rel(0.15, 0.5)),
        ConfigEffect("combustion_dead_volume",
                     {"v_comb_m3": ("chambers.v_comb_min_m3", "chambers.v_comb_init_m3")},
                     [P("v_comb_m3", 5e-6, 1.5e-5, "m^3", "combustion chamber volume at rest")],
                     "the chamber's rest volume differs (diaphragm plastic deformation)",
                     "ch. 6: V_comb,i TUNED, plastic deformation", draw_fn=_rel(0.2, 0.5)),
        ConfigEffect("pump_valve_discharge", {"cd": "check_valve.cd"},
                     [P("cd", 0.02, 0.3, "", "discharge coefficient of the pump check valve port")],
                     "the pump check valve's port (wire mesh) restricts the flow differently",
                     "README calibration (least certain decision), ch. 6 Fig 6-5",
                     draw_fn=_rel(0.3, 0.7)),
    ]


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


for _e in [SensorOffsetJump(), SensorGain(), SensorLag(), SensorDeadVolume()] + _plant_library():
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
    if spec.endswith(".py") or "/" in spec:
        path = Path(spec)
        if not path.exists():
            raise ConfigError(f"--plugin {spec}: no such file")
        name = f"hiflpc_plugin_{path.stem}"
        mod_spec = importlib.util.spec_from_file_location(name, path)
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


# --- switching an effect on: `hiflpc simulate --effect`, synthetic data ----------------------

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
        idx = SENSOR_NAMES.index(self.sensor)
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
