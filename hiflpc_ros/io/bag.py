"""rosbag2 bags of the hiflpc topics, written and read with rosbags (no ROS installation).

Layout as `ros2 bag record -s mcap -o DIR` writes it: a directory DIR holding `metadata.yaml`
and `DIR_0.mcap` (MCAP with ros2msg schemas, CDR messages, the rosbag2 metadata record).
Used by the recorder node (raw CDR bytes as received), by `hiflpc simulate --bag` (messages
built by `codec` with the rosbags backend and serialised here, see lockstep.bagsink) and by
`hiflpc export`.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..core.channels import COMMAND_NAMES, CSV_COLUMNS, SAMPLE_DT_S
from . import codec
from .files import AtomicFile, write_csv_header, write_csv_rows


class BagError(Exception):
    """A bag cannot be written, read, or does not hold what is asked of it."""


# --- writing --------------------------------------------------------------------------------

def _qos_profiles(kind: str | None):
    """rosbags Qos of a codec.QOS kind (the offered_qos_profiles of the topic's metadata)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    if kind is None or kind not in codec.QOS:
        return []
    q = codec.QOS[kind]
    inf = QosTime(9223372036, 854775807)  # rmw's "infinite" duration
    return [Qos(QosHistory.KEEP_LAST if q["history"] == "keep_last" else QosHistory.KEEP_ALL,
                q["depth"],
                QosReliability.RELIABLE if q["reliability"] == "reliable" else QosReliability.BEST_EFFORT,
                QosDurability.VOLATILE if q["durability"] == "volatile" else QosDurability.TRANSIENT_LOCAL,
                inf, inf, QosLiveliness.AUTOMATIC, inf, False)]


def _writer_class():
    """rosbags' Writer whose MCAP file is named `<dir>_0.mcap`, as rosbag2 names it."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter

    class Rosbag2McapWriter(McapWriter):
        def __init__(self, path, compression):
            super().__init__(path, compression)
            # rename before anything but the header is written; keep the open handle
            first = self.path
            self.path = path / f"{path.name}_0.mcap"
            os.replace(first, self.path)

    class Rosbag2Writer(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: Rosbag2McapWriter}

    return Rosbag2Writer, StoragePlugin


@dataclass
class _Conn:
    conn: object
    topic: str
    msgtype: str


class BagWriter:
    """A rosbag2 bag (MCAP storage) being written; `close()` makes it readable."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already (a bag is never overwritten)")
        writer_cls, plugin = _writer_class()
        self._ts = codec.typestore()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._w = writer_cls(self.path, version=9, storage_plugin=plugin.MCAP)
            self._w.open()
        except Exception as exc:  # noqa: BLE001 - rosbags WriterError, OSError
            raise BagError(f"{self.path}: cannot create bag: {exc}") from None
        self._topics: dict[str, _Conn] = {}
        self.count = 0
        self.closed = False

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None) -> _Conn:
        if topic in self._topics:
            return self._topics[topic]
        if msgtype not in self._ts.types:
            raise BagError(f"{topic}: message type {msgtype} is unknown to the rosbags typestore")
        conn = self._w.add_connection(topic, msgtype, typestore=self._ts,
                                      offered_qos_profiles=_qos_profiles(qos))
        c = self._topics[topic] = _Conn(conn, topic, msgtype)
        return c

    def write_raw(self, c: _Conn, t_ns: int, data: bytes | memoryview) -> None:
        self._w.write(c.conn, int(t_ns), data)
        self.count += 1

    def write(self, c: _Conn, t_ns: int, msg) -> None:
        """Write a rosbags message object (serialised to CDR here)."""
        self.write_raw(c, t_ns, self._ts.serialize_cdr(msg, c.msgtype))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._w.close()

    def abort(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._w.close()
            finally:
                shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


class AtomicBag(BagWriter):
    """A BagWriter that appears at its path only when closed successfully."""

    def __init__(self, path: str | os.PathLike):
        final = Path(path)
        if final.exists():
            raise BagError(f"{final}: exists already (a bag is never overwritten)")
        final.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
        self.final = final
        super().__init__(self._tmpdir / final.name)

    def close(self) -> None:
        if not self.closed:
            super().close()
            os.replace(self.path, self.final)
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self.path = self.final

    def abort(self) -> None:
        super().abort()
        shutil.rmtree(self._tmpdir, ignore_errors=True)


# --- reading --------------------------------------------------------------------------------

def _open_reader(path: Path):
    from rosbags.rosbag2 import Reader
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if path.is_file():
        raise BagError(f"{path}: a rosbag2 bag is a directory (with metadata.yaml)")
    if not (path / "metadata.yaml").exists():
        files = sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        hint = (f" (it holds {', '.join(files)}: was the recorder killed before it could "
                "close the bag?)") if files else ""
        raise BagError(f"{path}: not a rosbag2 bag: no metadata.yaml{hint}")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - ReaderError, FileNotFoundError, struct errors
        files = sorted(str(p) for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        where = " or ".join(files) if files else str(path / "metadata.yaml")
        raise BagError(f"{where}: damaged or truncated rosbag2 storage file, cannot be read "
                       f"({exc})") from None
    return reader


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """{topic: (msgtype, message count)} of a bag."""
    reader = _open_reader(Path(path))
    try:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    finally:
        reader.close()


def read_messages(path: str | os.PathLike, topics: Sequence[str] | None = None
                  ) -> Iterator[tuple[str, int, object]]:
    """(topic, log time ns, deserialised rosbags message) in log-time order."""
    path = Path(path)
    reader = _open_reader(path)
    ts = codec.typestore()
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, t_ns, ts.deserialize_cdr(raw, conn.msgtype)
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001 - truncated chunk, bad CDR
            files = ", ".join(sorted(str(p) for p in path.iterdir() if p.suffix == ".mcap"))
            raise BagError(f"{files or path}: damaged bag: {exc}") from None
    finally:
        reader.close()


def _pick(topics: dict, leaf: str, msgtype: str, namespace: str | None) -> str:
    want = "/" + leaf if not namespace else "/" + namespace.strip("/") + "/" + leaf
    if namespace is not None or want in topics:
        if want in topics and topics[want][0] == msgtype:
            return want
        if namespace is not None:
            raise BagError(f"the bag has no {want} ({msgtype})")
    cands = [t for t, (mt, _) in topics.items() if t.endswith("/" + leaf) and mt == msgtype]
    if not cands:
        raise BagError(f"the bag has no '{leaf}' topic ({msgtype}); it holds: "
                       f"{', '.join(sorted(topics)) or 'nothing'}")
    if len(cands) > 1:
        raise BagError(f"several '{leaf}' topics ({', '.join(cands)}): choose one with --namespace")
    return cands[0]


def _assemble(blocks: list[tuple[int, np.ndarray]], what: str, path) -> tuple[int, np.ndarray]:
    """Concatenate (k0, rows) blocks into one contiguous run; BagError on a gap or overlap."""
    if not blocks:
        raise BagError(f"{path}: the bag holds no {what} messages")
    blocks.sort(key=lambda b: b[0])
    out, k0 = [], blocks[0][0]
    k = k0
    for kb, rows in blocks:
        if kb < k:
            if kb + rows.shape[0] <= k:
                continue  # a repeat
            raise BagError(f"{path}: {what} samples overlap at t = {kb * SAMPLE_DT_S:.4f} s")
        if kb > k:
            raise BagError(f"{path}: {what} samples missing from t = {k * SAMPLE_DT_S:.4f} s "
                           f"to {kb * SAMPLE_DT_S:.4f} s")
        out.append(rows)
        k = kb + rows.shape[0]
    return k0, np.concatenate(out)


def _k0(t_s: np.ndarray, what: str, path) -> int:
    k = np.rint(t_s / SAMPLE_DT_S).astype(np.int64)
    if k.size and np.any(np.diff(k) != 1):
        raise BagError(f"{path}: a {what} message's samples are not consecutive")
    return int(k[0])


def bag_samples(path: str | os.PathLike, namespace: str | None = None) -> dict[str, np.ndarray]:
    """Every sample of a bag as columns by name: PRESSURE_CHANNELS and STATE_CHANNELS
    (the state's t_s is dropped), over the span both topics cover."""
    path = Path(path)
    topics = bag_topics(path)
    t_p = _pick(topics, "pressures", codec.FLOAT64_MULTI_ARRAY, namespace)
    t_s = _pick(topics, "state", codec.FLOAT64_MULTI_ARRAY, namespace)
    pb, sb, names = [], [], None
    for topic, _, msg in read_messages(path, [t_p, t_s]):
        try:
            if topic == t_p:
                rows = codec.decode_pressures(msg)
                if rows.shape[0]:
                    pb.append((_k0(rows[:, 0], "pressures", path), rows))
            else:
                nm, rows = codec.decode_state(msg)
                if names is None:
                    names = nm
                elif nm != names:
                    raise BagError(f"{path}: the state channels change within the bag")
                if rows.shape[0]:
                    sb.append((_k0(rows[:, 0], "state", path), rows))
        except codec.MessageError as exc:
            raise BagError(f"{path}: {topic}: {exc}") from None
    kp, P = _assemble(pb, "pressures", path)
    ks, S = _assemble(sb, "state", path)
    a, b = max(kp, ks), min(kp + P.shape[0], ks + S.shape[0])
    if b <= a:
        raise BagError(f"{path}: the pressures and state messages cover no common samples")
    P, S = P[a - kp:b - kp], S[a - ks:b - ks]
    cols = {n: P[:, i] for i, n in enumerate(codec.PRESSURE_CHANNELS)}
    for i, n in enumerate(names):
        # the state's true pressures share the sensor columns' names: the sensors' readings
        # (what a rig records) keep them; the truth is under "true_" + name
        if n in cols:
            cols["true_" + n] = S[:, i]
        elif n != "t_s":
            cols[n] = S[:, i]
    return cols


def csv_columns_from(cols: dict[str, np.ndarray]) -> np.ndarray:
    """The simulate CSV's columns (channels.CSV_COLUMNS) from bag_samples() columns."""
    out = []
    for c in CSV_COLUMNS:
        if c in codec.PRESSURE_CHANNELS:
            out.append(cols[c])
        elif c == "p_buf_pa":
            out.append(cols["p_buf_measured_pa"])
        elif c in COMMAND_NAMES:
            out.append(cols[c])
        else:
            raise BagError(f"the CSV column '{c}' has no source in the bag")
    return np.column_stack(out)


def export_csv(bag: str | os.PathLike, out: str | os.PathLike,
               namespace: str | None = None) -> int:
    """Write the simulate CSV of a bag; returns the number of rows."""
    rows = csv_columns_from(bag_samples(bag, namespace))
    with AtomicFile(out) as f:
        write_csv_header(f.fh)
        write_csv_rows(f.fh, rows)
    return rows.shape[0]
