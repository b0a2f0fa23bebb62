"""The plant's output messages serialized straight to CDR bytes, without message objects.

The plant publishes six messages per batch; building each as an rclpy message object and
having rclpy convert and serialize it cost more than the model's integration (docs/benches.md).
rclpy publishes serialized bytes as they are (`Publisher.publish(bytes)`), so the plant's
messages are built here with numpy and struct: the same layouts as `io.codec` (which stays the
one definition of what each field means), in the encoding Fast DDS uses (XCDR1 little endian:
the 4-byte encapsulation header 00 01 00 00, each primitive aligned to its size from the end
of that header, strings as length + bytes + NUL). Padding bytes are zero (Fast DDS leaves
whatever was in its buffer there; readers ignore them). ROS-free; tested against rclpy's and
rosbags' own serializers (test/test_codec.py).
"""
from __future__ import annotations

import json
import struct
from typing import Any, Mapping

import numpy as np

from ..core.channels import CYCLE_FIELDS, SAMPLE_NS, SENSOR_FRAME
from . import codec

_ENCAPSULATION = b"\x00\x01\x00\x00"   # CDR_LE
_TIME = struct.Struct("<iI")
_TWO_F8 = struct.Struct("<dd")


def _pad(n: int, align: int) -> int:
    return (-n) % align


def _string(s: str, at: int) -> tuple[bytes, int]:
    """A CDR string at payload offset `at` (aligned to 4): bytes and the new offset."""
    b = s.encode()
    pre = b"\x00" * _pad(at, 4)
    out = pre + struct.pack("<I", len(b) + 1) + b + b"\x00"
    return out, at + len(out)


class _MultiArrayHead:
    """The CDR of a Float64MultiArray up to its doubles, for one layout (cached)."""

    def __init__(self, dims: tuple[tuple[str, int, int], ...], data_offset: int, count: int):
        out = b""
        at = 0
        out += struct.pack("<I", len(dims))
        at += 4
        for label, size, stride in dims:
            s, at = _string(label, at)
            out += s
            p = _pad(at, 4)
            out += b"\x00" * p + struct.pack("<II", size, stride)
            at += p + 8
        p = _pad(at, 4)
        out += b"\x00" * p + struct.pack("<I", data_offset)
        at += p + 4
        out += struct.pack("<I", count)
        at += 4
        p = _pad(at, 8)
        out += b"\x00" * p
        self.bytes = _ENCAPSULATION + out


class CdrMessages:
    """The plant's output messages as CDR bytes (the methods of `codec.ObjectMessages`)."""

    def __init__(self):
        self._heads: dict[tuple, bytes] = {}
        self._frames: dict[str, bytes] = {}

    def _multi_array(self, label0: str, rows: np.ndarray, label1: str = "sample") -> bytes:
        c, n = rows.shape
        key = (label0, label1, c, n)
        head = self._heads.get(key)
        if head is None:
            head = self._heads[key] = _MultiArrayHead(
                ((label0, c, c * n), (label1, n, n)), 0, c * n).bytes
        return head + np.ascontiguousarray(rows, dtype="<f8").tobytes()

    def pressures(self, t_s: np.ndarray, measured: np.ndarray) -> bytes:
        return self._multi_array("channel", codec.pressure_rows(t_s, measured))

    def state(self, rows: np.ndarray) -> bytes:
        return self._multi_array(codec.STATE_LABEL, rows)

    def fluid_pressure(self, sensor: str, k: int, value: float, noise_pa: float) -> bytes:
        frame = self._frames.get(sensor)
        if frame is None:
            s, at = _string(SENSOR_FRAME[sensor], 8)
            frame = self._frames[sensor] = s + b"\x00" * _pad(at, 8)
        ns = int(k) * SAMPLE_NS
        return b"".join((_ENCAPSULATION, _TIME.pack(ns // 1_000_000_000, ns % 1_000_000_000),
                         frame, _TWO_F8.pack(float(value), float(noise_pa) ** 2)))

    def clock(self, k: int) -> bytes:
        return _ENCAPSULATION + struct.pack("<iI", *codec.k_to_stamp(k))

    def string(self, text: str) -> bytes:
        s, _ = _string(text, 0)
        return _ENCAPSULATION + s

    def cycle(self, cycle: Mapping[str, Any]) -> bytes:
        fields = list(CYCLE_FIELDS) + [k for k in cycle if k not in CYCLE_FIELDS]
        return self.string(json.dumps({k: codec.jsonable(cycle[k]) for k in fields
                                       if k in cycle}))
