"""Any DAQ's recording as a diagnosis run: a map of its columns (or topics), units, gauge
readings, its own sample rate, missing command channels, a start in mid-operation.

    hiflpc diagnose DATA --map MAP.yaml

MAP.yaml (every key but `sensors` optional; docs/diagnosis.md has the full list):

    time: {column: "Time [ms]", unit: ms}         # s, ms or us; or {sample_rate_hz: 5000}
    ambient_pa: 101353                             # gauge readings + this (default gas.p_atm_pa)
    delimiter: ","                                 # or ";", "\\t", " "
    header_line: 1                                 # the line holding the column names
    sensors:
      combustion:  {column: "P1 [kPa]", unit: kPa, gauge: true}   # Pa, kPa, MPa, bar, mbar, psi
      compression: {column: "P2 [psig]", unit: psi, gauge: true}
      reservoir:   {column: "P3 [bar]", unit: bar}
      buffer:      {column: "P4 [kPa]", unit: kPa}                 # optional
    commands:                                      # optional, any subset; on = level > threshold
      spark:    {column: "DO0"}                    # 0/1 (threshold 0.5)
      air_inj:  {column: "AI5", threshold: 2.5}    # volts
      fuel_inj: {column: "DO2", invert: true}      # active low
      exhaust:  {column: "DO3"}
    topics: {pressures: /rig/pressures, state: /rig/state}     # a bag: our batch topics renamed

For a bag, a sensor is a `topic:` instead of a `column:` (sensor_msgs/FluidPressure, one message
per sample, stamped; Pa unless `unit:` says otherwise).

Decisions (docs/diagnosis.md, "Any DAQ's format"):
- The comparison stays on the model's 10 kHz grid (its phases, commands and cycle alignment are
  defined there). A run at another constant rate (1-100 kHz) is resampled onto it: above 10 kHz
  a zero-phase anti-alias low pass (Kaiser FIR at 4.5 kHz) at the DAQ's rate first, then a cubic
  spline at the grid times; below, the cubic spline. Either way the resampled data and every model
  trace are then filtered alike by the same zero-phase FIR at 40 % of the lower of the two rates
  (BandLimit), so model and data are compared in the band both can hold. No decimation by
  dropping samples anywhere. A 10 kHz run is used as it is.
- Command edges: the first sample at the new level (at 10 kHz and above). Below 10 kHz an
  edge lies somewhere between the last sample before and the first after it (two or more grid
  samples): if the configured schedule (`controller.*`) at some cycle start reproduces every
  recorded level of every cycle at the DAQ's sample times, the recorded channels are taken
  from that schedule at those starts (snap_to_schedule; the run's meta says so); otherwise
  each edge is put at the midpoint between the two samples.
- Missing command channels: the timing comes from `controller.*` (core.controller.CycleTiming);
  the cycles are found in the combustion pressure (infer_cycle_starts). Missing channels of a
  partial set are filled in from the recorded ones and the configured timing.
- Mid-operation: the run is cut at its first cycle start (the first opening of the injector the
  configured cycle opens first, or the first inferred start). The samples before it serve only
  to find that start.
  The replay then runs one model cycle of the first cycle's commands from rest and sets the tanks
  back to their recorded pressures (the pre-roll, replay.py), so that the chambers and the
  reservoir hold what a running cycle leaves; the first recorded cycle is compared like the
  rest. That is so when the recorded commands ran before the cut; a run whose first cycle
  starts more than QUIET_CYCLES configured cycles in was at rest and starts from rest; otherwise
  (inferred commands, or quiet samples before a run from rest, which look alike) the run is
  replayed both ways and pre-rolled only if that halves its first cycle's misfit
  (replay.replay_for).
- No buffer sensor: its reading is taken as the model's own (the nominal model driven by the
  commands with the controller's regulator), from `initial.p_buf_pa`.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.channels import (C, N_COMMANDS, SAMPLE_DT_S, SAMPLE_RATE_HZ, SENSOR_INDEX, SENSOR_NAMES,
                             sample_index)
from ..core.config import Config, load_config
from .data import AT_REST, MID_OPERATION, DataError, RunData

PRESSURE_UNITS = {"pa": 1.0, "kpa": 1e3, "mpa": 1e6, "bar": 1e5, "mbar": 1e2, "hpa": 1e2,
                  "psi": 6894.757293168361, "psia": 6894.757293168361, "psig": 6894.757293168361}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
RATE_MIN_HZ, RATE_MAX_HZ = 1e3, 1e5
LOGGED_COMMANDS = ("spark", "air_inj", "fuel_inj", "exhaust")
REQUIRED_SENSORS = ("combustion", "compression", "reservoir")
BAND_FRACTION = 0.4        # the common band: 40 % of the lower of the two rates
ANTI_ALIAS_HZ = 4500.0     # above 10 kHz: the anti-alias low pass before interpolation


class MapError(DataError):
    """A map file cannot be used: unreadable, not YAML, an unknown or missing key."""


# --- the map --------------------------------------------------------------------------------

@dataclass
class Channel:
    name: str
    column: str | None = None
    topic: str | None = None
    scale: float = 1.0          # sensors: Pa per unit; commands: unused
    gauge: bool = False
    threshold: float = 0.5
    invert: bool = False


@dataclass
class DaqMap:
    source: str
    time_column: str | None = None
    time_scale: float = 1.0
    rate_hz: float | None = None
    ambient_pa: float | None = None
    delimiter: str = ","
    header_line: int | None = None
    sensors: dict = field(default_factory=dict)
    commands: dict = field(default_factory=dict)
    topics: dict = field(default_factory=dict)

    @property
    def is_bag_map(self) -> bool:
        return any(ch.topic for ch in self.sensors.values())


def _err(path, key, what):
    return MapError(f"{path}: {key}: {what}")


def _mapping(path, key, x):
    if not isinstance(x, dict):
        raise _err(path, key, f"expected a mapping, found {type(x).__name__} {x!r}")
    return x


def _unknown(path, key, d, allowed):
    bad = sorted(set(d) - set(allowed))
    if bad:
        raise _err(path, f"{key}.{bad[0]}" if key else bad[0],
                   f"unknown key (known: {', '.join(sorted(allowed))})")


def parse_map(data, path: str = "<map>") -> DaqMap:
    """A DaqMap from the parsed YAML (MapError naming the file and the key)."""
    d = _mapping(path, "the map", data)
    _unknown(path, "", d, ("time", "ambient_pa", "delimiter", "header_line", "sensors",
                           "commands", "topics"))
    m = DaqMap(path)
    if "time" in d:
        t = _mapping(path, "time", d["time"])
        _unknown(path, "time", t, ("column", "unit", "sample_rate_hz"))
        if ("column" in t) == ("sample_rate_hz" in t):
            raise _err(path, "time", "give either column (with unit) or sample_rate_hz")
        if "column" in t:
            m.time_column = str(t["column"])
            unit = str(t.get("unit", "s")).lower()
            if unit not in TIME_UNITS:
                raise _err(path, "time.unit", f"{t.get('unit')!r} is not one of s, ms, us")
            m.time_scale = TIME_UNITS[unit]
        else:
            m.rate_hz = _number(path, "time.sample_rate_hz", t["sample_rate_hz"])
            if not RATE_MIN_HZ <= m.rate_hz <= RATE_MAX_HZ:
                raise _err(path, "time.sample_rate_hz", f"{m.rate_hz:g} Hz is outside "
                           f"{RATE_MIN_HZ:g}-{RATE_MAX_HZ:g} Hz")
    if "ambient_pa" in d:
        m.ambient_pa = _number(path, "ambient_pa", d["ambient_pa"])
        if not 2e4 <= m.ambient_pa <= 1.2e5:
            raise _err(path, "ambient_pa", f"{m.ambient_pa:g} Pa is not an ambient pressure")
    if "delimiter" in d:
        m.delimiter = {"\\t": "\t", "tab": "\t", "space": " "}.get(str(d["delimiter"]),
                                                                   str(d["delimiter"]))
        if len(m.delimiter) != 1:
            raise _err(path, "delimiter", f"{d['delimiter']!r} is not one character")
    if "header_line" in d:
        m.header_line = int(_number(path, "header_line", d["header_line"]))
        if m.header_line < 1:
            raise _err(path, "header_line", "lines count from 1")
    sensors = _mapping(path, "sensors", d.get("sensors", {}))
    _unknown(path, "sensors", sensors, SENSOR_NAMES)
    for name, spec in sensors.items():
        key = f"sensors.{name}"
        spec = _mapping(path, key, spec)
        _unknown(path, key, spec, ("column", "topic", "unit", "gauge"))
        if ("column" in spec) == ("topic" in spec):
            raise _err(path, key, "give a column (CSV) or a topic (bag)")
        unit = str(spec.get("unit", "Pa"))
        if unit.lower() not in PRESSURE_UNITS:
            raise _err(path, f"{key}.unit", f"{unit!r} is not one of Pa, kPa, MPa, bar, mbar, psi")
        gauge = spec.get("gauge", unit.lower() == "psig")
        if not isinstance(gauge, bool):
            raise _err(path, f"{key}.gauge", f"{gauge!r} is not true or false")
        m.sensors[name] = Channel(name, spec.get("column"), spec.get("topic"),
                                  PRESSURE_UNITS[unit.lower()], gauge)
    missing = [s for s in REQUIRED_SENSORS if s not in m.sensors]
    if m.sensors and missing:
        raise _err(path, "sensors", f"missing {', '.join(missing)} (combustion, compression "
                   f"and reservoir are needed; buffer is optional)")
    cmds = _mapping(path, "commands", d.get("commands", {}) or {})
    _unknown(path, "commands", cmds, LOGGED_COMMANDS)
    for name, spec in cmds.items():
        key = f"commands.{name}"
        spec = _mapping(path, key, spec)
        _unknown(path, key, spec, ("column", "threshold", "invert"))
        if "column" not in spec:
            raise _err(path, key, "needs a column")
        thr = _number(path, f"{key}.threshold", spec.get("threshold", 0.5))
        inv = spec.get("invert", False)
        if not isinstance(inv, bool):
            raise _err(path, f"{key}.invert", f"{inv!r} is not true or false")
        m.commands[name] = Channel(name, str(spec["column"]), threshold=thr, invert=inv)
    topics = _mapping(path, "topics", d.get("topics", {}) or {})
    _unknown(path, "topics", topics, ("pressures", "state"))
    m.topics = {k: str(v) for k, v in topics.items()}
    return m


def _number(path, key, x) -> float:
    if isinstance(x, bool):
        raise _err(path, key, f"{x!r} is not a number")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise _err(path, key, f"{x!r} is not a number") from None
    if not math.isfinite(v):
        raise _err(path, key, f"{x!r} is not finite")
    return v


def load_map(path: str | os.PathLike) -> DaqMap:
    import yaml
    path = str(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except OSError as exc:
        raise MapError(f"{path}: cannot read the map: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise MapError(f"{path}: not valid YAML: {exc}") from None
    return parse_map(data, path)


def native_map() -> DaqMap:
    """The `hiflpc simulate --out` CSV's own columns (a run of ours at another rate)."""
    m = DaqMap("<hiflpc CSV columns>", time_column="t_s")
    for s, col in zip(SENSOR_NAMES, ("p_comb_pa", "p_comp_pa", "p_res_pa", "p_buf_pa")):
        m.sensors[s] = Channel(s, col)
    for c in LOGGED_COMMANDS:
        m.commands[c] = Channel(c, c)
    return m


# --- a DAQ's CSV ------------------------------------------------------------------------------

@dataclass
class Recording:
    """What a DAQ logged, in SI, at its own sample times."""
    source: str
    t_s: np.ndarray                      # (n,) uniform
    rate_hz: float
    pressures: dict                      # sensor -> (n,) Pa absolute
    commands: dict                       # command -> (n,) 0/1 levels
    lines: np.ndarray | None = None      # CSV line of each sample (messages)
    notes: list = field(default_factory=list)


def read_csv(path: str | os.PathLike, m: DaqMap, cfg: Config) -> Recording:
    path = str(path)
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file (undecodable bytes)") from None
    if m.header_line is not None:
        first = m.header_line - 1
        if first >= len(lines):
            raise DataError(f"{path}: the map's header_line {m.header_line} is past the end "
                            f"of the file ({len(lines)} lines)")
    else:
        first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
        if first is None:
            raise DataError(f"{path}: empty file")
    header = [h.strip().strip('"') for h in lines[first].split(m.delimiter)]
    wanted = []
    if m.time_column is not None:
        wanted.append(("time", m.time_column))
    wanted += [(f"sensor:{s}", ch.column) for s, ch in m.sensors.items()]
    wanted += [(f"command:{c}", ch.column) for c, ch in m.commands.items()]
    idx = []
    for what, col in wanted:
        if col not in header:
            near = [h for h in header if h.lower() == col.lower()]
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise DataError(f"{path}: line {first + 1}: no column {col!r} (the map's "
                            f"{what.replace(':', ' ')}){hint}; the header has: "
                            f"{', '.join(repr(h) for h in header[:12])}"
                            f"{', ...' if len(header) > 12 else ''}")
        idx.append(header.index(col))
    nf = len(header)
    rows, line_no = [], []
    for i in range(first + 1, len(lines)):
        ln = lines[i]
        if not ln.strip():
            continue
        parts = ln.split(m.delimiter)
        if len(parts) != nf:
            raise DataError(f"{path}: line {i + 1}: expected {nf} fields, found {len(parts)}"
                            + (" (truncated file?)" if i == len(lines) - 1 else ""))
        try:
            rows.append([float(parts[j]) for j in idx])
        except ValueError:
            for (what, col), j in zip(wanted, idx):
                try:
                    float(parts[j])
                except ValueError:
                    raise DataError(f"{path}: line {i + 1}: column {col!r}: "
                                    f"{parts[j].strip()!r} is not a number") from None
        line_no.append(i + 1)
    if len(rows) < 2:
        raise DataError(f"{path}: {'no' if not rows else 'only one'} sample after the header")
    a = np.array(rows, dtype=float)
    line_no = np.asarray(line_no)
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DataError(f"{path}: line {line_no[r]}: column {wanted[c][1]!r}: {a[r, c]} is not finite")
    cols = {what: a[:, k] for k, (what, _) in enumerate(wanted)}
    if m.time_column is not None:
        t, rate = uniform_time(cols["time"] * m.time_scale, path,
                               lambda i: f"line {line_no[i]}", m.time_column)
    else:
        rate = m.rate_hz or float(SAMPLE_RATE_HZ)
        t = np.arange(a.shape[0]) / rate
    p_amb = cfg["gas.p_atm_pa"] if m.ambient_pa is None else m.ambient_pa
    pres = {}
    for s, ch in m.sensors.items():
        x = cols[f"sensor:{s}"] * ch.scale
        pres[s] = x + p_amb if ch.gauge else x
    cmds = {c: levels(cols[f"command:{c}"], ch) for c, ch in m.commands.items()}
    rec = Recording(path, t, rate, pres, cmds, line_no)
    if m.ambient_pa is not None and abs(m.ambient_pa - cfg["gas.p_atm_pa"]) > 1000.0:
        rec.notes.append(f"the map's ambient_pa ({m.ambient_pa:.0f} Pa) converts the gauge "
                         f"readings; the model runs at gas.p_atm_pa = {cfg['gas.p_atm_pa']:.0f} "
                         f"Pa (set it with --set gas.p_atm_pa=... if the rig's ambient differs)")
    return rec


def levels(x: np.ndarray, ch: Channel) -> np.ndarray:
    on = x > ch.threshold
    return (~on if ch.invert else on).astype(float)


def uniform_time(t: np.ndarray, source: str, where, column: str) -> tuple[np.ndarray, float]:
    """Check that sample times are evenly spaced at 1-100 kHz; (the times as a uniform grid
    from a least-squares line, the rate). DataError naming the sample otherwise."""
    dt = np.diff(t)
    if dt.size == 0:
        raise DataError(f"{source}: one sample only")
    step = float(np.median(dt))
    if not step > 0:
        i = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise DataError(f"{source}: {where(i)}: {column} does not increase")
    bad = np.flatnonzero(np.abs(dt - step) > 0.25 * step)
    if bad.size:
        i = int(bad[0]) + 1
        raise DataError(f"{source}: {where(i)}: {column} = {t[i]:.9g} s follows {t[i - 1]:.9g} s; "
                        f"the samples must be evenly spaced ({step * 1e3:.4g} ms apart, "
                        f"{1 / step:.6g} Hz) with no gaps")
    n = t.size
    k = np.arange(n, dtype=float)
    slope, icept = np.polyfit(k, t, 1)
    rate = 1.0 / slope
    if not RATE_MIN_HZ * 0.999 <= rate <= RATE_MAX_HZ * 1.001:
        raise DataError(f"{source}: the sample rate is {rate:.6g} Hz; 1-100 kHz is supported")
    if abs(rate - SAMPLE_RATE_HZ) < 1e-6 * SAMPLE_RATE_HZ:
        rate = float(SAMPLE_RATE_HZ)
    return icept + k * slope, rate


# --- resampling onto the model's 10 kHz grid ------------------------------------------------

def _fir(cutoff_hz: float, fs: float, transition_hz: float):
    from scipy.signal import firwin, kaiserord
    numtaps, beta = kaiserord(80.0, transition_hz / (0.5 * fs))
    numtaps = max(numtaps | 1, 11)
    return firwin(numtaps, cutoff_hz, window=("kaiser", beta), fs=fs)


def _zero_phase(x: np.ndarray, taps: np.ndarray, spectra: dict | None = None) -> np.ndarray:
    """A symmetric FIR applied centred (zero phase), the ends mirrored about their values: the
    linear convolution by real FFTs of a fast length; `spectra` keeps the taps' transform per
    length (a band limit filters traces of a few lengths thousands of times)."""
    from scipy import fft
    h = len(taps) // 2
    x2 = x if x.ndim == 2 else x[:, None]
    n = x2.shape[0]
    if n <= h + 1:
        return x.copy()
    head = 2 * x2[:1] - x2[h:0:-1]
    tail = 2 * x2[-1:] - x2[-2:-h - 2:-1]
    xp = np.concatenate([head, x2, tail])
    size = fft.next_fast_len(xp.shape[0] + len(taps) - 1, real=True)
    H = spectra.get(size) if spectra is not None else None
    if H is None:
        H = fft.rfft(taps, size)[:, None]
        if spectra is not None:
            spectra[size] = H
    y = fft.irfft(fft.rfft(xp, size, axis=0) * H, size, axis=0)[2 * h:2 * h + n]
    return y if x.ndim == 2 else y[:, 0]


class BandLimit:
    """The common band of a resampled run (daq docstring): `filter` is the zero-phase FIR at
    10 kHz the data went through once; calling it on a model trace gives the model what the
    data went through. Below 10 kHz that is the DAQ's own sampling too: the trace is taken at
    the DAQ's sample times (`t_first_s`: the time of the trace's first row; the spec's
    `daq_t0_s` and `data_rate_hz` place the DAQ's samples), put back on the grid by the same
    cubic spline, then filtered. A DAQ without an anti-alias filter folds what lies above its
    Nyquist frequency into the band alike in data and model, so it does not show as a gap."""

    def __init__(self, spec: dict, t_first_s: float | None = None):
        self.spec = dict(spec)
        self.taps = _fir(spec["cutoff_hz"], SAMPLE_RATE_HZ, spec["transition_hz"])
        fs = float(spec.get("data_rate_hz", SAMPLE_RATE_HZ))
        self._resample = None
        self._plans: dict = {}       # trace rows -> its sampling plan (_plan)
        self._spectra: dict = {}     # FFT length -> the taps' transform (_zero_phase)
        if fs < SAMPLE_RATE_HZ and t_first_s is not None and "daq_t0_s" in spec:
            # the DAQ's sample times as positions on the trace's grid (rows)
            off = ((float(t_first_s) - float(spec["daq_t0_s"])) * fs) % 1.0
            self._resample = (fs, (1.0 - off) % 1.0 / fs / SAMPLE_DT_S)

    def filter(self, x: np.ndarray) -> np.ndarray:
        return _zero_phase(np.asarray(x, float), self.taps, self._spectra)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        if self._resample is not None:
            x = self._daq_sampled(x)
        return self.filter(x)

    def _daq_sampled(self, x: np.ndarray) -> np.ndarray:
        from scipy.interpolate import CubicSpline
        n = x.shape[0]
        if n not in self._plans:
            self._plans[n] = self._plan(n)
        u, rows, spline = self._plans[n]
        if u.size < 4:
            return x
        if spline is not None:
            return spline(x[rows])
        grid = np.arange(n, dtype=float)
        xs = x[rows] if rows is not None else CubicSpline(grid, x, axis=0)(u)
        return CubicSpline(u, xs, axis=0)(grid)

    def _plan(self, n: int) -> tuple:
        """(the DAQ's sample times as grid positions, the rows they fall on or None, the
        factorised spline or None) for a trace of n rows. When the samples fall on grid rows a
        whole number of rows apart (5, 2.5, 2, 1 kHz) the not-a-knot spline back onto the grid
        is the factorised _RowSpline; otherwise scipy's, the same spline."""
        fs, first = self._resample
        step = SAMPLE_RATE_HZ / fs
        u = first + np.arange(int(np.floor((n - 1 - first) / step)) + 1) * step
        if u.size < 4:
            return u, None, None
        rows = np.rint(u).astype(np.int64) if np.allclose(u, np.rint(u), atol=1e-9) else None
        k = int(round(step))
        spline = (_RowSpline(n, int(rows[0]), k, rows.size)
                  if rows is not None and abs(step - k) < 1e-9 else None)
        return u, rows, spline


class _RowSpline:
    """The not-a-knot cubic spline through values at rows first, first + k, ... (k a whole
    number of rows) evaluated at every row 0..n-1, as scipy's CubicSpline(knots, y)(rows) is
    (to rounding: test_diagnosis_daq checks it), with the knot slopes' tridiagonal system
    factorised once and solved and evaluated in one compiled pass (`_spline_body`: 1.1 ms for
    40,000 rows of three sensors, 5.1 ms with LAPACK's solve and numpy's evaluation). Slopes s
    (per knot spacing) solve s[i-1] + 4 s[i] + s[i+1] = 3 (y[i+1] - y[i-1]) inside and, not-a-knot at both ends, s[0] + 2 s[1] =
    (-5 y[0] + 4 y[1] + y[2]) / 2 and its mirror; each row is the cubic Hermite of its interval
    (before the first knot and after the last: the end intervals' cubics, extrapolated)."""

    def __init__(self, n: int, first: int, k: int, m: int | None = None):
        m = (n - 1 - first) // k + 1 if m is None else m
        if m < 4 or first + (m - 1) * k > n - 1:
            raise ValueError(f"{m} knots {k} rows apart from row {first} in {n} rows")
        self.n, self.first = n, first
        # the tridiagonal system's LU factors, once, as LAPACK's dgttrf forms them (it does not
        # pivot here: the first pivot ties and the later rows are diagonally dominant): the
        # multipliers lo, the pivots d, the super-diagonal du
        lo, d, du = np.ones(m), np.full(m, 4.0), np.ones(m)
        d[0] = d[-1] = 1.0
        du[0] = lo[-1] = 2.0
        lo[0] = du[-1] = 0.0
        for i in range(1, m):
            lo[i] = lo[i] / d[i - 1]
            d[i] = d[i] - lo[i] * du[i - 1]
        self._lu = (lo, d, du)
        self.w_body = np.ascontiguousarray(self._weights(np.arange(k) / k))   # (4, k)
        last = first + (m - 1) * k
        # rows before the first knot (on the first interval's cubic), and from the last knot on
        # (on the last interval's): (weights, the interval's knots, the rows)
        self.ends = [(self._weights((np.arange(first) - first) / k), (0, 1), slice(0, first)),
                     (self._weights((np.arange(last, n) - (last - k)) / k), (-2, -1),
                      slice(last, n))]

    @staticmethod
    def _weights(t: np.ndarray) -> np.ndarray:
        t2, t3 = t * t, t * t * t
        return np.stack([2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + t, 3 * t2 - 2 * t3, t3 - t2])

    def __call__(self, y: np.ndarray) -> np.ndarray:
        y2 = np.ascontiguousarray(y if y.ndim == 2 else y[:, None], dtype=float)
        out = np.empty((self.n, y2.shape[1]))
        s = _spline_body(y2, *self._lu, self.w_body, self.first, out)
        for wt, (a, b), rows in self.ends:
            if wt.shape[1]:
                wt = wt[:, :, None]
                out[rows] = wt[0] * y2[a] + wt[1] * s[a] + wt[2] * y2[b] + wt[3] * s[b]
        return out if y.ndim == 2 else out[:, 0]


def _spline_body_py(y, lo, d, du, w, first, out):
    """_RowSpline's knot slopes s and its rows first .. first + (m - 1) k - 1 written into out,
    each the cubic Hermite of its interval (weights w, (4, k)). The not-a-knot system is solved
    on its factors (lo, d, du) in dgttrs' order of operations, so the slopes are LAPACK's to the
    last bit. Returns s."""
    m, nc = y.shape
    k = w.shape[1]
    s = np.empty((m, nc))
    for c in range(nc):
        s[0, c] = 0.5 * (-5.0 * y[0, c] + 4.0 * y[1, c] + y[2, c])
        for i in range(1, m - 1):
            s[i, c] = 3.0 * (y[i + 1, c] - y[i - 1, c])
        s[m - 1, c] = 0.5 * (5.0 * y[m - 1, c] - 4.0 * y[m - 2, c] - y[m - 3, c])
        for i in range(1, m):
            s[i, c] = s[i, c] - lo[i] * s[i - 1, c]
        s[m - 1, c] = s[m - 1, c] / d[m - 1]
        for i in range(m - 2, -1, -1):
            s[i, c] = (s[i, c] - du[i] * s[i + 1, c]) / d[i]
        for j in range(m - 1):
            y0, s0, y1, s1 = y[j, c], s[j, c], y[j + 1, c], s[j + 1, c]
            row = first + j * k
            for q in range(k):
                out[row + q, c] = w[0, q] * y0 + w[1, q] * s0 + w[2, q] * y1 + w[3, q] * s1
    return s


_spline_body_jit = None


def _spline_body(y, lo, d, du, w, first, out):
    """`_spline_body_py` compiled by numba (on first use; numba's on-disk cache after)."""
    global _spline_body_jit
    if _spline_body_jit is None:
        from numba import njit
        _spline_body_jit = njit(cache=True)(_spline_body_py)
    return _spline_body_jit(y, lo, d, du, w, first, out)


def band_spec(rate_hz: float) -> dict:
    fc = BAND_FRACTION * min(rate_hz, SAMPLE_RATE_HZ)
    return {"cutoff_hz": fc, "transition_hz": 0.25 * fc, "data_rate_hz": rate_hz}


def to_grid(rec: Recording) -> tuple[np.ndarray, dict, dict, dict | None]:
    """(grid times, pressures on the grid, command levels on the grid, band spec or None)."""
    t0, fs = float(rec.t_s[0]), rec.rate_hz
    if fs == SAMPLE_RATE_HZ:
        return (rec.t_s.copy(), {k: v.copy() for k, v in rec.pressures.items()},
                {k: v.copy() for k, v in rec.commands.items()}, None)
    from scipy.interpolate import CubicSpline
    n_grid = int(math.floor((rec.t_s[-1] - t0) * SAMPLE_RATE_HZ + 1e-9)) + 1
    tg = t0 + np.arange(n_grid) * SAMPLE_DT_S
    spec = band_spec(fs)
    spec["daq_t0_s"] = t0
    band = BandLimit(spec)
    pres = {}
    aa = _fir(ANTI_ALIAS_HZ, fs, 0.1 * ANTI_ALIAS_HZ) if fs > SAMPLE_RATE_HZ else None
    for s, x in rec.pressures.items():
        if aa is not None:
            x = _zero_phase(x, aa)
        y = CubicSpline(rec.t_s, x)(tg)
        pres[s] = band.filter(y)
    cmds = {}
    for c, lv in rec.commands.items():
        g = np.zeros(n_grid)
        level = lv[0]
        ch = np.flatnonzero(np.diff(lv) != 0) + 1
        edges = []
        for i in ch:
            te = rec.t_s[i] if fs >= SAMPLE_RATE_HZ else 0.5 * (rec.t_s[i - 1] + rec.t_s[i])
            edges.append((int(round((te - t0) * SAMPLE_RATE_HZ)), lv[i]))
        g[:] = level
        for k, v in edges:
            if k < n_grid:
                g[max(k, 0):] = v
        cmds[c] = g
    return tg, pres, cmds, spec


# --- cycles when the commands are missing ------------------------------------------------------

def _template(cfg: Config):
    """The nominal model's combustion, compression and reservoir traces over its third cycle
    (the state of a run in progress), and the cycle timing."""
    from ..core.controller import CycleTiming
    from ..core.model import SampleBlock
    from ..core.runner import run_open_loop
    timing = CycleTiming.from_config(cfg)
    quiet = cfg.with_values({f"sensors.{s}_noise_pa": 0.0 for s in SENSOR_NAMES})
    blocks = []
    run_open_loop(quiet, 3, on_block=lambda b, _e: blocks.append(b))
    b = SampleBlock.concat(blocks)
    a = 2 * timing.period
    cut = lambda s: b.measured[a:a + timing.period, SENSOR_INDEX[s]]
    return cut("combustion"), cut("compression"), cut("reservoir"), timing


def _smooth(x, w):
    k = np.ones(w) / w
    return np.convolve(x, k, mode="same")


def _rises(comb: np.ndarray, p_atm: float, period: int) -> np.ndarray:
    """Sub-sample times (in samples) where the smoothed combustion pressure crosses half-way
    from ambient to its high level upwards, at most one per half period."""
    x = _smooth(comb, 11)
    hi = float(np.percentile(x, 99.5))
    lvl = p_atm + 0.5 * (hi - p_atm)
    up = np.flatnonzero((x[:-1] < lvl) & (x[1:] >= lvl))
    out = []
    for i in up:
        if out and i - out[-1] < period // 2:
            continue
        f = (lvl - x[i]) / (x[i + 1] - x[i])
        out.append(i + f)
    return np.array(out)


def _align(d: np.ndarray, tpl: np.ndarray, a: int, b: int, reach: int) -> float:
    """The shift (samples, sub-sample) that best aligns the data trace d with the template over
    the template's samples [a, b): min over s of |d(a+s : b+s) - (alpha tpl + beta)|^2."""
    seg = tpl[a:b]
    A = np.column_stack([seg, np.ones_like(seg)])
    costs = []
    shifts = range(-reach, reach + 1)
    for s in shifts:
        lo, hi = a + s, b + s
        if lo < 0 or hi > d.shape[0]:
            costs.append(np.inf)
            continue
        y = d[lo:hi]
        coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        costs.append(float(r @ r))
    costs = np.array(costs)
    j = int(np.argmin(costs))
    s = float(j - reach)
    if 0 < j < len(costs) - 1 and np.all(np.isfinite(costs[j - 1:j + 2])):
        c0, c1, c2 = costs[j - 1:j + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            s += 0.5 * (c0 - c2) / den
    return s, float(costs[j])


# How far the inferred cycle starts can lie from the controller's (the features the commands fix
# resolve the phase to a sample or two in a run with unmodelled effects, which reshape them):
# measured on the 18 runs without command channels of the studies on seeds 5501 and 4409, the
# inferred starts were 0 samples off in 9, 1 in 8 and 2 in 1 by those features alone; with the
# spark's rise deciding within a sample (SPARK_SETTLES) 0 in 16, 0-1 in 1 and 2 in 1 (residual
# piston motion reshaping the injection). An ignition delay fitted within it is not named
# (selection.unresolved).
PHASE_RESOLUTION_S = 2 * SAMPLE_DT_S
SPARK_SETTLES = True   # infer_cycle_starts: within a sample the spark's rise decides the phase
# Two features of different sensors that agree overrule the one of least misfit when it lies
# far from them (infer_cycle_starts, step 3). Why: an ignition delay of 2.5 ms or more (the
# effect's bounds reach 5 ms) moves the combustion pressure's rise, hence the provisional
# starts, by the delay; the combustion's injection rise and the reservoir's air injection dip
# then agree on the way back (3.8 ms: -37.9 and -36.5 samples), while the exhaust blow-down,
# reshaped by the late combustion, fitted best 32 samples the other way, and the starts ended
# 6.9 ms late (seed 6151 run 100: `unexplained` for an ignition delay). Measured on the 228
# runs without command channels of the harness plans of 19 seeds: inferred starts right to the
# sample in 204 without the rule, 207 with it (PHASE_ROUNDS 4: the way back can take more than
# two rounds of at most `reach` samples); every delay from 2.5 to 5 ms: 69 samples late
# without, within one sample with it.
AGREE_SAMPLES = 5.0    # the two agree within 0.5 ms ...
GROSS_SAMPLES = 10.0   # ... and the feature of least misfit lies more than 1 ms from them
PHASE_ROUNDS = 4       # rounds of the feature alignment (each moves the starts <= reach)


def infer_cycle_starts(comb: np.ndarray, comp: np.ndarray, res: np.ndarray, cfg: Config,
                       buf: np.ndarray | None = None,
                       band: "BandLimit | None" = None) -> tuple[list[int], dict]:
    """Cycle starts (samples of the 10 kHz grid) of a run without command channels, and a report.

    1. The nominal model's cycle (a template) gives where its combustion pressure crosses
       half-way to its peak after the cycle start; every such rise of the data is a cycle, and
       the provisional starts are the rises less the template's.
    2. The period: the configured one (controller.freq_hz) unless the rises' spacing differs
       by more than 0.5 % (then the data's own, from a straight line through them).
    3. The phase: the nominal model is replayed with the configured timing from these starts,
       and its mean cycle is aligned (least squares over a shift, with a free scale and offset)
       with the data's on features the commands fix rather than the combustion: the
       combustion pressure's injection rise and the exhaust's blow-down, and the reservoir's
       dip while the air injector draws on it. The feature the model reproduces best (the least misfit after the
       shift, relative to the mean cycle's own noise) fixes the phase, unless the reservoir's
       dip and one of the combustion features agree within AGREE_SAMPLES and that feature lies
       more than GROSS_SAMPLES from them (then the two do: two sensors and two injectors agree,
       as a reshaped feature does not by chance; an ignition delay of a few ms moves the
       provisional starts that far); up to PHASE_ROUNDS times, each from the corrected starts.
       At the configured period the starts are whole grid samples (the controller's): of the
       rounded starts and their neighbours one sample either way, the one whose replay fits
       the three features best together is taken (the rounded
       sub-sample estimate was one sample early in most cycles of a 5 kHz record). That
       choice is not sure (the three features' misfits differ by a fraction of their noise
       between neighbouring samples): where the spark's rise then lies within 1.5 samples of
       the model's, the starts are moved by its rounded offset (an ignition delay under
       PHASE_RESOLUTION_S is not diagnosed anyway; `phase_from` says so). An
       unmodelled effect changes the shape of the features it
       moves (a lag smooths them, offset steps jump, residual motion reshapes the injection), so
       the timing comes from a feature it leaves alone; an ignition delay moves only the
       features tied to the combustion (the spark's rise, the compression pressure's pump and
       return strokes: reported, not used).
    `band`: a run resampled from another rate (to_grid) is compared with the model through the
    same band limit as the diagnosis uses (a sharp feature smoothed in the data alone would
    bias the alignment: measured 0.1 ms at 5 kHz).
    The report gives how well the inferred sparks line up with the combustion pressure rises
    (their mean offset from the model's rise at the inferred timing, and the spread), and every
    feature's shift and misfit."""
    c_tpl, _, _, tm = _template(cfg)
    P = tm.period
    p_atm = cfg["gas.p_atm_pa"]
    n = comb.shape[0]
    t_tpl = _rises(np.concatenate([c_tpl, c_tpl]), p_atm, P)
    if t_tpl.size == 0:
        raise DataError("the nominal model's combustion pressure shows no rise to infer the "
                        "timing from")
    tau = float(t_tpl[0])
    rises = _rises(comb, p_atm, P)
    if rises.size < 3:
        raise DataError(f"{rises.size} combustion pressure rise(s) found: too few cycles to "
                        f"infer the timing from (give the command channels in the map)")
    k = np.round((rises - rises[0]) / P)
    if np.any(np.diff(k) <= 0):
        raise DataError("the combustion pressure rises are not one per controller period "
                        f"({1 / cfg['controller.freq_hz'] * 1e3:.0f} ms): check "
                        "controller.freq_hz or give the command channels in the map")
    slope, icept = np.polyfit(k, rises, 1)
    period = float(P)
    notes = []
    if abs(slope - P) > 0.005 * P:
        period = float(slope)
        notes.append(f"the rises are {slope * SAMPLE_DT_S * 1e3:.2f} ms apart, not the "
                     f"configured {P * SAMPLE_DT_S * 1e3:.2f} ms: the data's period is used")
    start0 = icept - tau
    # cycles before the first clear rise (a weaker first cycle from rest): kept if the
    # combustion pressure still rises a quarter of the way where their spark would be
    xs = _smooth(comb, 11)
    hi = float(np.percentile(xs, 99.5))
    j = 0
    while True:
        s0 = start0 - (j + 1) * period
        a, b = int(round(s0 + tau - 20)), int(round(s0 + tau + 100))
        if s0 < -5 or b <= 0 or xs[max(a, 0):b].max(initial=-np.inf) < p_atm + 0.25 * (hi - p_atm):
            break
        j += 1
    starts = start0 + np.arange(-j, int(k[-1]) + 2) * period
    measured = np.column_stack([comb, comp, res, buf if buf is not None else
                                np.full(n, cfg["initial.p_buf_pa"])])
    reach = 40
    pad = lambda tr: np.concatenate([np.full(reach, tr[0]), tr, np.full(reach, tr[-1])])
    w = lambda a, b: (max(0, a) + reach, min(P, b) + reach)
    windows = {
        "combustion: injection": (0, w(tm.fuel_on, max(tm.fuel_on + 20, tm.spark_on - 10))),
        "combustion: exhaust blow-down": (0, w(tm.exh_on - 20, tm.exh_on + 100)),
        "reservoir: air injection dip": (2, w(tm.air_on - 30, tm.air_off + 50)),
        "combustion: spark rise": (0, w(tm.spark_on - 10, tm.spark_on + 60)),
        "compression: pump stroke": (1, w(tm.spark_on, tm.spark_on + 200)),
        "compression: return stroke": (1, w(tm.exh_on - 50, tm.exh_on + 400)),
    }
    tied = tuple(list(windows)[:3])
    total = 0.0
    for _ in range(PHASE_ROUNDS):
        ks = _whole(starts)
        full = [s for s in ks if s >= 0 and s + P <= n]
        if len(full) < 2:
            raise DataError("fewer than two complete cycles in the run to infer the timing from")
        mmeas = _replayed(ks, n, measured, cfg, band)
        shifts, chi, noises = {}, {}, {}
        for f, (col, (a, b)) in windows.items():
            d = np.array([measured[s:s + P, col] for s in full])
            mcyc = pad(np.mean([mmeas[s:s + P, col] for s in full], axis=0))
            # the mean cycle's random part in the window, each cycle's own level removed (the
            # reservoir climbs from cycle to cycle)
            dw = d[:, a - reach:b - reach]
            dw = dw - dw.mean(axis=1, keepdims=True)
            noise = float(np.sum(np.var(dw, axis=0, ddof=1))) / len(full)
            shifts[f], ssr = _align(pad(d.mean(axis=0)), mcyc, a, b, reach)
            chi[f] = ssr / max(noise, 1e-300)
            noises[f] = max(noise, 1e-300)
        best = min(tied, key=lambda f: (chi[f], f))
        delta = shifts[best]
        agree = _agreeing(shifts, tied)
        if agree is not None and abs(agree[1] - delta) > GROSS_SAMPLES:
            best, delta = agree
        starts = starts + delta
        total += delta
        if abs(delta) < 0.3:
            break
    if period == float(P):
        # the controller's starts are whole grid samples: of the rounded starts and their
        # neighbours one sample either way, the one whose replay fits the features the
        # commands fix best together (the sum of their misfits relative to their noise;
        # replayed, not shifted: a record below 10 kHz shifted by an odd number of grid
        # samples compares interpolated with sampled values, which biased the sub-sample
        # estimate by about half a sample at 5 kHz)
        base = _whole(starts)
        fits = {o: _feature_fit(base, o, {f: windows[f] for f in tied}, noises, measured, n,
                                P, reach, cfg, band) for o in (0, -1, 1)}
        o = min(fits, key=lambda x: (fits[x][0], abs(x)))
        starts = np.array(base, float) + o
        mmeas = fits[o][1]
        if SPARK_SETTLES:
            # within a sample either way the features the commands fix do not tell the phase
            # (null runs at 5 kHz mid-operation: one sample early in a third of them, the
            # spark's rise then 0.10 ms late with a spread of 0.02 ms), and an ignition delay
            # that small is not diagnosed (PHASE_RESOLUTION_S): there the spark's rise
            # decides, aligned as the other features are (free scale and offset: an effect on
            # the combustion's size does not move it)
            base = _whole(starts)
            full = [k for k in base if k + P <= n]
            col, (a, b) = windows["combustion: spark rise"]
            d = pad(np.mean([measured[k:k + P, col] for k in full], axis=0))
            m = pad(np.mean([mmeas[k:k + P, col] for k in full], axis=0))
            sh = _align(d, m, a, b, reach)[0]
            o = int(round(sh))
            if o != 0 and abs(sh) <= 1.5:
                starts = np.array([k + o for k in base if k + o >= 0], float)
                mmeas = _replayed([int(k) for k in starts], n, measured, cfg, band)
                best += f", moved {o:+d} sample(s) by the spark's rise"
    jitter = _spark_offsets(mmeas[:, 0], rises, p_atm, P)
    out = _whole(starts)
    # the data's combustion pressure rises against the model's at the inferred timing
    jitter = jitter * SAMPLE_DT_S
    ms = lambda x: float(x) * SAMPLE_DT_S * 1e3
    report = {
        "timing": "inferred",
        "period_ms": ms(period),
        "cycles_found": int(rises.size),
        "phase_from": best,
        "features_shift_ms": {f: ms(v - delta) for f, v in shifts.items()},
        "features_misfit": chi,
        "spark_rise_offset_ms": float(np.mean(jitter)) * 1e3,
        "spark_rise_spread_ms": float(np.std(jitter)) * 1e3,
        "spark_rise_max_ms": float(np.max(np.abs(jitter - np.mean(jitter)))) * 1e3,
        "phase_resolution_ms": PHASE_RESOLUTION_S * 1e3,
        "notes": notes,
    }
    return out, report


def _agreeing(shifts: dict, tied: tuple) -> tuple[str, float] | None:
    """(what, shift) when the reservoir's air injection dip and one of the combustion features
    agree on the phase within AGREE_SAMPLES (infer_cycle_starts: two sensors, two injectors);
    else None."""
    dip = tied[2]
    d, f = min((abs(shifts[f] - shifts[dip]), f) for f in tied[:2])
    if d > AGREE_SAMPLES:
        return None
    return f"{f} and {dip} together", 0.5 * (shifts[f] + shifts[dip])


def _whole(starts) -> list[int]:
    """Cycle starts as whole grid samples, in order (a start up to 5 samples before the run's
    first sample is taken as sample 0)."""
    return sorted({max(0, int(round(s))) for s in starts if s >= -5})


def _spark_offsets(model_comb, rises, p_atm: float, P: int) -> np.ndarray:
    """The data's combustion pressure rises less the model's (samples), cycle by cycle."""
    m_rises = _rises(model_comb, p_atm, P)
    j = np.array([r - m_rises[int(np.argmin(np.abs(m_rises - r)))] for r in rises]) \
        if m_rises.size else np.zeros(1)
    return j[np.abs(j) < 0.25 * P]


def _replayed(starts, n, measured, cfg, band):
    """The nominal model's sensors replayed with the configured schedule at `starts` (the
    chamber sensors through the run's band limit, if it has one)."""
    from .replay import Replay
    cmds = commands_from(starts, n, cfg, {})
    model = Replay(RunData("<timing>", np.arange(n) * SAMPLE_DT_S, measured, cmds), cfg).simulate()
    if band is None:
        return model.measured
    return np.column_stack([band(model.measured[:, :3]), model.measured[:, 3:]])


def _feature_fit(base, o, windows, noises, measured, n, P, reach, cfg, band):
    """(sum over the features of the residual sum of squares / noise, band-limited model
    sensors) of the nominal replay with the cycle starts `base` moved by `o` samples, on each
    feature's window of the mean cycle (free scale and offset, as _align)."""
    ks = [k + o for k in base if k + o >= 0]
    full = [s for s in ks if s + P <= n]
    mm = _replayed(ks, n, measured, cfg, band)
    total = 0.0
    for f, (col, (a, b)) in windows.items():
        a, b = a - reach, b - reach
        d = np.mean([measured[s + a:s + b, col] for s in full], axis=0)
        m = np.mean([mm[s + a:s + b, col] for s in full], axis=0)
        A = np.column_stack([m, np.ones_like(m)])
        coef, *_ = np.linalg.lstsq(A, d, rcond=None)
        r = d - A @ coef
        total += float(r @ r) / noises[f]
    return total, mm


def commands_from(starts: list[int], n: int, cfg: Config, have: dict) -> np.ndarray:
    """The four logged command channels (n, N_COMMANDS): the recorded ones as they are, the
    others from the configured timing of each cycle start."""
    from ..core.controller import CycleTiming
    tm = CycleTiming.from_config(cfg)
    cmds = np.zeros((n, N_COMMANDS))
    for c in LOGGED_COMMANDS:
        if c in have:
            cmds[:, C[c]] = have[c]
            continue
        for s in starts:
            for k, ch, v in tm.events(s):
                if ch == c and 0 <= k < n:
                    cmds[k:, C[c]] = v
    return cmds


def snap_to_schedule(rec: Recording, tg: np.ndarray, starts: list[int], cfg: Config,
                     reach: int = 3) -> list[int] | None:
    """Cycle starts on the 10 kHz grid at which the configured schedule reproduces every
    recorded command level at the DAQ's own sample times (a DAQ below 10 kHz sees an edge only
    between two of its samples); None if some cycle has no such start. Each start is searched
    within `reach` grid samples of its estimate from the midpoint edges; of several consistent
    ones the nearest to the estimate is taken."""
    from ..core.controller import CycleTiming
    tm = CycleTiming.from_config(cfg)
    t0 = float(tg[0])
    g = np.rint((rec.t_s - t0) / SAMPLE_DT_S).astype(np.int64)   # DAQ samples on the grid
    chans = [c for c in LOGGED_COMMANDS if c in rec.commands]
    rec_lv = {c: rec.commands[c] > 0.5 for c in chans}
    out = []
    bounds = list(starts[1:]) + [None]
    for s0, s_next in zip(starts, bounds):
        hi = s0 + tm.period if s_next is None else min(s_next, s0 + tm.period)
        sel = np.flatnonzero((g >= max(s0, 0)) & (g < hi))
        if sel.size == 0:
            out.append(s0)
            continue
        best = None
        for d in sorted(range(-reach, reach + 1), key=abs):
            s = s0 + d
            ok = True
            for c in chans:
                lv = np.zeros(sel.size, bool)
                for k, ch, v in tm.events(s):
                    if ch == c:
                        lv[g[sel] >= k] = v > 0.5
                if np.any(lv != rec_lv[c][sel]):
                    ok = False
                    break
            if ok:
                best = s
                break
        if best is None:
            return None
        out.append(best)
    return out


def cycle_starts_from(have: dict, n: int, cfg: Config) -> list[int] | None:
    """Cycle starts from the recorded channels: the openings of the injector that opens first
    in the configured cycle (of those recorded), else the sparks, else the exhaust openings,
    less their configured time from the cycle start (None: no channel to take them from)."""
    from ..core.controller import CycleTiming
    tm = CycleTiming.from_config(cfg)
    offsets = {"fuel_inj": tm.fuel_on, "air_inj": tm.air_on, "spark": tm.spark_on,
               "exhaust": tm.exh_on}
    for group in (("fuel_inj", "air_inj"), ("spark",), ("exhaust",)):
        chans = [c for c in group if c in have]
        if not chans:
            continue
        c = min(chans, key=lambda x: (offsets[x], x))
        on = have[c] > 0
        up = np.flatnonzero(on[1:] & ~on[:-1]) + 1
        if on[0]:
            up = np.concatenate([[0], up])
        if up.size:
            return [int(u) - offsets[c] for u in up]
    return None


# --- the whole conversion -----------------------------------------------------------------------

def to_run(rec: Recording, cfg: Config, fmt: str, extra_meta: dict | None = None) -> RunData:
    """A Recording as a diagnosis run: on the 10 kHz grid, with the four logged command channels
    (recorded, filled in or inferred), cut at its first cycle start."""
    tg, pres, have, spec = to_grid(rec)
    n = tg.shape[0]
    meta = {"format": fmt, "data_rate_hz": rec.rate_hz, "notes": list(rec.notes)}
    if spec:
        meta["band"] = spec
    if extra_meta:
        meta.update(extra_meta)
    starts = cycle_starts_from(have, n, cfg)
    if starts is None:
        starts, report = infer_cycle_starts(pres["combustion"], pres["compression"],
                                            pres["reservoir"], cfg, pres.get("buffer"),
                                            BandLimit(spec, float(tg[0])) if spec else None)
        meta["timing"] = report
    else:
        meta["timing"] = {"timing": "recorded" if len(have) == len(LOGGED_COMMANDS) else
                          f"recorded ({', '.join(sorted(have))}), the rest from controller.*"}
    if have and rec.rate_hz < SAMPLE_RATE_HZ and meta["timing"]["timing"].startswith("recorded"):
        snapped = snap_to_schedule(rec, tg, starts, cfg)
        if snapped is not None:
            starts, have = snapped, {}
            meta["timing"]["edges"] = ("on the 10 kHz grid by the configured schedule (every "
                                       "recorded level reproduced at the DAQ's sample times)")
        else:
            meta["timing"]["edges"] = ("midway between the DAQ samples around each edge (the "
                                       "configured schedule does not reproduce them)")
    cmds = commands_from(starts, n, cfg, have)
    measured = np.zeros((n, len(SENSOR_NAMES)))
    for s in SENSOR_NAMES:
        if s in pres:
            measured[:, SENSOR_INDEX[s]] = pres[s]
    run = RunData(rec.source, tg, measured, cmds, has_buf_valve=False, has_draw=False, meta=meta)
    run = start_at_first_cycle(run, cfg)
    if "buffer" not in pres:
        run = _model_buffer(run, cfg)
    return run


def _starts_a_cycle(commands: np.ndarray, cfg: Config) -> bool:
    """Whether the injectors on at sample 0 are a cycle starting there by the configured
    schedule (controller.*): each opens at the cycle start and closes after its configured
    duration (within 2 samples: a DAQ below 10 kHz puts an edge between two of its samples)."""
    from ..core.controller import CycleTiming
    tm = CycleTiming.from_config(cfg)
    for c, on, off in (("fuel_inj", tm.fuel_on, tm.fuel_off), ("air_inj", tm.air_on, tm.air_off)):
        x = commands[:, C[c]] > 0
        if not x[0]:
            continue
        shut = np.flatnonzero(~x)
        if on != 0 or off <= on or not shut.size or abs(int(shut[0]) - off) > 2:
            return False
    return True


# A rig firing at its configured rate starts a cycle within one cycle period of any sample; a
# run whose first cycle start (recorded, or inferred from the combustion pressure) lies later
# than QUIET_CYCLES periods in was not firing before it (a DAQ started before the controller, as
# a lab's test run has it), and is replayed from rest without asking (replay.replay_for). The
# margin covers an inferred start a few samples late. Why it matters: the choice between the two
# starts by the first cycle's misfit (replay.PREROLL_GAIN) took 1 of 70 runs from rest of a
# harness plan (seed 77) for a running rig, a pump valve discharge coefficient of 0.081 whose
# first cycle from rest differs from its second by more than a state left by a cycle does.
QUIET_CYCLES = 1.25


def at_rest_before(quiet_samples: int, timing) -> bool:
    """Whether `quiet_samples` without a cycle start before a run's first are more than a rig
    firing at the configured rate (`timing`: the config's CycleTiming) can have (QUIET_CYCLES
    cycles): it was at rest."""
    return quiet_samples > QUIET_CYCLES * timing.period


def start_at_first_cycle(run: RunData, cfg: Config | None = None) -> RunData:
    """A run that starts before its first cycle (mid-operation, or quiet samples first) cut at
    its first cycle start. A run whose injector is on at sample 0 starts its first cycle there
    (as `hiflpc simulate` writes it) if neither a spark nor the exhaust is on too and the
    injectors on close as the configured schedule has them close (`cfg`; _starts_a_cycle);
    otherwise its first cycle starts at the first opening of the injector the configured cycle
    opens first (CycleTiming.lead_injector: an opening of the other can be the second injector
    of the cycle the run started in, which opens 5 ms after the propane one closes). Without
    `cfg`: the first injector opening, after the first spark if an injector is on at sample 0.
    meta['trimmed']['why']: MID_OPERATION if commands ran before the cut, AT_REST if the cut lies
    more than QUIET_CYCLES configured cycles in (`cfg`), otherwise that the samples before it
    cannot tell (replay.replay_for decides).

    (The test of sample 0 was the combustion pressure against 20 kPa above ambient, a single
    sample: its noise crossed it in about 2 % of the harness's null runs, which were then cut
    at the air injector's opening, off the controller's period grid by 76 samples: the
    replay's buffer valve then decided at the wrong times, and the reservoir misfit alarmed.)"""
    inj = (run.commands[:, C["air_inj"]] > 0) | (run.commands[:, C["fuel_inj"]] > 0)
    if not inj.any():
        return run
    busy = bool(run.commands[0, C["spark"]] > 0 or run.commands[0, C["exhaust"]] > 0)
    if inj[0] and cfg is not None:
        busy |= not _starts_a_cycle(run.commands, cfg)
    if inj[0] and not busy:
        return run
    timing = None
    if cfg is not None:
        # the opening of the injector the configured cycle opens first, and no other: a run
        # that starts between the propane injector's closing and the air injector's opening
        # (5.4 ms of each 250 ms cycle on the default config) has the air injector open first,
        # inside the cycle it started in
        from ..core.controller import CycleTiming
        timing = CycleTiming.from_config(cfg)
        lead = run.commands[:, C[timing.lead_injector]] > 0
        up = np.flatnonzero(lead[1:] & ~lead[:-1]) + 1
    else:
        up = np.flatnonzero(inj[1:] & ~inj[:-1]) + 1
        if inj[0]:
            spark = run.commands[:, C["spark"]] > 0
            sp = np.flatnonzero(spark)
            if sp.size:
                up = up[up > sp[0]]
    if up.size == 0:
        return run
    k = int(up[0])
    meta = dict(run.meta)
    if busy or inj[0] or run.commands[:k].any():
        why = MID_OPERATION
    elif timing is not None and at_rest_before(k, timing):
        why = AT_REST
    else:
        why = ("the samples before the first cycle start (a run picked up mid-operation, or "
               "quiet samples first)")
    meta["trimmed"] = {"samples": k, "seconds": k * SAMPLE_DT_S, "why": why}
    return RunData(run.source, run.t_s[k:], np.ascontiguousarray(run.measured[k:]),
                   np.ascontiguousarray(run.commands[k:]), run.has_buf_valve, run.has_draw, meta)


def _model_buffer(run: RunData, cfg: Config) -> RunData:
    """No buffer sensor: the model's own buffer pressure (the commands, the controller's
    regulator on the model's buffer sensor, from initial.p_buf_pa) stands in for it. The run's
    commands are scheduled period by period, in time order with the regulator's decisions (the
    plant refuses a command before one already scheduled)."""
    from ..core import model
    from ..core.controller import BufferRegulator
    from .replay import command_events, start_pressure
    quiet = cfg.with_values({f"sensors.{s}_noise_pa": 0.0 for s in SENSOR_NAMES})
    sim = model.Simulator(quiet, p_res0=start_pressure(run, cfg, "reservoir"))
    events = sorted(command_events(run.commands, LOGGED_COMMANDS), key=lambda e: e[0])
    reg = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
    period = max(1, sample_index(cfg["controller.period_s"]))
    out = np.empty(run.n)
    k, last, j = 0, None, 0
    while k < run.n:
        end = min(k + period, run.n)
        if last is not None:
            v = reg.decide(last)
            if v is not None:
                sim.push(k, "buf_valve", v)
        while j < len(events) and events[j][0] < end:
            sim.push(*events[j])
            j += 1
        b = sim.advance(end - k)
        out[k:end] = b.measured[:, SENSOR_INDEX["buffer"]]
        last = float(out[end - 1])
        k = end
    measured = run.measured.copy()
    measured[:, SENSOR_INDEX["buffer"]] = out
    meta = dict(run.meta)
    meta["buffer"] = "no buffer sensor: the model's own buffer pressure from initial.p_buf_pa"
    return RunData(run.source, run.t_s, measured, run.commands, run.has_buf_valve, run.has_draw,
                   meta)


def load_csv_with_map(path, m: DaqMap, cfg: Config | None = None) -> RunData:
    cfg = cfg if cfg is not None else load_config()
    if m.is_bag_map:
        raise MapError(f"{m.source}: sensors name topics; {path} is a CSV (use column:)")
    if not m.sensors:
        raise MapError(f"{m.source}: sensors: the map names no sensor columns")
    rec = read_csv(path, m, cfg)
    return to_run(rec, cfg, "csv (map)" if m.source != native_map().source else "csv",
                  {"map": m.source})


# --- bags -----------------------------------------------------------------------------------

def _bag_topics(path: Path) -> dict:
    from ..io.bag import BagError, bag_topics
    try:
        return bag_topics(path)
    except BagError as exc:
        raise DataError(str(exc)) from None


def _messages(path: Path, topics):
    from ..io.bag import BagError, read_messages
    try:
        yield from read_messages(path, topics)
    except BagError as exc:
        raise DataError(str(exc)) from None


def _find_topic(topics: dict, want: str, msgtype: str, path, what: str) -> str:
    name = want if want.startswith("/") else "/" + want
    if name in topics:
        if topics[name][0] != msgtype:
            raise DataError(f"{path}: topic {name} ({what}) is a {topics[name][0]}, "
                            f"expected {msgtype}")
        return name
    cands = [t for t, (mt, _) in topics.items() if t.endswith("/" + want.strip("/")) and mt == msgtype]
    if len(cands) == 1:
        return cands[0]
    raise DataError(f"{path}: no topic {name} ({what}, {msgtype}); the bag holds: "
                    f"{', '.join(sorted(topics)) or 'nothing'}")


def _stitch(blocks, what, path, topic) -> np.ndarray:
    """Batches (k0, rows) into one contiguous run; DataError on a gap or overlap."""
    if not blocks:
        raise DataError(f"{path}: topic {topic}: no {what} messages")
    blocks.sort(key=lambda b: b[0])
    out, k = [], blocks[0][0]
    for kb, rows in blocks:
        if kb < k:
            if kb + rows.shape[0] <= k:
                continue
            raise DataError(f"{path}: topic {topic}: samples overlap at t = {kb * SAMPLE_DT_S:.4f} s")
        if kb > k:
            raise DataError(f"{path}: topic {topic}: samples missing from t = "
                            f"{k * SAMPLE_DT_S:.4f} s to {kb * SAMPLE_DT_S:.4f} s")
        out.append(rows)
        k = kb + rows.shape[0]
    return np.concatenate(out)


def _batches(path: Path, topic: str, decode, what: str):
    from ..io import codec
    blocks = []
    names = None
    for _, _, msg in _messages(path, [topic]):
        try:
            got = decode(msg)
        except codec.MessageError as exc:
            raise DataError(f"{path}: topic {topic}: {exc}") from None
        if isinstance(got, tuple):
            nm, rows = got
            if names is None:
                names = nm
            elif nm != names:
                raise DataError(f"{path}: topic {topic}: the channels change within the bag")
        else:
            rows = got
        if rows.shape[0]:
            blocks.append((int(round(rows[0, 0] / SAMPLE_DT_S)), rows))
    return names, _stitch(blocks, what, path, topic)


def read_bag(path, m: DaqMap, cfg: Config) -> RunData:
    """A bag through a map: our `pressures` / `state` batches under other topic names, or one
    sensor_msgs/FluidPressure message per sample and sensor (a rig's driver)."""
    from ..io import codec
    path = Path(path)
    if path.is_file() and path.suffix in (".mcap", ".db3"):
        path = path.parent
    topics = _bag_topics(path)
    if not m.is_bag_map:
        tp = _find_topic(topics, m.topics.get("pressures", "pressures"), codec.FLOAT64_MULTI_ARRAY,
                         path, "pressure batches")
        ts = _find_topic(topics, m.topics.get("state", "state"), codec.FLOAT64_MULTI_ARRAY, path,
                         "state batches")
        _, P = _batches(path, tp, codec.decode_pressures, "pressures")
        names, S = _batches(path, ts, codec.decode_state, "state")
        kp, ks = int(round(P[0, 0] / SAMPLE_DT_S)), int(round(S[0, 0] / SAMPLE_DT_S))
        a, b = max(kp, ks), min(kp + P.shape[0], ks + S.shape[0])
        if b <= a:
            raise DataError(f"{path}: topics {tp} and {ts} cover no common samples")
        P, S = P[a - kp:b - kp], S[a - ks:b - ks]
        idx = {n: i for i, n in enumerate(names)}
        need = ("p_buf_measured_pa",) + tuple(c for c in LOGGED_COMMANDS)
        miss = [c for c in need if c not in idx]
        if miss:
            raise DataError(f"{path}: topic {ts}: no channel {', '.join(miss)}")
        t = P[:, 0]
        measured = np.column_stack([P[:, 1], P[:, 2], P[:, 3], S[:, idx["p_buf_measured_pa"]]])
        cmds = np.zeros((t.size, N_COMMANDS))
        for c in ("spark", "air_inj", "fuel_inj", "exhaust", "buf_valve", "draw_kg_s"):
            if c in idx:
                cmds[:, C[c]] = S[:, idx[c]]
        run = RunData(str(path), t, measured, cmds, has_buf_valve="buf_valve" in idx,
                      has_draw="draw_kg_s" in idx,
                      meta={"format": "rosbag2 (map)", "map": m.source,
                            "topics": {"pressures": tp, "state": ts}})
        return start_at_first_cycle(run, cfg)
    # one FluidPressure per sample
    series = {}
    for s, ch in m.sensors.items():
        if not ch.topic:
            raise MapError(f"{m.source}: sensors.{s}: a bag's sensor needs a topic")
        tname = _find_topic(topics, ch.topic, codec.FLUID_PRESSURE, path, f"{s} sensor")
        ts_, ps_ = [], []
        for _, _, msg in _messages(path, [tname]):
            st = msg.header.stamp
            ts_.append(st.sec + st.nanosec * 1e-9)
            ps_.append(float(msg.fluid_pressure))
        if len(ts_) < 2:
            raise DataError(f"{path}: topic {tname}: {len(ts_)} message(s); one per sample expected")
        order = np.argsort(ts_, kind="stable")
        t = np.asarray(ts_)[order]
        x = np.asarray(ps_)[order] * ch.scale
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise DataError(f"{path}: topic {tname}: message {int(order[bad[0]]) + 1}: "
                            f"fluid_pressure is not finite")
        t, rate = uniform_time(t, f"{path}: topic {tname}",
                               lambda i, o=order: f"message {int(o[i]) + 1}", "header.stamp")
        p_amb = cfg["gas.p_atm_pa"] if m.ambient_pa is None else m.ambient_pa
        series[s] = (t, x + p_amb if ch.gauge else x, rate, tname)
    ref = series["combustion"]
    t0 = max(v[0][0] for v in series.values())
    t1 = min(v[0][-1] for v in series.values())
    keep = (ref[0] >= t0 - 1e-9) & (ref[0] <= t1 + 1e-9)
    t = ref[0][keep]
    pres = {}
    for s, (ts_, x, rate, tname) in series.items():
        if abs(rate - ref[2]) > 1e-4 * ref[2]:
            raise DataError(f"{path}: topic {tname} runs at {rate:.6g} Hz, the combustion "
                            f"sensor's at {ref[2]:.6g} Hz")
        pres[s] = x[keep] if ts_.shape == ref[0].shape and np.allclose(ts_, ref[0]) else \
            np.interp(t, ts_, x)
    have = {}
    try:
        st_topic = _find_topic(topics, m.topics.get("state", "state"), codec.FLOAT64_MULTI_ARRAY,
                               path, "state batches")
    except DataError:
        st_topic = None
    if st_topic is not None:
        names, S = _batches(path, st_topic, codec.decode_state, "state")
        idx = {n: i for i, n in enumerate(names)}
        for c in LOGGED_COMMANDS:
            if c in idx:
                have[c] = np.interp(t, S[:, 0], S[:, idx[c]]) > 0.5
    rec = Recording(str(path), t, ref[2], pres, {c: v.astype(float) for c, v in have.items()})
    return to_run(rec, cfg, "rosbag2 (FluidPressure per sample)",
                  {"map": m.source, "topics": {s: v[3] for s, v in series.items()}})


def load_run(path, map_path=None, cfg: Config | None = None) -> RunData:
    """A recorded run of any supported form: with `map_path`, a DAQ's CSV or a bag through the
    map; without, a bag of the graph or a CSV in the `hiflpc simulate` columns (at 10 kHz as
    data.load_csv reads it, or at another constant rate, resampled)."""
    from .data import SpacingError, is_bag, load_run as load_plain
    cfg = cfg if cfg is not None else load_config()
    if not os.path.exists(path):
        raise DataError(f"{path}: no such file or directory")
    if map_path is not None:
        m = load_map(map_path)
        return read_bag(path, m, cfg) if is_bag(path) else load_csv_with_map(path, m, cfg)
    try:
        return load_plain(path)
    except SpacingError as first:
        try:
            return load_csv_with_map(path, native_map(), cfg)
        except DataError:
            raise first from None


def describe_input(run: RunData) -> dict:
    """What the conversion did, for the JSON's `data` section."""
    keys = ("data_rate_hz", "band", "timing", "trimmed", "buffer", "notes", "map")
    return {k: run.meta[k] for k in keys if k in run.meta}


__all__ = ["DaqMap", "MapError", "load_map", "parse_map", "native_map", "read_csv", "to_run",
           "to_grid", "BandLimit", "infer_cycle_starts", "start_at_first_cycle",
           "load_csv_with_map", "describe_input", "Recording", "PRESSURE_UNITS"]
