"""Message encoding/decoding (hiflpc_ros.ros_io), built directly, without a ROS graph.

Both backends are exercised: the rclpy message classes the nodes publish and the rosbags
classes the bag writer uses; their CDR bytes must be identical.
"""
import math

import numpy as np
import pytest

from hiflpc_ros import ros_io
from hiflpc_ros.core.channels import (COMMAND_NAMES, CYCLE_FIELDS, OUTPUT_NAMES, SAMPLE_DT_S,
                                      SENSOR_NAMES, SENSORS)
from hiflpc_ros.ros_io import MessageError


@pytest.fixture(scope="module")
def rb():
    return ros_io.rosbags_backend()


@pytest.fixture(scope="module")
def rc():
    return ros_io.rclpy_backend()


@pytest.fixture(params=["rclpy", "rosbags"])
def B(request, rb, rc):
    return rc if request.param == "rclpy" else rb


def block(k0=1200, n=100, seed=1):
    rng = np.random.default_rng(seed)
    t_s = (k0 + np.arange(n)) * SAMPLE_DT_S
    measured = 1e5 + 1e6 * rng.random((n, len(SENSORS)))
    true = rng.random((n, len(OUTPUT_NAMES)))
    cmds = (rng.random((n, len(COMMAND_NAMES))) > 0.5).astype(float)
    return t_s, measured, true, cmds


def test_topics_defined_once_with_types_from_the_allowed_packages():
    names = [t.name for t in ros_io.TOPICS]
    assert len(names) == len(set(names))
    for t in ros_io.TOPICS:
        assert t.msgtype.split("/")[0] in ("std_msgs", "sensor_msgs", "rosgraph_msgs")
        assert t.name == "/clock" or not t.name.startswith("/"), "relative names (namespaces)"
    required = {"pressures": ros_io.FLOAT64_MULTI_ARRAY, "combustion/pressure": ros_io.FLUID_PRESSURE,
                "compression/pressure": ros_io.FLUID_PRESSURE,
                "reservoir/pressure": ros_io.FLUID_PRESSURE, "/clock": ros_io.CLOCK,
                "state": ros_io.FLOAT64_MULTI_ARRAY, "cycle_report": ros_io.STRING,
                "reservoir/draw": ros_io.FLOAT64, "commands": ros_io.FLOAT64_MULTI_ARRAY}
    for name, mt in required.items():
        assert ros_io.TOPIC[name].msgtype == mt


def test_pressures_layout_row_major(B):
    t_s, meas, _, _ = block()
    msg = ros_io.encode_pressures(B, t_s, meas)
    d0, d1 = msg.layout.dim
    assert (d0.label, d0.size, d0.stride) == ("channel", 4, 400)
    assert (d1.label, d1.size, d1.stride) == ("sample", 100, 100)
    assert msg.layout.data_offset == 0
    data = np.asarray(msg.data)
    si = {s: i for i, s in enumerate(SENSOR_NAMES)}
    np.testing.assert_array_equal(data[:100], t_s)
    np.testing.assert_array_equal(data[100:200], meas[:, si["combustion"]])
    np.testing.assert_array_equal(data[200:300], meas[:, si["compression"]])
    np.testing.assert_array_equal(data[300:400], meas[:, si["reservoir"]])
    rows = ros_io.decode_pressures(msg)
    assert rows.shape == (100, 4)
    np.testing.assert_array_equal(rows[:, 0], t_s)


def test_state_names_every_channel(B):
    t_s, meas, true, cmds = block()
    flows = np.arange(len(ros_io.FLOW_CHANNELS), dtype=float)
    msg = ros_io.encode_state(B, ros_io.state_rows(t_s, true, cmds, meas, flows))
    names, rows = ros_io.decode_state(msg)
    assert names == ros_io.STATE_CHANNELS
    assert set(OUTPUT_NAMES) <= set(names) and set(COMMAND_NAMES) <= set(names)
    assert {n for n, _ in ros_io.STATE_DOC} == set(names)
    col = {n: i for i, n in enumerate(names)}
    np.testing.assert_array_equal(rows[:, col["t_s"]], t_s)
    np.testing.assert_array_equal(rows[:, col["v_comb_m3"]], true[:, OUTPUT_NAMES.index("v_comb_m3")])
    np.testing.assert_array_equal(rows[:, col["spark"]], cmds[:, 0])
    np.testing.assert_array_equal(rows[:, col["p_buf_measured_pa"]],
                                  meas[:, SENSOR_NAMES.index("buffer")])
    assert rows[0, col[ros_io.FLOW_CHANNELS[2]]] == 2.0


def test_fluid_pressure_and_clock_stamps_exact(B):
    k = 123456789
    msg = ros_io.encode_fluid_pressure(B, "reservoir", k, 5.4e5, 100.0)
    assert msg.header.frame_id == "reservoir"
    assert msg.fluid_pressure == 5.4e5 and msg.variance == 1e4
    assert ros_io.stamp_to_ns(msg.header.stamp) == k * 100000
    clk = ros_io.encode_clock(B, k)
    assert ros_io.stamp_to_ns(clk.clock) == k * 100000


def test_commands_round_trip_with_lookahead(B):
    ev = [(105, "fuel_inj", 1.0), (120, "air_inj", 1.0), (150, "spark", 1.0)]
    spec = [(230, "spark", 0.0), (250, "exhaust", 1.0)]
    guards = [(200, "buffer", 2e5, math.inf), (300, "reservoir", 4.5e5, math.inf)]
    msg = ros_io.encode_commands(B, 100, 200, ev, 400, spec, guards)
    assert msg.layout.data_offset == 3
    assert [d.label for d in msg.layout.dim] == ["row", ros_io.COMMAND_FIELDS_LABEL]
    b = ros_io.decode_commands(msg)
    assert (b.k_from, b.k_until, b.k_spec) == (100, 200, 400)
    assert list(b.events) == ev and list(b.spec_events) == spec and list(b.guards) == guards
    plain = ros_io.decode_commands(ros_io.encode_commands(B, 0, 100, []))
    assert plain.events == () and plain.k_spec is None


def _commands(rc, head, rows):
    """A commands message with arbitrary content (as a faulty publisher could send)."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 4)
    return ros_io._matrix_msg(rc, "row", rows, ros_io.COMMAND_FIELDS_LABEL, offset_data=head)


@pytest.mark.parametrize("head,rows,words", [
    ((0.0, 0.01, 0.01), [(0.005, 0, 1.0, 0), (0.002, 1, 1.0, 0)], "out of order"),
    ((0.0, 0.01, 0.01), [(0.005, 9, 1.0, 0)], "kind"),
    ((0.0, 0.01, 0.01), [(0.005, 0, 0.5, 0)], "0 or 1"),
    ((0.0, 0.01, 0.01), [(0.005, 5, -1.0, 0)], "[0, 1]"),
    ((0.0, 0.01, 0.01), [(0.005, 0, math.nan, 0)], "not finite"),
    ((0.0, 0.01, 0.01), [(math.nan, 0, 1.0, 0)], "not finite"),
    ((0.0, 0.01, 0.01), [(0.02, 0, 1.0, 0)], "outside"),
    ((0.0, 0.01, 0.01), [(0.00015, 0, 1.0, 0)], "sample time"),
    ((0.01, 0.0, 0.0), [], "not after"),
    ((0.0, 0.01, 0.02), [(0.005, -4, 1.0, 2.0)], "guard"),
    ((0.0, 0.01, 0.02), [(0.01, -4, 3.0, 2.0)], "empty"),
])
def test_malformed_commands_refused(rc, head, rows, words):
    with pytest.raises(MessageError) as e:
        ros_io.decode_commands(_commands(rc, head, rows))
    assert words in str(e.value)


def test_commands_layout_errors(rc):
    msg = ros_io.encode_commands(rc, 0, 100, [(5, "spark", 1.0)])
    msg.layout.dim[0].size = 3          # says 3 rows, holds 1
    with pytest.raises(MessageError, match="layout"):
        ros_io.decode_commands(msg)
    msg = ros_io.encode_commands(rc, 0, 100, [])
    msg.layout.data_offset = 2
    with pytest.raises(MessageError):
        ros_io.decode_commands(msg)
    empty = rc[ros_io.FLOAT64_MULTI_ARRAY]()
    with pytest.raises(MessageError, match="dimensions"):
        ros_io.decode_commands(empty)


def test_sample_hold_round_trip(B):
    msg = ros_io.encode_sample_hold(B, 300, 400, (1.0, 2.0, 3.0, 4.0))
    r = ros_io.decode_sample_hold(msg)
    assert (r.k_from, r.k_until) == (300, 400)
    assert r.sensor("reservoir") == 3.0 and r.sensor("buffer") == 4.0
    first = ros_io.decode_sample_hold(ros_io.encode_sample_hold(B, 0, 100, None))
    assert first.measured is None and first.sensor("buffer") is None
    assert msg.layout.dim[0].label == ros_io.SAMPLE_HOLD_LABEL


@pytest.mark.parametrize("value,ok", [(0.0, True), (3e-5, True), (1.0, True), (math.nan, False),
                                      (-1e-6, False), (1.5, False), (math.inf, False)])
def test_draw(rc, value, ok):
    msg = ros_io.encode_float(rc, value)
    if ok:
        assert ros_io.decode_draw(msg) == value
    else:
        with pytest.raises(MessageError):
            ros_io.decode_draw(msg)


def test_cycle_report_json(B):
    c = {k: float(i) for i, k in enumerate(CYCLE_FIELDS)}
    c.update(index=3, t_start_s=0.75, fuel_method="eq13", peak_comb_pa=-math.inf)
    d = ros_io.decode_cycle(ros_io.encode_cycle(B, c))
    assert list(d)[:len(CYCLE_FIELDS)] == list(CYCLE_FIELDS)
    assert d["index"] == 3 and d["fuel_method"] == "eq13" and d["peak_comb_pa"] is None
    with pytest.raises(MessageError):
        ros_io.decode_cycle(ros_io.encode_string(B, "{not json"))


def _plain(msg):
    """A message as nested python values (fields in order), for comparing two decoders."""
    if isinstance(msg, (bool, int, float, str)):
        return msg
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [_plain(x) for x in msg]
    fields = getattr(msg, "__dataclass_fields__", None) or getattr(msg, "__slots__", ())
    return {f.lstrip("_"): _plain(getattr(msg, f)) for f in fields if f != "__msgtype__"}


def test_rclpy_and_rosbags_serialise_alike(rb, rc):
    """The bag writer's messages (rosbags) are what the nodes publish (rclpy): same CDR length
    and, decoded by rosbags and by rclpy, the same content (CDR padding bytes may differ)."""
    from rclpy.serialization import deserialize_message, serialize_message
    ts = ros_io.typestore()
    t_s, meas, true, cmds = block()
    rows = ros_io.state_rows(t_s, true, cmds, meas, np.ones(len(ros_io.FLOW_CHANNELS)))
    cases = [
        (ros_io.FLOAT64_MULTI_ARRAY, lambda B: ros_io.encode_pressures(B, t_s, meas)),
        (ros_io.FLOAT64_MULTI_ARRAY, lambda B: ros_io.encode_state(B, rows)),
        (ros_io.FLOAT64_MULTI_ARRAY, lambda B: ros_io.encode_commands(
            B, 0, 100, [(5, "spark", 1.0)], 200, [(150, "exhaust", 1.0)],
            [(100, "buffer", 2e5, math.inf)])),
        (ros_io.FLOAT64_MULTI_ARRAY, lambda B: ros_io.encode_sample_hold(B, 100, 200, (1., 2., 3., 4.))),
        (ros_io.FLUID_PRESSURE, lambda B: ros_io.encode_fluid_pressure(B, "combustion", 77, 2e6, 0)),
        (ros_io.CLOCK, lambda B: ros_io.encode_clock(B, 35000)),
        (ros_io.STRING, lambda B: ros_io.encode_cycle(B, {k: 1.0 for k in CYCLE_FIELDS})),
    ]
    for msgtype, enc in cases:
        a = bytes(serialize_message(enc(rc)))
        b = bytes(ts.serialize_cdr(enc(rb), msgtype))
        assert len(a) == len(b)
        assert _plain(ts.deserialize_cdr(a, msgtype)) == _plain(ts.deserialize_cdr(b, msgtype))
        cls = rc[msgtype]
        assert deserialize_message(b, cls) == deserialize_message(a, cls)


def test_ros_io_imports_no_rclpy():
    import subprocess
    import sys
    code = ("import sys, hiflpc_ros.ros_io, hiflpc_ros.lockstep, hiflpc_ros.bag\n"
            "import hiflpc_ros.commands.export, hiflpc_ros.commands.simulate\n"
            "assert 'rclpy' not in sys.modules, 'rclpy imported'\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
