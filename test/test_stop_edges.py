"""Edges of stopping: a recorder stopped before its first message, a recording bounded by
duration_s, a simulate plot refused before anything is written (found by the tests of issue 12)."""
import subprocess, sys
import pytest
from test_graph import Graph, Listener, ns_for, _log_time


@pytest.mark.parametrize("plot", ["run.xyz", "no_dir/run.png"])
def test_simulate_bad_plot_refused_nothing_written(tmp_path, plot):
    r = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles", "1", "--quiet",
                        "--out", str(tmp_path / "r.csv"), "--plot", str(tmp_path / plot)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-300:]
    assert list(tmp_path.iterdir()) == []


def test_recorder_duration_shorter_than_startup_exits_0(ros_env, tmp_path):
    r = subprocess.run([sys.executable, "-m", "hiflpc_ros.nodes.recorder", "--ros-args", "-p",
                        f"output:={tmp_path / 'b'}", "-p", "duration_s:=0.001"],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-300:]


def test_recorder_duration_bounds_the_recording(ros_env, tmp_path, request):
    ns = ns_for(request)
    lis = Listener("dur_listener", topics=("pressures",), namespace=ns)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": 8.0, "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: lis.n_samples >= 1000, 60), g.logs()
        rec = g.start("recorder", {"output": str(tmp_path / "b"), "duration_s": 1.0})
        assert lis.spin_until(lambda: rec.poll() is not None, 30) and plant.poll() is None
        log = rec.log()
    lis.close()
    ran = _log_time(log, "bag ") - _log_time(log, "recording ")
    assert ran < 1.5, ran      # measured 3.0 s in 2 of 3 runs (1.3 s in one)
