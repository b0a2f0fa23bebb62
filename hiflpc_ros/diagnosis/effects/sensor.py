"""The built-in sensor effects: offset jumps, gain and offset, lag, dead volume (recess)."""
from __future__ import annotations

import math

from ...core.channels import O
from ...core.sensors import (STAGE_ORDER, calibration_stage, jumps_stage, lag_stage,
                             recess_stage, sensor_keys, window_offset)
from .base import REFERENCE_PA, Param, SensorEffect

# The transforms are core.sensors' stages, so that a fitted effect written back as the
# `sensors.*` config keys (`hiflpc diagnose --emit-config`) reads exactly the same in the
# SensorBank of `hiflpc simulate --config` and of the plant node.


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

    order = STAGE_ORDER.index("jumps")

    def transform(self, v, cfg, x, true, commands, t_s, state):
        return jumps_stage(x, v["spark_step_pa"], v["inj_step_pa"], v["tau_s"], commands, state)

    def initial_level(self, v, cfg, x, commands=None, samples=0):
        # the steps within the averaged first readings (the fuel injector opens at sample 0)
        if commands is None:
            return x
        return x - window_offset(v["spark_step_pa"], v["inj_step_pa"], v["tau_s"], commands,
                                 samples)

    def config_values(self, v, cfg, sensor):
        k = sensor_keys(sensor)
        s0, i0 = cfg[k["jump_spark_pa"]], cfg[k["jump_inj_pa"]]
        note = "" if s0 == 0.0 and i0 == 0.0 else (
            "added to the configured steps (exact only for the same decay time)")
        return {k["jump_spark_pa"]: s0 + v["spark_step_pa"], k["jump_inj_pa"]: i0 + v["inj_step_pa"],
                k["jump_tau_s"]: v["tau_s"]}, note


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

    order = STAGE_ORDER.index("calibration")

    def transform(self, v, cfg, x, true, commands, t_s, state):
        return calibration_stage(x, v["gain"], v["offset_pa"])

    def initial_level(self, v, cfg, x, commands=None, samples=0):
        return (x - v["offset_pa"]) / v["gain"]

    def config_values(self, v, cfg, sensor):
        # on top of the configured calibration: g (g0 p + o0) + o
        k = sensor_keys(sensor)
        g0, o0 = cfg[k["gain"]], cfg[k["offset_pa"]]
        return {k["gain"]: v["gain"] * g0, k["offset_pa"]: v["gain"] * o0 + v["offset_pa"]}, ""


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

    order = STAGE_ORDER.index("lag")

    def transform(self, v, cfg, x, true, commands, t_s, state):
        return lag_stage(x, v["tau_s"], state)

    def config_values(self, v, cfg, sensor):
        k = sensor_keys(sensor)
        t0 = cfg[k["lag_s"]]
        return {k["lag_s"]: t0 + v["tau_s"]}, ("" if t0 == 0.0 else
                                                "added to the configured lag (two lags in series "
                                                "as one: first order in the time constants)")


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

    order = STAGE_ORDER.index("recess")

    def transform(self, v, cfg, x, true, commands, t_s, state):
        gam = cfg["gas.cp_air_j_kg_k"] / cfg["gas.cv_air_j_kg_k"]
        return recess_stage(x, true[:, O["v_comp_m3"]], v["v_seal_m3"], v["squeeze_per_ml"],
                            gam, state)

    def config_values(self, v, cfg, sensor):
        k = sensor_keys(sensor)
        note = "" if cfg[k["recess_squeeze_per_ml"]] == 0.0 else "replaces the configured recess"
        return {k["recess_v_seal_m3"]: v["v_seal_m3"],
                k["recess_squeeze_per_ml"]: v["squeeze_per_ml"]}, note

