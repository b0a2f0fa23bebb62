"""The real nodes as processes on an isolated graph (the session's ROS_DOMAIN_ID, localhost
discovery, a namespace per test), heard with rclpy from this process.

The reference is core.runner.run_open_loop on the same (default) config: the calibration is
being tuned, so no model numbers are hard-coded here.
"""
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hiflpc_ros.io import codec
from hiflpc_ros.core.channels import C, SENSOR_NAMES
from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.controller import CycleTiming
from hiflpc_ros.core.model import SampleBlock
from hiflpc_ros.core.runner import run_open_loop
from hiflpc_ros.tools.launcher import Graph, Listener

from test_scheduling import fifo_allowed

CYCLES = 5
SI = {n: i for i, n in enumerate(SENSOR_NAMES)}


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def core(cfg):
    blocks = []
    res = run_open_loop(cfg, CYCLES, on_block=lambda b, _e: blocks.append(b))
    return SampleBlock.concat(blocks), res.cycles


def end_s(cfg, cycles=CYCLES):
    return cycles * CycleTiming.from_config(cfg).period * 1e-4


def ns_for(request):
    return "t_" + request.node.name.replace("[", "_").replace("]", "").replace("-", "_")[:40]


def wait_rc(proc, timeout, g):
    rc = proc.wait(timeout)
    assert rc == 0, f"{proc.name} rc {rc}\n{g.logs()[-6000:]}"


# --- a fast run, recorded and heard ----------------------------------------------------------

@pytest.fixture(scope="module")
def fast_run(cfg, ros_env, tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    ns = "t_fast"
    lis = Listener("fast_listener", keep_samples=True, keep_state=True, namespace=ns,
                   coalesce_s=0.005)
    with Graph(d / "logs", env=ros_env, namespace=ns) as g:
        rec = g.start("recorder", {"output": str(d / "bag")})
        ctl = g.start("controller", {"wait_for_subscribers": 2})
        plant = g.start("plant", {"mode": "fast", "end_s": end_s(cfg), "wait_for_subscribers": 2})
        assert lis.spin_until(lambda: plant.poll() is not None, 120), g.logs()
        lis.spin_for(0.2)
        wait_rc(plant, 10, g)
        assert rec.stop() == 0, rec.log()     # Ctrl-C: the bag holds everything received
        ctl.stop()
        logs = {p.name: p.log() for p in g.nodes}
    lis.close()
    return {"listener": lis, "bag": d / "bag", "logs": logs, "dir": d}


def test_fast_run_gives_the_core_samples(fast_run, core):
    ref, ref_cycles = core
    lis = fast_run["listener"]
    got = lis.all_samples()
    assert got.shape[0] == ref.n
    np.testing.assert_array_equal(got[:, 0], ref.t_s)
    for j, s in enumerate(codec.PRESSURE_SENSORS, start=1):
        np.testing.assert_array_equal(got[:, j], ref.measured[:, SI[s]])
    assert lis.cycles == ref_cycles


def test_sample_continuity(fast_run, core):
    lis = fast_run["listener"]
    assert lis.gaps == 0 and lis.repeats == 0 and lis.k_first == 0
    k = np.rint(lis.all_samples()[:, 0] / 1e-4).astype(np.int64)
    np.testing.assert_array_equal(np.diff(k), 1)
    assert lis.batches == core[0].n // 100     # default: 100 samples a message


def test_10khz_against_clock(fast_run, core):
    """Two fields the plant fills separately: the samples' own times (the t_s row of every
    `pressures` message) and the /clock stamps (sec + nanosec). Each batch's /clock is the
    time of the sample after its last one; between two /clock stamps lie exactly
    (their difference) x 10 kHz samples, judged by each sample's t_s alone."""
    lis = fast_run["listener"]
    clk = np.sort(np.array(lis.clock_ns, dtype=np.int64))
    batches = sorted(lis.samples, key=lambda rows: rows[0, 0])   # one per message
    assert clk.size == len(batches) == lis.batches
    assert np.unique(clk).size == clk.size and clk[0] > 0
    # the stamp of each batch = its last sample's t_s + one 10 kHz period, to 1 ns (a
    # sample is 100000 ns: a stamp or a t_s off by any fraction of a sample fails)
    t_after = np.array([rows[-1, 0] for rows in batches]) + 1e-4
    np.testing.assert_allclose(t_after * 1e9, clk, rtol=0, atol=1.0)
    # samples counted per /clock interval (each t_s placed with half a sample of slack)
    t_ns = np.concatenate([rows[:, 0] for rows in batches]) * 1e9
    edges = np.concatenate([[0], clk])
    counts, _ = np.histogram(t_ns + 50000.0, bins=edges)
    assert counts.sum() == t_ns.size == core[0].n
    np.testing.assert_array_equal(counts * 100000, np.diff(edges))   # 10 kHz of /clock time
    assert np.all(np.abs(np.diff(t_ns) - 100000.0) < 1.0)            # evenly, 0.1 ms apart


def test_fluid_pressure_in_pa(fast_run, core):
    lis, ref = fast_run["listener"], core[0]
    from hiflpc_ros.core.channels import SENSORS
    frames = {s[0]: s[3] for s in SENSORS}
    for s in codec.PRESSURE_SENSORS:
        msgs = lis.fluid[s]
        assert len(msgs) == lis.batches
        stamps = np.array([m[0] for m in msgs])
        k_last = stamps // 100000
        assert set(m[1] for m in msgs) == {frames[s]}
        np.testing.assert_array_equal(np.array([m[2] for m in msgs]), ref.measured[k_last, SI[s]])
    res = np.array([m[2] for m in lis.fluid["reservoir"]])
    assert 5e4 < res.min() and res.max() < 1e7   # pascals, not kPa or bar


def test_commands_reach_the_plant(fast_run, core, cfg):
    ref = core[0]
    names, _ = fast_run["listener"].state[0]
    state = np.concatenate([r for _, r in fast_run["listener"].state])
    col = {n: i for i, n in enumerate(names)}
    for ch in ("spark", "air_inj", "fuel_inj", "exhaust", "buf_valve"):
        np.testing.assert_array_equal(state[:, col[ch]], ref.commands[:, C[ch]])
    T = CycleTiming.from_config(cfg)
    rises = np.flatnonzero(np.diff(state[:, col["spark"]]) > 0) + 1
    np.testing.assert_array_equal(rises, [c * T.period + T.spark_on for c in range(CYCLES)])
    log = fast_run["logs"]["plant"]
    assert "0 refused" in log and "run complete" in log


def test_recorded_bag_read_back_independently(fast_run, tmp_path, core):
    bag = fast_run["bag"]
    files = sorted(p.name for p in bag.iterdir())
    assert files == ["bag_0.mcap", "metadata.yaml"]
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    rows = []
    topics = set()
    with open(bag / "bag_0.mcap", "rb") as fh:
        for _s, ch, _m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]
                                           ).iter_decoded_messages():
            topics.add(ch.topic)
            if ch.topic == "/t_fast/pressures":
                n = msg.layout.dim[1].size
                rows.append(np.asarray(msg.data).reshape(4, n).T)
    assert {"/t_fast/pressures", "/t_fast/state", "/t_fast/commands", "/clock",
            "/t_fast/reservoir/pressure", "/t_fast/cycle_report"} <= topics
    got = np.concatenate(sorted(rows, key=lambda r: r[0, 0]))
    np.testing.assert_array_equal(got, fast_run["listener"].all_samples())
    # and the rosbags reader, through `hiflpc export`, gives `hiflpc simulate`'s CSV
    env = dict(os.environ)
    r1 = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "export", str(bag), "--out",
                         str(tmp_path / "graph.csv")], capture_output=True, text=True,
                        timeout=120, env=env)
    assert r1.returncode == 0, r1.stderr
    r2 = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles",
                         str(CYCLES), "--quiet", "--out", str(tmp_path / "sim.csv")],
                        capture_output=True, text=True, timeout=300, env=env)
    assert r2.returncode == 0, r2.stderr
    assert (tmp_path / "graph.csv").read_bytes() == (tmp_path / "sim.csv").read_bytes()


# --- realtime, with bad input thrown at it -----------------------------------------------------

def _set_params(lis, node_name, params):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(lis.node, node_name)
    assert lis.spin_until(lambda: client.services_are_ready(), 20) or client.wait_for_services(5)
    fut = client.set_parameters([Parameter(k, value=v) for k, v in params])
    assert lis.spin_until(fut.done, 20)
    return fut.result().results


def test_realtime_with_bad_input(cfg, core, ros_env, tmp_path, request):
    ref, ref_cycles = core
    ns = ns_for(request)
    lis = Listener("rt_listener", keep_samples=True, namespace=ns,
                   topics=("pressures", "/clock", "cycle_report", "plant_status",
                           "/diagnostics"))
    B = lis.B
    t_end = end_s(cfg, 4)
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": t_end, "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: lis.n_samples > 2000, 60), g.logs()
        # the realtime loop (the main thread) runs at SCHED_FIFO 50 where the host allows it
        # (nodes.common.ThreadScheduling), and says so on /diagnostics
        if fifo_allowed():
            assert os.sched_getscheduler(plant.pid) == os.SCHED_FIFO, g.logs()
            assert os.sched_getparam(plant.pid).sched_priority == 50
        assert lis.spin_until(lambda: any(s.value("loop scheduling")
                                          for s in lis.statuses("plant")), 10), g.logs()
        sched = [s.value("loop scheduling") for s in lis.statuses("plant")][-1]
        assert sched == "SCHED_FIFO 50" if fifo_allowed() else "refused" in sched
        assert lis.status["scheduling"] == sched
        cmds, draw = lis.publisher("commands"), lis.publisher("reservoir/draw")
        # malformed and out-of-order commands, bad draws
        bad = codec._matrix_msg(B, "row", np.array([[0.5, 0, 1, 0], [0.4, 0, 0, 0]]),
                                 codec.COMMAND_FIELDS_LABEL, offset_data=(0.4, 0.6, 0.6))
        cmds.publish(bad)
        cmds.publish(codec.encode_commands(B, 90000, 90100, [(90050, "spark", 1.0)]))
        cmds.publish(B[codec.FLOAT64_MULTI_ARRAY]())
        for v in (math.nan, -1e-3, 5.0):
            draw.publish(codec.encode_float(B, v))
        res = _set_params(lis, "plant", [("no.such_parameter", 1.0),
                                         ("gas.p_atm_pa", 1.01e5),
                                         ("valves.cd", 7.0),
                                         ("mode", "warp")])
        assert [r.successful for r in res] == [False] * 4
        assert all(r.reason for r in res)
        assert "outside" in res[2].reason or "range" in res[2].reason
        cres = _set_params(lis, "controller", [("controller.exhaust_dur_s", 0.9)])
        assert not cres[0].successful and "exhaust" in cres[0].reason
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()
        wait_rc(plant, 10, g)
        ctl.stop()
        log = plant.log()
    got = lis.all_samples()
    lis.close()
    n = int(round(t_end / 1e-4))
    assert lis.gaps == 0 and lis.repeats == 0 and got.shape[0] == n
    np.testing.assert_array_equal(got[:, 3], ref.measured[:n, SI["reservoir"]])
    np.testing.assert_array_equal(got[:, 1], ref.measured[:n, SI["combustion"]])
    assert lis.cycles == ref_cycles[:3] + [lis.cycles[3]]  # the 4th closes at the run's end
    for words in ("commands refused", "reservoir/draw refused", "parameter change refused"):
        assert words in log, log[-3000:]
    # simulated time followed wall time
    recv = np.array(lis.recv, dtype=float)
    wall = (recv[-1, 1] - recv[0, 1]) * 1e-9
    sim = (recv[-1, 0] - recv[0, 0]) * 1e-4
    assert wall == pytest.approx(sim, rel=0.15)


# --- realtime: a controller that stalls, and the plant catching up ------------------------------

class _StatusListener(Listener):
    """A Listener that keeps every plant_status (wall time of receipt, status)."""

    def __init__(self, *a, **kw):
        self.statuses: list[tuple[int, dict]] = []
        super().__init__(*a, **kw)

    def _on_status(self, msg) -> None:
        super()._on_status(msg)
        self.statuses.append((time.monotonic_ns(), self.status))


def test_realtime_plant_catches_up_after_a_stalled_controller(cfg, ros_env, tmp_path, request):
    """The controller is frozen (SIGSTOP) for 1.5 s of a realtime run, then resumed: the plant,
    which never integrates past the commands it holds, waits and says so, then publishes the
    late samples at once and is back on its wall-clock schedule (no re-anchoring: every sample
    stays due at anchor + k * 0.1 ms); no sample is lost or changed."""
    ns = ns_for(request)
    stall_s = 1.5
    lis = _StatusListener("lag_listener", keep_samples=True, namespace=ns,
                          topics=("pressures", "plant_status"))
    t_cont = None

    def lateness(recv, anchor):
        """Seconds from each batch's due time (its last sample's, on the plant's anchor) to its
        receipt here, both on CLOCK_MONOTONIC (the clock the plant paces with)."""
        k, rx = np.asarray(recv, dtype=np.float64).T
        return (rx - (anchor + k * 1e5)) * 1e-9

    def back_on_time():
        """The last 50 batches (0.5 s) arrived after the resume, each < 50 ms late, and a status
        sent since says the lag is gone."""
        anchor = (lis.status or {}).get("anchor_monotonic_ns")
        if anchor is None or len(lis.recv) < 50 or lis.recv[-50][1] < t_cont:
            return False
        if lateness(lis.recv[-50:], anchor).max() >= 0.05:
            return False
        t_st, st = lis.statuses[-1]
        return t_st > lis.recv[-50][1] and st["lag_s"] < 0.05
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": 60.0, "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: lis.n_samples >= 5000, 60), g.logs()
        os.kill(ctl.pid, signal.SIGSTOP)
        t_stop = time.monotonic_ns()
        try:
            lis.spin_for(stall_s)
        finally:
            os.kill(ctl.pid, signal.SIGCONT)
        t_cont = time.monotonic_ns()
        # measured: back on time 0.2-0.5 s after the resume; up to 4.2 s when the DDS's
        # reliable-delivery repair holds the first commands after the resume back (~3 s)
        recovered = lis.spin_until(back_on_time, 20)
        t_ok = time.monotonic_ns()
        # alive until stopped (a crash while catching up, not at the stop, says so here)
        assert plant.poll() is None, g.logs()
        assert plant.stop() == 0 and plant.poll() == 0, g.logs()
        ctl.stop()
        log = plant.log()
    lis.close()
    assert recovered, (lis.statuses[-3:], g.logs()[-3000:])
    # nothing lost, nothing repeated, nothing changed by the wait
    got = lis.all_samples()
    n = got.shape[0]
    assert lis.gaps == 0 and lis.repeats == 0 and lis.k_first == 0
    assert n > 5000 + (t_ok - t_stop) * 1e-9 * 1e4 - 1000     # the stall and the catch-up
    blocks = []
    run_open_loop(cfg, -(-n // CycleTiming.from_config(cfg).period),
                  on_block=lambda b, _e: blocks.append(b))
    ref = SampleBlock.concat(blocks)
    np.testing.assert_array_equal(got[:, 0], ref.t_s[:n])
    for j, s in enumerate(codec.PRESSURE_SENSORS, start=1):
        np.testing.assert_array_equal(got[:, j], ref.measured[:n, SI[s]])
    # during the stall the samples waited for the controller: the batch due just before it
    # resumed came stall_s late less the <= 0.1 s of look-ahead commands the plant held
    # (measured 1.4-1.5 s); bound stall_s - 0.5 s. The plant warned (throttled: the warning
    # may be an earlier, smaller lag's on a loaded machine).
    anchor = lis.status["anchor_monotonic_ns"]
    late = lateness(lis.recv, anchor)
    due = anchor + np.array([k for k, _ in lis.recv]) * 1e5
    stalled = (due > t_stop + 0.2e9) & (due < t_cont)
    assert stalled.sum() > 50 and late[stalled].max() > stall_s - 0.5, late[stalled].max()
    assert "controller lags" in log, log[-3000:]


# --- the recorder stopped by a signal ----------------------------------------------------------

def test_recorder_signals_leave_readable_bags(ros_env, tmp_path, request):
    from mcap.reader import make_reader
    from hiflpc_ros.io.bag import bag_samples
    ns = ns_for(request)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        r_int = g.start("recorder", {"output": str(tmp_path / "b_int")}, label="rec_int")
        # `hiflpc record` (the CLI running the same recorder), stopped by SIGTERM
        from hiflpc_ros.tools.launcher import NodeProcess
        r_term = NodeProcess("hiflpc_record", [sys.executable, "-m", "hiflpc_ros.cli", "record",
                                               "-o", str(tmp_path / "b_term"), "--namespace", ns],
                             ros_env, tmp_path / "hiflpc_record.log")
        g.nodes.append(r_term)
        g.start("controller", {"wait_for_subscribers": 3})
        plant = g.start("plant", {"mode": "realtime", "end_s": 60.0, "wait_for_subscribers": 2})
        lis = Listener("sig_listener", topics=("pressures",), namespace=ns)
        assert lis.spin_until(lambda: lis.n_samples >= 8000, 60), g.logs()
        lis.close()
        assert r_int.stop(signal.SIGINT, 20) == 0, r_int.log()
        assert r_term.stop(signal.SIGTERM, 20) == 0, r_term.log()
        assert plant.stop(signal.SIGINT, 20) == 0, plant.log()
    for b in ("b_int", "b_term"):
        cols = bag_samples(tmp_path / b)        # rosbags, contiguous samples
        assert cols["t_s"].size >= 5000
        with open(tmp_path / b / f"{b}_0.mcap", "rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count > 0


# --- the recorder stopping by itself ------------------------------------------------------------

def _log_time(log: str, words: str) -> float:
    """The wall time (s) of the first ROS log line holding `words` ([LEVEL] [sec.nsec] ...)."""
    m = re.search(r"^\[\w+\] \[(\d+\.\d+)\] \[[^]]+\]: " + re.escape(words), log, re.M)
    assert m, (words, log[-2000:])
    return float(m.group(1))


def test_recorder_idle_timeout_and_duration(ros_env, tmp_path, request):
    """`idle_timeout_s`: the recorder stops once nothing has arrived for that long after the
    first message; `duration_s`: it stops by itself after that much wall time. Both close a
    readable bag and exit 0 with no signal sent."""
    from hiflpc_ros.io.bag import bag_samples, read_messages
    ns = ns_for(request)
    t_end, idle, dur = 2.5, 1.5, 4.0
    lis = Listener("rec_listener", topics=("pressures",), namespace=ns)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        t_launch = time.time()            # the duration recorder's process starts (wall)
        r_dur = g.start("recorder", {"output": str(tmp_path / "b_dur"), "duration_s": dur},
                        label="rec_dur")
        r_idle = g.start("recorder", {"output": str(tmp_path / "b_idle"), "idle_timeout_s": idle},
                         label="rec_idle")
        g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": t_end, "wait_for_subscribers": 2})
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()
        # no signal: both recorders end on their own
        assert lis.spin_until(lambda: r_idle.poll() is not None and r_dur.poll() is not None,
                              30), g.logs()
        assert r_idle.poll() == 0 and r_dur.poll() == 0, g.logs()
        logs = {r.name: r.log() for r in (r_idle, r_dur)}
    lis.close()
    # the idle recorder heard the whole run (it did not stop while samples came) ...
    cols = bag_samples(tmp_path / "b_idle")
    assert cols["t_s"].size == int(round(t_end / 1e-4)) and cols["t_s"][0] == 0.0
    last_rx = max(t for _, t, _ in read_messages(tmp_path / "b_idle")) * 1e-9
    # ... and closed its bag idle_timeout_s after the last message arrived (log times and
    # receipt times: both the wall clock); measured 1.72-1.79 s for 1.5 s, bound [1.5, 2.5] s
    quiet = _log_time(logs["rec_idle"], "bag ") - last_rx
    assert idle <= quiet < idle + 1.0, quiet
    # the duration recorder closed its bag, readable, at least duration_s after its launch
    # (the run it heard, if any, depends on this machine's start-up and discovery times;
    # duration_s is well above the node's start-up, which it must not be shorter than)
    from mcap.reader import make_reader
    ran = _log_time(logs["rec_dur"], "bag ") - t_launch
    assert ran >= dur, ran
    with open(tmp_path / "b_dur" / "b_dur_0.mcap", "rb") as fh:
        assert make_reader(fh).get_summary() is not None
    read_messages(tmp_path / "b_dur")


# --- the installed executables, found the way `ros2 run` finds them ---------------------------

ROS2_RUN = r'''
import os, sys
from ament_index_python.packages import get_package_prefix
prefix = get_package_prefix("hiflpc_ros")
base = os.path.join(prefix, "lib", "hiflpc_ros")
for name in sys.argv[1:]:
    paths = [os.path.join(base, f) for f in os.listdir(base)
             if f == name and os.access(os.path.join(base, f), os.X_OK)]
    assert len(paths) == 1, (name, os.listdir(base))
    print(paths[0])
'''


def test_installed_executables_on_the_graph(install_env, install_prefix, tmp_path, request):
    res = subprocess.run([sys.executable, "-c", ROS2_RUN, "plant", "controller", "recorder"],
                         env=install_env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    exes = [Path(p) for p in res.stdout.split()]
    assert all(p.parent == install_prefix / "hiflpc_ros" / "lib" / "hiflpc_ros" for p in exes)
    ns = ns_for(request)
    params = tmp_path / "params.yaml"   # ROS-style parameters, keyed by node name
    params.write_text(f"/{ns}/plant:\n  ros__parameters:\n    batch_samples: 50\n"
                      "    end_s: 0.5\n    sensors:\n      reservoir_noise_pa: 0.0\n"
                      f"/{ns}/controller:\n  ros__parameters:\n    controller:\n"
                      "      freq_hz: 4\n")
    lis = Listener("inst_listener", topics=("pressures", "plant_status"), namespace=ns)
    pf = ["--params-file", str(params)]
    with Graph(tmp_path / "logs", env=install_env, exe_dir=exes[0].parent, namespace=ns) as g:
        ctl = g.start("controller", {}, extra=pf)
        plant = g.start("plant", {"wait_for_subscribers": 1}, extra=pf)
        assert plant.argv[0] == str(exes[0])
        # the first start from the install space may compile the kernel (numba cache)
        assert lis.spin_until(lambda: plant.poll() is not None, 240), g.logs()
        lis.spin_for(0.3)
        wait_rc(plant, 10, g)
        ctl.stop()
    lis.close()
    assert lis.n_samples == 5000 and lis.gaps == 0
    assert lis.batches == 100          # 50 samples a message, from the params file
    assert lis.status is not None and lis.status["finished"]


# --- closed loop, run-time parameters, fire on demand -----------------------------------------

def _lockstep_p_res(cfg, sp, n, gain=None):
    """The reservoir sensor of the in-process closed loop (hiflpc_ros.lockstep), no draw."""
    from hiflpc_ros.lockstep import ClosedLoopSettings, ControllerLogic, run_lockstep
    closed = ClosedLoopSettings(sp) if gain is None else ClosedLoopSettings(sp, gain=gain)
    p = []
    run_lockstep(cfg, n, ControllerLogic(cfg, mode="closed_loop", closed=closed), lookahead=9,
                 on_step=lambda s: p.append(s.block.measured[:, SI["reservoir"]]))
    return np.concatenate(p)


def test_closed_loop_holds_setpoint_under_changing_draw(cfg, ros_env, tmp_path, request):
    from hiflpc_ros.lockstep import setpoint_error
    ns = ns_for(request)
    sp = cfg["initial.p_res_pa"]
    sim_s, t_draw, draw = 14.0, 7.0, 3e-5
    cfg0 = cfg.with_values({"initial.p_res_pa": sp - 30e3})
    lis = Listener("closed_loop_listener", keep_samples=True, namespace=ns,
                   topics=("pressures", "/clock", "cycle_report"))
    pub = lis.publisher("reservoir/draw")
    sent = []

    def step():   # the draw changes once /clock passes t_draw (and the plant hears it)
        if (not sent and lis.clock_ns and lis.clock_ns[-1] >= t_draw * 1e9
                and pub.get_subscription_count() > 0):
            pub.publish(codec.encode_float(lis.B, draw))
            sent.append(lis.clock_ns[-1])
        return plant.poll() is not None
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"mode": "closed_loop", "setpoint_pa": float(sp)})
        plant = g.start("plant", {"mode": "fast", "end_s": sim_s, "wait_for_subscribers": 1,
                                  "initial.p_res_pa": float(sp - 30e3)})
        assert lis.spin_until(step, 150), g.logs()
        lis.spin_for(0.3)
        wait_rc(plant, 10, g)
        ctl.stop()
        log = plant.log()
    got = lis.all_samples()
    lis.close()
    assert lis.gaps == 0 and got.shape[0] == int(round(sim_s / 1e-4)) and lis.cycles
    applied = re.findall(r"reservoir draw ([\d.e+-]+) kg/s from t = ([\d.]+) s", log)
    assert len(applied) == 1 and float(applied[0][0]) == draw, (sent, log[-3000:])
    k_draw = int(round(float(applied[0][1]) / 1e-4))
    # applied from the plant's horizon once /clock passed 7 s: measured 7.01-7.11 s; by 11 s
    # (a listener ~1 s of wall time late), so that >= 3 s of the run has the draw
    assert 70000 <= k_draw <= 110000, applied
    t, p_res = got[:, 0], got[:, 3]
    # up to the draw the graph run is the in-process lockstep closed loop, sample for sample
    # (same decisions, same injection scaling)
    ref = _lockstep_p_res(cfg0, sp, k_draw)
    np.testing.assert_array_equal(p_res[:k_draw], ref)
    # the injection scaling speeds the climb from 30 kPa below the setpoint: reached at
    # 1.32 s, at 1.57 s with injection_gain 0 (0.84 of it); bound 0.92 of the gain-0 time
    ref0 = _lockstep_p_res(cfg0, sp, k_draw, gain=0.0)
    reach, reach0 = int(np.argmax(p_res >= sp)), int(np.argmax(ref0 >= sp))
    assert p_res[reach] >= sp and ref0[reach0] >= sp and reach < 0.92 * reach0, (reach, reach0)
    # measured after 5 s: 2.07 kPa rms overall, 2.27 kPa rms in the draw's segment (from 2 s
    # after it); bounds 2.5 and 2.8 kPa (20 % margins; the draw's time varies by ~0.1 s)
    e = setpoint_error(t, p_res, sp, 5.0, [(0.0, 0.0), (k_draw * 1e-4, draw)])
    assert e["rms_pa"] < 2.5e3, e
    assert e["segments"][-1]["draw_kg_s"] == draw and e["segments"][-1]["rms_pa"] < 2.8e3, e


def test_runtime_parameters_and_fire_on_demand(cfg, ros_env, tmp_path, request):
    ns = ns_for(request)
    lis = Listener("param_listener", namespace=ns,
                   topics=("pressures", "reservoir/pressure", "cycle_report", "plant_status"))
    T = CycleTiming.from_config(cfg).period * 1e-4
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"autostart": False})
        plant = g.start("plant", {"mode": "realtime", "end_s": 30.0, "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: lis.n_samples >= 1000, 60), g.logs()
        assert lis.cycles == []                                  # nothing fires unasked
        res = _set_params(lis, "plant", [("sensors.reservoir_noise_pa", 25.0),
                                         ("batch_samples", 200)])
        assert all(r.successful for r in res), [r.reason for r in res]
        res = _set_params(lis, "controller", [("controller.freq_hz", 4.0 * 0.8),
                                              ("lookahead_periods", 3)])
        assert all(r.successful for r in res), [r.reason for r in res]
        lis.publisher("fire").publish(codec.encode_int(lis.B, 2))
        k_fire = lis.k_next
        assert lis.spin_until(lambda: len(lis.cycles) >= 1, 30), g.logs()
        n0 = lis.batches
        lis.spin_until(lambda: lis.batches >= n0 + 5, 10)
        plant.stop()
        ctl.stop()
    lis.close()
    start = lis.cycles[0]["t_start_s"]
    assert k_fire * 1e-4 <= start < k_fire * 1e-4 + 1.0
    assert lis.fluid["reservoir"][0][3] == cfg["sensors.reservoir_noise_pa"] ** 2
    assert lis.fluid["reservoir"][-1][3] == 25.0 ** 2              # noise std 25 Pa, live
    sizes = np.diff([k for k, _ in lis.recv][-4:])
    assert set(sizes) == {200}                                   # the new batch size


def test_demo_runs_on_the_graph(cfg, ros_env, tmp_path):
    """`hiflpc demo`'s artefacts checked here, not its own "yes": the bag (read with the
    independent mcap reader and with the project's), its metadata, the printed report and the
    plot, each against the core run."""
    import json
    import yaml
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from matplotlib.colors import to_rgb
    import matplotlib.image as mpimg
    from hiflpc_ros.io.bag import bag_samples
    cycles = 3
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "demo", "--cycles", str(cycles),
                          "--out-dir", str(out)], env=ros_env, capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    blocks = []
    ref_res = run_open_loop(cfg, cycles, on_block=lambda b, _e: blocks.append(b))
    ref = SampleBlock.concat(blocks)
    n = cycles * CycleTiming.from_config(cfg).period
    assert ref.n == n == 7500

    bag = out / "demo_bag"
    assert sorted(p.name for p in bag.iterdir()) == ["demo_bag_0.mcap", "metadata.yaml"]
    rows, reports, counts, last_clock = [], [], {}, 0
    with open(bag / "demo_bag_0.mcap", "rb") as fh:
        for _s, ch, _m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]
                                           ).iter_decoded_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if ch.topic == "/pressures":
                k = msg.layout.dim[1].size
                rows.append(np.asarray(msg.data).reshape(4, k).T)
            elif ch.topic == "/cycle_report":
                reports.append(json.loads(msg.data))
            elif ch.topic == "/clock":
                last_clock = max(last_clock, msg.clock.sec * 10**9 + msg.clock.nanosec)
    got = np.concatenate(sorted(rows, key=lambda r: r[0, 0]))
    assert got.shape == (n, 4)
    np.testing.assert_array_equal(got[:, 0], ref.t_s)
    for j, s in enumerate(codec.PRESSURE_SENSORS, start=1):
        np.testing.assert_array_equal(got[:, j], ref.measured[:, SI[s]])
    assert last_clock == n * 100000                       # /clock reached the run's end
    assert [c["index"] for c in reports] == list(range(cycles))
    assert reports == ref_res.cycles                      # the JSON, figure for figure
    # the project's reader: every topic the bag holds, and the same samples
    cols = bag_samples(bag)
    assert cols["t_s"].size == n
    np.testing.assert_array_equal(cols["p_res_pa"], ref.measured[:, SI["reservoir"]])
    # metadata.yaml counts what the MCAP file holds
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == sum(counts.values())
    assert {t["topic_metadata"]["name"]: t["message_count"]
            for t in info["topics_with_message_count"] if t["message_count"]} == counts
    assert counts["/pressures"] == counts["/clock"] == n // 100   # 100 samples a message

    # the per-cycle report printed as heard: the core run's figures, row by row
    printed = re.findall(r"^\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.e+-]+)\s", res.stdout, re.M)
    assert [(int(i), float(a), float(b), float(f)) for i, a, b, f in printed] == [
        (c["index"], round(c["p_res_start_pa"] / 1e3, 2), round(c["p_res_end_pa"] / 1e3, 2),
         float(f"{c['fuel_kg']:.4e}")) for c in ref_res.cycles]
    assert f"{n} samples heard on pressures (0 gaps, 0 repeats)" in res.stdout
    assert f"model {ref_res.cycles[-1]['p_res_end_pa'] / 1e3:.1f} kPa" in res.stdout

    # the plot: 10 x 10 in at 90 dpi; top third the three sensors over the run (C0-C2 lines),
    # bottom third the two chamber volumes (C0, C1 only). Measured: 4.8 % of pixels inked;
    # top-third line pixels 229 / 134 / 189, bottom 989 / 1087 / 0
    img = mpimg.imread(out / "demo.png")[:, :, :3]
    assert img.shape == (900, 900, 3)
    assert (img.min(axis=2) < 0.95).mean() > 0.02

    def line_pixels(part, colour):
        return int(np.all(np.abs(part - np.array(to_rgb(colour))) < 0.12, axis=2).sum())
    top, bottom = img[:300], img[600:]
    assert min(line_pixels(top, c) for c in ("C0", "C1", "C2")) > 50
    assert min(line_pixels(bottom, c) for c in ("C0", "C1")) > 300
    assert line_pixels(bottom, "C2") == 0
    assert {p.name for p in (out / "demo_logs").iterdir()} == {
        "plant.log", "controller.log", "recorder.log"}
