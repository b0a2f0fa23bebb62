"""The fitted model handed back: the `sensors.*` keys read exactly as the diagnosis' sensor
effects, leave the nominal model bit-identical at their defaults, and `--emit-config` writes an
overrides file that `hiflpc simulate`, the plant's lockstep side and `hiflpc diagnose` take;
on the same data the augmented model leaves `none`."""
import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from hiflpc_ros.core.channels import SENSOR_NAMES
from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.sensors import sensor_keys
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import synth

CFG = load_config()

# one value per key (away from its default), and the same as a diagnosis effect
CASES = [
    ("sensor_gain", "reservoir", {"gain": 0.93, "offset_pa": -2500.0}),
    ("sensor_lag", "combustion", {"tau_s": 8e-4}),
    ("sensor_offset_jump", "compression", {"spark_step_pa": 9e3, "inj_step_pa": -3e3, "tau_s": 0.2}),
    ("sensor_dead_volume", "compression", {"v_seal_m3": 9e-6, "squeeze_per_ml": 0.1}),
]


def hiflpc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


@pytest.mark.parametrize("eid, sensor, vals", CASES)
def test_sensor_keys_read_as_the_effect(eid, sensor, vals):
    eff = fx.get_effect(eid)
    keys, _ = eff.config_values(vals, CFG, sensor)
    assert keys and all(k in sensor_keys(sensor).values() for k in keys)
    by_key = synth.simulate_run(3, [], CFG.with_values(keys), seed=2, noise={}, c2c=0.0)
    by_effect = synth.simulate_run(3, [fx.ActiveEffect(eff, vals, sensor)], CFG, seed=2,
                                   noise={}, c2c=0.0)
    j = SENSOR_NAMES.index(sensor)
    assert not np.allclose(by_key.measured[:, j], by_key.true[:, [0, 1, 2, 3][j]])
    np.testing.assert_allclose(by_key.measured, by_effect.measured, rtol=1e-13, atol=1e-9)


def test_default_sensor_keys_leave_the_model_bit_identical():
    """With noise on, the defaults add nothing: the reading is the true pressure plus the
    per-sensor noise stream, to the bit (a stage left on at its default would change bits)."""
    cfg = CFG.with_values({f"sensors.{s}_noise_pa": 1000.0 for s in SENSOR_NAMES})
    b = synth.simulate_run(2, [], cfg, seed=4, noise={s: 1000.0 for s in SENSOR_NAMES}, c2c=0.0)
    rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(4).spawn(4)]
    from hiflpc_ros.core.channels import O, SENSORS
    per = 100   # the runner measures controller period by controller period
    for i, (_, out, *_r) in enumerate(SENSORS):
        noise = np.concatenate([rngs[i].normal(0.0, 1000.0, per) for _ in range(b.n // per)])
        assert np.array_equal(b.measured[:, i], b.true[:, O[out]] + noise)


@pytest.fixture(scope="module")
def emitted(tmp_path_factory):
    """A plant x sensor run (reservoir leak, compression gain error) diagnosed by the CLI with
    --emit-config, then diagnosed again with that file as its config."""
    d = tmp_path_factory.mktemp("emit")
    run = d / "run.csv"
    leak, gain = fx.get_effect("reservoir_leak"), fx.get_effect("sensor_gain")
    synth.make_run(run, cycles=8, cfg=CFG, seed=21,
                   effects=[fx.ActiveEffect(leak, {"area_m2": 1e-7}),
                            fx.ActiveEffect(gain, {"gain": 1.06, "offset_pa": 3000.0}, "compression")])
    subset = "reservoir_leak,sensor_gain"
    r1 = hiflpc("diagnose", str(run), "--json", str(d / "a.json"), "--emit-config",
                str(d / "fit.yaml"), "--effects", subset, "--quiet", "--workers", "1")
    assert r1.returncode == 0, r1.stderr
    from hiflpc_ros.diagnosis.daq import load_run
    from hiflpc_ros.diagnosis.engine import diagnose
    cfg2 = load_config(d / "fit.yaml")           # as `hiflpc diagnose --config fit.yaml` reads it
    again = diagnose(load_run(run, None, cfg2), cfg2, subset.split(","), progress=False)
    return d, json.loads((d / "a.json").read_text()), (d / "fit.yaml").read_text(), again


def test_emit_config_holds_the_set_with_sources(emitted):
    _, res, text, _ = emitted
    v = res["verdict"]
    assert sorted(m["label"] for m in v["effects"]) == ["reservoir_leak", "sensor_gain:compression"]
    data = yaml.safe_load(text)
    leak = data["reservoir"]["leak_area_m2"]
    assert leak["value"] == pytest.approx(1e-7, rel=0.05)
    assert data["sensors"]["compression_gain"]["value"] == pytest.approx(1.06, abs=0.003)
    for sec in data.values():
        for entry in sec.values():
            assert "fitted by hiflpc diagnose" in entry["source"] and "1 sigma" in entry["source"]
    cfg = load_config(emitted[0] / "fit.yaml")
    assert cfg["sensors.compression_offset_pa"] == pytest.approx(3000.0, abs=300.0)


def test_the_augmented_model_leaves_none_on_the_same_data(emitted):
    _, first, _, again = emitted
    assert first["verdict"]["effect"] != "none"
    assert again["verdict"]["effect"] == "none", again["verdict"]
    assert again["gap_total"] < 0.1 * first["gap_total"]


def test_simulate_and_the_plants_lockstep_run_the_augmented_model(emitted):
    d = emitted[0]
    r = hiflpc("simulate", "--cycles", "2", "--config", str(d / "fit.yaml"), "--out",
               str(d / "aug.csv"), "--quiet")
    assert r.returncode == 0, r.stderr
    from hiflpc_ros.diagnosis.data import load_csv
    sim = load_csv(d / "aug.csv")
    cfg = load_config(d / "fit.yaml")
    from hiflpc_ros.lockstep.runner import run_lockstep
    ls = run_lockstep(cfg, sim.n, keep_blocks=True)
    from hiflpc_ros.core.model import SampleBlock
    blk = SampleBlock.concat(ls.blocks)
    np.testing.assert_allclose(blk.measured[:sim.n], sim.measured, atol=1e-3)
    nominal = synth.simulate_run(2, [], CFG, noise={}, c2c=0.0)
    j = SENSOR_NAMES.index("compression")
    assert np.abs(sim.measured[:, j] - nominal.measured[:sim.n, j]).max() > 1e4
