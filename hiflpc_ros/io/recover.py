"""Recovery of a bag whose writer was killed (`hiflpc bag recover DIR`): a stream read of its
MCAP file record by record, as far as its records are complete, and a new bag (summary, chunk
CRCs, metadata.yaml) written from every complete chunk (docs/faults.md)."""
from __future__ import annotations

import os
import shutil
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from .bag import (MCAP_MAGIC, OP_CHANNEL, OP_CHUNK, OP_CHUNK_INDEX, OP_DATA_END, OP_FOOTER,
                  OP_MESSAGE, OP_MESSAGE_INDEX, OP_SCHEMA, BagError, BagWriter, open_reader)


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
            reader = open_reader(path)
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


