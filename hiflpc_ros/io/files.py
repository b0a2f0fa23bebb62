"""Files the package writes: the run CSV (`hiflpc simulate --out`, `hiflpc export`) and the
atomic write every output goes through.

The CSV: one row per 10 kHz sample, columns channels.CSV_COLUMNS (time, the four sensors as
measured, in Pa, and the four logged command levels), written with `CSV_FMT`. An output file
appears at its path only once it is complete (written under a hidden temporary name in the same
directory, then renamed), so a failed or interrupted run never leaves a half-written file;
once in place it has the permissions a newly created file gets under the process's umask
(0666 & ~umask, as `cp` or `tar` give), not tempfile's 0600. A write that fails (disk full,
file size limit) is reported as an `OutputError` naming the path and the space needed.
"""
from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import numpy as np

from ..core.channels import C, CSV_COLUMNS, SENSOR_INDEX

CSV_FMT = ["%.4f", "%.3f", "%.3f", "%.3f", "%.3f", "%d", "%d", "%d", "%d"]
CSV_HEADER = ",".join(CSV_COLUMNS) + "\n"
_CSV_SENSORS = ("combustion", "compression", "reservoir", "buffer")  # CSV_COLUMNS[1:5]


class OutputError(Exception):
    """An output cannot be written (disk full, file size limit, no such directory, ...);
    the message names the path and, where it is known, the space needed."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def apply_umask(path: str | os.PathLike, directory: bool = False) -> None:
    """Give a file (0666) or directory (0777) the mode the umask allows, as open() would."""
    try:
        os.chmod(path, (0o777 if directory else 0o666) & ~_umask())
    except FileNotFoundError:
        pass


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n} bytes"


def describe_write_error(exc: OSError, path, needed: int | None = None,
                         free: int | None = None) -> str:
    """One line for a failed write: the path, the reason, the space needed and left."""
    code = getattr(exc, "errno", None)
    if code in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left on the device" if code == errno.ENOSPC else "disk quota exceeded"
    elif code == errno.EFBIG:
        what = "file size limit exceeded (ulimit -f / RLIMIT_FSIZE)"
    else:
        what = exc.strerror or str(exc)
    text = f"{path}: cannot write: {what}"
    if needed:
        text += f"; it needs about {_mb(int(needed))}"
    if free is not None:
        text += f" ({_mb(int(free))} free on its file system)"
    return text


def check_output_path(path: str | os.PathLike, what: str = "output") -> None:
    """Refuse (OutputError) an output whose directory does not exist or is not writable, or
    that is a directory: checked before any output is written."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a directory")
    if not parent.is_dir():
        raise OutputError(f"{what} {p}: no such directory {parent}"
                          if not parent.exists() else f"{what} {p}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: the directory {parent} is not writable")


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

    def bytes_hint(self) -> int:
        """Bytes written so far (for the space a failed write needed)."""
        try:
            return os.path.getsize(self.tmp)
        except OSError:
            return 0

    def commit(self) -> None:
        try:
            self.fh.close()
            os.chmod(self.tmp, 0o666 & ~_umask())
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        try:
            self.fh.close()
        except OSError:
            pass   # the failed write's buffer cannot be flushed either: it goes with the file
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
