"""The rig's pressure transducers (seed ch. 6): calibration, bandwidth and noise.

Ideal by default. Each sensor reads one output channel (channels.SENSORS) through
    measured = lowpass(true) + noise,
a first-order low pass of bandwidth `<sensor>_bandwidth_hz` (0 = none, discretised exactly at
10 kHz) and white noise of std `<sensor>_noise_pa`, from a generator seeded per sensor so the
same seed gives the same noise however the samples are chunked. Extra transforms (the
diagnosis library's sensor effects) can be appended with `add_transform`.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .channels import O, SAMPLE_DT_S, SENSORS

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
        self._ideal = not any(self.alpha) and not self.noise.any()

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
            a = self.alpha[i]
            if a > 0.0:
                if self._zi[i] is None:
                    self._zi[i] = np.array([x[0]])  # start settled on the first reading
                x = lowpass(np.ascontiguousarray(x), a, self._zi[i])
            else:
                x = x.copy()
            for fn in self.transforms:
                x = fn(i, t_s, true, commands, x)
            if self.noise[i] > 0.0:
                x = x + self._rngs[i].normal(0.0, self.noise[i], n)
            out[:, i] = x
        self._k += n
        return out
