"""The rig's pressure transducers (seed ch. 6): recess, dynamics, calibration, pickup, noise.

Ideal by default. Each sensor reads one output channel (channels.SENSORS) through, in order
(the physical chain from the chamber to the DAQ):
    recess     (compression only) the pocket sealed by the diaphragm late in the pump stroke:
               `compression_recess_v_seal_m3`, `compression_recess_squeeze_per_ml` (0 = none)
    bandwidth  a first-order low pass of corner `<sensor>_bandwidth_hz` (0 = none)
    lag        a further first-order lag of time constant `<sensor>_lag_s` (0 = none)
    calibration  gain x reading + offset: `<sensor>_gain`, `<sensor>_offset_pa`
    offset jumps  DC steps at each spark (`<sensor>_jump_spark_pa`) and injector opening
               (`<sensor>_jump_inj_pa`), each decaying with `<sensor>_jump_tau_s`
    transforms appended with `add_transform` (what-if runs of the diagnosis' sensor effects)
    noise      white, std `<sensor>_noise_pa`, from a generator seeded per sensor so the same
               seed gives the same noise however the samples are chunked.
Every stage is exact at 10 kHz (the lags discretised as exp(-dt / tau)) and skipped at its
default, so the default config reads the true pressures bit for bit. These are the keys
`hiflpc diagnose --emit-config` writes for fitted sensor effects; the diagnosis' sensor effects
(diagnosis/effects/sensor.py) compute with the same functions, in the same order (STAGE_ORDER).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .channels import C, O, SAMPLE_DT_S, SENSORS

# transform(sensor_index, t_s, true_rows, command_rows, measured_column) -> measured_column
Transform = Callable[[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def lowpass_coefficient(bandwidth_hz: float) -> float:
    """The pole a of the 10 kHz first-order low pass of corner `bandwidth_hz` (0: no filter),
    the exact discretisation exp(-2 pi fc dt) of 1 / (1 + s / (2 pi fc))."""
    return math.exp(-2.0 * math.pi * bandwidth_hz * SAMPLE_DT_S) if bandwidth_hz > 0 else 0.0


def _lowpass_py(x, a, z):
    """First-order low pass y[n] = a y[n-1] + (1 - a) x[n]; z[0] carries y across calls."""
    y = np.empty_like(x)
    s = z[0]
    for i in range(x.shape[0]):
        s = a * s + (1.0 - a) * x[i]
        y[i] = s
    z[0] = s
    return y


_lowpass_jit = None


def lowpass(x, a, z):
    """`_lowpass_py` compiled by numba (imported only when a sensor has a bandwidth)."""
    global _lowpass_jit
    if _lowpass_jit is None:
        from numba import njit
        _lowpass_jit = njit(cache=True)(_lowpass_py)
    return _lowpass_jit(x, a, z)


def _decaying_steps_py(w, a, z):
    """o[i] = a o[i-1] + w[i]: a sum of steps w[i] that decay by a per sample; z carries o."""
    o = np.empty_like(w)
    s = z[0]
    for i in range(w.shape[0]):
        s = a * s + w[i]
        o[i] = s
    z[0] = s
    return o


def _recess_py(x, v, v_seal, s, gam, st):
    """The recessed sensor: below v_seal the pocket is sealed at the pressure it then read and
    compressed adiabatically, p = p_seal (1 - s (v_seal - v))^-gam (volume ratio floored at
    0.1); st = [sealed, p_seal] carries the state across calls."""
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


_jit: dict = {}


def _compiled(fn):
    """fn compiled by numba on first use (numba is imported only when a stage needs it)."""
    f = _jit.get(fn.__name__)
    if f is None:
        from numba import njit
        f = _jit[fn.__name__] = njit(cache=True)(fn)
    return f


def decaying_steps(w, a, z):
    return _compiled(_decaying_steps_py)(w, a, z)


def recess(x, v, v_seal, s, gam, st):
    return _compiled(_recess_py)(x, v, v_seal, s, gam, st)


def rising_edges(cmd: np.ndarray, prev: float) -> np.ndarray:
    """1.0 where a command level rises above 0 (prev: the level before the first sample)."""
    on = cmd > 0
    before = np.concatenate([[prev > 0], on[:-1]])
    return (on & ~before).astype(float)


# --- the stages, shared by SensorBank and the diagnosis' sensor effects ------------------------
# Order of the stages along a sensor's chain (the diagnosis applies several effects on one
# sensor in this order too).
STAGE_ORDER = ("recess", "bandwidth", "lag", "calibration", "jumps")
RECESS_SENSORS = ("compression",)   # the sensor whose pocket the diaphragm can seal


def lag_stage(x, tau_s: float, state: dict) -> np.ndarray:
    """A first-order lag of time constant tau_s (settled on the first reading)."""
    if tau_s <= 0.0:
        return x
    z = state.get("z")
    if z is None:
        z = state["z"] = np.array([x[0]])
    return lowpass(np.ascontiguousarray(x), math.exp(-SAMPLE_DT_S / tau_s), z)


def calibration_stage(x, gain: float, offset_pa: float) -> np.ndarray:
    return gain * x + offset_pa


def jumps_stage(x, spark_pa: float, inj_pa: float, tau_s: float, commands, state: dict):
    """DC offset steps at every spark and injector opening, each decaying with tau_s."""
    if spark_pa == 0.0 and inj_pa == 0.0:
        return x
    prev = state.setdefault("prev", np.zeros(3))
    z = state.setdefault("z", np.zeros(1))
    w = spark_pa * rising_edges(commands[:, C["spark"]], prev[0])
    w += inj_pa * (rising_edges(commands[:, C["air_inj"]], prev[1])
                   + rising_edges(commands[:, C["fuel_inj"]], prev[2]))
    prev[:] = commands[-1, [C["spark"], C["air_inj"], C["fuel_inj"]]]
    a = math.exp(-SAMPLE_DT_S / tau_s)
    return x + decaying_steps(np.ascontiguousarray(w), a, z)


def recess_stage(x, v_comp, v_seal_m3: float, squeeze_per_ml: float, gamma: float,
                 state: dict) -> np.ndarray:
    if squeeze_per_ml <= 0.0:
        return x
    st = state.setdefault("st", np.zeros(2))
    return recess(np.ascontiguousarray(x), np.ascontiguousarray(v_comp), v_seal_m3,
                  squeeze_per_ml * 1e6, gamma, st)


def sensor_keys(sensor: str) -> dict[str, str]:
    """The config keys of one sensor's stages (without noise and bandwidth)."""
    pre = f"sensors.{sensor}_"
    keys = {"gain": pre + "gain", "offset_pa": pre + "offset_pa", "lag_s": pre + "lag_s",
            "jump_spark_pa": pre + "jump_spark_pa", "jump_inj_pa": pre + "jump_inj_pa",
            "jump_tau_s": pre + "jump_tau_s"}
    if sensor in RECESS_SENSORS:
        keys.update(recess_v_seal_m3=pre + "recess_v_seal_m3",
                    recess_squeeze_per_ml=pre + "recess_squeeze_per_ml")
    return keys


def window_offset(spark_pa: float, inj_pa: float, tau_s: float, commands, samples: int) -> float:
    """The mean over the first `samples` samples (at least one) of the offset steps jumps_stage
    adds from a fresh state: a tank's reading averaged there holds the steps of any spark or
    injector opening within it (the first cycle's fuel injection opens at sample 0)."""
    n = max(1, min(int(samples), len(commands)))
    return float(np.mean(jumps_stage(np.zeros(n), spark_pa, inj_pa, tau_s, commands[:n], {})))


def static_inverse(cfg, sensor: str, reading: float, commands=None, samples: int = 0) -> float:
    """The pressure a configured sensor reads as `reading` on a steady signal: the mean of its
    first `samples` readings (0: its reading at sample 0) of a run driven by `commands`. The
    configured offset steps within that window and the calibration stage are undone; the lags
    and an open recess read a steady signal as it is. Without commands: no steps."""
    k = sensor_keys(sensor)
    if commands is not None:
        reading -= window_offset(cfg[k["jump_spark_pa"]], cfg[k["jump_inj_pa"]],
                                 cfg[k["jump_tau_s"]], commands, samples)
    return (reading - cfg[k["offset_pa"]]) / cfg[k["gain"]]


class _Stages:
    """One sensor's configured stages (only those away from their default)."""

    def __init__(self, cfg, sensor: str):
        k = sensor_keys(sensor)
        self.gain, self.offset = cfg[k["gain"]], cfg[k["offset_pa"]]
        self.lag = cfg[k["lag_s"]]
        self.jump = (cfg[k["jump_spark_pa"]], cfg[k["jump_inj_pa"]], cfg[k["jump_tau_s"]])
        self.recess = ((cfg[k["recess_v_seal_m3"]], cfg[k["recess_squeeze_per_ml"]])
                       if "recess_v_seal_m3" in k else (0.0, 0.0))
        self.gamma = cfg["gas.cp_air_j_kg_k"] / cfg["gas.cv_air_j_kg_k"]
        self.pre = self.recess[1] > 0.0
        self.post = (self.lag > 0.0 or self.gain != 1.0 or self.offset != 0.0
                     or self.jump[0] != 0.0 or self.jump[1] != 0.0)


class SensorBank:
    """Turns the model's true outputs into what the four transducers report."""

    def __init__(self, cfg, seed: int = 0):
        self.columns = [O[s[1]] for s in SENSORS]
        self.retune(cfg)
        self._zi: list[np.ndarray | None] = [None] * len(SENSORS)
        self._rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(seed).spawn(len(SENSORS))]
        self.transforms: list[Transform] = []
        self._k = 0
        self._cols = np.array(self.columns)

    def retune(self, cfg) -> None:
        """Noise and bandwidth from `cfg` (from the next sample measured on; the low pass keeps
        its state)."""
        self.noise = np.array([cfg[f"sensors.{s[0]}_noise_pa"] for s in SENSORS])
        self.alpha = [lowpass_coefficient(cfg[f"sensors.{s[0]}_bandwidth_hz"]) for s in SENSORS]
        self.stages = [_Stages(cfg, s[0]) for s in SENSORS]
        if not hasattr(self, "_state"):
            self._state = [{"recess": {}, "lag": {}, "jumps": {}} for _ in SENSORS]
        self._ideal = (not any(self.alpha) and not self.noise.any()
                       and not any(st.pre or st.post for st in self.stages))

    def add_transform(self, fn: Transform) -> None:
        self.transforms.append(fn)

    def measure(self, true: np.ndarray, commands: np.ndarray) -> np.ndarray:
        n = true.shape[0]
        if self._ideal and not self.transforms:  # ideal transducers: the true pressures
            self._k += n
            return true.take(self._cols, axis=1)
        out = np.empty((n, len(SENSORS)))
        t_s = (self._k + np.arange(n)) * SAMPLE_DT_S
        for i, col in enumerate(self.columns):
            x = true[:, col]
            st, state = self.stages[i], self._state[i]
            if st.pre:
                x = recess_stage(x, true[:, O["v_comp_m3"]], st.recess[0], st.recess[1],
                                 st.gamma, state["recess"])
            a = self.alpha[i]
            if a > 0.0:
                if self._zi[i] is None:
                    self._zi[i] = np.array([x[0]])  # start settled on the first reading
                x = lowpass(np.ascontiguousarray(x), a, self._zi[i])
            else:
                x = x.copy()
            if st.post:
                x = lag_stage(x, st.lag, state["lag"])
                if st.gain != 1.0 or st.offset != 0.0:
                    x = calibration_stage(x, st.gain, st.offset)
                x = jumps_stage(x, st.jump[0], st.jump[1], st.jump[2], commands, state["jumps"])
            for fn in self.transforms:
                x = fn(i, t_s, true, commands, x)
            if self.noise[i] > 0.0:
                x = x + self._rngs[i].normal(0.0, self.noise[i], n)
            out[:, i] = x
        self._k += n
        return out
