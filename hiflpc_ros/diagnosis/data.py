"""Recorded runs: the rig DAQ's CSV (the `hiflpc simulate` format) or a rosbag2 bag.

A run is a uniform 10 kHz record of the four sensors and the four logged commands
(channels.CSV_COLUMNS). The buffer regulating valve and the robot's air draw are not in the
CSV: `has_buf_valve` / `has_draw` say whether the source carried them (a bag of the graph
does); otherwise the replay reconstructs the valve (replay.py) and takes the draw as zero.
Every error names the file, and where it can, the line and the column.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.channels import (C, COMMAND_NAMES, CSV_COLUMNS, N_COMMANDS, SAMPLE_DT_S,
                             SENSOR_INDEX)


class DataError(ValueError):
    """A recorded run cannot be used: unreadable, empty, malformed, or missing a column."""


class SpacingError(DataError):
    """The CSV's samples are not 1e-4 s apart (another rate: `load_run` resamples it)."""


SENSOR_COLUMNS = tuple(CSV_COLUMNS[1:5])    # p_comb_pa, p_comp_pa, p_res_pa, p_buf_pa
COMMAND_COLUMNS = tuple(CSV_COLUMNS[5:])    # spark, air_inj, fuel_inj, exhaust
OPTIONAL_COLUMNS = ("buf_valve", "draw_kg_s")
# meta['trimmed']['why'] of a run cut at its first cycle start whose recorded commands ran
# before the cut (daq.start_at_first_cycle; replay.replay_for pre-rolls such a run)
MID_OPERATION = "the run starts mid-operation"
# ... and of one whose first cycle starts later than a running rig's would (no cycle, recorded or
# inferred, for longer than daq.QUIET_CYCLES configured cycles): the rig was not firing before
# it, so replay.replay_for starts it from rest
AT_REST = "the rig was at rest before its first cycle start"


@dataclass
class RunData:
    """One recorded run, samples k0, k0+1, ... at 10 kHz."""
    source: str
    t_s: np.ndarray                  # (n,)
    measured: np.ndarray             # (n, 4) in channels.SENSORS order
    commands: np.ndarray             # (n, N_COMMANDS) in channels.COMMANDS order
    has_buf_valve: bool = False
    has_draw: bool = False
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.t_s.shape[0]

    @property
    def k0(self) -> int:
        return int(round(self.t_s[0] / SAMPLE_DT_S))

    def sensor(self, name: str) -> np.ndarray:
        return self.measured[:, SENSOR_INDEX[name]]


def _read_lines(path: str) -> list[str]:
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            return fh.read().splitlines()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file (undecodable bytes)") from None


def _header(path: str, lines: list[str]) -> tuple[int, list[str]]:
    """(line index of the header, its column names); DataError if a column is missing."""
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        raise DataError(f"{path}: empty file (expected a header line: {','.join(CSV_COLUMNS)})")
    header = [h.strip() for h in lines[first].split(",")]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: line {first + 1}: missing column{'s' if len(missing) > 1 else ''} "
                        f"{', '.join(repr(m) for m in missing)} (expected {','.join(CSV_COLUMNS)})")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise DataError(f"{path}: line {first + 1}: duplicate column {dup[0]!r}")
    return first, header


def _rows(path: str, lines: list[str], first: int, nf: int, wanted: list[str],
          idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The wanted columns of every data line as floats, and each row's line number."""
    rows, line_no = [], []
    for i in range(first + 1, len(lines)):
        ln = lines[i]
        if not ln.strip():
            continue
        parts = ln.split(",")
        if len(parts) != nf:
            raise DataError(f"{path}: line {i + 1}: expected {nf} fields, found {len(parts)}"
                            + (" (truncated file?)" if i == len(lines) - 1 else ""))
        try:
            rows.append([float(parts[j]) for j in idx])
        except ValueError:
            for c, j in zip(wanted, idx):
                try:
                    float(parts[j])
                except ValueError:
                    raise DataError(f"{path}: line {i + 1}: column {c!r}: {parts[j].strip()!r} "
                                    f"is not a number") from None
        line_no.append(i + 1)
    if not rows:
        raise DataError(f"{path}: no samples after the header")
    return np.array(rows, dtype=float), np.asarray(line_no)


def _check_values(path: str, a: np.ndarray, line_no: np.ndarray, wanted: list[str]) -> None:
    """Finite values, 0/1 command levels, draws in [0, 1] kg/s, samples 1e-4 s apart."""
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DataError(f"{path}: line {line_no[r]}: column {wanted[c]!r}: {a[r, c]} is not finite")
    for c in COMMAND_COLUMNS + tuple(x for x in ("buf_valve",) if x in wanted):
        j = wanted.index(c)
        nb = np.flatnonzero((a[:, j] != 0.0) & (a[:, j] != 1.0))
        if nb.size:
            r = int(nb[0])
            raise DataError(f"{path}: line {line_no[r]}: column {c!r}: {a[r, j]:g} is not 0 or 1")
    if "draw_kg_s" in wanted:
        j = wanted.index("draw_kg_s")
        nb = np.flatnonzero((a[:, j] < 0.0) | (a[:, j] > 1.0))
        if nb.size:
            r = int(nb[0])
            raise DataError(f"{path}: line {line_no[r]}: column 'draw_kg_s': {a[r, j]:g} is not in [0, 1]")
    t = a[:, 0]
    bad = np.flatnonzero(np.abs(np.diff(t) - SAMPLE_DT_S) > 0.25 * SAMPLE_DT_S)
    if bad.size:
        i = int(bad[0]) + 1
        raise SpacingError(f"{path}: line {line_no[i]}: t_s = {t[i]:.6g} s follows {t[i - 1]:.6g} s; "
                           f"samples must be {SAMPLE_DT_S:g} s apart (10 kHz, no gaps)")


def load_csv(path: str | os.PathLike) -> RunData:
    """Read a run in the `hiflpc simulate --out` format (extra columns are ignored, except the
    optional `buf_valve` and `draw_kg_s`, which are used when present)."""
    path = str(path)
    lines = _read_lines(path)
    first, header = _header(path, lines)
    wanted = list(CSV_COLUMNS) + [c for c in OPTIONAL_COLUMNS if c in header]
    a, line_no = _rows(path, lines, first, len(header), wanted, [header.index(c) for c in wanted])
    _check_values(path, a, line_no, wanted)
    cmds = np.zeros((a.shape[0], N_COMMANDS))
    for c in COMMAND_COLUMNS + tuple(c for c in OPTIONAL_COLUMNS if c in wanted):
        cmds[:, C[c]] = a[:, wanted.index(c)]
    return RunData(path, a[:, 0], np.ascontiguousarray(a[:, 1:5]), cmds,
                   has_buf_valve="buf_valve" in wanted, has_draw="draw_kg_s" in wanted,
                   meta={"format": "csv"})


def from_arrays(t_s, measured, commands, source="<arrays>", has_buf_valve=True,
                has_draw=True) -> RunData:
    """A RunData from in-memory arrays (synthetic data, tests)."""
    return RunData(source, np.asarray(t_s, float), np.asarray(measured, float),
                   np.asarray(commands, float), has_buf_valve, has_draw, {"format": "arrays"})


def is_bag(path: str | os.PathLike) -> bool:
    p = Path(path)
    return p.is_dir() or p.suffix in (".mcap", ".db3")


def read_bag(path: str | os.PathLike, namespace: str | None = None) -> RunData:
    """A rosbag2 bag of the graph as a recorded run, through the project's bag reader.

    `io.bag.bag_samples` assembles the plant's `pressures` and `state` topics into per-sample
    columns. The diagnosis takes from them only what a rig records: the three chamber sensors,
    the buffer sensor (`p_buf_measured_pa`) and the command levels as applied; a bag also
    carries the buffer regulating valve and the robot's draw, so neither has to be
    reconstructed. The model's own states in the bag (the emulator's truth) are never used."""
    from ..io.bag import BagError, bag_samples
    p = Path(path)
    if p.is_file() and p.suffix in (".mcap", ".db3"):
        p = p.parent  # a bag's storage file: the bag is its directory
    try:
        cols = bag_samples(p, namespace)
    except BagError as exc:
        raise DataError(str(exc)) from None
    need = ("t_s", "p_comb_pa", "p_comp_pa", "p_res_pa", "p_buf_measured_pa") + COMMAND_NAMES
    missing = [c for c in need if c not in cols]
    if missing:
        raise DataError(f"{p}: the bag lacks {', '.join(missing)}")
    t = np.asarray(cols["t_s"], float)
    if t.size == 0:
        raise DataError(f"{p}: the bag holds no samples")
    measured = np.column_stack([cols["p_comb_pa"], cols["p_comp_pa"], cols["p_res_pa"],
                                cols["p_buf_measured_pa"]]).astype(float)
    cmds = np.zeros((t.size, N_COMMANDS))
    for c in COMMAND_NAMES:
        cmds[:, C[c]] = cols[c]
    return RunData(str(p), t, measured, cmds, has_buf_valve=True, has_draw=True,
                   meta={"format": "rosbag2"})


def load_bag(path: str | os.PathLike) -> RunData:
    """A rosbag2 bag of the graph (see read_bag)."""
    return read_bag(path)


def load_run(path: str | os.PathLike) -> RunData:
    """A bag (a directory, .mcap or .db3) or a CSV (a DAQ's own format: daq.load_run)."""
    if not os.path.exists(path):
        raise DataError(f"{path}: no such file or directory")
    return load_bag(path) if is_bag(path) else load_csv(path)


def describe(run: RunData) -> dict:
    out = {"source": run.source, "samples": run.n, "duration_s": run.n * SAMPLE_DT_S,
           "t0_s": float(run.t_s[0]), "format": run.meta.get("format"),
           "buf_valve": "recorded" if run.has_buf_valve else "reconstructed",
           "draw": "recorded" if run.has_draw else "assumed zero"}
    for k in ("data_rate_hz", "band", "timing", "trimmed", "buffer", "notes", "map", "topics"):
        if k in run.meta:
            out[k] = run.meta[k]
    return out


__all__ = ["DataError", "SpacingError", "RunData", "load_csv", "load_bag", "read_bag", "load_run", "from_arrays",
           "describe"]
