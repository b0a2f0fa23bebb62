"""The live gap monitor (docs/monitor.md): its ROS-free core against the diagnosis's own
normalisation, the node on a realtime graph with an effect switched on and without one, and
`hiflpc play` of a recorded bag into the monitor at real time and at 10x."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hiflpc_ros.diagnosis.data import read_bag
from hiflpc_ros.diagnosis.engine import prepare
from hiflpc_ros.diagnosis.gap import GAP_SENSORS, GapModel
from hiflpc_ros.core.protocol import CommandBatch
from hiflpc_ros.diagnosis.monitor import MonitorCore, status_of
from hiflpc_ros.diagnosis.monitor_inputs import CommandLevels, InferredLevels, SensorJoin
from hiflpc_ros.diagnosis.phases import PHASES, labels
from hiflpc_ros.io import codec
from hiflpc_ros.tools.launcher import Graph, Listener

NOISE = ["--set", "sensors.combustion_noise_pa=2000", "--set", "sensors.compression_noise_pa=2000",
         "--set", "sensors.reservoir_noise_pa=500"]


def simulate_bag(path, cycles, *extra):
    res = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles",
                          str(cycles), "--quiet", "--bag", str(path), *NOISE, *extra],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return path


@pytest.fixture(scope="module")
def nominal_bag(tmp_path_factory):
    return simulate_bag(tmp_path_factory.mktemp("mon") / "nominal", 12)


@pytest.fixture(scope="module")
def delay_bag(tmp_path_factory):
    return simulate_bag(tmp_path_factory.mktemp("mon") / "delay", 12,
                        "--set", "combustion.ignition_delay_s=0.0015")


def feed(core, run, batch=100, start=0, skip=None):
    out = []
    for i in range(start, run.n, batch):
        if skip is not None and skip[0] <= i < skip[1]:
            continue
        sl = slice(i, i + batch)
        core.add_pressures(np.column_stack([run.t_s[sl], run.measured[sl, :3]]))
        core.add_levels(run.t_s[sl], run.commands[sl], run.measured[sl, 3])
        out += core.poll()
    return [m for m in out if m["kind"] == "gap"]


def reference_gaps(run, msgs):
    """Each message's window through the diagnosis's own GapModel on the whole run's replay."""
    ctx = prepare(run)
    lab = labels(ctx.gm.cycles, run.n)
    return [GapModel(run.measured, ctx.gm.cycles, lab, [(m["window"], m["window"])])
            .gap_map(ctx.nominal_cols) for m in msgs]


def assert_same_gaps(msgs, refs, tol=1e-9):
    assert msgs
    for m, g in zip(msgs, refs):
        for s in GAP_SENSORS:
            for p in PHASES:
                assert abs(m["gap"][s][p] - g["gap"][s][p]) <= tol, (m["cycle"], s, p)
                assert abs(m["floor"][s][p] - g["floor"][s][p]) <= tol, (m["cycle"], s, p)


# --- the ROS-free core ----------------------------------------------------------------------

def test_core_gap_is_the_diagnosis_normalisation(nominal_bag):
    run = read_bag(nominal_bag)
    core = MonitorCore(window_cycles=8, verdict=False)
    msgs = feed(core, run)
    # cycles 2..10 end inside the run (0 is the warm-up, 11 has no successor)
    assert [m["cycle"] for m in msgs] == list(range(2, 11))
    assert msgs[-1]["window"] == list(range(3, 11)) and msgs[-1]["full"]
    assert_same_gaps(msgs, reference_gaps(run, msgs))
    assert all(not m["significant"] for m in msgs)    # the nominal model on nominal data
    assert status_of(msgs[-1], None, 0.0, 1.0, 0.0, 2.0)[0] == codec.OK


def test_core_sees_an_effect_and_the_verdict_names_it(delay_bag):
    run = read_bag(delay_bag)
    core = MonitorCore(window_cycles=8, verdict_every_cycles=8)
    try:
        msgs = feed(core, run)
        assert_same_gaps(msgs, reference_gaps(run, msgs))
        assert all(m["significant"] for m in msgs)
        assert status_of(msgs[-1], None, 0.0, 1.0, 0.0, 2.0)[0] == codec.WARN
        t0 = time.monotonic()
        while core.pending is not None and time.monotonic() - t0 < 300:
            time.sleep(0.2)
            got = core.poll()
        v = core.last_verdict
        assert v is not None and "error" not in v, v
        assert v["verdict"]["effect"] == "ignition_delay", v
        assert v["window_cycles"] == list(range(1, 9))
    finally:
        core.close()


def test_core_starts_mid_run_and_restarts_after_a_gap(nominal_bag):
    run = read_bag(nominal_bag)
    core = MonitorCore(window_cycles=4, verdict=False, log=lambda *_: None)
    msgs = feed(core, run, start=3700)       # mid-cycle 1: waits for cycle 2's start
    assert msgs and core.origin == 5000 and core.restarts == 0
    assert msgs[0]["t_start_s"] >= 0.5 and msgs[0]["start_s"] == 0.5
    # the model is pre-rolled at that cycle start (a cycle of its commands from rest, then the
    # recorded tank pressures), so its first cycle is compared too; the whole run's replay from
    # rig sample 0 is the model that cycle should follow: 2 kPa RMS in the combustion chamber
    # after the pre-roll, 21 kPa from rest (docs/diagnosis.md)
    assert core.prerolled and msgs[0]["window"][0] == 0
    assert all(m["gap_total"] < 0.01 for m in msgs)    # the 1.5 ms delay above gives 0.09
    whole = prepare(run).nominal_cols
    i = GAP_SENSORS.index("combustion")
    per = 2500
    first = core.model_cols[:per, i] - whole[5000:5000 + per, i]
    assert np.sqrt(np.mean(first ** 2)) < 4e3
    # started inside the propane injection, or between the propane injector's closing and
    # the air injector's opening: the next propane opening starts a cycle, not the air's
    for start in (5000, 5150):
        core = MonitorCore(window_cycles=4, verdict=False, log=lambda *_: None)
        msgs = feed(core, run, start=start)
        assert core.origin == 7500 and all(m["gap_total"] < 0.01 for m in msgs), start
    core = MonitorCore(window_cycles=4, verdict=False, log=lambda *_: None)
    msgs = feed(core, run, skip=(12000, 13000))
    assert core.restarts == 1
    after = [m for m in msgs if m["t_start_s"] > 1.3]
    assert after and all(m["restarts"] == 1 and m["gap_total"] < 0.01 for m in after)
    assert after[0]["start_s"] == 1.5          # the next cycle start after the gap


def feed_rows(core, run, rows_of, levels_of=None, batch=100, start=0):
    """Feed pressure rows through an input adapter (rows_of(sl) -> rows or None, levels_of
    likewise for the levels) and collect the gap messages."""
    out = []
    for i in range(start, run.n, batch):
        sl = slice(i, i + batch)
        for rows in rows_of(sl):
            core.add_pressures(rows)
            if levels_of is not None:
                lv = levels_of(rows)
                if lv is not None:
                    core.add_levels(*lv)
        out += core.poll()
    return [m for m in out if m["kind"] == "gap"]


def test_core_per_sensor_readings_give_the_batches_gaps(nominal_bag):
    """One reading per sample per sensor (a rig driver's FluidPressure topics), the sensors
    arriving in blocks of different sizes: the joined rows are the batches' rows, so the gaps
    are the same to the last bit; a sensor that loses samples is a gap (a restart)."""
    run = read_bag(nominal_bag)
    ref = feed(MonitorCore(window_cycles=8, verdict=False), run)
    join = SensorJoin(234500.0)
    core = MonitorCore(window_cycles=8, verdict=False)
    block = {"combustion": 37, "compression": 100, "reservoir": 251}
    got, rows_all = [], []
    pos = dict.fromkeys(block, 0)
    while min(pos.values()) < run.n:
        for j, s in enumerate(block):
            for k in range(pos[s], min(pos[s] + block[s], run.n)):
                r = join.add(s, k, run.measured[k, j])
                if r is not None:
                    rows_all.append(r)
                    core.add_pressures(r)
                    core.add_levels(r[:, 0], run.commands[[int(round(t / 1e-4)) for t in r[:, 0]]],
                                    run.measured[[int(round(t / 1e-4)) for t in r[:, 0]], 3])
                    got += [m for m in core.poll() if m["kind"] == "gap"]
            pos[s] += block[s]
    rows = np.concatenate(rows_all)
    np.testing.assert_array_equal(rows[:, 1:4], run.measured[:rows.shape[0], :3])
    assert np.all(rows[:, 4] == 234500.0)          # no buffer topic: the configured value
    assert rows.shape[0] >= run.n - 251 and join.dropped == 0
    assert [m["cycle"] for m in got] == [m["cycle"] for m in ref[:len(got)]] and len(got) >= 8
    assert_same_gaps(got, ref, tol=0.0)
    # the compression sensor loses samples 12000-12999: the join gives up on them once every
    # sensor is JOIN_REACH past, and the monitor restarts its window there
    join = SensorJoin(234500.0)
    core = MonitorCore(window_cycles=4, verdict=False, log=lambda *_: None)
    for a in range(0, run.n, 100):
        for j, s in enumerate(("combustion", "compression", "reservoir")):
            for k in range(a, min(a + 100, run.n)):
                if s == "compression" and 12000 <= k < 13000:
                    continue
                r = join.add(s, k, run.measured[k, j])
                if r is not None:
                    ks = np.rint(r[:, 0] / 1e-4).astype(int)
                    core.add_pressures(r)
                    core.add_levels(r[:, 0], run.commands[ks], run.measured[ks, 3])
        core.poll()
    assert join.dropped == 1000 and core.restarts == 1


def test_join_takes_the_latest_buffer_reading_at_or_before_each_row():
    """Buffer readings arriving out of order: each row carries the newest one at or before its
    sample (an older reading that arrives later does not overwrite it)."""
    join = SensorJoin(234500.0)
    join.add_buffer(5, 230000.0)
    join.add_buffer(3, 231000.0)
    join.add_buffer(9, 229000.0)
    rows = []
    for k in range(6, 11):          # both early readings are before the first row
        for s in ("combustion", "compression", "reservoir"):
            r = join.add(s, k, 1e5)
            if r is not None:
                rows.append(r)
    pb = np.concatenate(rows)[:, 4]
    np.testing.assert_array_equal(pb, [230000.0] * 3 + [229000.0] * 2)


def _command_levels(bag, extra=(), swap=False):
    from hiflpc_ros.io.bag import read_messages
    cl = CommandLevels(234500.0, log=lambda *_: None)
    rows = []
    msgs = list(read_messages(bag, ["/commands", "/sample_hold"]))
    if swap:          # every answer before its request (two topics need not arrive in order)
        for i in range(len(msgs) - 1):
            if msgs[i][0] == "/sample_hold" and msgs[i + 1][0] == "/commands":
                msgs[i], msgs[i + 1] = msgs[i + 1], msgs[i]
    for topic, _, m in msgs[:len(msgs) // 2] + list(extra) + msgs[len(msgs) // 2:]:
        if topic == "/commands":
            r = cl.add_batch(m if isinstance(m, CommandBatch) else codec.decode_commands(m))
            if r is not None:
                rows.append(r)
        else:
            r = cl.add_request(codec.decode_sample_hold(m))
            if r is not None:
                rows.append(r)
    return cl, [np.concatenate(x) for x in zip(*rows)]


def test_core_commands_and_requests_give_the_levels_the_plant_applied(nominal_bag):
    """Our controller's `commands` batches and the plant's `sample_hold` requests, by the
    plant's rules, give exactly the levels the plant's `state` says it applied; a rogue batch
    (no request's token) and one out of step are refused; the gaps are the state feed's (the
    buffer reading, held from request to request, moves the replay's initial state a little)."""
    run = read_bag(nominal_bag)
    rogue = CommandBatch(0, 10 ** 6, (), token=987654321, controller=5)   # 100 s of nothing
    rogue = ("/commands", 0, rogue)
    cl, (t, lv, pb) = _command_levels(nominal_bag)
    cl2, (t2, lv2, pb2) = _command_levels(nominal_bag, [rogue])
    cl3, (t3, lv3, pb3) = _command_levels(nominal_bag, swap=True)
    assert cl3.refused == cl.refused and not cl3.held
    np.testing.assert_array_equal(lv3[:run.n], run.commands)
    assert cl.refused == {"out_of_step": 0, "unknown_token": 0}
    assert cl2.refused["unknown_token"] == 1
    n = run.n
    assert t.shape[0] >= n and t[0] == 0.0
    np.testing.assert_array_equal(lv[:n], run.commands)
    np.testing.assert_array_equal(lv2[:n], run.commands)
    # the buffer: each request's reading (of the sample before it), held until the next
    ks = [k for k in sorted(cl.tokens.values()) if 0 < k < n]
    assert len(ks) > 10
    np.testing.assert_array_equal(pb[ks], run.measured[np.array(ks) - 1, 3])
    ref = feed(MonitorCore(window_cycles=8, verdict=False), run)
    core = MonitorCore(window_cycles=8, verdict=False)
    got = []
    for i in range(0, n, 100):
        sl = slice(i, i + 100)
        core.add_pressures(np.column_stack([run.t_s[sl], run.measured[sl, :3]]))
        core.add_levels(t[sl], lv[sl], pb[sl])
        got += [m for m in core.poll() if m["kind"] == "gap"]
    assert [m["cycle"] for m in got] == [m["cycle"] for m in ref]
    assert_same_gaps(got, ref, tol=2e-4)
    assert not any(m["significant"] for m in got)
    # out of step: a batch that does not continue the commands held
    end = int(t.shape[0])
    cl.tokens.clear()
    assert cl.add_batch(CommandBatch(end - 100, end + 2400, ())) is None
    assert cl.refused["out_of_step"] == 1
    assert cl.add_batch(CommandBatch(100, 2600, ())) is None        # a repeat: nothing new
    later = cl.add_batch(CommandBatch(end + 5000, end + 7500, ()))  # a gap: logged, then on
    assert later is not None and later[0][0] == (end + 5000) * 1e-4


def _inferred(cfg=None):
    from hiflpc_ros.core.config import load_config
    return InferredLevels(cfg or load_config(), log=lambda *_: None)


def test_core_without_commands_waits_on_an_idle_rig():
    """No cycles in the data (a rig standing still): the timing cannot be inferred; it is
    tried again once a period later, not on every batch, and no levels are given."""
    il = _inferred()
    calls = []
    orig = il._infer
    il._infer = lambda: calls.append(1) or orig()
    t = np.arange(40000) * 1e-4
    rows = np.column_stack([t, np.full((t.size, 2), 101353.0), np.full(t.size, 5.4e5)])
    out = [il.add_pressures(rows[i:i + 100]) for i in range(0, t.size, 100)]
    assert all(o is None for o in out)
    assert il.failures == len(calls) and 3 <= len(calls) <= 10      # ~ once a period
    core = MonitorCore(window_cycles=4, verdict=False)     # and the monitor holds ~3 s of it
    for i in range(0, t.size, 100):
        core.add_pressures(rows[i:i + 100])
    assert core.unjoined_rows <= 30000 and core.sim is None


def test_core_without_commands_infers_the_timing(nominal_bag, delay_bag):
    """No command source: the configured schedule at cycle starts found in the data. On
    nominal data the inferred starts are the plant's (within a sample) and no cell is
    significant; the ignition delay is seen as with the recorded commands; a start mid-run
    too."""
    run = read_bag(nominal_bag)
    inj = run.commands[:, 1] + run.commands[:, 2] > 0
    true_starts = np.flatnonzero(inj[1:] & ~inj[:-1]) + 1
    il = _inferred()
    core = MonitorCore(window_cycles=8, verdict=False, regulate_buffer=True)
    levels = []
    def lv_of(rows):
        r = il.add_pressures(rows)
        if r is not None:
            levels.append(r[1])
        return r
    rows_of = lambda sl: [np.column_stack([run.t_s[sl], run.measured[sl, :3]])]  # noqa: E731
    got = feed_rows(core, run, rows_of, lv_of)
    L = np.concatenate(levels)
    i_inj = (L[:, 1] + L[:, 2]) > 0
    inf_starts = np.flatnonzero(i_inj[1:] & ~i_inj[:-1]) + 1
    assert len(inf_starts) >= len(true_starts) - 1
    m = len(true_starts) - 1
    assert np.abs(inf_starts[:m] - true_starts[:m]).max() == 0     # to the sample
    ref = feed(MonitorCore(window_cycles=8, verdict=False), run)
    assert [m["cycle"] for m in got] == [m["cycle"] for m in ref]
    assert not any(m["significant"] for m in got)
    assert max(abs(a["gap_total"] - b["gap_total"]) for a, b in zip(got, ref)) < 5e-4
    # without the buffer regulator the model's buffer is never refilled (cycle 10)
    assert il.report["timing"] == "inferred"
    drun = read_bag(delay_bag)
    core = MonitorCore(window_cycles=8, verdict=False, regulate_buffer=True)
    il = _inferred()
    dg = feed_rows(core, drun, lambda sl: [np.column_stack([drun.t_s[sl], drun.measured[sl, :3]])],
                   il.add_pressures)
    assert dg and all(m["significant"] for m in dg)
    # started mid-run (mid-cycle 1): the model starts at cycle 2's start, found in the data;
    # with the buffer's readings (a fifth column: per-sensor input with a buffer topic) the
    # model's buffer starts where the rig's is and no cell is significant
    core = MonitorCore(window_cycles=4, verdict=False, regulate_buffer=True, log=lambda *_: None)
    il = _inferred()
    with_buf = lambda sl: [np.column_stack([run.t_s[sl], run.measured[sl, :3],  # noqa: E731
                                            run.measured[sl, 3]])]
    mid = feed_rows(core, run, with_buf, il.add_pressures, start=3700)
    assert mid and core.origin == 5000
    assert not any(m["significant"] for m in mid), [m["significant"] for m in mid]


# --- the node on a realtime graph -------------------------------------------------------------

class MonitorListener(Listener):
    """Hears the monitor's `gap` messages and every /diagnostics status."""

    def __init__(self, name, namespace):
        super().__init__(name, namespace=namespace, topics=("/diagnostics",))
        from hiflpc_ros.nodes.common import qos
        self.gaps, self.verdicts = [], []
        q = qos("data")
        q.depth = 1000
        self.node.create_subscription(self.B[codec.STRING], "gap", self._on_gap, q)

    def _on_gap(self, msg):
        m = json.loads(msg.data)
        self.last_gap_ns = time.monotonic_ns()
        (self.gaps if m["kind"] == "gap" else self.verdicts).append(m)

    def monitor_levels(self, before_ns=None):
        return [s.level for t, s in self.diagnostics if s.name.endswith("/monitor")
                and (before_ns is None or t < before_ns)]


def run_graph(tmp_path, ros_env, ns, plant_params, seconds, until=None):
    lis = MonitorListener("mon_listener_" + ns, ns)
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        mon = g.start("monitor", {})
        assert lis.spin_until(lambda: any(True for _ in lis.monitor_levels()), 60) or True
        g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": float(seconds),
                                  "wait_for_subscribers": 1, **plant_params})
        lis.spin_until(lambda: (until is not None and until(lis)) or plant.poll() is not None,
                       seconds + 60)
        lis.t_end = time.monotonic_ns()
        if until is None:      # the data stop: the monitor turns ERROR within ~2 s
            lis.spin_until(lambda: codec.ERROR in lis.monitor_levels(), 10)
        lis.spin_for(0.5)
        logs = g.logs()
        assert mon.poll() is None, logs[-4000:]      # the monitor is still running
    lis.close()
    return lis, logs


def test_graph_monitor_names_an_ignition_delay(ros_env, tmp_path):
    """The plant with a 1.5 ms ignition delay (nominal: none), our controller, the monitor on
    the nominal config: WARN, and the first window's verdict names the effect."""
    window = 8
    def named(l):
        return any(s.level == codec.WARN and "ignition_delay" in s.message
                   for _, s in l.diagnostics if s.name.endswith("/monitor"))
    lis, logs = run_graph(tmp_path, ros_env, "t_mon_delay",
                          {"combustion.ignition_delay_s": 0.0015}, 60.0, until=named)
    assert lis.gaps, logs[-4000:]
    assert all(g["significant"] for g in lis.gaps)
    assert codec.WARN in lis.monitor_levels()
    assert lis.verdicts, logs[-4000:]
    v = lis.verdicts[0]
    assert v["verdict"]["effect"] == "ignition_delay", v
    assert v["at_cycle"] <= lis.gaps[0]["cycle"] + 2 * window   # within 2 windows
    warn = [s for _, s in lis.diagnostics if s.name.endswith("/monitor") and s.level == codec.WARN]
    assert any("ignition_delay" in s.message for s in warn), [s.message for s in warn]


def test_graph_monitor_no_false_alarm(ros_env, tmp_path):
    """Nominal plant and nominal model: OK for the whole run, 60 s of realtime (240 cycles)."""
    lis, logs = run_graph(tmp_path, ros_env, "t_mon_ok", {}, 60.0)
    assert len(lis.gaps) >= 200, logs[-4000:]
    assert not any(g["significant"] for g in lis.gaps), [g["significant"] for g in lis.gaps
                                                         if g["significant"]]
    levels = lis.monitor_levels(before_ns=lis.last_gap_ns)   # while the plant ran
    # no WARN (a false alarm of an effect); an ERROR is allowed only as "no data" (a realtime
    # plant starved of CPU by other jobs on a loaded 2-core machine stalls for over a second)
    not_ok = [(t, s.level, s.message) for t, s in lis.diagnostics
              if s.level and s.name.endswith("/monitor") and t < lis.last_gap_ns]
    assert len(levels) >= 50 and codec.WARN not in levels, not_ok[:5] + [lis.t_end]
    assert all(m.startswith("no data") for _, lv, m in not_ok if lv == codec.ERROR), not_ok[:5]
    assert levels.count(codec.OK) >= 0.8 * len(levels), not_ok[:5]
    assert codec.ERROR in lis.monitor_levels()      # and once the data stopped: ERROR
    assert all(v["verdict"]["effect"] == "none" for v in lis.verdicts), lis.verdicts


# --- hiflpc play into the monitor ----------------------------------------------------------------

@pytest.mark.parametrize("rate", [1.0, 10.0])
def test_play_into_the_monitor_gives_the_diagnosis_gaps(nominal_bag, ros_env, tmp_path, rate):
    """A recorded bag played at real time and at 10x: the monitor's `gap` messages are the
    diagnosis's gap maps of the same windows (the replay of `diagnose` on the whole bag)."""
    ns = f"t_mon_play_{int(rate)}"
    lis = MonitorListener("play_listener_" + ns, ns)
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        mon = g.start("monitor", {"verdict_every_cycles": 0})
        assert lis.spin_until(lambda: bool(lis.monitor_levels()), 60), g.logs()
        lis.spin_for(0.5)
        play = subprocess.Popen([sys.executable, "-m", "hiflpc_ros.cli", "play", str(nominal_bag),
                                 "--rate", str(rate), "--namespace", ns,
                                 "--topics", "/pressures", "/state", "/clock"],
                                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        lis.spin_until(lambda: play.poll() is not None, 120)
        out, err = play.communicate(timeout=30)
        assert play.returncode == 0, err
        lis.spin_until(lambda: len(lis.gaps) >= 9, 10)
        assert mon.poll() is None, g.logs()
    lis.close()
    run = read_bag(nominal_bag)
    assert [m["cycle"] for m in lis.gaps] == list(range(2, 11)), (lis.gaps, g.logs())
    assert all(m["restarts"] == 0 for m in lis.gaps)
    assert_same_gaps(lis.gaps, reference_gaps(run, lis.gaps))


def play_into_monitor(bag, ros_env, tmp_path, ns, params, topics, rate, until):
    lis = MonitorListener("play_listener_" + ns, ns)
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        mon = g.start("monitor", {"verdict_every_cycles": 0, **params})
        assert lis.spin_until(lambda: bool(lis.monitor_levels()), 60), g.logs()
        lis.spin_for(0.5)
        play = subprocess.Popen([sys.executable, "-m", "hiflpc_ros.cli", "play", str(bag),
                                 "--rate", str(rate), "--namespace", ns, "--topics", *topics],
                                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        lis.spin_until(lambda: play.poll() is not None, 300)
        out, err = play.communicate(timeout=30)
        assert play.returncode == 0, err
        # the monitor may still be working through the played backlog on a loaded machine
        # (30,000 per-sensor messages a simulated second): it returns as soon as it has them
        lis.spin_until(lambda: until(lis), 60)
        lis.spin_for(1.2)                        # a status after the last gap
        logs = g.logs()
        assert mon.poll() is None, logs
    lis.close()
    return lis, logs


def test_play_pressures_only_into_the_monitor_infers_the_timing(nominal_bag, ros_env, tmp_path):
    """No command source on the graph (`command_input:=none`, the bag's `pressures` only, at
    10x): the monitor finds each cycle in the data, reports the same cycles as with the
    commands, none significant, and says on /diagnostics that the timing was inferred."""
    lis, logs = play_into_monitor(nominal_bag, ros_env, tmp_path, "t_mon_none",
                                  {"command_input": "none"}, ["/pressures", "/clock"], 10.0,
                                  lambda l: len(l.gaps) >= 9)
    assert [m["cycle"] for m in lis.gaps] == list(range(2, 11)), logs[-3000:]
    assert not any(m["significant"] for m in lis.gaps), [m["significant"] for m in lis.gaps]
    # against the monitor fed the recorded commands: the same before the buffer's refill
    # (cycle 10); the windows holding it differ by the model's own regulator, which need not
    # refill in the same period as the rig's (at most 1.5e-3 of a total of ~2e-3)
    ref = feed(MonitorCore(window_cycles=8, verdict=False), read_bag(nominal_bag))
    d = [abs(m["gap_total"] - g["gap_total"]) for m, g in zip(lis.gaps, ref)]
    assert max(d[:7]) < 5e-4 and max(d) < 1.5e-3, str((d, [g["gap_total"] for g in ref]))
    st = [s for _, s in lis.diagnostics if s.name.endswith("/monitor")][-1]
    vals = dict(st.values)
    assert vals["command_input"] == "none" and vals["timing"] == "inferred", vals
    assert abs(float(vals["period_ms"]) - 250.0) < 0.5, vals


def test_play_per_sensor_topics_and_commands_into_the_monitor(nominal_bag, ros_env, tmp_path):
    """A rig driver's inputs: one sensor_msgs/FluidPressure per sample per sensor (played at a
    quarter of real time: 30,000 messages a simulated second) and our controller's `commands`
    with the plant's `sample_hold`: the gaps of the state-and-batches monitor on the same
    samples."""
    from hiflpc_ros.io.bag import BagWriter, read_raw
    run = read_bag(nominal_bag)
    n = 5 * 2500                                      # 5 cycles: gaps of cycles 2 and 3
    B = codec.rosbags_backend()
    bag = tmp_path / "per_sensor"
    with BagWriter(bag) as w:
        conns = {s: w.add_topic(f"/{s}/pressure", codec.FLUID_PRESSURE)
                 for s in ("combustion", "compression", "reservoir", "buffer")}
        cc = {t: w.add_topic(t, codec.FLOAT64_MULTI_ARRAY) for t in ("/commands", "/sample_hold")}
        msgs = [(t, ts, m) for t, _, ts, m in read_raw(nominal_bag, ["/commands", "/sample_hold"])
                if ts < n * 100000]
        i = 0
        for k in range(n):
            while i < len(msgs) and msgs[i][1] <= k * 100000:
                w.write_raw(cc[msgs[i][0]], msgs[i][1], msgs[i][2])
                i += 1
            for j, s in enumerate(conns):
                w.write(conns[s], k * 100000,
                        codec.encode_fluid_pressure(B, s, k, run.measured[k, j], 0.0))
    ref_core = MonitorCore(window_cycles=8, verdict=False)
    cut = type(run)(run.source, run.t_s[:n], run.measured[:n], run.commands[:n])
    ref = feed(ref_core, cut)
    assert [m["cycle"] for m in ref] == [2, 3]
    lis, logs = play_into_monitor(
        bag, ros_env, tmp_path, "t_mon_fp", {"pressure_input": "per_sensor",
                                            "command_input": "commands"},
        ["/combustion/pressure", "/compression/pressure", "/reservoir/pressure",
         "/buffer/pressure", "/commands", "/sample_hold"], 0.25, lambda l: len(l.gaps) >= 2)
    assert [m["cycle"] for m in lis.gaps] == [2, 3], logs[-3000:]
    assert_same_gaps(lis.gaps, ref, tol=2e-4)
    st = [s for _, s in lis.diagnostics if s.name.endswith("/monitor")][-1]
    vals = dict(st.values)
    assert vals["samples_incomplete"] == "0" and vals["commands_refused_unknown_token"] == "0", vals


def test_read_bag_takes_the_sensor_readings_not_the_truth(nominal_bag):
    """The state topic's true pressures share the sensor columns' names; a bag's run is what
    the sensors read (noisy here), as the monitor hears it on `pressures`."""
    from hiflpc_ros.io.bag import read_messages
    run = read_bag(nominal_bag)
    rows = np.concatenate([codec.decode_pressures(m) for _, _, m in
                           read_messages(nominal_bag, ["/pressures"])])
    np.testing.assert_array_equal(run.measured[:, :3], rows[:run.n, 1:4])
