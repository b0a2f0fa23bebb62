"""Files the package writes: the run CSV (`hiflpc simulate --out`, `hiflpc export`) and the
atomic write every output goes through.

The CSV: one row per 10 kHz sample, columns channels.CSV_COLUMNS (time, the four sensors as
measured, in Pa, and the four logged command levels), written with `CSV_FMT`. An output file
appears at its path only once it is complete (written under a hidden temporary name in the same
directory, then renamed), so a failed or interrupted run never leaves a half-written file.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..core.channels import C, CSV_COLUMNS, SENSOR_INDEX

CSV_FMT = ["%.4f", "%.3f", "%.3f", "%.3f", "%.3f", "%d", "%d", "%d", "%d"]
CSV_HEADER = ",".join(CSV_COLUMNS) + "\n"
_CSV_SENSORS = ("combustion", "compression", "reservoir", "buffer")  # CSV_COLUMNS[1:5]


def csv_rows(block) -> np.ndarray:
    """The CSV columns (channels.CSV_COLUMNS) of a SampleBlock: measured pressures, commands."""
    m = block.measured
    cols = [block.t_s] + [m[:, SENSOR_INDEX[s]] for s in _CSV_SENSORS]
    cols += [block.commands[:, C[c]] for c in CSV_COLUMNS[5:]]
    return np.column_stack(cols)


class AtomicFile:
    """A file written under a temporary name and renamed into place by `commit`.

    As a context manager: committed on a clean exit, removed on an exception."""

    def __init__(self, path: str | os.PathLike, mode: str = "w"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
        self.fh = os.fdopen(fd, mode)

    def commit(self) -> None:
        self.fh.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.fh.close()
        if os.path.exists(self.tmp):
            os.unlink(self.tmp)

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_csv_header(fh) -> None:
    fh.write(CSV_HEADER)


def write_csv_rows(fh, rows: np.ndarray) -> None:
    np.savetxt(fh, rows, fmt=CSV_FMT, delimiter=",")


def write_csv(path: str | os.PathLike, rows: np.ndarray) -> None:
    """A whole run CSV (rows in CSV_COLUMNS order), atomically."""
    with AtomicFile(path) as f:
        write_csv_header(f.fh)
        write_csv_rows(f.fh, rows)
