"""ROS 2 Jazzy and Kilted on one graph: a plant of this venv's distribution heard by a listener
of the other's, and the reverse.

`make setup` builds the Jazzy venv (.venv), `make setup ROS_DISTRO=kilted` the Kilted one
(.venv-kilted); CI builds both. The test is skipped, saying which, only when the other
distribution's venv is absent.
"""
import json
import os
import subprocess
from pathlib import Path

import pytest

from hiflpc_ros.io.distro import ros_distro
from hiflpc_ros.tools.launcher import Graph, Listener, NodeProcess, env_for_python

REPO = Path(__file__).resolve().parents[1]
VENVS = {"jazzy": REPO / ".venv", "kilted": REPO / ".venv-kilted"}
HERE = ros_distro()
OTHER = "kilted" if HERE == "jazzy" else "jazzy"
SAMPLES = 5000          # 0.5 s simulated, fast


@pytest.fixture(scope="module")
def other_python():
    py = VENVS[OTHER] / "bin" / "python"
    if not py.exists():
        pytest.skip(f"no ROS 2 {OTHER} venv at {VENVS[OTHER]}: run `make setup "
                    f"ROS_DISTRO={OTHER}` (.ci/run builds both) to test {HERE} with {OTHER}")
    res = subprocess.run([str(py), "-c", "from hiflpc_ros.io.distro import ros_distro; "
                          "print(ros_distro())"], capture_output=True, text=True, timeout=120,
                         env=env_for_python(os.environ, str(py)))
    assert res.returncode == 0 and res.stdout.strip() == OTHER, res.stdout + res.stderr
    return str(py)


def test_plant_heard_by_the_other_distribution(other_python, ros_env, tmp_path):
    ns = f"t_{HERE}_to_{OTHER}"
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        listener = NodeProcess(
            f"listener_{OTHER}", [other_python, "-m", "hiflpc_ros.tools.listen", "--namespace",
                                  ns, "--samples", str(SAMPLES), "--timeout", "90"],
            env_for_python(ros_env, other_python), tmp_path / "listener.log")
        g.nodes.append(listener)
        ctl = g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "fast", "end_s": SAMPLES * 1e-4,
                                  "wait_for_subscribers": 1})
        assert listener.wait(120) == 0, g.logs()[-4000:]
        assert plant.wait(30) == 0, g.logs()[-4000:]
        ctl.stop()
        out = json.loads(listener.log().strip().splitlines()[-1])
    assert out["distro"] == OTHER
    assert out["samples"] == SAMPLES and out["gaps"] == 0 and out["repeats"] == 0
    assert out["k_first"] == 0 and out["cycles"] >= 2
    assert f"hiflpc_ros: {ns}/plant" in out["statuses"], out["statuses"]


def test_the_other_distributions_plant_heard_here(other_python, ros_env, tmp_path):
    ns = f"t_{OTHER}_to_{HERE}"
    lis = Listener("here_listener", namespace=ns,
                   topics=("pressures", "cycle_report", "/diagnostics"))
    with Graph(tmp_path / "logs", env=ros_env, python=other_python, namespace=ns) as g:
        ctl = g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "fast", "end_s": SAMPLES * 1e-4,
                                  "wait_for_subscribers": 1})
        assert lis.spin_until(lambda: plant.poll() is not None, 120), g.logs()[-4000:]
        lis.spin_for(0.3)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        # the controller's once-a-second status (a fast plant may end before its first)
        assert lis.spin_until(lambda: lis.statuses("/controller"), 10), g.logs()[-4000:]
        ctl.stop()
        logs = g.logs()
    lis.close()
    assert lis.n_samples == SAMPLES and lis.gaps == 0 and lis.repeats == 0, logs[-3000:]
    assert len(lis.cycles) >= 2
    assert lis.statuses("/plant") and lis.statuses("/controller")
    assert all(p.argv[0] == other_python for p in g.nodes)
