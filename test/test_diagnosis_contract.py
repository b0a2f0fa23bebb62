"""`hiflpc diagnose`: the output contract, the HTML report, `none` on agreeing data, and bad
input refused with exit 2 and nothing written."""
import json
import re
import subprocess
import sys

import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import synth
from hiflpc_ros.diagnosis.engine import diagnose
from hiflpc_ros.diagnosis.gap import GAP_SENSORS
from hiflpc_ros.diagnosis.phases import PHASES

CFG = load_config()
SUBSET = "sensor_gain,sensor_lag,reservoir_leak,friction_factor"


def hiflpc(*args):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def diagnosed(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    csv = d / "run.csv"
    e = fx.get_effect("sensor_gain")
    synth.make_run(csv, cycles=8, effects=[fx.ActiveEffect(e, {"gain": 1.08, "offset_pa": -4000.0},
                                                           "compression")], cfg=CFG, seed=11)
    out, rep = d / "out.json", d / "out.html"
    r = hiflpc("diagnose", str(csv), "--json", str(out), "--report", str(rep),
               "--effects", SUBSET, "--quiet")
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text()), rep.read_text(), r.stdout


def test_output_contract(diagnosed):
    res, _, stdout = diagnosed
    assert set(res["gap"]) == set(GAP_SENSORS)
    for s in GAP_SENSORS:
        assert set(res["gap"][s]) == set(PHASES)
        assert all(v >= 0 for v in res["gap"][s].values())
    assert set(res["where"]) >= {"sensor", "phase"}
    assert res["where"]["sensor"] == "compression"
    labels = [c["effect"] + (":" + c["sensor"] if c.get("sensor") else "") for c in res["candidates"]]
    assert len(labels) == 3 + 3 + 1 + 1 and labels[0] == "sensor_gain:compression"
    for c in res["candidates"]:
        assert {"effect", "params", "gap_before", "gap_after", "shrink"} <= set(c)
        assert c["shrink"] == pytest.approx(1 - c["gap_after"] / c["gap_before"], abs=1e-3)
        if fx.get_effect(c["effect"]).kind == "sensor":
            assert c["sensor"] in GAP_SENSORS
    v = res["verdict"]
    assert v["effect"] == "sensor_gain" and v["sensor"] == "compression" and v["shrink"] > 0.7
    assert res["candidates"][0]["params"]["gain"] == pytest.approx(1.08, abs=0.01)
    assert "verdict: sensor_gain:compression" in stdout
    held = {c for f in res["cycles"]["folds"] for c in f["held_out"]}
    for f in res["cycles"]["folds"]:
        assert not set(f["fit"]) & set(f["held_out"])
    assert held == {c for f in res["cycles"]["folds"] for c in f["fit"]}
    assert "scale_pa" in res["normalisation"]


def test_report_has_the_gap_map_and_traces(diagnosed):
    _, html, _ = diagnosed
    imgs = re.findall(r"<img alt='([^']+)' src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)
    assert [a for a, _ in imgs] == ["gap map", "traces"]
    assert all(len(b) > 5000 for _, b in imgs)
    assert "Verdict: sensor_gain (compression sensor)" in html


def test_agreeing_data_says_none():
    run = synth.make_run(cycles=6, cfg=CFG, seed=2)
    res = diagnose(run, CFG, ["sensor_gain", "reservoir_leak"], progress=False)
    assert res["verdict"]["effect"] == "none"
    assert res["where"]["sensor"] is None


@pytest.mark.parametrize("args, pattern", [
    (["nope.csv"], "no such file"),
    (["RUN", "--set", "piston.nosuch=1"], "unknown parameter"),
    (["RUN", "--effects", "nosuch"], "unknown effect"),
    (["RUN", "--plugin", "no_such_module_xyz"], "cannot import"),
    (["SHORT"], "needs at least 4 cycles"),
])
def test_bad_input_exit_2_nothing_written(tmp_path, args, pattern):
    run = tmp_path / "run.csv"
    synth.make_run(run, cycles=4, cfg=CFG, seed=1)
    short = tmp_path / "short.csv"
    synth.make_run(short, cycles=3, cfg=CFG, seed=1)
    args = [str(run) if a == "RUN" else str(short) if a == "SHORT" else a for a in args]
    out, rep = tmp_path / "o.json", tmp_path / "o.html"
    r = hiflpc("diagnose", *args, "--json", str(out), "--report", str(rep), "--quiet")
    assert r.returncode == 2, r.stderr
    assert re.search(pattern, r.stderr), r.stderr
    assert not out.exists() and not rep.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]
