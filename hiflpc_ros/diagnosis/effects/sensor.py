"""The built-in sensor effects: offset jumps, gain and offset, lag, dead volume (recess)."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...core.channels import C, O, SAMPLE_DT_S
from ...core.sensors import lowpass
from .base import REFERENCE_PA, Param, SensorEffect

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

