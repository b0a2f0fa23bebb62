"""rosbag2 bags of the hiflpc topics, written and read with rosbags (no ROS installation).

Layout as `ros2 bag record -s mcap -o DIR` writes it: a directory DIR holding `metadata.yaml`
and `DIR_0.mcap` (MCAP with ros2msg schemas, CDR messages, the rosbag2 metadata record).
Used by the recorder node (raw CDR bytes as received), by `hiflpc simulate --bag` (messages
built by `codec` with the rosbags backend and serialised here, see lockstep.bagsink), by
and `hiflpc export`.

What survives what (docs/faults.md):
- every chunk carries the CRC-32 of its records, so a changed byte is refused by the
  reader (rosbags checks it), never read as a changed sample;
- a chunk is written (unbuffered: in the kernel once `write` returns) when it reaches 1 MiB,
  and with `flush_s` also once its first message is `flush_s` old (wall time) or its
  messages span `flush_s` of sample time: a killed writer loses at most that;
- a bag whose writer was killed (no summary, no metadata.yaml) is rebuilt from its complete
  chunks by `io.recover.recover_bag` (`hiflpc bag recover DIR`);
- a write that fails (disk full, file size limit, I/O error) raises `BagWriteError` after the
  bag has been closed (summary, metadata.yaml) up to the last complete chunk; the failed
  chunk is cut off, nothing half-written stays in the file;
- the reader refuses a bag whose sample times go back (two runs of the plant in one bag) or
  have a gap; the recorder writes a bag per run (`io.runs.RunBags`).
"""
from __future__ import annotations

import os
import shutil
import struct
import tempfile
import time
import zlib
from array import array
from collections import deque
from dataclasses import dataclass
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


class _ChunkIndexes:
    """The chunk indexes of the summary, kept in an unlinked temporary file next to the bag
    instead of memory (a bag of an hour in fast mode has ~11,000 of ~230 bytes each: the
    recorder's memory would grow by ~2.5 MB an hour). What rosbags' McapWriter.close needs
    of its `chunks` list: len, iteration (BytesIO records), clear; and append / pop for the
    writer. Nothing is left on disk whatever happens to the process."""

    def __init__(self, directory: Path):
        self.fh = tempfile.TemporaryFile(dir=directory, prefix=".chunk_indexes.")
        self.starts = array("q")          # where each index starts in the file
        self.end = 0

    def __len__(self) -> int:
        return len(self.starts)

    def append(self, record: bytes) -> None:
        self.fh.seek(self.end)
        self.fh.write(record)
        self.fh.flush()                   # a full disk shows here, not at close
        self.starts.append(self.end)
        self.end += len(record)

    def pop(self) -> None:
        self.end = self.starts.pop()
        self.fh.truncate(self.end)

    def __iter__(self) -> Iterator[BytesIO]:
        self.fh.flush()
        bounds = list(self.starts) + [self.end]
        for a, b in zip(bounds, bounds[1:]):
            self.fh.seek(a)
            rec = BytesIO()
            rec.write(self.fh.read(b - a))   # rosbags writes rec.tell() bytes of rec
            yield rec

    def clear(self) -> None:
        self.fh.close()
        self.starts = array("q")
        self.end = 0


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, length, channel, sequence, log, publish time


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
            self.chunks = _ChunkIndexes(path)

        @property
        def n_chunks(self) -> int:
            return len(self.ends)

        @property
        def good_end(self) -> int:
            return self.ends[-1] if self.ends else self.header_end

        def close(self, version, metadata):
            # rosbags writes each chunk index of `chunks` (_ChunkIndexes: read back from its
            # file, as many times as a retried close needs)
            if self.chunk.bio.tell():
                self.close_chunk()
            super().close(version, metadata)

        def pending_bytes(self) -> int:
            return self.chunk.bio.tell()

        def add_message(self, cid: int, t_ns: int, data) -> None:
            """McapWriter.write of one message, with its record header packed at once (the
            recorder's hot path: ~12,000 messages a second in fast mode)."""
            ch = self.chunk
            if t_ns < ch.message_start_time:
                ch.message_start_time = t_ns
                if t_ns < self.message_start_time:
                    self.message_start_time = t_ns
            if t_ns > ch.message_end_time:
                ch.message_end_time = t_ns
                if t_ns > self.message_end_time:
                    self.message_end_time = t_ns
            self.channel_stats[cid] += 1
            bio = ch.bio
            n = data.nbytes if isinstance(data, memoryview) else len(data)
            ch.msgs[cid].append((t_ns, bio.tell()))
            bio.write(_MESSAGE_HEAD.pack(OP_MESSAGE, 22 + n, cid, 0, t_ns, t_ns))
            bio.write(data)
            if bio.tell() > CHUNK_BYTES:
                self.close_chunk()

        def close_chunk(self) -> None:
            """Write the pending chunk and its message indexes, with the CRC-32 of its
            uncompressed records (rosbags writes 0: "not computed"): the chunk's bytes straight
            from the pending buffer (no copy of the megabyte; a failed write is cut off by
            keep_chunks)."""
            ch = self.chunk
            raw = ch.bio.getbuffer()
            try:
                compressed = self.compressor(bytes(raw)) if self.compression else raw
                comp = _mcap_string(self.compression)
                body_len = 28 + len(comp) + 8 + len(compressed)
                head = (struct.pack("<BQ", OP_CHUNK, body_len)
                        + struct.pack("<QQQI", ch.message_start_time, ch.message_end_time,
                                      len(raw), zlib.crc32(raw))
                        + comp + struct.pack("<Q", len(compressed)))
                start = self.bio.tell()
                chunk_len = 9 + body_len
                offsets, parts, pos = [], [], start + chunk_len
                for cid, msgs in ch.msgs.items():
                    offsets.append((cid, pos))
                    flat = [v for m in msgs for v in m]
                    rec = struct.pack(f"<BQHI{len(flat)}Q", OP_MESSAGE_INDEX, 6 + 8 * len(flat),
                                      cid, 8 * len(flat), *flat)
                    parts.append(rec)
                    pos += len(rec)
                indexes = b"".join(parts)
                index_len = len(indexes)
                self.bio.write(head)                    # each all of it, or OSError
                self.bio.write(compressed)
                self.bio.write(indexes)
                n_compressed, n_raw = len(compressed), len(raw)
            finally:
                raw.release()    # the pending buffer is exported no more
            idx = BytesIO()
            idx.write(struct.pack("<QQQQI", ch.message_start_time, ch.message_end_time, start,
                                  chunk_len, 10 * len(offsets)))
            for cid, off in offsets:
                idx.write(struct.pack("<HQ", cid, off))
            idx.write(struct.pack("<Q", index_len))
            idx.write(_mcap_string(self.compression))
            idx.write(struct.pack("<QQ", n_compressed, n_raw))
            self.chunks.append(bytes(idx.getbuffer()))
            self.ends.append(start + chunk_len + index_len)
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
        t_ns = int(t_ns)
        w, cid = self._w, c.conn.id
        try:
            # rosbags' Writer.write without its per-message checks (the connection is ours,
            # no per-message compression): the storage's record, the metadata's counts
            self._store.add_message(cid, t_ns, data)
        except OSError as exc:
            self._fail(exc)
        w.counts[cid] += 1
        if t_ns < w.min_timestamp:
            w.min_timestamp = t_ns
        if t_ns > w.max_timestamp:
            w.max_timestamp = t_ns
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


def open_reader(path: Path):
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
    reader = open_reader(Path(path))
    try:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    finally:
        reader.close()


def read_raw(path: str | os.PathLike, topics: Sequence[str] | None = None
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, log time ns, CDR bytes) in log-time order; every chunk's CRC is
    checked (a damaged chunk is a BagError)."""
    path = Path(path)
    reader = open_reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:       # (rosbags reads every connection when given none)
            return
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
        # the state's true pressures share the sensor columns' names: the sensors' readings
        # (what a rig records) keep them; the truth is under "true_" + name
        if n in cols:
            cols["true_" + n] = S[:, i]
        elif n != "t_s":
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
