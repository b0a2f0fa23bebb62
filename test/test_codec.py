"""Message encoding/decoding (hiflpc_ros.io.codec), built directly, without a ROS graph.

Both backends are exercised: the rclpy message classes the nodes publish and the rosbags
classes the bag writer uses; their CDR bytes must be identical.
"""
import array
import math

import numpy as np
import pytest

from hiflpc_ros.io import codec
from hiflpc_ros.core.channels import (COMMAND_NAMES, CYCLE_FIELDS, OUTPUT_NAMES, SAMPLE_DT_S,
                                      SENSOR_NAMES, SENSORS)
from hiflpc_ros.core.protocol import MessageError


@pytest.fixture(scope="module")
def rb():
    return codec.rosbags_backend()


@pytest.fixture(scope="module")
def rc():
    return codec.rclpy_backend()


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
    names = [t.name for t in codec.TOPICS]
    assert len(names) == len(set(names))
    for t in codec.TOPICS:
        assert t.msgtype.split("/")[0] in ("std_msgs", "sensor_msgs", "rosgraph_msgs",
                                            "diagnostic_msgs")
        assert t.name in ("/clock", "/diagnostics") or not t.name.startswith("/"), \
            "relative names (namespaces); /clock and /diagnostics are absolute, as in ROS"
    required = {"pressures": codec.FLOAT64_MULTI_ARRAY, "combustion/pressure": codec.FLUID_PRESSURE,
                "compression/pressure": codec.FLUID_PRESSURE,
                "reservoir/pressure": codec.FLUID_PRESSURE, "/clock": codec.CLOCK,
                "state": codec.FLOAT64_MULTI_ARRAY, "cycle_report": codec.STRING,
                "reservoir/draw": codec.FLOAT64, "commands": codec.FLOAT64_MULTI_ARRAY}
    for name, mt in required.items():
        assert codec.TOPIC[name].msgtype == mt


def test_pressures_layout_row_major(B):
    t_s, meas, _, _ = block()
    msg = codec.encode_pressures(B, t_s, meas)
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
    rows = codec.decode_pressures(msg)
    assert rows.shape == (100, 4)
    np.testing.assert_array_equal(rows[:, 0], t_s)


def test_state_names_every_channel(B):
    t_s, meas, true, cmds = block()
    flows = np.arange(len(codec.FLOW_CHANNELS), dtype=float)
    msg = codec.encode_state(B, codec.state_rows(t_s, true, cmds, meas, flows))
    names, rows = codec.decode_state(msg)
    assert names == codec.STATE_CHANNELS
    assert set(OUTPUT_NAMES) <= set(names) and set(COMMAND_NAMES) <= set(names)
    assert {n for n, _ in codec.STATE_DOC} == set(names)
    col = {n: i for i, n in enumerate(names)}
    np.testing.assert_array_equal(rows[:, col["t_s"]], t_s)
    np.testing.assert_array_equal(rows[:, col["v_comb_m3"]], true[:, OUTPUT_NAMES.index("v_comb_m3")])
    np.testing.assert_array_equal(rows[:, col["spark"]], cmds[:, 0])
    np.testing.assert_array_equal(rows[:, col["p_buf_measured_pa"]],
                                  meas[:, SENSOR_NAMES.index("buffer")])
    assert rows[0, col[codec.FLOW_CHANNELS[2]]] == 2.0


def test_fluid_pressure_and_clock_stamps_exact(B):
    k = 123456789
    msg = codec.encode_fluid_pressure(B, "reservoir", k, 5.4e5, 100.0)
    assert msg.header.frame_id == "reservoir"
    assert msg.fluid_pressure == 5.4e5 and msg.variance == 1e4
    assert codec.stamp_to_ns(msg.header.stamp) == k * 100000
    clk = codec.encode_clock(B, k)
    assert codec.stamp_to_ns(clk.clock) == k * 100000


def test_commands_round_trip_with_lookahead(B):
    ev = [(105, "fuel_inj", 1.0), (120, "air_inj", 1.0), (150, "spark", 1.0)]
    spec = [(230, "spark", 0.0), (250, "exhaust", 1.0)]
    guards = [(200, "buffer", 2e5, math.inf), (300, "reservoir", 4.5e5, math.inf)]
    msg = codec.encode_commands(B, 100, 200, ev, 400, spec, guards, token=2**48 - 1,
                                controller=12345)
    assert msg.layout.data_offset == 5
    assert [d.label for d in msg.layout.dim] == ["row", codec.COMMAND_FIELDS_LABEL]
    b = codec.decode_commands(msg)
    assert (b.k_from, b.k_until, b.k_spec) == (100, 200, 400)
    assert (b.token, b.controller) == (2**48 - 1, 12345)
    assert list(b.events) == ev and list(b.spec_events) == spec and list(b.guards) == guards
    plain = codec.decode_commands(codec.encode_commands(B, 0, 100, [], token=1, controller=2))
    assert plain.events == () and plain.k_spec is None


def _commands(rc, head, rows):
    """A commands message with arbitrary content (as a faulty publisher could send); a
    3-value head gets a valid token and controller id."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 4)
    head = tuple(head) + ((7.0, 9.0) if len(head) == 3 else ())
    return codec._matrix_msg(rc, "row", rows, codec.COMMAND_FIELDS_LABEL, offset_data=head)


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
    ((0.0, 0.01, 0.01, 0.0, 9.0), [], "token"),           # no token
    ((0.0, 0.01, 0.01, 7.5, 9.0), [], "token"),
    ((0.0, 0.01, 0.01, 2.0**48, 9.0), [], "token"),
    ((0.0, 0.01, 0.01, 7.0, 0.0), [], "controller"),      # no controller id
    ((0.0, 0.01, 0.01, 7.0, math.nan), [], "controller"),
    ((0.0, 0.01, 0.01, 7.0, 9.0, 1.0), [], "data_offset"),
])
def test_malformed_commands_refused(rc, head, rows, words):
    with pytest.raises(MessageError) as e:
        codec.decode_commands(_commands(rc, head, rows))
    assert words in str(e.value)


def test_commands_layout_errors(rc):
    msg = codec.encode_commands(rc, 0, 100, [(5, "spark", 1.0)])
    msg.layout.dim[0].size = 3          # says 3 rows, holds 1
    with pytest.raises(MessageError, match="layout"):
        codec.decode_commands(msg)
    msg = codec.encode_commands(rc, 0, 100, [])
    msg.layout.data_offset = 2
    with pytest.raises(MessageError):
        codec.decode_commands(msg)
    empty = rc[codec.FLOAT64_MULTI_ARRAY]()
    with pytest.raises(MessageError, match="dimensions"):
        codec.decode_commands(empty)


def test_sample_hold_round_trip(B):
    levels = (0.0, 0.0, 0.0, 1.0, 1.0, 2e-5)
    msg = codec.encode_sample_hold(B, 300, 400, (1.0, 2.0, 3.0, 4.0), 2**47 + 3, 99, levels)
    r = codec.decode_sample_hold(msg)
    assert (r.k_from, r.k_until) == (300, 400)
    assert r.sensor("reservoir") == 3.0 and r.sensor("buffer") == 4.0
    assert (r.token, r.controller, r.levels) == (2**47 + 3, 99, levels)
    assert r.level("exhaust") == 1.0 and r.level("spark") == 0.0
    first = codec.decode_sample_hold(codec.encode_sample_hold(B, 0, 100, None))
    assert first.measured is None and first.sensor("buffer") is None
    assert first.controller == 0 and first.levels == (0.0,) * len(COMMAND_NAMES)
    assert msg.layout.dim[0].label == codec.SAMPLE_HOLD_LABEL
    assert codec.SAMPLE_HOLD_FIELDS[7:9] == ("token", "controller")


def test_sample_hold_strict(rc):
    good = codec.encode_sample_hold(rc, 300, 400, (1.0, 2.0, 3.0, 4.0), 5, 6)
    short = rc[codec.FLOAT64_MULTI_ARRAY](layout=good.layout, data=good.data[:7])
    with pytest.raises(MessageError, match="values"):
        codec.decode_sample_hold(short)             # the layout before the token
    bad = codec.encode_sample_hold(rc, 300, 400, (1.0, 2.0, 3.0, 4.0), 5, 6,
                                   (0.5, 0, 0, 0, 0, 0))
    with pytest.raises(MessageError, match="0 or 1"):
        codec.decode_sample_hold(bad)
    bad = codec.encode_sample_hold(rc, 300, 400, (1.0, 2.0, 3.0, 4.0), -1, 6)
    with pytest.raises(MessageError, match="token"):
        codec.decode_sample_hold(bad)
    good.layout.dim[0].label = "field:t_from_s"
    with pytest.raises(MessageError, match="layout"):
        codec.decode_sample_hold(good)


def test_size_check_before_decoding():
    codec.check_size("commands", codec.MAX_BYTES["commands"])
    with pytest.raises(MessageError) as e:
        codec.check_size("commands", 10 * 2**20)
    assert e.value.kind == "too_large" and "10485760 bytes" in str(e.value)
    with pytest.raises(MessageError):
        codec.check_size("sample_hold", 5000, limit=4096)


def test_diagnostics_round_trip(B):
    name, hw = codec.status_name("plant", "/rig1")
    assert (name, hw) == ("hiflpc_ros: rig1/plant", "hiflpc_ros/rig1")
    assert codec.status_name("plant") == ("hiflpc_ros: plant", "hiflpc_ros")
    st = codec.diagnostic_status(name, codec.WARN, "a second controller is refused",
                                 {"lag_ms": 0.25, "in_charge": "00000000abcd", "paired": True,
                                  "refused.stale": 3, "none": None}, hw)
    msg = codec.encode_diagnostics(B, 12 * 10**9 + 5, [st])
    stamp, out = codec.decode_diagnostics(msg)
    assert stamp == 12 * 10**9 + 5 and out == [st]
    assert st.value("lag_ms") == "0.25" and st.value("paired") == "true"
    assert st.value("refused.stale") == "3" and st.value("none") == ""
    with pytest.raises(ValueError):
        codec.diagnostic_status(name, 7, "no such level")


@pytest.mark.parametrize("value,ok", [(0.0, True), (3e-5, True), (1.0, True), (math.nan, False),
                                      (-1e-6, False), (1.5, False), (math.inf, False)])
def test_draw(rc, value, ok):
    """A draw message decodes to its value; the plant applies the command rule to it once."""
    from hiflpc_ros.core.config import load_config
    from hiflpc_ros.core.protocol import CommandBatch
    from hiflpc_ros.lockstep import PlantLogic
    msg = codec.encode_float(rc, value)
    v = codec.decode_draw(msg)
    assert v == value or (math.isnan(v) and math.isnan(value))
    plant = PlantLogic(load_config())
    plant.accept(CommandBatch(0, 100, ()))
    if ok:
        assert plant.push_draw(v) == 100
    else:
        with pytest.raises(MessageError, match="draw_kg_s"):
            plant.push_draw(v)


def test_cycle_report_json(B):
    c = {k: float(i) for i, k in enumerate(CYCLE_FIELDS)}
    c.update(index=3, t_start_s=0.75, fuel_method="eq13", peak_comb_pa=-math.inf)
    d = codec.decode_cycle(codec.encode_cycle(B, c))
    assert list(d)[:len(CYCLE_FIELDS)] == list(CYCLE_FIELDS)
    assert d["index"] == 3 and d["fuel_method"] == "eq13" and d["peak_comb_pa"] is None
    with pytest.raises(MessageError):
        codec.decode_cycle(codec.encode_string(B, "{not json"))


def _plain(msg):
    """A message as nested python values (fields in order), for comparing two decoders."""
    if isinstance(msg, (bool, int, float, str)):
        return msg
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, array.array):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [_plain(x) for x in msg]
    fields = getattr(msg, "__dataclass_fields__", None) or getattr(msg, "__slots__", ())
    return {f.lstrip("_"): _plain(getattr(msg, f)) for f in fields if f != "__msgtype__"}


def test_rclpy_and_rosbags_serialise_alike(rb, rc):
    """The bag writer's messages (rosbags) are what the nodes publish (rclpy): same CDR length
    and, decoded by rosbags and by rclpy, the same content (CDR padding bytes may differ)."""
    from rclpy.serialization import deserialize_message, serialize_message
    ts = codec.typestore()
    t_s, meas, true, cmds = block()
    rows = codec.state_rows(t_s, true, cmds, meas, np.ones(len(codec.FLOW_CHANNELS)))
    cases = [
        (codec.FLOAT64_MULTI_ARRAY, lambda B: codec.encode_pressures(B, t_s, meas)),
        (codec.FLOAT64_MULTI_ARRAY, lambda B: codec.encode_state(B, rows)),
        (codec.FLOAT64_MULTI_ARRAY, lambda B: codec.encode_commands(
            B, 0, 100, [(5, "spark", 1.0)], 200, [(150, "exhaust", 1.0)],
            [(100, "buffer", 2e5, math.inf)], token=3, controller=4)),
        (codec.FLOAT64_MULTI_ARRAY, lambda B: codec.encode_sample_hold(
            B, 100, 200, (1., 2., 3., 4.), 5, 6, (0, 0, 0, 1, 0, 1e-5))),
        (codec.DIAGNOSTIC_ARRAY, lambda B: codec.encode_diagnostics(B, 10**9 + 7, [
            codec.diagnostic_status("hiflpc_ros: plant", codec.ERROR, "stalled",
                                    {"lag_ms": 12.5}),
            codec.diagnostic_status("hiflpc_ros: controller", codec.OK, "in charge")])),
        (codec.FLUID_PRESSURE, lambda B: codec.encode_fluid_pressure(B, "combustion", 77, 2e6, 0)),
        (codec.CLOCK, lambda B: codec.encode_clock(B, 35000)),
        (codec.STRING, lambda B: codec.encode_cycle(B, {k: 1.0 for k in CYCLE_FIELDS})),
    ]
    for msgtype, enc in cases:
        a = bytes(serialize_message(enc(rc)))
        b = bytes(ts.serialize_cdr(enc(rb), msgtype))
        assert len(a) == len(b)
        assert _plain(ts.deserialize_cdr(a, msgtype)) == _plain(ts.deserialize_cdr(b, msgtype))
        cls = rc[msgtype]
        assert deserialize_message(b, cls) == deserialize_message(a, cls)


def test_jazzy_and_kilted_types_are_the_same():
    """Every type on the topics has one definition and type hash in both distributions, so a
    bag (or a graph) of either is read by the other."""
    j, k = codec.typestore("jazzy"), codec.typestore("kilted")
    for t in codec.MSGTYPES:
        assert j.generate_msgdef(t, ros_version=2) == k.generate_msgdef(t, ros_version=2), t
        assert j.hash_rihs01(t) == k.hash_rihs01(t), t
    with pytest.raises(ValueError, match="humble"):
        codec.typestore("humble")
    # and a message serialized with one store's classes is read back by the other's
    t_s, meas, true, cmds = block(n=5)
    for a_, b_ in (("jazzy", "kilted"), ("kilted", "jazzy")):
        A, tb = codec.rosbags_backend(a_), codec.typestore(b_)
        msgs = [(codec.FLOAT64_MULTI_ARRAY, codec.encode_pressures(A, t_s, meas)),
                (codec.FLUID_PRESSURE, codec.encode_fluid_pressure(A, "reservoir", 9, 5e5, 3.0)),
                (codec.DIAGNOSTIC_ARRAY, codec.encode_diagnostics(A, 7, [
                    codec.diagnostic_status("hiflpc_ros: plant", codec.WARN, "m", {"k": 1})]))]
        for t, m in msgs:
            raw = codec.typestore(a_).serialize_cdr(m, t)
            assert _plain(tb.deserialize_cdr(raw, t)) == _plain(m), (a_, b_, t)


def test_distro_from_the_installed_wheels():
    from importlib import metadata
    from hiflpc_ros.io.distro import RCLPY_MAJOR, ros_distro
    major = int(metadata.version("ros-rclpy").split(".")[0])
    assert ros_distro() == RCLPY_MAJOR[major]


def test_cdr_bytes_are_the_messages(rb, rc):
    """The plant publishes io.cdr's bytes: each deserializes (rclpy and rosbags) to the
    message the codec builds, and is as long as rclpy's own serialization of it."""
    from rclpy.serialization import deserialize_message, serialize_message
    from hiflpc_ros.io.cdr import CdrMessages
    ts = codec.typestore()
    enc, obj_rc, obj_rb = CdrMessages(), codec.ObjectMessages(rc), codec.ObjectMessages(rb)
    t_s, meas, true, cmds = block(n=37)
    rows = codec.state_rows(t_s, true, cmds, meas, np.ones(len(codec.FLOW_CHANNELS)))
    cycle = {k: 1.5 for k in CYCLE_FIELDS} | {"fuel_method": "eq13", "peak_comb_pa": math.nan}
    cases = [(codec.FLOAT64_MULTI_ARRAY, "pressures", (t_s, meas)),
             (codec.FLOAT64_MULTI_ARRAY, "state", (rows,)),
             (codec.FLUID_PRESSURE, "fluid_pressure", ("compression", 12345, 3.2e5, 40.0)),
             (codec.CLOCK, "clock", (10**9 + 7,)),
             (codec.STRING, "cycle", (cycle,))]
    for msgtype, method, args in cases:
        raw = getattr(enc, method)(*args)
        assert isinstance(raw, bytes) and raw[:4] == b"\x00\x01\x00\x00"
        want = getattr(obj_rc, method)(*args)
        assert len(raw) == len(bytes(serialize_message(want))), method
        assert _plain(deserialize_message(raw, rc[msgtype])) == _plain(want), method
        assert _plain(ts.deserialize_cdr(raw, msgtype)) == _plain(getattr(obj_rb, method)(*args))
    assert enc.pressures(t_s, meas) == enc.pressures(t_s, meas)   # cached layouts reused
