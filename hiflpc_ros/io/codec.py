"""The ROS 2 interface of hiflpc_ros: topic table, message layouts, encoders and decoders.

The protocol's types (`Event`, `Guard`, `CommandBatch`, `Request`, `MessageError`) live in
`hiflpc_ros.core.protocol`; this module gives them their message layouts.

ROS-free: nothing here imports rclpy. Every encoder takes a message *backend* (`MsgBackend`),
which is either the rclpy message classes (`rclpy_backend()`, used by the nodes) or the
rosbags typestore classes (`rosbags_backend()`, used by `hiflpc simulate --bag` and the bag
reader), so the graph and the bag writer build byte-identical messages from the same code.
Decoders accept a message of either kind (they only read attributes).

Topics (relative names, so a namespace applies; /clock is absolute) are listed once, in
`TOPICS`. All times are simulated time; sample k is at t = k * 1e-4 s. All pressures in Pa.

pressures (std_msgs/Float64MultiArray), one message per batch of `batch_samples` samples:
    layout.dim[0] = (label "channel", size 4, stride 4 n)
    layout.dim[1] = (label "sample",  size n, stride n)
    data = [t_s[0..n), p_comb_pa[0..n), p_comp_pa[0..n), p_res_pa[0..n)]   (row-major)
    The three pressures are what the sensors report (channels.SENSORS); consecutive t_s differ
    by exactly one sample (1e-4 s), across messages too.

state (std_msgs/Float64MultiArray), one message per batch, the same samples as `pressures`:
    layout.dim[0] = (label "channel:" + ",".join(STATE_CHANNELS), size len(STATE_CHANNELS))
    layout.dim[1] = (label "sample", size n); data row-major as for pressures.
    Channels (`STATE_CHANNELS`, units in the names): t_s; every kernel output (channels.OUTPUTS:
    true pressures, chamber volumes, piston flow, check-valve lift, temperatures, heat-release
    rate, valve openings, injected propane, released heat); the command levels as applied at
    each sample (channels.COMMANDS); the buffer-tank sensor reading (p_buf_measured_pa); and
    mass flows `mdot_*_kg_s`, each the mean over the controller period holding the sample,
    from the model's mass accumulators (channels.STATES `acc_m_*`).

<sensor>/pressure (sensor_msgs/FluidPressure) for combustion, compression, reservoir: one per
    batch, the batch's last sample; header.stamp = that sample's time, frame_id =
    channels.SENSORS frame, variance = the configured noise std squared.

/clock (rosgraph_msgs/Clock): one per batch, published after the batch's other messages;
    clock = (last sample index + 1) * 1e-4 s, the simulated time the plant has reached.

cycle_report (std_msgs/String): JSON object per completed cycle, keys channels.CYCLE_FIELDS
    plus t_start_s and fuel_method (see core/performance.py), SI units.

commands (std_msgs/Float64MultiArray), controller -> plant, the answer to each sample_hold:
    layout.data_offset = 3; data[0..3) = t_from_s, t_until_s, t_spec_s; then n rows of four
    (t_s, kind, a, b) in time order; layout.dim[0] = ("row", n, 4 n),
    dim[1] = ("t_s,kind,a,b", 4, 4).
    kind >= 0: a command: channels.COMMAND_NAMES[kind] (0 spark, 1 air_inj, 2 fuel_inj,
      3 exhaust, 4 buf_valve, 5 draw_kg_s) takes value a from sample round(t_s / 1e-4)
      (b unused, 0).
    kind < 0: a guard on sensor SENSOR_NAMES[-1 - kind] (-1 combustion, -2 compression,
      -3 reservoir, -4 buffer) at the period boundary t_s: the commands from t_s on hold only
      if that sensor read a value in [a, b] (inclusive, +-inf allowed) at the sample before t_s.
    Every command in [t_from_s, t_until_s) is there unconditionally ("complete through
    t_until_s"): the plant never integrates a sample at or after t_until_s on this message
    alone. Rows in [t_until_s, t_spec_s) are the controller's look-ahead: the commands it
    would send for those periods if the readings stay inside the guards; the plant uses them
    period by period while every guard at the period's start holds, and otherwise drops the
    rest and asks again from that boundary. t_spec_s = t_until_s: no look-ahead. A message
    with no rows is valid (nothing changes).

sample_hold (std_msgs/Float64MultiArray), plant -> controller, one per controller period:
    data = [t_from_s, t_until_s, t_last_s, p_comb_pa, p_comp_pa, p_res_pa, p_buf_pa]:
    the plant holds commands through t_from_s and asks for those in [t_from_s, t_until_s);
    the rest is what the four sensors read at the last sample before t_from_s (t_last_s and
    the pressures are NaN before the first sample). layout.dim[0] = ("field:" + names, 7, 1).

reservoir/draw (std_msgs/Float64): the robot's air consumption, kg/s, in [0, 1].
fire (std_msgs/Int32) -> controller: n > 0 fire n cycles, 0 stop (the cycle under way
    completes), n < 0 fire until stopped.
plant_status (std_msgs/String): JSON, about once a second: mode, simulated time, realtime
    anchor and lag, refused-message counts.
/diagnostics (diagnostic_msgs/DiagnosticArray, absolute name as ROS tools expect it): 1 Hz
    from each node; one DiagnosticStatus per node (level OK 0 / WARN 1 / ERROR 2 / STALE 3,
    name "<node's full name>: <part>", values as strings). Built by `encode_diagnostics` from
    plain dicts, read back by `decode_diagnostics`.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..core.channels import (COMMAND_NAMES, COMMANDS, CYCLE_FIELDS, N_COMMANDS, OUTPUT_NAMES,
                             FLOW_CHANNELS, FLOW_SOURCES, OUTPUTS, PRESSURE_SENSORS, SAMPLE_DT_S,
                             SAMPLE_NS, SENSOR_FRAME, SENSOR_INDEX, SENSOR_NAMES, SENSOR_OUTPUT)
from ..core.protocol import (CommandBatch, Event, Guard, MessageError, Request,  # noqa: F401
                             check_event)

# --- topics -------------------------------------------------------------------------------

FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"
CLOCK = "rosgraph_msgs/msg/Clock"
STRING = "std_msgs/msg/String"
FLOAT64 = "std_msgs/msg/Float64"
INT32 = "std_msgs/msg/Int32"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"


@dataclass(frozen=True)
class Topic:
    name: str          # relative (namespaced) unless it starts with '/'
    msgtype: str       # rosbag2 / ROS 2 type name
    publisher: str     # node that publishes it ("plant", "controller", "robot")
    qos: str           # "data" | "lockstep" | "control"
    doc: str


# The sensors with a FluidPressure topic and a row in `pressures`: channels.PRESSURE_SENSORS.
PRESSURE_CHANNELS = ("t_s",) + tuple(SENSOR_OUTPUT[s] for s in PRESSURE_SENSORS)

TOPICS: tuple[Topic, ...] = (
    Topic("pressures", FLOAT64_MULTI_ARRAY, "plant", "data",
          "every 10 kHz sensor sample, batched: t_s, p_comb_pa, p_comp_pa, p_res_pa"),
    *(Topic(f"{s}/pressure", FLUID_PRESSURE, "plant", "data",
            f"{s} sensor, last sample of each batch, Pa") for s in PRESSURE_SENSORS),
    Topic("/clock", CLOCK, "plant", "data", "simulated time reached, once per batch"),
    Topic("state", FLOAT64_MULTI_ARRAY, "plant", "data",
          "model quantities a rig cannot measure, every sample (STATE_CHANNELS)"),
    Topic("cycle_report", STRING, "plant", "data", "per-cycle performance figures, JSON"),
    Topic("sample_hold", FLOAT64_MULTI_ARRAY, "plant", "lockstep",
          "lockstep request: span needing commands + sensor sample for the controller"),
    Topic("plant_status", STRING, "plant", "control", "plant diagnostics, JSON, ~1 Hz"),
    Topic("commands", FLOAT64_MULTI_ARRAY, "controller", "lockstep",
          "actuation events stamped in simulated time, complete through t_until_s"),
    Topic("reservoir/draw", FLOAT64, "robot", "control", "air drawn from the reservoir, kg/s"),
    Topic("fire", INT32, "robot", "control", "fire n cycles (n>0), stop (0), run (n<0)"),
    Topic("/diagnostics", DIAGNOSTIC_ARRAY, "nodes", "control",
          "health of each node (OK / WARN / ERROR with key-values), 1 Hz, as ROS tools read it"),
)
TOPIC = {t.name: t for t in TOPICS}
MSGTYPES = sorted({t.msgtype for t in TOPICS})

# QoS of each kind (plain data; the nodes turn it into rclpy QoSProfile). Everything is
# reliable: a lost `commands` or `sample_hold` would stall the lockstep, a lost batch is a gap.
QOS = {
    "data": {"reliability": "reliable", "history": "keep_last", "depth": 1000,
             "durability": "volatile"},
    "lockstep": {"reliability": "reliable", "history": "keep_last", "depth": 100,
                 "durability": "volatile"},
    "control": {"reliability": "reliable", "history": "keep_last", "depth": 10,
                "durability": "volatile"},
}

# --- the state channels -------------------------------------------------------------------

STATE_CHANNELS = (("t_s",) + OUTPUT_NAMES + COMMAND_NAMES + ("p_buf_measured_pa",)
                  + FLOW_CHANNELS)
STATE_INDEX = {n: i for i, n in enumerate(STATE_CHANNELS)}
STATE_DOC = (
    ("t_s", "simulated time of the sample"),
    *((n, f"{d} (model, not a sensor)") for n, d in OUTPUTS),
    *((n, f"command level as applied: {d}") for n, d in COMMANDS),
    ("p_buf_measured_pa", "propane buffer tank sensor (Festo SDE-16-10V) reading"),
    *((c, f"mean over the controller period: {d} (from {n})")
      for c, (n, d) in zip(FLOW_CHANNELS, FLOW_SOURCES)),
)
SAMPLE_HOLD_FIELDS = ("t_from_s", "t_until_s", "t_last_s", "p_comb_pa", "p_comp_pa",
                      "p_res_pa", "p_buf_pa")


# --- backends -----------------------------------------------------------------------------

class MsgBackend:
    """Message classes by type name plus the float-array conversion their `data` field wants."""

    def __init__(self, classes: Mapping[str, type], farray: Callable[[np.ndarray], Any],
                 name: str):
        self.cls = dict(classes)
        self.farray = farray
        self.name = name

    def __getitem__(self, msgtype: str) -> type:
        return self.cls[msgtype]


_HELPER_TYPES = ("std_msgs/msg/MultiArrayDimension", "std_msgs/msg/MultiArrayLayout",
                 "std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                 "diagnostic_msgs/msg/DiagnosticStatus", "diagnostic_msgs/msg/KeyValue")


def rclpy_backend() -> MsgBackend:
    """The rclpy (rosidl-generated) message classes."""
    import array
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure
    from std_msgs.msg import (Float64, Float64MultiArray, Header, Int32, MultiArrayDimension,
                              MultiArrayLayout, String)
    classes = {FLOAT64_MULTI_ARRAY: Float64MultiArray, FLUID_PRESSURE: FluidPressure,
               CLOCK: Clock, STRING: String, FLOAT64: Float64, INT32: Int32,
               "std_msgs/msg/MultiArrayDimension": MultiArrayDimension,
               "std_msgs/msg/MultiArrayLayout": MultiArrayLayout,
               "std_msgs/msg/Header": Header, "builtin_interfaces/msg/Time": Time,
               DIAGNOSTIC_ARRAY: DiagnosticArray,
               "diagnostic_msgs/msg/DiagnosticStatus": DiagnosticStatus,
               "diagnostic_msgs/msg/KeyValue": KeyValue}

    def farray(x: np.ndarray):
        a = array.array("d")
        a.frombytes(np.ascontiguousarray(x, dtype=np.float64).tobytes())
        return a
    return MsgBackend(classes, farray, "rclpy")


_TYPESTORE = None


def typestore():
    """The rosbags typestore for ROS 2 kilted (cached)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_KILTED)
    return _TYPESTORE


def rosbags_backend() -> MsgBackend:
    """The rosbags typestore dataclasses (no ROS installation needed)."""
    ts = typestore()
    classes = {t: ts.types[t] for t in list(MSGTYPES) + list(_HELPER_TYPES)}
    return MsgBackend(classes, lambda x: np.ascontiguousarray(x, dtype=np.float64), "rosbags")


# --- helpers ------------------------------------------------------------------------------

def k_to_stamp(k: int) -> tuple[int, int]:
    """(sec, nanosec) of sample k, exact."""
    ns = int(k) * SAMPLE_NS
    return ns // 1_000_000_000, ns % 1_000_000_000


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def t_to_k(t_s: float, what: str = "time") -> int:
    """The sample index of a stamped time; refuses times that are not on the 10 kHz grid."""
    if not math.isfinite(t_s):
        raise MessageError(f"{what} {t_s} is not finite")
    x = t_s / SAMPLE_DT_S
    if not abs(x) < 2.0 ** 62:     # also a huge finite time: it has no sample index
        raise MessageError(f"{what} {t_s!r} s is out of range")
    k = int(round(x))
    if abs(x - k) > 1e-3 or k < 0:
        raise MessageError(f"{what} {t_s!r} s is not a sample time (a multiple of 1e-4 s >= 0)")
    return k


def _time(B: MsgBackend, k: int):
    sec, nsec = k_to_stamp(k)
    return B["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _dim(B, label: str, size: int, stride: int):
    return B["std_msgs/msg/MultiArrayDimension"](label=label, size=int(size), stride=int(stride))


def _matrix_msg(B: MsgBackend, label0: str, rows: np.ndarray, label1: str = "sample",
                offset_data: Sequence[float] = ()):
    """Float64MultiArray of a (channels x samples) matrix, row-major, optional leading data."""
    c, n = rows.shape
    layout = B["std_msgs/msg/MultiArrayLayout"](
        dim=[_dim(B, label0, c, c * n), _dim(B, label1, n, n)], data_offset=len(offset_data))
    data = np.concatenate([np.asarray(offset_data, dtype=np.float64), rows.ravel()]) \
        if len(offset_data) else rows.ravel()
    return B[FLOAT64_MULTI_ARRAY](layout=layout, data=B.farray(data))


def _as_array(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.astype(np.float64, copy=False)
    try:
        return np.frombuffer(memoryview(data), dtype=np.float64)  # array.array('d')
    except (TypeError, ValueError):
        return np.asarray(list(data), dtype=np.float64)


def _matrix_from(msg, label0: str | None, label1: str = "sample",
                 prefix: bool = False) -> tuple[str, np.ndarray, np.ndarray]:
    """(label0, header data, matrix) of a Float64MultiArray written by _matrix_msg."""
    dims = list(msg.layout.dim)
    if len(dims) != 2:
        raise MessageError(f"expected 2 layout dimensions, got {len(dims)}")
    l0 = str(dims[0].label)
    if label0 is not None and not (l0.startswith(label0) if prefix else l0 == label0):
        raise MessageError(f"dim[0] label {l0!r}, expected {label0!r}")
    if str(dims[1].label) != label1:
        raise MessageError(f"dim[1] label {dims[1].label!r}, expected {label1!r}")
    c, n = int(dims[0].size), int(dims[1].size)
    off = int(msg.layout.data_offset)
    data = _as_array(msg.data)
    if data.size != off + c * n:
        raise MessageError(f"data holds {data.size} values, layout says {off} + {c} x {n}")
    return l0, data[:off], data[off:].reshape(c, n)


# --- pressures, sensors, clock ------------------------------------------------------------

def pressure_rows(t_s: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """(4, n) rows of the pressures message from sample times and the (n, 4) sensor block."""
    cols = [SENSOR_INDEX[s] for s in PRESSURE_SENSORS]
    return np.vstack([t_s, measured[:, cols].T])


def encode_pressures(B: MsgBackend, t_s: np.ndarray, measured: np.ndarray):
    return _matrix_msg(B, "channel", pressure_rows(t_s, measured))


def decode_pressures(msg) -> np.ndarray:
    """(n, 4) array: t_s, p_comb_pa, p_comp_pa, p_res_pa."""
    _, _, m = _matrix_from(msg, "channel")
    if m.shape[0] != len(PRESSURE_CHANNELS):
        raise MessageError(f"pressures: {m.shape[0]} channels, expected {len(PRESSURE_CHANNELS)}")
    return m.T


def encode_fluid_pressure(B: MsgBackend, sensor: str, k: int, value: float, noise_pa: float):
    header = B["std_msgs/msg/Header"](stamp=_time(B, k), frame_id=SENSOR_FRAME[sensor])
    return B[FLUID_PRESSURE](header=header, fluid_pressure=float(value),
                             variance=float(noise_pa) ** 2)


def encode_clock(B: MsgBackend, k: int):
    return B[CLOCK](clock=_time(B, k))


# --- state --------------------------------------------------------------------------------

STATE_LABEL = "channel:" + ",".join(STATE_CHANNELS)


def state_rows(t_s, true, commands, measured, flows) -> np.ndarray:
    """(len(STATE_CHANNELS), n) rows; flows is (len(FLOW_CHANNELS),) or (n, ...)."""
    n = true.shape[0]
    fl = np.broadcast_to(np.asarray(flows, dtype=np.float64), (n, len(FLOW_CHANNELS)))
    return np.vstack([t_s[None, :], true.T, commands.T,
                      measured[:, SENSOR_INDEX["buffer"]][None, :], fl.T])


def encode_state(B: MsgBackend, rows: np.ndarray):
    return _matrix_msg(B, STATE_LABEL, rows)


def decode_state(msg) -> tuple[tuple[str, ...], np.ndarray]:
    """(channel names, (n, channels) array)."""
    label, _, m = _matrix_from(msg, "channel:", prefix=True)
    names = tuple(label[len("channel:"):].split(","))
    if len(names) != m.shape[0]:
        raise MessageError(f"state: label names {len(names)} channels, layout {m.shape[0]}")
    return names, m.T


# --- cycle report -------------------------------------------------------------------------

def _jsonable(v):
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def encode_cycle(B: MsgBackend, cycle: Mapping[str, Any]):
    fields = list(CYCLE_FIELDS) + [k for k in cycle if k not in CYCLE_FIELDS]
    return B[STRING](data=json.dumps({k: _jsonable(cycle[k]) for k in fields if k in cycle}))


def decode_cycle(msg) -> dict:
    try:
        d = json.loads(msg.data)
    except (TypeError, ValueError) as exc:
        raise MessageError(f"cycle_report is not JSON: {exc}") from None
    if not isinstance(d, dict) or not set(CYCLE_FIELDS) <= set(d):
        raise MessageError("cycle_report lacks the cycle fields")
    return d


# --- commands -----------------------------------------------------------------------------

COMMAND_FIELDS_LABEL = "t_s,kind,a,b"


def encode_commands(B: MsgBackend, k_from: int, k_until: int, events: Iterable[Event],
                    k_spec: int | None = None, spec_events: Iterable[Event] = (),
                    guards: Iterable[Guard] = ()):
    rows = [(k * SAMPLE_DT_S, float(COMMAND_NAMES.index(ch)), float(v), 0.0)
            for k, ch, v in list(events) + list(spec_events)]
    rows += [(k * SAMPLE_DT_S, float(-1 - SENSOR_INDEX[s]), float(lo), float(hi))
             for k, s, lo, hi in guards]
    rows.sort(key=lambda r: (r[0], r[1] >= 0))   # by time; a boundary's guards first (stable)
    arr = np.array(rows, dtype=np.float64).reshape(len(rows), 4)
    k_spec = k_until if k_spec is None else k_spec
    return _matrix_msg(B, "row", arr, COMMAND_FIELDS_LABEL,
                       offset_data=(k_from * SAMPLE_DT_S, k_until * SAMPLE_DT_S,
                                    k_spec * SAMPLE_DT_S))


def encode_command_batch(B: MsgBackend, batch: CommandBatch):
    return encode_commands(B, batch.k_from, batch.k_until, batch.events, batch.k_spec,
                           batch.spec_events, batch.guards)


def decode_commands(msg) -> CommandBatch:
    """Validated commands; raises MessageError naming the first problem."""
    _, head, rows = _matrix_from(msg, "row", COMMAND_FIELDS_LABEL)
    if head.size != 3:
        raise MessageError("commands: data_offset must be 3 (t_from_s, t_until_s, t_spec_s), "
                           f"got {head.size}")
    if rows.shape[1] != 4:
        raise MessageError(f"commands: rows must have 4 fields, got {rows.shape[1]}")
    k_from = t_to_k(float(head[0]), "t_from_s")
    k_until = t_to_k(float(head[1]), "t_until_s")
    k_spec = t_to_k(float(head[2]), "t_spec_s")
    if k_until <= k_from:
        raise MessageError(f"commands: t_until_s {head[1]} is not after t_from_s {head[0]}")
    if k_spec < k_until:
        raise MessageError(f"commands: t_spec_s {head[2]} is before t_until_s {head[1]}")
    events, spec, guards = [], [], []
    last = k_from
    for i, (t, kind, a, b) in enumerate(rows):
        k = t_to_k(float(t), f"row {i} t_s")
        if not k_from <= k < k_spec:
            raise MessageError(f"row {i} at {t} s lies outside [{head[0]}, {head[2]})")
        if k < last:
            raise MessageError(f"row {i} at {t} s is out of order")
        last = k
        if not (math.isfinite(kind) and kind == int(kind)
                and -len(SENSOR_NAMES) <= kind < N_COMMANDS):
            raise MessageError(f"row {i}: kind {kind} is neither a command channel "
                               f"0..{N_COMMANDS - 1} nor a guard -1..-{len(SENSOR_NAMES)}")
        if kind < 0:
            if not k_until <= k:
                raise MessageError(f"row {i}: a guard at {t} s lies before t_until_s {head[1]}")
            if math.isnan(a) or math.isnan(b) or a > b:
                raise MessageError(f"row {i}: guard interval [{a}, {b}] is empty or NaN")
            guards.append((k, SENSOR_NAMES[-1 - int(kind)], float(a), float(b)))
            continue
        name = COMMAND_NAMES[int(kind)]
        check_event(name, float(a))
        (events if k < k_until else spec).append((k, name, float(a)))
    return CommandBatch(k_from, k_until, tuple(events),
                        k_spec if k_spec > k_until else None, tuple(spec), tuple(guards))


# --- sample hold --------------------------------------------------------------------------

SAMPLE_HOLD_LABEL = "field:" + ",".join(SAMPLE_HOLD_FIELDS)


def encode_sample_hold(B: MsgBackend, k_from: int, k_until: int, measured) -> Any:
    if measured is None:
        last = [math.nan] * (1 + len(SENSOR_NAMES))
    else:
        last = [(k_from - 1) * SAMPLE_DT_S] + [float(x) for x in measured]
    data = np.array([k_from * SAMPLE_DT_S, k_until * SAMPLE_DT_S] + last, dtype=np.float64)
    layout = B["std_msgs/msg/MultiArrayLayout"](
        dim=[_dim(B, SAMPLE_HOLD_LABEL, data.size, 1)], data_offset=0)
    return B[FLOAT64_MULTI_ARRAY](layout=layout, data=B.farray(data))


def decode_sample_hold(msg) -> Request:
    data = _as_array(msg.data)
    if data.size != len(SAMPLE_HOLD_FIELDS):
        raise MessageError(f"sample_hold: {data.size} values, expected {len(SAMPLE_HOLD_FIELDS)}")
    k_from = t_to_k(float(data[0]), "t_from_s")
    k_until = t_to_k(float(data[1]), "t_until_s")
    if k_until <= k_from:
        raise MessageError("sample_hold: t_until_s is not after t_from_s")
    meas = data[3:]
    measured = None if np.isnan(data[2]) else tuple(float(x) for x in meas)
    if measured is not None and not all(math.isfinite(x) for x in measured):
        raise MessageError("sample_hold: non-finite sensor value")
    return Request(k_from, k_until, measured)


# --- inputs from the robot ----------------------------------------------------------------

def decode_draw(msg) -> float:
    """The draw of a reservoir/draw message, kg/s (its value rules are the command rules,
    applied once, where the plant schedules it: lockstep.PlantLogic.push_draw)."""
    try:
        return float(msg.data)
    except (TypeError, ValueError):
        raise MessageError(f"reservoir/draw: {msg.data!r} is not a number") from None


def encode_float(B: MsgBackend, value: float):
    return B[FLOAT64](data=float(value))


def encode_string(B: MsgBackend, text: str):
    return B[STRING](data=text)


def encode_int(B: MsgBackend, value: int):
    return B[INT32](data=int(value))


# --- diagnostics --------------------------------------------------------------------------

DIAG_LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}
DIAG_LEVEL_NAMES = {v: k for k, v in DIAG_LEVELS.items()}


def _diag_level(level) -> int:
    if isinstance(level, str):
        if level.upper() not in DIAG_LEVELS:
            raise MessageError(f"diagnostics: unknown level {level!r} (OK, WARN, ERROR, STALE)")
        return DIAG_LEVELS[level.upper()]
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise MessageError(f"diagnostics: level {level!r} is not one byte")
        level = level[0]
    lv = int(level)
    if lv not in DIAG_LEVEL_NAMES:
        raise MessageError(f"diagnostics: level {level!r} is not 0..3")
    return lv


def encode_diagnostics(B: MsgBackend, statuses: Iterable[Mapping[str, Any]], stamp_ns: int = 0):
    """A diagnostic_msgs/DiagnosticArray of plain status dicts.

    Each status: {"name": str, "level": 0..3 or "OK"/"WARN"/"ERROR"/"STALE",
    "message": str, "hardware_id": str (optional, default ""), "values": {key: value}}
    (values are turned into strings; their order is kept). `stamp_ns`: header stamp (the
    node's clock), 0 if not given. The level is a `byte` field: bytes of one byte for rclpy,
    an int for rosbags."""
    out = []
    for st in statuses:
        lv = _diag_level(st.get("level", 0))
        values = [B["diagnostic_msgs/msg/KeyValue"](key=str(k), value=str(v))
                  for k, v in dict(st.get("values") or {}).items()]
        out.append(B["diagnostic_msgs/msg/DiagnosticStatus"](
            level=bytes([lv]) if B.name == "rclpy" else lv, name=str(st["name"]),
            message=str(st.get("message", "")), hardware_id=str(st.get("hardware_id", "")),
            values=values))
    ns = int(stamp_ns)
    header = B["std_msgs/msg/Header"](
        stamp=B["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000,
                                              nanosec=ns % 1_000_000_000), frame_id="")
    return B[DIAGNOSTIC_ARRAY](header=header, status=out)


def decode_diagnostics(msg) -> list[dict]:
    """The statuses of a DiagnosticArray as the dicts `encode_diagnostics` takes (level an
    int); MessageError on a level outside 0..3."""
    out = []
    for st in msg.status:
        out.append({"name": str(st.name), "level": _diag_level(st.level),
                    "message": str(st.message), "hardware_id": str(st.hardware_id),
                    "values": {str(kv.key): str(kv.value) for kv in st.values}})
    return out


# --- sample times of raw (serialised) messages ----------------------------------------------

# How the recorder finds the sample time of a message it writes without deserialising it:
# "matrix": a Float64MultiArray whose first sample time is data[data_offset] and whose
# dim[1].size is the number of samples (pressures, state); "head": a Float64MultiArray whose
# data[0] is a sample time (sample_hold, commands); "stamp": a message starting with a
# builtin_interfaces/Time (FluidPressure's header, Clock).
SAMPLE_TIME_LAYOUT = {"pressures": "matrix", "state": "matrix", "sample_hold": "head",
                      "commands": "head", "/clock": "stamp",
                      **{f"{s}/pressure": "stamp" for s in PRESSURE_SENSORS}}


def _cdr_reader(raw):
    """(buffer, little-endian?) of a CDR-serialised message; MessageError if too short."""
    mv = memoryview(raw).cast("B")
    if len(mv) < 8:
        raise MessageError(f"{len(mv)} bytes: too short for a CDR message")
    if mv[1] not in (0, 1):
        raise MessageError(f"unknown CDR encapsulation {bytes(mv[:2]).hex()}")
    return mv, mv[1] == 1


def peek_samples(layout: str, raw) -> tuple[int, int]:
    """(first sample index k, number of samples n) of a raw CDR message of the given
    SAMPLE_TIME_LAYOUT kind, read without deserialising it; MessageError if it is not one."""
    import struct
    mv, le = _cdr_reader(raw)
    e = "<" if le else ">"
    size = len(mv)
    pos = 4

    def take(fmt: str, align: int):
        nonlocal pos
        pos += (-(pos - 4)) % align
        n = struct.calcsize(fmt)
        if pos + n > size:
            raise MessageError("message ends early")
        v = struct.unpack_from(e + fmt, mv, pos)
        pos += n
        return v

    if layout == "stamp":
        sec, nsec = take("iI", 4)
        if nsec >= 1_000_000_000 or sec < 0:
            raise MessageError(f"stamp {sec}.{nsec:09d} is not a time")
        return (sec * 1_000_000_000 + nsec) // SAMPLE_NS, 1
    if layout not in ("matrix", "head"):
        raise MessageError(f"unknown sample-time layout {layout!r}")
    (ndim,) = take("I", 4)
    if ndim > 16:
        raise MessageError(f"{ndim} layout dimensions")
    sizes = []
    for _ in range(ndim):
        (ln,) = take("I", 4)
        if pos + ln > size:
            raise MessageError("message ends early")
        pos += ln
        sizes.append(take("II", 4)[0])
    (off,) = take("I", 4)
    (ndata,) = take("I", 4)
    first = off if layout == "matrix" else 0
    if first >= ndata:
        raise MessageError("no sample time in the data")
    pos += (-(pos - 4)) % 8
    if pos + 8 * ndata > size:
        raise MessageError("message ends early")
    (t,) = struct.unpack_from(e + "d", mv, pos + 8 * first)
    k = t_to_k(t, "sample time")
    n = sizes[1] if layout == "matrix" and len(sizes) == 2 else 1
    return k, max(int(n), 1)
