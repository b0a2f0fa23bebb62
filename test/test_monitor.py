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
