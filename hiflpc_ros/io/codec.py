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
    layout.data_offset = 5; data[0..5) = t_from_s, t_until_s, t_spec_s, token, controller;
    then n rows of four (t_s, kind, a, b) in time order; layout.dim[0] = ("row", n, 4 n),
    dim[1] = ("t_s,kind,a,b", 4, 4).
    token: the token of the sample_hold it answers; controller: the sending controller's id
      (both integers in [1, 2^48), exact in a float64). The plant takes an answer only if it
      carries the token of its outstanding request, spans exactly that request's
      [t_from_s, t_until_s), and comes from the controller it is paired with (the first to
      answer; another once that one has been silent for the plant's controller_timeout_s);
      it caps the look-ahead at its max_lookahead_s and refuses a message over
      max_commands_bytes before decoding it.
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
    data = [t_from_s, t_until_s, t_last_s, p_comb_pa, p_comp_pa, p_res_pa, p_buf_pa, token,
    controller, spark, air_inj, fuel_inj, exhaust, buf_valve, draw_kg_s]:
    the plant holds commands through t_from_s and asks for those in [t_from_s, t_until_s);
    then what the four sensors read at the last sample before t_from_s (t_last_s and the
    pressures are NaN before the first sample); the request's token (a fresh random integer
    in [1, 2^48) per span asked for; a repeated request keeps it); the id of the controller
    the plant takes commands from (0: none: the next to answer is taken); the command levels
    the plant holds at that last sample (its actuators' state, what a controller starting on
    a running plant starts from). layout.dim[0] = ("field:" + names, 15, 1).

reservoir/draw (std_msgs/Float64): the robot's air consumption, kg/s, in [0, 1].
fire (std_msgs/Int32) -> controller: n > 0 fire n cycles, 0 stop (the cycle under way
    completes), n < 0 fire until stopped.
plant_status (std_msgs/String): JSON, about once a second: mode, simulated time, realtime
    anchor and lag, refused-message counts.
/diagnostics (diagnostic_msgs/DiagnosticArray): once a second from the plant and from the
    controller (and the recorder), one DiagnosticStatus each, as diagnostic_updater lays it
    out: name "hiflpc_ros: <node>" (the namespace before the node: "hiflpc_ros: rig1/plant"),
    hardware_id "hiflpc_ros" (+ "/<namespace>"), level OK / WARN / ERROR, a one-line message
    and key-values (values as text; see `diagnostic_status`). Absolute: every node of every
    namespace publishes on the one /diagnostics, as rqt_robot_monitor and Foxglove expect.

Size limits (`MAX_BYTES`): the plant and the controller take their variable-size inputs
(commands, sample_hold) as serialized bytes and refuse one over its limit before decoding it.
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
from ..core.protocol import (ID_LIMIT, REFUSAL_KINDS, CommandBatch, Event, Guard,  # noqa: F401
                             MessageError, Request, check_event)
from .distro import ros_distro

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
)
# Not one of the rig's topics (TOPICS, what the recorder records by default): one topic for
# every node of every namespace, published for as long as the nodes live (a recorder's
# idle_timeout_s would never expire on it). `topics:=[..., /diagnostics]` records it.
DIAGNOSTICS = Topic("/diagnostics", DIAGNOSTIC_ARRAY, "every node", "control",
                    "health of plant, controller and recorder, 1 Hz, for rqt_robot_monitor "
                    "and Foxglove")
# Not one of the rig's topics either: a recorder's progress, published next to each `pressures`
# it records (`<ns>/recorded` for `<ns>/pressures`), so that a fast plant does not run more
# than `recorder_lead_s` ahead of what its recorders have written (lockstep.recorders).
RECORDED = Topic("recorded", FLOAT64_MULTI_ARRAY, "recorder", "control",
                 "a recorder's progress: [samples of `pressures` written, recorder id]; "
                 "-1 samples: it has stopped")
TOPIC = {t.name: t for t in TOPICS + (DIAGNOSTICS, RECORDED)}
MSGTYPES = sorted({t.msgtype for t in TOPIC.values()})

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
                      "p_res_pa", "p_buf_pa", "token", "controller") + COMMAND_NAMES

# Serialized size limits of the variable-size inputs, bytes. A commands message of a 1 s
# look-ahead (the plant's default cap) holds a few hundred rows of 32 bytes; sample_hold is
# 15 float64s. Anything far larger is not one of ours: refused before it is decoded.
MAX_BYTES = {"commands": 256 * 1024, "sample_hold": 4096}


def check_size(topic: str, nbytes: int, limit: int | None = None) -> None:
    """MessageError (kind 'too_large') if a serialized message is over its topic's limit."""
    limit = MAX_BYTES[topic] if limit is None else int(limit)
    if nbytes > limit:
        raise MessageError(f"{topic}: {nbytes} bytes, over the limit of {limit} bytes "
                           "(refused before decoding)", "too_large")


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


_TYPESTORES: dict[str, Any] = {}


def typestore(distro: str | None = None):
    """The rosbags typestore of a ROS 2 distribution (default: this environment's,
    `distro.ros_distro()`), cached. Every type hiflpc_ros uses has the same definition (and
    type hash) in Jazzy and Kilted, so a bag written with either is read with either."""
    distro = distro or ros_distro()
    if distro not in _TYPESTORES:
        from rosbags.typesys import Stores, get_typestore
        stores = {"jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED}
        if distro not in stores:
            raise ValueError(f"no rosbags typestore for ROS 2 {distro!r} (known: "
                             f"{', '.join(stores)})")
        _TYPESTORES[distro] = get_typestore(stores[distro])
    return _TYPESTORES[distro]


def rosbags_backend(distro: str | None = None) -> MsgBackend:
    """The rosbags typestore dataclasses (no ROS installation needed)."""
    ts = typestore(distro)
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

_PRESSURE_COLS = [SENSOR_INDEX[s] for s in PRESSURE_SENSORS]


def pressure_rows(t_s: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """(4, n) rows of the pressures message from sample times and the (n, 4) sensor block."""
    out = np.empty((1 + len(_PRESSURE_COLS), t_s.shape[0]))
    out[0] = t_s
    out[1:] = measured[:, _PRESSURE_COLS].T
    return out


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


_N_OUT, _N_CMD = len(OUTPUT_NAMES), len(COMMAND_NAMES)


def state_rows(t_s, true, commands, measured, flows) -> np.ndarray:
    """(len(STATE_CHANNELS), n) rows; flows is (len(FLOW_CHANNELS),) or (n, ...)."""
    n = true.shape[0]
    out = np.empty((len(STATE_CHANNELS), n))
    out[0] = t_s
    a = 1 + _N_OUT
    out[1:a] = true.T
    out[a:a + _N_CMD] = commands.T
    a += _N_CMD
    out[a] = measured[:, SENSOR_INDEX["buffer"]]
    fl = np.asarray(flows, dtype=np.float64)
    out[a + 1:] = fl[:, None] if fl.ndim == 1 else fl.T
    return out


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

def jsonable(v):
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def encode_cycle(B: MsgBackend, cycle: Mapping[str, Any]):
    fields = list(CYCLE_FIELDS) + [k for k in cycle if k not in CYCLE_FIELDS]
    return B[STRING](data=json.dumps({k: jsonable(cycle[k]) for k in fields if k in cycle}))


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
COMMANDS_HEADER = ("t_from_s", "t_until_s", "t_spec_s", "token", "controller")


def _id(x: float, what: str, zero_ok: bool) -> int:
    """A token or controller id from a float64 field: an integer in [1, 2^48) (0 if allowed)."""
    if not (math.isfinite(x) and x == int(x) and (0 if zero_ok else 1) <= x < ID_LIMIT):
        raise MessageError(f"{what} {x!r} is not an integer in [{0 if zero_ok else 1}, 2^48)")
    return int(x)


def encode_commands(B: MsgBackend, k_from: int, k_until: int, events: Iterable[Event],
                    k_spec: int | None = None, spec_events: Iterable[Event] = (),
                    guards: Iterable[Guard] = (), token: int = 0, controller: int = 0):
    rows = [(k * SAMPLE_DT_S, float(COMMAND_NAMES.index(ch)), float(v), 0.0)
            for k, ch, v in list(events) + list(spec_events)]
    rows += [(k * SAMPLE_DT_S, float(-1 - SENSOR_INDEX[s]), float(lo), float(hi))
             for k, s, lo, hi in guards]
    rows.sort(key=lambda r: (r[0], r[1] >= 0))   # by time; a boundary's guards first (stable)
    arr = np.array(rows, dtype=np.float64).reshape(len(rows), 4)
    k_spec = k_until if k_spec is None else k_spec
    return _matrix_msg(B, "row", arr, COMMAND_FIELDS_LABEL,
                       offset_data=(k_from * SAMPLE_DT_S, k_until * SAMPLE_DT_S,
                                    k_spec * SAMPLE_DT_S, float(token), float(controller)))


def encode_command_batch(B: MsgBackend, batch: CommandBatch):
    return encode_commands(B, batch.k_from, batch.k_until, batch.events, batch.k_spec,
                           batch.spec_events, batch.guards, batch.token, batch.controller)


def decode_commands(msg) -> CommandBatch:
    """Validated commands; raises MessageError naming the first problem."""
    _, head, rows = _matrix_from(msg, "row", COMMAND_FIELDS_LABEL)
    if head.size != len(COMMANDS_HEADER):
        raise MessageError(f"commands: data_offset must be {len(COMMANDS_HEADER)} "
                           f"({', '.join(COMMANDS_HEADER)}), got {head.size}"
                           + (" (a controller from before the token: update it)"
                              if head.size == 3 else ""))
    if rows.shape[1] != 4:
        raise MessageError(f"commands: rows must have 4 fields, got {rows.shape[1]}")
    k_from = t_to_k(float(head[0]), "t_from_s")
    k_until = t_to_k(float(head[1]), "t_until_s")
    k_spec = t_to_k(float(head[2]), "t_spec_s")
    token = _id(float(head[3]), "commands: token", zero_ok=False)
    controller = _id(float(head[4]), "commands: controller id", zero_ok=False)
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
                        k_spec if k_spec > k_until else None, tuple(spec), tuple(guards),
                        token, controller)


# --- sample hold --------------------------------------------------------------------------

SAMPLE_HOLD_LABEL = "field:" + ",".join(SAMPLE_HOLD_FIELDS)
_N_HOLD_HEAD = 3 + len(SENSOR_NAMES)           # t_from, t_until, t_last, the 4 sensors


def encode_sample_hold(B: MsgBackend, k_from: int, k_until: int, measured, token: int = 0,
                       controller: int = 0, levels=None) -> Any:
    """`levels`: the command levels held (COMMAND_NAMES order; None: the start-up levels,
    all 0)."""
    if measured is None:
        last = [math.nan] * (1 + len(SENSOR_NAMES))
    else:
        last = [(k_from - 1) * SAMPLE_DT_S] + [float(x) for x in measured]
    lv = [0.0] * N_COMMANDS if levels is None else [float(x) for x in levels]
    data = np.array([k_from * SAMPLE_DT_S, k_until * SAMPLE_DT_S] + last
                    + [float(token), float(controller)] + lv, dtype=np.float64)
    layout = B["std_msgs/msg/MultiArrayLayout"](
        dim=[_dim(B, SAMPLE_HOLD_LABEL, data.size, 1)], data_offset=0)
    return B[FLOAT64_MULTI_ARRAY](layout=layout, data=B.farray(data))


def decode_sample_hold(msg) -> Request:
    dims = list(msg.layout.dim)
    if len(dims) != 1 or str(dims[0].label) != SAMPLE_HOLD_LABEL:
        raise MessageError("sample_hold: layout is not (" + SAMPLE_HOLD_LABEL[:40] + "...)")
    data = _as_array(msg.data)
    if data.size != len(SAMPLE_HOLD_FIELDS) or int(dims[0].size) != data.size:
        raise MessageError(f"sample_hold: {data.size} values, expected {len(SAMPLE_HOLD_FIELDS)}")
    k_from = t_to_k(float(data[0]), "t_from_s")
    k_until = t_to_k(float(data[1]), "t_until_s")
    if k_until <= k_from:
        raise MessageError("sample_hold: t_until_s is not after t_from_s")
    meas = data[3:_N_HOLD_HEAD]
    measured = None if np.isnan(data[2]) else tuple(float(x) for x in meas)
    if measured is not None and not all(math.isfinite(x) for x in measured):
        raise MessageError("sample_hold: non-finite sensor value")
    token = _id(float(data[_N_HOLD_HEAD]), "sample_hold: token", zero_ok=True)
    controller = _id(float(data[_N_HOLD_HEAD + 1]), "sample_hold: controller id", zero_ok=True)
    levels = tuple(check_event(n, float(v))
                   for n, v in zip(COMMAND_NAMES, data[_N_HOLD_HEAD + 2:]))
    return Request(k_from, k_until, measured, token, controller, levels)


RECORDED_LABEL = "field:samples_written,recorder"


def recorded_topic(pressures_topic: str) -> str:
    """The `recorded` topic next to a (full) `pressures` topic name."""
    return pressures_topic[: -len("pressures")] + RECORDED.name


def encode_recorded(B: MsgBackend, samples: int, recorder: int) -> Any:
    """A recorder's progress: `samples` of `pressures` written (-1: it has stopped)."""
    data = np.array([float(samples), float(recorder)], dtype=np.float64)
    layout = B["std_msgs/msg/MultiArrayLayout"](dim=[_dim(B, RECORDED_LABEL, 2, 1)],
                                                data_offset=0)
    return B[FLOAT64_MULTI_ARRAY](layout=layout, data=B.farray(data))


def decode_recorded(msg) -> tuple[int, int]:
    """(samples written, -1 if the recorder has stopped; recorder id); MessageError."""
    dims = list(msg.layout.dim)
    data = _as_array(msg.data)
    if len(dims) != 1 or str(dims[0].label) != RECORDED_LABEL or data.size != 2:
        raise MessageError(f"recorded: layout is not ({RECORDED_LABEL}), 2 values")
    n = float(data[0])
    if not (math.isfinite(n) and n == int(n) and -1 <= n < 2 ** 53):
        raise MessageError(f"recorded: samples written {n!r} is not an integer >= -1")
    return int(n), _id(float(data[1]), "recorded: recorder id", zero_ok=False)


# --- diagnostics --------------------------------------------------------------------------

OK, WARN, ERROR, STALE = 0, 1, 2, 3      # diagnostic_msgs/DiagnosticStatus levels
LEVEL_NAMES = ("OK", "WARN", "ERROR", "STALE")


@dataclass(frozen=True)
class DiagnosticStatus:
    """One diagnostic_msgs/DiagnosticStatus, backend-free (`diagnostic_status` builds it)."""
    name: str
    level: int
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...] = ()

    def value(self, key: str) -> str | None:
        return dict(self.values).get(key)


def _text(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return "" if v is None else str(v)


def status_name(node: str, namespace: str = "/") -> tuple[str, str]:
    """(name, hardware_id) of a node's status: ("hiflpc_ros: plant", "hiflpc_ros") in the
    root namespace, ("hiflpc_ros: rig1/plant", "hiflpc_ros/rig1") in /rig1."""
    ns = namespace.strip("/")
    return (f"hiflpc_ros: {ns + '/' if ns else ''}{node}",
            "hiflpc_ros" + (f"/{ns}" if ns else ""))


def diagnostic_status(name: str, level: int, message: str,
                      values: Mapping[str, Any] | Iterable[tuple[str, Any]] = (),
                      hardware_id: str = "hiflpc_ros") -> DiagnosticStatus:
    """A status as rqt_robot_monitor and Foxglove's diagnostics panel read it: level OK (0),
    WARN (1), ERROR (2) or STALE (3); values in the given order, each turned to text (floats
    to 6 significant digits, booleans to true/false, None to '')."""
    if level not in (OK, WARN, ERROR, STALE):
        raise ValueError(f"diagnostic level {level!r} is not one of 0..3 (OK, WARN, ERROR, STALE)")
    items = values.items() if isinstance(values, Mapping) else values
    return DiagnosticStatus(str(name), int(level), str(message), str(hardware_id),
                            tuple((str(k), _text(v)) for k, v in items))


def encode_diagnostics(B: MsgBackend, stamp_ns: int, statuses: Iterable[DiagnosticStatus]):
    """diagnostic_msgs/DiagnosticArray of the statuses; header.stamp = stamp_ns (the node's
    clock), frame_id ''."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    header = B["std_msgs/msg/Header"](stamp=B["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                      frame_id="")
    S, KV = B["diagnostic_msgs/msg/DiagnosticStatus"], B["diagnostic_msgs/msg/KeyValue"]
    # `byte level`: bytes of length 1 in rclpy, an int in rosbags
    lvl = (lambda n: bytes([n])) if B.name == "rclpy" else int
    return B[DIAGNOSTIC_ARRAY](header=header, status=[
        S(level=lvl(s.level), name=s.name, message=s.message, hardware_id=s.hardware_id,
          values=[KV(key=k, value=v) for k, v in s.values]) for s in statuses])


def decode_diagnostics(msg) -> tuple[int, list[DiagnosticStatus]]:
    """(stamp ns, statuses) of a DiagnosticArray of either backend."""
    out = []
    for s in msg.status:
        lv = s.level
        lv = lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)
        out.append(DiagnosticStatus(str(s.name), lv, str(s.message), str(s.hardware_id),
                                    tuple((str(kv.key), str(kv.value)) for kv in s.values)))
    return stamp_to_ns(msg.header.stamp), out


# --- inputs from the robot ----------------------------------------------------------------

def decode_draw(msg) -> float:
    """The draw of a reservoir/draw message, kg/s (its value rules are the command rules,
    applied once, where the plant schedules it: lockstep.PlantLogic.push_draw)."""
    try:
        return float(msg.data)
    except (TypeError, ValueError):
        raise MessageError(f"reservoir/draw: {msg.data!r} is not a number") from None


class ObjectMessages:
    """The plant's output messages as message objects of a backend; `io.cdr.CdrMessages` has
    the same methods giving serialized bytes (what the plant node publishes). `lockstep.
    step_messages` takes either."""

    def __init__(self, B: MsgBackend):
        self.B = B

    def pressures(self, t_s, measured):
        return encode_pressures(self.B, t_s, measured)

    def state(self, rows):
        return encode_state(self.B, rows)

    def fluid_pressure(self, sensor: str, k: int, value: float, noise_pa: float):
        return encode_fluid_pressure(self.B, sensor, k, value, noise_pa)

    def clock(self, k: int):
        return encode_clock(self.B, k)

    def cycle(self, cycle: Mapping[str, Any]):
        return encode_cycle(self.B, cycle)


def encode_float(B: MsgBackend, value: float):
    return B[FLOAT64](data=float(value))


def encode_string(B: MsgBackend, text: str):
    return B[STRING](data=text)


def encode_int(B: MsgBackend, value: int):
    return B[INT32](data=int(value))


# --- diagnostics --------------------------------------------------------------------------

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
