"""rosbag2 bags of the hiflpc topics, written and read with rosbags (no ROS installation).

Layout as `ros2 bag record -s mcap -o DIR` writes it: a directory DIR holding `metadata.yaml`
and `DIR_0.mcap` (MCAP with ros2msg schemas, CDR messages, the rosbag2 metadata record).
Used by the recorder node (raw CDR bytes as received), by `hiflpc simulate --bag` (messages
built by `codec` with the rosbags backend and serialised here, see lockstep.bagsink), by
`hiflpc export` and `hiflpc bag recover`.

What survives what (docs/faults.md):
- every chunk carries the CRC-32 of its records, so a changed byte is refused by the
  reader (rosbags checks it), never read as a changed sample;
- a chunk is written (unbuffered: in the kernel once `write` returns) when it reaches 1 MiB,
  and with `flush_s` also once its first message is `flush_s` old (wall time) or its
  messages span `flush_s` of sample time: a killed writer loses at most that;
- a bag whose writer was killed (no summary, no metadata.yaml) is rebuilt from its complete
  chunks by `recover_bag` (`hiflpc bag recover DIR`);
- a write that fails (disk full, file size limit, I/O error) raises `BagWriteError` after the
  bag has been closed (summary, metadata.yaml) up to the last complete chunk; the failed
  chunk is cut off, nothing half-written stays in the file;
- the reader refuses a bag whose sample times go back (two runs of the plant in one bag) or
  have a gap.
"""
from __future__ import annotations

import errno
import os
import shutil
import struct
import tempfile
import time
import zlib
from array import array
from collections import deque
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..core.channels import COMMAND_NAMES, CSV_COLUMNS, SAMPLE_DT_S
from . import codec
from .files import (AtomicFile, OutputError, apply_umask, describe_write_error,
                    write_csv_header, write_csv_rows)


class BagError(Exception):
    """A bag cannot be written, read, or does not hold what is asked of it."""


class BagWriteError(BagError):
    """Writing a bag failed (disk full, file size limit, I/O error); the bag was closed
    (readable) up to its last complete chunk, as the message says. `oserror`: the cause."""

    def __init__(self, msg: str, oserror: OSError | None = None):
        super().__init__(msg)
        self.oserror = oserror


KEEP_CHUNK_COUNTS = 32       # chunks a failed write may drop to make room for the summary
CHUNK_BYTES = 2 ** 20          # a chunk is written once it holds this much (rosbags' size)
MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_DATA_END = 0x07, 0x08, 0x0F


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


class _File:
    """An unbuffered file whose `write` writes everything or raises (a short write on a full
    disk is retried until the kernel says why it cannot), with `truncate` to cut a failed
    record off. The MCAP writer's output: once `write` returns, the bytes are the kernel's
    and survive the process being killed."""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY)
        os.lseek(self.fd, 0, os.SEEK_END)

    def write(self, b) -> int:
        mv = memoryview(b).cast("B")
        total = len(mv)
        while len(mv):
            n = os.write(self.fd, mv)
            mv = mv[n:]
        return total

    def tell(self) -> int:
        return os.lseek(self.fd, 0, os.SEEK_CUR)

    def truncate(self, size: int) -> None:
        os.ftruncate(self.fd, size)
        os.lseek(self.fd, size, os.SEEK_SET)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


def _record(out, op: int, body) -> None:
    out.write(struct.pack("<BQ", op, len(body)))
    out.write(body)


def _mcap_string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _writer_class():
    """rosbags' Writer whose MCAP file is named `<dir>_0.mcap`, as rosbag2 names it, with
    chunk CRCs, unbuffered writes and a record of where each complete chunk ends."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk
    from collections import defaultdict

    class Rosbag2McapWriter(McapWriter):
        def __init__(self, path, compression):
            super().__init__(path, compression)
            # rename before anything but the header is written; then write unbuffered
            first = self.path
            self.path = path / f"{path.name}_0.mcap"
            os.replace(first, self.path)
            self.bio.close()
            self.bio = _File(self.path)
            self.header_end = self.bio.tell()
            # per complete chunk: where it ends and its log-time span (24 bytes a chunk, for
            # the summary after a failed write); messages per channel of the latest ones
            self.ends, self.t0s, self.t1s = array("q"), array("q"), array("q")
            self.recent: deque = deque(maxlen=KEEP_CHUNK_COUNTS)

        @property
        def n_chunks(self) -> int:
            return len(self.ends)

        @property
        def good_end(self) -> int:
            return self.ends[-1] if self.ends else self.header_end

        def close(self, version, metadata):
            # rosbags writes each chunk index with record.tell() / getbuffer(): BytesIO again
            # (kept as bytes while writing: a long recording holds one per chunk)
            if self.chunk.bio.tell():
                self.close_chunk()
            bios = []
            for b in self.chunks:
                bio = BytesIO()
                bio.write(b)
                bios.append(bio)
            self.chunks = bios
            try:
                super().close(version, metadata)
            except BaseException:
                self.chunks = [bytes(b.getbuffer()) for b in bios]
                raise

        def pending_bytes(self) -> int:
            return self.chunk.bio.tell()

        def close_chunk(self) -> None:
            """Write the pending chunk and its message indexes in one write, with the CRC-32
            of its uncompressed records (rosbags writes 0: "not computed")."""
            ch = self.chunk
            raw = ch.bio.getbuffer()
            compressed = self.compressor(bytes(raw)) if self.compression else raw
            head = struct.pack("<QQQI", ch.message_start_time, ch.message_end_time, len(raw),
                               zlib.crc32(raw))
            body = BytesIO()
            body.write(head)
            body.write(_mcap_string(self.compression))
            body.write(struct.pack("<Q", len(compressed)))
            body.write(compressed)
            out = BytesIO()
            _record(out, OP_CHUNK, body.getbuffer())
            del raw
            start = self.bio.tell()
            chunk_len = out.tell()
            offsets = []
            for cid, msgs in ch.msgs.items():
                offsets.append((cid, start + out.tell()))
                flat = [v for m in msgs for v in m]
                _record(out, OP_MESSAGE_INDEX,
                        struct.pack(f"<HI{len(flat)}Q", cid, 8 * len(flat), *flat))
            index_len = out.tell() - chunk_len
            self.bio.write(out.getbuffer())          # all of it, or OSError
            idx = BytesIO()
            idx.write(struct.pack("<QQQQI", ch.message_start_time, ch.message_end_time, start,
                                  chunk_len, 10 * len(offsets)))
            for cid, off in offsets:
                idx.write(struct.pack("<HQ", cid, off))
            idx.write(struct.pack("<Q", index_len))
            idx.write(_mcap_string(self.compression))
            idx.write(struct.pack("<QQ", len(compressed), ch.bio.tell()))
            self.chunks.append(bytes(idx.getbuffer()))
            self.ends.append(start + out.tell())
            self.t0s.append(min(ch.message_start_time, 2**63 - 1))
            self.t1s.append(ch.message_end_time)
            self.recent.append({c: len(m) for c, m in ch.msgs.items()})
            self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))

        def can_keep(self, n: int) -> bool:
            return self.n_chunks - len(self.recent) <= n <= self.n_chunks

        def chunk_messages(self, i: int) -> int:
            """Messages in complete chunk i (one of the latest KEEP_CHUNK_COUNTS)."""
            return sum(self.recent[i - self.n_chunks].values())

        def keep_chunks(self, n: int) -> None:
            """Forget the pending chunk and every complete chunk after the n-th (one of the
            latest KEEP_CHUNK_COUNTS); cut the file after the n-th; statistics as of those."""
            for cid, msgs in self.chunk.msgs.items():
                self.channel_stats[cid] -= len(msgs)
            self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
            while self.n_chunks > n:
                for cid, k in self.recent.pop().items():
                    self.channel_stats[cid] -= k
                self.ends.pop()
                self.t0s.pop()
                self.t1s.pop()
                self.chunks.pop()
            self.bio.truncate(self.good_end)
            self.message_start_time = min(self.t0s, default=2**63 - 1)
            self.message_end_time = max(self.t1s, default=0)

    class Rosbag2Writer(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: Rosbag2McapWriter}

    return Rosbag2Writer, StoragePlugin


@dataclass
class _Conn:
    conn: object
    topic: str
    msgtype: str


def free_bytes(path: Path) -> int | None:
    try:
        st = os.statvfs(path)
        return st.f_bavail * st.f_frsize
    except OSError:
        return None


class BagWriter:
    """A rosbag2 bag (MCAP storage) being written; `close()` makes it readable.

    `flush_s` (the recorder's): also write the pending chunk once it is that old (wall time,
    checked on each write and by `tick()`) or spans that much sample time (the `k` given to
    `write_raw`); None: chunks of CHUNK_BYTES only."""

    def __init__(self, path: str | os.PathLike, flush_s: float | None = None):
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already (a bag is never overwritten)")
        writer_cls, plugin = _writer_class()
        self._ts = codec.typestore()
        created = not self.path.parent.exists()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._w = writer_cls(self.path, version=9, storage_plugin=plugin.MCAP)
            self._w.open()
        except Exception as exc:  # noqa: BLE001 - rosbags WriterError, OSError
            shutil.rmtree(self.path, ignore_errors=True)
            if created:
                shutil.rmtree(self.path.parent, ignore_errors=True)
            raise BagError(f"{self.path}: cannot create bag: {exc}") from None
        self._store = self._w.storage
        self.mcap_path = self._store.path
        self._topics: dict[str, _Conn] = {}
        self.count = 0
        self.closed = False
        self.failed: BagWriteError | None = None
        self.flush_s = flush_s
        self._chunk_t0: float | None = None     # monotonic time of the pending chunk's first message
        self._chunk_k: list[int] | None = None  # [lowest, highest] sample index in it
        self._t_open = time.monotonic()

    # -- topics and messages --

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None,
                  qos_profiles=None, msgdef: tuple[str, str] | None = None) -> _Conn:
        """A connection for `topic`; `qos` a codec.QOS kind or `qos_profiles` rosbags Qos
        objects; a type unknown to the typestore is taken from `msgdef` = (encoding, text)
        of an MCAP schema (ros2msg)."""
        if topic in self._topics:
            return self._topics[topic]
        if msgtype not in self._ts.types:
            if msgdef is None or msgdef[0] != "ros2msg":
                raise BagError(f"{topic}: message type {msgtype} is unknown to the rosbags "
                               "typestore")
            from rosbags.typesys import get_types_from_msg
            self._ts.register(_types_of_schema(msgdef[1], msgtype, get_types_from_msg))
        profiles = _qos_profiles(qos) if qos_profiles is None else qos_profiles
        conn = self._w.add_connection(topic, msgtype, typestore=self._ts,
                                      offered_qos_profiles=profiles)
        c = self._topics[topic] = _Conn(conn, topic, msgtype)
        return c

    def write_raw(self, c: _Conn, t_ns: int, data: bytes | memoryview,
                  k: tuple[int, int] | None = None) -> None:
        """Write one serialised message; `k` = (first sample index, samples) if it has a
        sample time (codec.peek_samples), for the flush-by-time rule."""
        if self.failed is not None:
            raise self.failed
        if self.closed:
            raise BagError(f"{self.path}: the bag is closed")
        try:
            self._w.write(c.conn, int(t_ns), data)
        except OSError as exc:
            self._fail(exc)
        self.count += 1
        if self._store.pending_bytes() == 0:          # that write completed a chunk
            self._chunk_t0, self._chunk_k = None, None
            return
        if self._chunk_t0 is None:
            self._chunk_t0 = time.monotonic()
        if k is not None:
            lo, hi = k[0], k[0] + k[1]
            if self._chunk_k is None:
                self._chunk_k = [lo, hi]
            else:
                self._chunk_k = [min(self._chunk_k[0], lo), max(self._chunk_k[1], hi)]
        if self.flush_s is not None:
            self.tick()

    def write(self, c: _Conn, t_ns: int, msg) -> None:
        """Write a rosbags message object (serialised to CDR here)."""
        self.write_raw(c, t_ns, self._ts.serialize_cdr(msg, c.msgtype))

    def tick(self) -> bool:
        """Write the pending chunk if the flush rule says so; True if it did."""
        if self.closed or self.flush_s is None or self._chunk_t0 is None:
            return False
        due = time.monotonic() - self._chunk_t0 >= self.flush_s
        if not due and self._chunk_k is not None:
            due = (self._chunk_k[1] - self._chunk_k[0]) * SAMPLE_DT_S >= self.flush_s
        if due:
            self.flush()
        return due

    def flush(self) -> None:
        """Write the pending chunk now (it survives the process being killed)."""
        if self.closed or self._store.pending_bytes() == 0:
            return
        try:
            self._store.close_chunk()
        except OSError as exc:
            self._fail(exc)
        self._chunk_t0, self._chunk_k = None, None

    @property
    def bytes_written(self) -> int:
        return self._store.good_end if not self.closed else self._written_at_close

    @property
    def pending_messages(self) -> int:
        return sum(len(m) for m in self._store.chunk.msgs.values())

    # -- failure --

    def _fail(self, exc: OSError):
        """A write failed: cut the failed chunk off, close the bag on its complete chunks
        (dropping the last ones only if the index does not fit otherwise), raise."""
        st = self._store
        lost_pending = self.pending_messages
        failed_bytes = st.pending_bytes()
        n = st.n_chunks
        dropped = 0
        note = ""
        if self._w.storage is None:     # the MCAP is complete; writing metadata.yaml failed
            note = ("; its metadata.yaml could not be written: free some space and run "
                    f"`hiflpc bag recover {self.path}`")
        while self._w.storage is not None:
            try:
                st.keep_chunks(n)
                w = self._w
                for cid in list(w.counts):
                    w.counts[cid] = st.channel_stats.get(cid, 0)
                w.min_timestamp = st.message_start_time
                w.max_timestamp = max(st.message_end_time, 0)
                w.close()
                break
            except OSError:
                if self._w.storage is None:
                    note = ("; its metadata.yaml could not be written: free some space and "
                            f"run `hiflpc bag recover {self.path}`")
                    break
                if n == 0 or not st.can_keep(n - 1):
                    note = (f"; not even its index fits: free some space and run "
                            f"`hiflpc bag recover {self.path}`")
                    break
                dropped += st.chunk_messages(n - 1)
                n -= 1
        self.closed = True
        self._written_at_close = st.good_end
        kept = sum(st.channel_stats.values())
        what = describe_write_error(exc, self.mcap_path, failed_bytes,
                                    free_bytes(self.path.parent))
        msg = (f"{what}; the bag {self.path} is closed with the {kept} messages of its "
               f"complete chunks ({lost_pending} unwritten messages lost"
               + (f", {dropped} more dropped to make room for its index" if dropped else "")
               + ")" + note)
        self.failed = BagWriteError(msg, exc)
        try:
            st.bio.close()
        except OSError:
            pass
        raise self.failed

    # -- closing --

    def close(self) -> None:
        if self.failed is not None:
            raise self.failed
        if not self.closed:
            try:
                self._w.close()
            except OSError as exc:
                self._fail(exc)
            self.closed = True
            self._written_at_close = self._store.good_end
            apply_umask(self.mcap_path)
            apply_umask(self.path / "metadata.yaml")
            apply_umask(self.path, directory=True)

    def abort(self) -> None:
        """Close without a summary and remove the bag (no-op once closed)."""
        if not self.closed:
            self.closed = True
            try:
                self._w.abort()
            except Exception:  # noqa: BLE001 - already failing; the files go anyway
                pass
            shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _types_of_schema(text: str, msgtype: str, get_types_from_msg) -> dict:
    """The rosbags types of a ros2msg schema (the main type, then its '=====' sections)."""
    types = {}
    parts = text.split("\n" + "=" * 80 + "\n")
    types.update(get_types_from_msg(parts[0], msgtype))
    for part in parts[1:]:
        first, _, rest = part.partition("\n")
        if first.startswith("MSG: "):
            name = first[5:].strip()
            if "/msg/" not in name and name.count("/") == 1:
                name = name.replace("/", "/msg/")
            types.update(get_types_from_msg(rest, name))
    return types


class AtomicBag(BagWriter):
    """A BagWriter that appears at its path only when closed successfully; removed (with its
    hidden temporary directory) when aborted or when writing fails."""

    def __init__(self, path: str | os.PathLike, flush_s: float | None = None):
        final = Path(path)
        if final.exists():
            raise BagError(f"{final}: exists already (a bag is never overwritten)")
        final.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
        self.final = final
        try:
            super().__init__(self._tmpdir / final.name, flush_s)
        except BaseException:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            raise

    def _fail(self, exc):
        try:
            super()._fail(exc)
        except BagWriteError:
            pass
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        self.failed = BagWriteError(
            describe_write_error(exc, self.final, None, free_bytes(self.final.parent))
            + f"; nothing written at {self.final}", exc)
        raise self.failed from None

    def close(self) -> None:
        if not self.closed:
            try:
                super().close()
                os.replace(self.path, self.final)
            except BaseException:
                shutil.rmtree(self._tmpdir, ignore_errors=True)
                raise
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self.path = self.final
            self.mcap_path = self.final / self.mcap_path.name

    def abort(self) -> None:
        try:
            super().abort()
        finally:
            shutil.rmtree(self._tmpdir, ignore_errors=True)


# --- reading --------------------------------------------------------------------------------

def _storage_files(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


def _open_reader(path: Path):
    from rosbags.rosbag2 import Reader
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if path.is_file():
        raise BagError(f"{path}: a rosbag2 bag is a directory (with metadata.yaml)")
    if not (path / "metadata.yaml").exists():
        files = _storage_files(path)
        hint = (f" (it holds {', '.join(files)}: the recorder was killed before it could "
                "close the bag, or is still recording; once it has stopped, "
                f"`hiflpc bag recover {path}` rebuilds the bag from every complete chunk)"
                ) if files else ""
        raise BagError(f"{path}: not a closed rosbag2 bag: no metadata.yaml{hint}")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - ReaderError, FileNotFoundError, struct errors
        files = sorted(str(p) for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        where = " or ".join(files) if files else str(path / "metadata.yaml")
        raise BagError(f"{where}: damaged or truncated rosbag2 storage file, cannot be read "
                       f"({exc}); `hiflpc bag recover {path}` rebuilds it from its complete "
                       "chunks") from None
    return reader


def _damaged(path: Path, exc: Exception) -> BagError:
    files = ", ".join(sorted(str(p) for p in path.iterdir() if p.suffix == ".mcap"))
    text = str(exc)
    if "checksum" in text.lower():
        text = ("a chunk's CRC-32 does not match its data: the file was changed or damaged "
                "after it was written, its samples are not read")
    return BagError(f"{files or path}: damaged bag: {text}")


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """{topic: (msgtype, message count)} of a bag."""
    reader = _open_reader(Path(path))
    try:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    finally:
        reader.close()


def read_raw(path: str | os.PathLike, topics: Sequence[str] | None = None
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, log time ns, CDR bytes) in log-time order; every chunk's CRC is
    checked (a damaged chunk is a BagError)."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, t_ns, raw
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001 - truncated chunk, bad CRC
            raise _damaged(path, exc) from None
    finally:
        reader.close()


def read_messages(path: str | os.PathLike, topics: Sequence[str] | None = None
                  ) -> Iterator[tuple[str, int, object]]:
    """(topic, log time ns, deserialised rosbags message) in log-time order."""
    path = Path(path)
    ts = codec.typestore()
    for topic, msgtype, t_ns, raw in read_raw(path, topics):
        try:
            msg = ts.deserialize_cdr(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - bad CDR
            raise _damaged(path, exc) from None
        yield topic, t_ns, msg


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


def _k0(t_s: np.ndarray, what: str, path) -> int:
    k = np.rint(t_s / SAMPLE_DT_S).astype(np.int64)
    if k.size and np.any(np.diff(k) != 1):
        raise BagError(f"{path}: a {what} message's samples are not consecutive")
    return int(k[0])


MAX_PENDING_SAMPLES = 2_000_000   # one topic ahead of the other by more: refused (memory)


class _Series:
    """One topic's sample blocks in the order recorded, waiting to be paired."""

    def __init__(self, what: str, path):
        self.what, self.path = what, path
        self.blocks: deque = deque()      # [k0, rows]
        self.next_k: int | None = None
        self.first_k: int | None = None
        self.pending = 0

    def push(self, k0: int, rows: np.ndarray) -> None:
        n = rows.shape[0]
        if self.next_k is not None and k0 != self.next_k:
            if k0 < self.next_k:
                raise BagError(
                    f"{self.path}: the {self.what} sample times go back from t = "
                    f"{(self.next_k - 1) * SAMPLE_DT_S:.4f} s to t = {k0 * SAMPLE_DT_S:.4f} s: "
                    "the bag holds more than one run (the plant restarted while it was being "
                    "recorded); it is not exported as one. The recorder writes each run to a "
                    "bag of its own (<bag>, <bag>_run2, ...)")
            raise BagError(f"{self.path}: {self.what} samples missing from t = "
                           f"{self.next_k * SAMPLE_DT_S:.4f} s to {k0 * SAMPLE_DT_S:.4f} s")
        if self.first_k is None:
            self.first_k = k0
        self.next_k = k0 + n
        if n:
            self.blocks.append([k0, rows])
            self.pending += n
            if self.pending > MAX_PENDING_SAMPLES:
                raise BagError(f"{self.path}: {self.pending} {self.what} samples without the "
                               "other topic's: the pressures and state messages do not line up")

    def head(self) -> int:
        return self.blocks[0][0]

    def drop_before(self, k: int) -> None:
        while self.blocks and self.blocks[0][0] < k:
            b = self.blocks[0]
            n = b[1].shape[0]
            cut = min(k - b[0], n)
            self.pending -= cut
            if cut == n:
                self.blocks.popleft()
            else:
                b[0], b[1] = k, b[1][cut:]

    def take(self, n: int) -> np.ndarray:
        b = self.blocks[0]
        rows = b[1][:n]
        if n == b[1].shape[0]:
            self.blocks.popleft()
        else:
            b[0], b[1] = b[0] + n, b[1][n:]
        self.pending -= n
        return rows


def iter_sample_blocks(path: str | os.PathLike, namespace: str | None = None
                       ) -> Iterator[tuple[int, np.ndarray, tuple[str, ...], np.ndarray]]:
    """The bag's samples in order, streamed: (k0, pressures rows (n, 4), state channel names,
    state rows (n, channels)) over the samples both topics cover. Constant memory (one chunk
    and the few messages one topic runs ahead of the other). BagError on a gap, on sample
    times that go back (two runs) and on a damaged bag."""
    path = Path(path)
    topics = bag_topics(path)
    t_p = _pick(topics, "pressures", codec.FLOAT64_MULTI_ARRAY, namespace)
    t_s = _pick(topics, "state", codec.FLOAT64_MULTI_ARRAY, namespace)
    P, S = _Series("pressures", path), _Series("state", path)
    names = None
    for topic, _, msg in read_messages(path, [t_p, t_s]):
        try:
            if topic == t_p:
                rows = codec.decode_pressures(msg)
                if rows.shape[0]:
                    P.push(_k0(rows[:, 0], "pressures", path), rows)
            else:
                nm, rows = codec.decode_state(msg)
                if names is None:
                    names = nm
                elif nm != names:
                    raise BagError(f"{path}: the state channels change within the bag")
                if rows.shape[0]:
                    S.push(_k0(rows[:, 0], "state", path), rows)
        except codec.MessageError as exc:
            raise BagError(f"{path}: {topic}: {exc}") from None
        while P.blocks and S.blocks:
            a = max(P.head(), S.head())
            P.drop_before(a)
            S.drop_before(a)
            if not (P.blocks and S.blocks):
                break
            n = min(P.blocks[0][1].shape[0], S.blocks[0][1].shape[0])
            yield a, P.take(n), names, S.take(n)
    for ser in (P, S):
        if ser.first_k is None:
            raise BagError(f"{path}: the bag holds no {ser.what} messages")


def bag_samples(path: str | os.PathLike, namespace: str | None = None) -> dict[str, np.ndarray]:
    """Every sample of a bag as columns by name: PRESSURE_CHANNELS and STATE_CHANNELS
    (the state's t_s is dropped), over the span both topics cover."""
    pb, sb, names = [], [], None
    for _k, p, nm, s in iter_sample_blocks(path, namespace):
        pb.append(p)
        sb.append(s)
        names = nm
    if not pb:
        raise BagError(f"{path}: the pressures and state messages cover no common samples")
    P, S = np.concatenate(pb), np.concatenate(sb)
    cols = {n: P[:, i] for i, n in enumerate(codec.PRESSURE_CHANNELS)}
    for i, n in enumerate(names):
        if n != "t_s":
            cols[n] = S[:, i]
    return cols


def _csv_sources(names: Sequence[str]) -> list[tuple[str, int]]:
    """For each CSV column: ("p", index in pressures rows) or ("s", index in state rows)."""
    si = {n: i for i, n in enumerate(names)}
    out = []
    for c in CSV_COLUMNS:
        if c in codec.PRESSURE_CHANNELS:
            out.append(("p", codec.PRESSURE_CHANNELS.index(c)))
        elif c == "p_buf_pa" and "p_buf_measured_pa" in si:
            out.append(("s", si["p_buf_measured_pa"]))
        elif c in COMMAND_NAMES and c in si:
            out.append(("s", si[c]))
        else:
            raise BagError(f"the CSV column '{c}' has no source in the bag")
    return out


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
    """Write the simulate CSV of a bag, streamed (constant memory); returns the number of
    rows. Nothing is left at `out` unless it succeeds: BagError for the bag, OutputError
    (naming the path and the space needed) if the CSV cannot be written."""
    bag = Path(bag)
    topics = bag_topics(bag)
    n_msgs = topics[_pick(topics, "pressures", codec.FLOAT64_MULTI_ARRAY, namespace)][1]
    n = 0
    try:
        f = AtomicFile(out)
    except OSError as exc:
        raise OutputError(describe_write_error(exc, Path(out))) from None
    try:
        src = None
        for _k, p, names, s in iter_sample_blocks(bag, namespace):
            if src is None:
                src = _csv_sources(names)
                per_msg = p.shape[0]
                write_csv_header(f.fh)
            rows = np.column_stack([p[:, j] if w == "p" else s[:, j] for w, j in src])
            write_csv_rows(f.fh, rows)
            n += rows.shape[0]
        if n == 0:
            raise BagError(f"{bag}: the pressures and state messages cover no common samples")
        f.commit()
    except OSError as exc:
        done = f.bytes_hint()
        f.abort()
        need = None
        if n and done:
            need = int(done / n * max(n_msgs * per_msg, n))
        raise OutputError(describe_write_error(exc, Path(out), need,
                                               free_bytes(Path(out).parent))
                          + "; nothing written") from None
    except BaseException:
        f.abort()
        raise
    return n


# --- recovery -------------------------------------------------------------------------------

@dataclass
class ScanResult:
    """What a stream read of an MCAP file found."""
    schemas: dict = field(default_factory=dict)     # id -> (name, encoding, data)
    channels: dict = field(default_factory=dict)    # id -> (topic, schema id, metadata dict)
    chunks: int = 0                                  # complete chunks with a good CRC
    damaged: list = field(default_factory=list)      # (offset, reason) of chunks skipped
    messages: int = 0
    end: int = 0                                     # offset after the last complete record
    size: int = 0
    closed: bool = False                             # DataEnd / Footer reached
    reason: str = ""                                 # why the scan stopped early


def _rd_string(buf, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError("string runs past its record")
    return bytes(buf[pos:pos + n]).decode(), pos + n


def _rd_map(buf, pos: int) -> tuple[dict, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    end = pos + n
    out = {}
    while pos < end:
        k, pos = _rd_string(buf, pos)
        v, pos = _rd_string(buf, pos)
        out[k] = v
    return out, pos


def _decompress(data, compression: str, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    try:
        from rosbags.rosbag2.storage_mcap import DECOMPRESSORS
    except ImportError:  # pragma: no cover
        DECOMPRESSORS = {}
    if compression not in DECOMPRESSORS:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    return DECOMPRESSORS[compression](bytes(data), size)


def _inner_records(res: ScanResult, buf, on_message) -> None:
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            raise ValueError("record header runs past the chunk")
        op, ln = struct.unpack_from("<BQ", buf, pos)
        body = buf[pos + 9:pos + 9 + ln]
        if len(body) != ln:
            raise ValueError("record runs past the chunk")
        pos += 9 + ln
        _handle(res, op, body, on_message)


def _handle(res: ScanResult, op: int, body, on_message) -> None:
    if op == OP_SCHEMA:
        (sid,) = struct.unpack_from("<H", body, 0)
        name, p = _rd_string(body, 2)
        enc, p = _rd_string(body, p)
        (ln,) = struct.unpack_from("<I", body, p)
        res.schemas[sid] = (name, enc, bytes(body[p + 4:p + 4 + ln]).decode())
    elif op == OP_CHANNEL:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, p = _rd_string(body, 4)
        enc, p = _rd_string(body, p)
        meta, p = _rd_map(body, p)
        res.channels[cid] = (topic, sid, enc, meta)
    elif op == OP_MESSAGE:
        cid, _seq, log_t, _pub_t = struct.unpack_from("<HIQQ", body, 0)
        if cid not in res.channels:
            raise ValueError(f"message on channel {cid} before its channel record")
        on_message(cid, log_t, bytes(body[22:]))


def scan_mcap(path: str | os.PathLike, on_message=lambda cid, t, data: None,
              res: ScanResult | None = None) -> ScanResult:
    """Stream-read an MCAP file record by record, as far as its records are complete:
    schemas, channels and the messages of every complete chunk whose CRC (if not 0) holds,
    passed to `on_message(channel id, log time, data)` in file order. A chunk whose CRC or
    records are wrong is skipped and listed in `damaged`; the scan stops at the first record
    that runs past the end of the file (the unwritten tail of a killed writer). `res`: the
    ScanResult to fill (its schemas and channels are known when on_message runs)."""
    res = ScanResult() if res is None else res
    path = Path(path)
    with open(path, "rb") as fh:
        res.size = os.fstat(fh.fileno()).st_size
        if fh.read(8) != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file (no magic)")
        pos = res.end = 8
        while True:
            head = fh.read(9)
            if len(head) < 9:
                res.reason = "" if not head else "a record header is cut off"
                break
            op, ln = struct.unpack("<BQ", head)
            if op == 0 or pos + 9 + ln > res.size:
                res.reason = (f"the record at offset {pos} runs past the end of the file"
                              if op else f"zero bytes from offset {pos}")
                break
            if op in (OP_MESSAGE_INDEX, OP_CHUNK_INDEX) or op > OP_DATA_END:
                fh.seek(ln, os.SEEK_CUR)
            else:
                body = fh.read(ln)
                if op == OP_CHUNK:
                    try:
                        t0, t1, usize, crc = struct.unpack_from("<QQQI", body, 0)
                        comp, p = _rd_string(body, 28)
                        (csize,) = struct.unpack_from("<Q", body, p)
                        data = _decompress(body[p + 8:p + 8 + csize], comp, usize)
                        if len(data) != usize:
                            raise ValueError("size differs from its header")
                        if crc and zlib.crc32(data) != crc:
                            raise ValueError("CRC-32 mismatch")
                        got: list = []
                        _inner_records(res, memoryview(data),
                                       lambda c, t, d: got.append((c, t, d)))
                    except (ValueError, struct.error, UnicodeDecodeError) as exc:
                        res.damaged.append((pos, str(exc)))
                    else:
                        res.chunks += 1
                        for m in got:
                            on_message(*m)
                        res.messages += len(got)
                elif op in (OP_DATA_END, OP_FOOTER):
                    res.closed = True
                    res.end = pos + 9 + ln
                    break
                else:
                    try:
                        before = res.messages
                        _handle(res, op, memoryview(body),
                                lambda c, t, d: on_message(c, t, d))
                        if op == OP_MESSAGE:
                            res.messages = before + 1
                    except (ValueError, struct.error, UnicodeDecodeError) as exc:
                        res.damaged.append((pos, str(exc)))
            pos += 9 + ln
            res.end = pos
    return res


@dataclass
class Recovery:
    path: Path
    messages: int
    chunks: int
    damaged: list
    lost_bytes: int            # the incomplete tail left out
    original: Path | None      # where the file as found was kept
    topics: dict               # topic -> messages


def recover_bag(path: str | os.PathLike, keep_original: bool = True) -> Recovery:
    """Rebuild a bag whose writer was killed (no summary, no metadata.yaml) from every
    complete chunk of its MCAP file(s): a new MCAP (summary, chunk CRCs) and metadata.yaml,
    readable by rosbags and the mcap reader. The file as found is kept as
    `<name>.mcap.orig` beside it (unless keep_original=False). BagError if there is no bag,
    nothing to recover (a closed, readable bag) or no complete chunk."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: no such bag directory" if not path.exists() else
                       f"{path}: a rosbag2 bag is a directory")
    files = sorted(p for p in path.iterdir() if p.suffix == ".mcap")
    if not files:
        raise BagError(f"{path}: no .mcap file to recover")
    if (path / "metadata.yaml").exists():
        try:
            reader = _open_reader(path)
            reader.close()
        except BagError:
            pass
        else:
            raise BagError(f"{path}: a closed, readable bag: nothing to recover")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.recover.", dir=path.parent))
    try:
        w = BagWriter(tmp / path.name)
        conns: dict = {}
        counts: dict = {}
        from rosbags.rosbag2.metadata import parse_qos

        def on_message(fi, res, cid, t_ns, data):
            key = (fi, cid)
            if key not in conns:
                topic, sid, _enc, meta = res.channels[cid]
                name, enc, text = res.schemas.get(sid, ("", "", ""))
                try:
                    profiles = parse_qos(meta.get("offered_qos_profiles", "") or [])
                except Exception:  # noqa: BLE001 - unparsable QoS: keep the topic anyway
                    profiles = []
                conns[key] = w.add_topic(topic, name, qos_profiles=profiles,
                                         msgdef=(enc, text))
                counts.setdefault(topic, 0)
            w.write_raw(conns[key], t_ns, data)
            counts[conns[key].topic] += 1

        total = chunks = lost = 0
        damaged = []
        for fi, f in enumerate(files):
            res = ScanResult()
            scan_mcap(f, lambda c, t, d, _fi=fi, _r=res: on_message(_fi, _r, c, t, d), res)
            total += res.messages
            chunks += res.chunks
            damaged += [(f.name, off, why) for off, why in res.damaged]
            lost += res.size - res.end
        if total == 0:
            raise BagError(f"{path}: no complete chunk to recover ({', '.join(f.name for f in files)}"
                           " holds no complete chunk with messages)")
        w.close()
        new_mcap = w.mcap_path
        target = path / new_mcap.name
        original = None
        for f in files:
            if keep_original:
                original = f.with_name(f.name + ".orig")
                os.replace(f, original)
            else:
                f.unlink()
        os.replace(new_mcap, target)
        os.replace(w.path / "metadata.yaml", path / "metadata.yaml")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return Recovery(path, total, chunks, damaged, lost, original, counts)


# --- the recorder's bags: one per run of the plant -------------------------------------------

# Topics (leaf names) whose sample times going back mean the plant's run restarted; the
# other topics with a sample time (codec.SAMPLE_TIME_LAYOUT: commands, sample_hold, /clock,
# which any node or another plant may publish) follow into the new bag but never open one.
RUN_TOPICS = ("pressures", "state") + tuple(f"{s}/pressure" for s in codec.PRESSURE_SENSORS)


def _leaf_of(topic: str) -> str | None:
    """The codec.TOPICS name a full topic name ends with (longest match), or None."""
    if topic in codec.SAMPLE_TIME_LAYOUT:
        return topic
    best = None
    for name in codec.SAMPLE_TIME_LAYOUT:
        if not name.startswith("/") and topic.endswith("/" + name):
            if best is None or len(name) > len(best):
                best = name
    return best


def run_bag_path(base: Path, run: int) -> Path:
    """Where the recorder writes run `run` (1-based): the bag itself, then <bag>_run2, ..."""
    return base if run == 1 else base.with_name(f"{base.name}_run{run}")


class RunBags:
    """The bags of a recording: `base` for the plant's first run, `<base>_run2`, ... for each
    restart (the sample times of a RUN_TOPICS topic go back). A message goes to the run its own
    topic is in, so the last messages of a run still in flight when the next one starts land
    in their own bag; a superseded bag is closed `grace_s` after the next one opened.
    Messages without a sample time go to the newest bag. Errors: BagError / BagWriteError
    from the writers."""

    def __init__(self, base: str | os.PathLike, flush_s: float | None = 0.5,
                 grace_s: float = 2.0, on_new_run=None):
        self.base = Path(base)
        self.flush_s, self.grace_s = flush_s, grace_s
        self.on_new_run = on_new_run           # called (old path, new path, why)
        self.bags: list[BagWriter] = [BagWriter(self.base, flush_s)]
        self.opened = [time.monotonic()]
        self.conns: list[dict] = [{}]
        self.topics: dict[str, tuple] = {}     # topic -> (msgtype, qos kind)
        self.layout: dict[str, str | None] = {}
        self.run_of: dict[str, int] = {}
        self.last_k: dict[str, int] = {}
        self.samples = 0                       # `pressures` samples written, every run
        self.messages = 0

    @property
    def current(self) -> BagWriter:
        return self.bags[-1]

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None) -> None:
        self.topics[topic] = (msgtype, qos)
        leaf = _leaf_of(topic)
        self.layout[topic] = codec.SAMPLE_TIME_LAYOUT.get(leaf) if leaf else None
        for bag, conns in zip(self.bags, self.conns):
            if not bag.closed:
                conns[topic] = bag.add_topic(topic, msgtype, qos)

    def _new_run(self, why: str) -> None:
        run = len(self.bags) + 1
        path = run_bag_path(self.base, run)
        while path.exists():
            run += 1
            path = run_bag_path(self.base, run)
        bag = BagWriter(path, self.flush_s)
        conns = {t: bag.add_topic(t, mt, q) for t, (mt, q) in self.topics.items()}
        old = self.current
        self.bags.append(bag)
        self.conns.append(conns)
        self.opened.append(time.monotonic())
        old.flush()
        if self.on_new_run is not None:
            self.on_new_run(old.path, path, why)

    def write(self, topic: str, t_ns: int, raw) -> None:
        lay = self.layout.get(topic)
        k = None
        if lay is not None:
            try:
                k = codec.peek_samples(lay, raw)
            except codec.MessageError:
                k = None
        newest = len(self.bags) - 1
        r = newest
        if k is not None:
            r = self.run_of.get(topic, newest)
            last = self.last_k.get(topic)
            if last is not None and k[0] < last:
                if r < newest:
                    r += 1
                elif _leaf_of(topic) in RUN_TOPICS:
                    self._new_run(f"{topic} went back from t = {last * SAMPLE_DT_S:.4f} s to "
                                  f"t = {k[0] * SAMPLE_DT_S:.4f} s")
                    r = newest = len(self.bags) - 1
            if self.bags[r].closed:
                r = newest
            self.run_of[topic] = r
            self.last_k[topic] = k[0]
        self.bags[r].write_raw(self.conns[r][topic], t_ns, raw, k)
        self.messages += 1
        if k is not None and lay == "matrix" and _leaf_of(topic) == "pressures":
            self.samples += k[1]

    def tick(self) -> None:
        """Flush by time; close superseded bags whose grace time is over."""
        now = time.monotonic()
        for i, bag in enumerate(self.bags):
            if bag.closed:
                continue
            if i < len(self.bags) - 1 and now - self.opened[i + 1] >= self.grace_s:
                bag.close()
                for t, r in list(self.run_of.items()):
                    if r == i:
                        del self.run_of[t]
                        self.last_k.pop(t, None)
            else:
                bag.tick()

    @property
    def pending_messages(self) -> int:
        return sum(b.pending_messages for b in self.bags if not b.closed)

    def close(self) -> None:
        """Close every bag (the first error is raised after trying all)."""
        err = None
        for bag in self.bags:
            try:
                bag.close()
            except BagError as exc:
                err = err or exc
        if err is not None:
            raise err
