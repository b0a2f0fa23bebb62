"""Edges of the command line: too few cycles for `diagnose`, its output checks and plugins,
`simulate --seed`, the replay's buffer-valve rule on a clean run, permissions of the
diagnosis outputs."""
import os
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis.data import load_csv
from hiflpc_ros.diagnosis.replay import (Replay, reconstruct_buffer_valve,
                                         unexplained_buffer_rises, valve_close_samples)


def hiflpc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("edges")
    for n in (3, 5, 16):
        res = hiflpc("simulate", "--cycles", str(n), "--quiet", "--out", str(d / f"c{n}.csv"))
        assert res.returncode == 0, res.stderr
    return d


def test_diagnose_refuses_fewer_than_4_cycles(runs, tmp_path):
    res = hiflpc("diagnose", str(runs / "c3.csv"), "--json", str(tmp_path / "d.json"), "--quiet")
    assert res.returncode == 2, res.stdout + res.stderr
    assert "at least 4 cycles" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "d.json").exists()


@pytest.mark.parametrize("args,words", [
    (["--json", "{t}/no/d.json"], "no such directory"),
    (["--json", "{t}/d.json", "--report", "{t}/no/r.html"], "no such directory"),
    (["--json", "{t}/d.json", "--plugin", "{runs}/c5.csv"], "not a Python module"),
    (["--json", "{t}/d.json", "--plugin", "{t}/missing.py"], "no such file"),
    (["--json", "{t}/d.json", "--scheduler", "not-an-address"], "is not of the form"),
    (["--json", "{t}/d.json", "--scheduler", "tcp://127.0.0.1:9"], "cannot reach the dask scheduler"),
])
def test_diagnose_bad_arguments_exit_2_before_anything_is_written(runs, tmp_path, args, words):
    args = [a.format(t=tmp_path, runs=runs) for a in args]
    res = hiflpc("diagnose", str(runs / "c5.csv"), *args, "--quiet")
    assert res.returncode == 2, res.stdout + res.stderr
    assert words in res.stderr and "Traceback" not in res.stderr
    assert os.listdir(tmp_path) == []


def test_diagnose_outputs_follow_the_umask(runs, tmp_path):
    old = os.umask(0o027)
    try:
        res = hiflpc("diagnose", str(runs / "c5.csv"), "--json", str(tmp_path / "d.json"),
                     "--report", str(tmp_path / "r.html"), "--effects", "reservoir_leak",
                     "--quiet")
    finally:
        os.umask(old)
    assert res.returncode == 0, res.stderr
    for f in ("d.json", "r.html"):
        assert (tmp_path / f).stat().st_mode & 0o777 == 0o640


@pytest.mark.parametrize("seed", ["-1", str(2 ** 63)])
def test_simulate_refuses_a_bad_seed(tmp_path, seed):
    res = hiflpc("simulate", "--cycles", "1", "--quiet", "--seed", seed,
                 "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2 and "--seed" in res.stderr and "Traceback" not in res.stderr
    assert os.listdir(tmp_path) == []


def test_simulate_checks_every_output_first(tmp_path):
    res = hiflpc("simulate", "--cycles", "1", "--quiet", "--out", str(tmp_path / "x.csv"),
                 "--summary", str(tmp_path / "no" / "s.json"))
    assert res.returncode == 2 and "no such directory" in res.stderr
    assert os.listdir(tmp_path) == []


def test_a_clean_run_has_no_replay_warning(runs):
    """The controller opens the buffer's regulating valve for one period and shuts it (the
    default run's refill); the valve (a second-order lag) is still closing for ~16 ms, and the
    pressure rises meanwhile: that rise is the model's own, not an unexplained one."""
    cfg = load_config()
    run = load_csv(runs / "c16.csv")
    rep = Replay(run, cfg)
    assert rep.warnings == []
    closing = valve_close_samples(cfg["valves.bfv_wn_rad_s"], cfg["valves.zeta"])
    assert 100 < closing < 200                          # ~16 ms for wn 419 rad/s, zeta 1
    # the rule itself: without the closing time the same run is flagged where the valve shuts
    ev = reconstruct_buffer_valve(run.measured[:, 3], rep.cfg)
    assert [v for _, _, v in ev][:2] == [1.0, 0.0]       # the run has a refill
    k_open, k_shut = ev[0][0], ev[1][0]
    p = run.measured[:, 3]
    level = np.zeros(run.n, bool)
    level[k_open:k_shut] = True                          # the controller's valve command
    flagged = unexplained_buffer_rises(p, level, closing=0)
    assert flagged and abs(flagged[0] - k_shut) <= 2
    assert unexplained_buffer_rises(p, level, closing=closing) == []
    # and a rise while the valve has long been shut is still reported
    q = p.copy()
    q[k_open - 5000:] += np.minimum(np.arange(q.size - k_open + 5000) * 50.0, 10000.0)
    assert unexplained_buffer_rises(q, level, closing=closing) != []


def test_a_buffer_opening_hidden_by_a_5_khz_record_is_taken_from_its_rise(tmp_path):
    """At 5 kHz the reading the controller decided the refill on is not in the record; put back
    on the grid it lay 24 Pa above buf_on (the controller's own was 94 Pa below), so the rule
    kept the valve shut, the replay lost the refill and every later cycle (reservoir misfit up
    to 90 % of its swing in this run). The rise the opening gave is in the record: the replay
    opens the valve there. A rise with the reading far above the threshold is still reported."""
    from hiflpc_ros.diagnosis import synth
    from hiflpc_ros.diagnosis.harness import DAQ_FORMS, load_form
    from hiflpc_ros.diagnosis.data import from_arrays
    cfg = load_config()
    block = synth.simulate_run(16, [], cfg, seed=501, c2c=0.0)
    run = load_form(block, dict(DAQ_FORMS[0]), str(tmp_path), cfg)
    rep = Replay(run, cfg)
    assert rep.warnings == [], rep.warnings
    assert "opened where the record rises" in rep.buf_valve_source
    model = rep.simulate()
    err = np.abs(model.measured[:, 2] - run.measured[:, 2]).max()
    assert err < 2000.0, err                   # the reservoir followed (lost refill: ~10 kPa)
    # a rise while the buffer reads 7 kPa above buf_on (a third of the band): not an opening
    m = block.measured.copy()
    k = int(1.0 / 1e-4)
    assert m[k, 3] - cfg["controller.buf_on_pa"] > 5000.0
    m[k:, 3] += np.minimum(np.arange(m.shape[0] - k) * 50.0, 10000.0)
    odd = from_arrays(block.t_s, m, block.commands, "<rise>", has_buf_valve=False, has_draw=False)
    odd.commands[:, 4:] = 0.0
    assert any("rises at t = 0.987" in w for w in Replay(odd, cfg).warnings)
