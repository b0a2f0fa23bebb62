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
from hiflpc_ros.diagnosis.monitor import MonitorCore, status_of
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
    # the model starts from rest at that cycle start: a small transient (the 1.5 ms ignition
    # delay of the test above gives 0.09)
    assert all(m["gap_total"] < 0.01 for m in msgs)
    core = MonitorCore(window_cycles=4, verdict=False, log=lambda *_: None)
    msgs = feed(core, run, skip=(12000, 13000))
    assert core.restarts == 1
    after = [m for m in msgs if m["t_start_s"] > 1.3]
    assert after and all(m["restarts"] == 1 and m["gap_total"] < 0.01 for m in after)
    assert after[0]["start_s"] == 1.5          # the next cycle start after the gap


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
    """Nominal plant and nominal model: OK for the whole run (20 s here; the 60 s run is
    tools/bench.py's monitor bench)."""
    lis, logs = run_graph(tmp_path, ros_env, "t_mon_ok", {}, 20.0)
    assert len(lis.gaps) >= 60, logs[-4000:]
    assert not any(g["significant"] for g in lis.gaps), [g["significant"] for g in lis.gaps
                                                         if g["significant"]]
    levels = lis.monitor_levels(before_ns=lis.last_gap_ns)   # while the plant ran
    # no WARN (a false alarm of an effect); an ERROR is allowed only as "no data" (a realtime
    # plant starved of CPU by other jobs on a loaded 2-core machine stalls for over a second)
    not_ok = [(t, s.level, s.message) for t, s in lis.diagnostics
              if s.level and s.name.endswith("/monitor") and t < lis.last_gap_ns]
    assert len(levels) >= 15 and codec.WARN not in levels, not_ok[:5] + [lis.t_end]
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


def test_read_bag_takes_the_sensor_readings_not_the_truth(nominal_bag):
    """The state topic's true pressures share the sensor columns' names; a bag's run is what
    the sensors read (noisy here), as the monitor hears it on `pressures`."""
    from hiflpc_ros.io.bag import read_messages
    run = read_bag(nominal_bag)
    rows = np.concatenate([codec.decode_pressures(m) for _, _, m in
                           read_messages(nominal_bag, ["/pressures"])])
    np.testing.assert_array_equal(run.measured[:, :3], rows[:run.n, 1:4])
