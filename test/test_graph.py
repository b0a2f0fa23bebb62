"""The real nodes as processes on an isolated graph (the session's ROS_DOMAIN_ID, localhost
discovery, a namespace per test), heard with rclpy from this process.

The reference is core.runner.run_open_loop on the same (default) config: the calibration is
being tuned, so no model numbers are hard-coded here.
"""
import math
import os
import signal
import subprocess
import sys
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
    lis = fast_run["listener"]
    clk = np.array(lis.clock_ns)
    assert clk.size == lis.batches
    np.testing.assert_array_equal(np.sort(clk), np.array([k for k, _ in lis.recv]) * 100000)
    # samples per second of /clock time: exactly 10 kHz
    assert (lis.n_samples - lis.k_first) / ((clk.max() - 0) * 1e-9) == pytest.approx(1e4, rel=1e-12)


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
    lis = Listener("rt_listener", keep_samples=True, namespace=ns)
    B = lis.B
    t_end = end_s(cfg, 4)
    with Graph(tmp_path, env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": t_end, "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: lis.n_samples > 2000, 60), g.logs()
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

def test_closed_loop_holds_setpoint_under_changing_draw(cfg, tmp_path, request):
    from hiflpc_ros.tools.bench_graph import bench_closed_loop
    sp = cfg["initial.p_res_pa"]
    e = bench_closed_loop(sim_s=14.0, setpoint_pa=sp, p_res0=sp - 30e3, settle_s=5.0,
                          draws=[(0.0, 0.0), (7.0, 3e-5)], workdir=tmp_path,
                          namespace=ns_for(request), quiet=True)
    assert "error" not in e, e.get("log")
    assert e["gaps"] == 0 and e["cycles"] > 0
    assert [v for _, v in e["draws_applied"]][-1] == 3e-5
    assert e["rms_pa"] < 0.05 * sp, e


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


def test_demo_runs_on_the_graph(ros_env, tmp_path):
    res = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "demo", "--cycles", "3",
                          "--out-dir", str(tmp_path / "out")], env=ros_env, capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    assert "as heard on cycle_report" in out
    assert "same samples and cycle figures as the core run (hiflpc simulate): yes" in out
    assert "model vs the prototype" in out
    assert (tmp_path / "out" / "demo.png").stat().st_size > 0
    assert (tmp_path / "out" / "demo_bag" / "metadata.yaml").exists()
