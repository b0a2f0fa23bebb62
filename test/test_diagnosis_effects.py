"""The candidate library: each effect is the nominal model at its nominal values, changes what
it should and nothing else; the extension point; `hiflpc simulate --effect`."""
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.channels import C, O, SENSOR_NAMES
from hiflpc_ros.core.config import ConfigError, load_config
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import synth
from hiflpc_ros.diagnosis.engine import prepare

CFG = load_config()
REQUIRED = ("sensor_offset_jump", "sensor_gain", "sensor_lag", "sensor_dead_volume",
            "residual_piston_motion", "diaphragm_damping", "ignition_delay", "combustion_energy",
            "wall_heat_loss", "reservoir_heat_loss", "reservoir_leak", "check_valve_leak",
            "friction_factor", "diaphragm_stiffness")


@pytest.fixture(scope="module")
def clean():
    """A noise-free 3-cycle run of the nominal model."""
    return synth.simulate_run(3, cfg=CFG, noise={}, c2c=0.0)


def test_library_has_the_issue_effects_with_valid_bounds():
    lib = fx.library()
    for eid in REQUIRED:
        assert eid in lib
    assert lib["sensor_dead_volume"].sensors == ("compression",)
    for e in lib.values():
        for sensor in (e.sensors or (None,)):
            specs = e.param_specs(CFG, sensor)
            nom = e.nominal(CFG, sensor)
            assert set(nom) == {p.name for p in specs}
            rng = np.random.default_rng(0)
            for _ in range(5):
                d = e.draw(rng, CFG, sensor)
                for p in specs:
                    assert p.lo <= nom[p.name] <= p.hi, (e.id, p.name)
                    assert p.lo <= d[p.name] <= p.hi, (e.id, p.name)


@pytest.mark.parametrize("eid", [e for e in REQUIRED if fx.get_effect(e).kind == "sensor"])
def test_sensor_effect_changes_only_its_sensor(eid, clean):
    e = fx.get_effect(eid)
    for sensor in e.sensors:
        vals = e.draw(np.random.default_rng(1), CFG, sensor)
        m = clean.measured.copy()
        j = SENSOR_NAMES.index(sensor)
        x = e.apply(vals, CFG, m[:, j], clean.true, clean.commands)
        assert not np.allclose(x, m[:, j]), (eid, sensor)
        # nominal values: the identity
        x0 = e.apply(e.nominal(CFG, sensor), CFG, m[:, j], clean.true, clean.commands)
        assert np.array_equal(x0, m[:, j])
        # through the SensorBank hook, the other sensors stay bit-identical
        run = synth.simulate_run(3, [fx.ActiveEffect(e, vals, sensor)], CFG, noise={}, c2c=0.0)
        for i in range(len(SENSOR_NAMES)):
            same = np.array_equal(run.measured[:, i], clean.measured[:, i])
            assert same == (i != j), (eid, sensor, SENSOR_NAMES[i])
        assert np.array_equal(run.true, clean.true)  # the plant never sees a sensor effect


def test_sensor_effects_act_where_the_physics_says(clean):
    comp = SENSOR_NAMES.index("compression")
    x = clean.measured[:, comp]
    v = clean.true[:, O["v_comp_m3"]]
    dv = fx.get_effect("sensor_dead_volume")
    y = dv.apply({"v_seal_m3": 8e-6, "squeeze_per_ml": 0.15}, CFG, x, clean.true, clean.commands)
    sealed = v < 8e-6
    assert sealed.any() and np.array_equal(y[~sealed], x[~sealed])
    assert np.all(y[sealed] >= x[sealed] * 0.999) and y.max() > 1.3 * x.max()  # a late-stroke spike
    oj = fx.get_effect("sensor_offset_jump")
    y = oj.apply({"spark_step_pa": 2e4, "inj_step_pa": 0.0, "tau_s": 0.5}, CFG, x, clean.true,
                 clean.commands)
    first_spark = int(np.flatnonzero(clean.commands[:, C["spark"]] > 0)[0])
    assert np.array_equal(y[:first_spark], x[:first_spark])
    assert y[first_spark] - x[first_spark] == pytest.approx(2e4)
    lag = fx.get_effect("sensor_lag")
    y = lag.apply({"tau_s": 2e-3}, CFG, x, clean.true, clean.commands)
    assert y[0] == x[0] and y.max() < x.max()
    assert abs(int(np.argmax(y)) - int(np.argmax(x))) > 5  # the peak comes later


@pytest.mark.parametrize("eid", [e for e in fx.BUILTIN_IDS if fx.get_effect(e).kind == "plant"])
def test_plant_effect_sets_only_its_config_keys(eid):
    e = fx.get_effect(eid)
    nom = e.nominal(CFG)
    ov = e.overrides(nom, CFG)
    assert all(CFG[k] == v for k, v in ov.items())       # nominal: the config as it is
    d = e.draw(np.random.default_rng(2), CFG)
    ov = e.overrides(d, CFG)
    changed = {k for k, v in ov.items() if CFG[k] != v}
    assert changed and changed == set(ov)
    cfg2 = CFG.with_values(ov)
    assert {k for k in CFG if CFG[k] != cfg2[k]} == changed


def test_plant_effects_change_the_traces_they_should():
    base = synth.simulate_run(4, cfg=CFG, noise={}, c2c=0.0)   # diagnosis needs 4 cycles
    cases = {
        "residual_piston_motion": ({"flow_m3_s": 4e-4}, "p_comb_pa", "injection"),
        "ignition_delay": ({"delay_s": 2e-3}, "p_comb_pa", "combustion"),
        "reservoir_leak": ({"area_m2": 1e-7}, "p_res_pa", "return"),
    }
    ctx = prepare(synth.as_run(base), CFG)
    from hiflpc_ros.diagnosis.phases import PHASES, labels
    lab = labels(ctx.gm.cycles, base.n)
    for eid, (vals, out, phase) in cases.items():
        e = fx.get_effect(eid)
        run = synth.simulate_run(4, [fx.ActiveEffect(e, e.check(vals, CFG))], CFG, noise={}, c2c=0.0)
        d = np.abs(run.true[:, O[out]] - base.true[:, O[out]])
        assert d[lab == PHASES.index(phase)].max() > 1e3, eid


def test_parse_effect_arg_and_errors():
    a = fx.parse_effect_arg("sensor_gain:compression=gain=1.05,offset_pa=2000", CFG)
    assert a.sensor == "compression" and a.values == {"gain": 1.05, "offset_pa": 2000.0}
    a = fx.parse_effect_arg("reservoir_leak=area_m2=2e-7", CFG)
    assert a.overrides(CFG) == {"reservoir.leak_area_m2": 2e-7}
    assert fx.parse_effect_arg("sensor_dead_volume=v_seal_m3=8e-6,squeeze_per_ml=0.1", CFG).sensor == "compression"
    for bad, msg in (("nosuch=x=1", "unknown effect"), ("sensor_gain=gain=1.1", "name the sensor"),
                     ("reservoir_leak:reservoir=area_m2=1e-8", "names no sensor"),
                     ("reservoir_leak=area=1e-8", "unknown parameter"),
                     ("reservoir_leak=area_m2=1", "outside its bounds"),
                     ("sensor_lag:buffer=tau_s=1e-3", "applies to")):
        with pytest.raises(ConfigError, match=msg):
            fx.parse_effect_arg(bad, CFG)


class _Hysteresis(fx.SensorEffect):
    id = "test_hysteresis"
    sensors = ("compression",)
    params = (fx.Param("band_pa", 0.0, 2e4, "Pa"),)

    def nominal(self, cfg, sensor=None):
        return {"band_pa": 0.0}

    def transform(self, v, cfg, x, true, commands, t_s, state):
        return x - v["band_pa"] * np.sign(np.gradient(x))


def test_extension_point_register_and_plugin(tmp_path):
    try:
        fx.register_effect(_Hysteresis())
        assert "test_hysteresis" in fx.library()
        assert [c.label for c in fx.candidates(["test_hysteresis"])] == ["test_hysteresis:compression"]
        with pytest.raises(ValueError, match="already registered"):
            fx.register_effect(_Hysteresis())
    finally:
        fx.unregister_effect("test_hysteresis")
    plug = tmp_path / "my_effects.py"
    plug.write_text(
        "from hiflpc_ros.diagnosis.effects import ConfigEffect, Param, register_effect\n"
        "register_effect(ConfigEffect('test_exhaust_area', {'area_m2': 'valves.exh_area_m2'},\n"
        "    [Param('area_m2', 1e-5, 7.854e-5, 'm^2')], 'exhaust valve smaller'))\n")
    try:
        fx.load_plugin(str(plug))
        e = fx.get_effect("test_exhaust_area")
        assert e.overrides({"area_m2": 2e-5}, CFG) == {"valves.exh_area_m2": 2e-5}
    finally:
        fx.unregister_effect("test_exhaust_area")
    with pytest.raises(ConfigError, match="cannot import"):
        fx.load_plugin("no_such_module_xyz")


def hiflpc(*args):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True)


def test_simulate_effect_what_if(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    r = hiflpc("simulate", "--cycles", "1", "--out", str(a), "--quiet")
    assert r.returncode == 0, r.stderr
    r = hiflpc("simulate", "--cycles", "1", "--out", str(b), "--quiet",
               "--effect", "sensor_gain:compression=gain=1.05,offset_pa=2000")
    assert r.returncode == 0, r.stderr
    da, db = (np.loadtxt(f, delimiter=",", skiprows=1) for f in (a, b))
    assert np.array_equal(da[:, [1, 3, 4]], db[:, [1, 3, 4]])
    assert np.allclose(db[:, 2], 1.05 * da[:, 2] + 2000, atol=2e-3)
    c = tmp_path / "c.csv"
    r = hiflpc("simulate", "--cycles", "1", "--out", str(c), "--quiet",
               "--effect", "sensor_gain:combustion=gain=1.5")
    assert r.returncode == 2 and "outside its bounds" in r.stderr and not c.exists()


# --- the entry-point group hiflpc_ros.effects ------------------------------------------------
#
# A throwaway distribution on sys.path (a .dist-info with entry_points.txt, as pip installs
# one) publishing an effect in each of the four forms the group accepts: an Effect, a list of
# them, a function returning them and a module that registers them on import; plus one entry
# point in another group, which must not load.

_EP_MODULE = '''
from hiflpc_ros.diagnosis.effects import ConfigEffect, Param, register_effect


def _exhaust(eid):
    return ConfigEffect(eid, {"area_m2": "valves.exh_area_m2"},
                        [Param("area_m2", 1e-5, 7.854e-5, "m^2")], "exhaust valve smaller")


EFFECT = _exhaust("ep_object")
EFFECTS = [_exhaust("ep_list_a"), _exhaust("ep_list_b")]
OTHER_GROUP = _exhaust("ep_other_group")


def effects():
    return [_exhaust("ep_function")]
'''
_EP_REGISTERING = '''
from hiflpc_test_effects import _exhaust
from hiflpc_ros.diagnosis.effects import register_effect
register_effect(_exhaust("ep_module"))
'''
_EP_CHECK = r'''
import json
from hiflpc_ros.diagnosis import effects as fx
names = fx.load_entry_points()
lib = fx.library()
print(json.dumps({"names": sorted(names), "again": fx.load_entry_points(),
                  "added": sorted(set(lib) - set(fx.BUILTIN_IDS)),
                  "builtins_first": list(lib)[:len(fx.BUILTIN_IDS)] == list(fx.BUILTIN_IDS),
                  "candidates": [c.label for c in fx.candidates(["ep_object", "ep_module"])]}))
'''


def _effects_distribution(root):
    (root / "hiflpc_test_effects.py").write_text(_EP_MODULE)
    (root / "hiflpc_test_effects_registering.py").write_text(_EP_REGISTERING)
    info = root / "hiflpc_test_effects-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hiflpc-test-effects\n"
                                   "Version: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[hiflpc_ros.effects]\n"
        "object = hiflpc_test_effects:EFFECT\n"
        "list = hiflpc_test_effects:EFFECTS\n"
        "function = hiflpc_test_effects:effects\n"
        "module = hiflpc_test_effects_registering\n"
        "\n[hiflpc_ros.not_effects]\n"
        "other = hiflpc_test_effects:OTHER_GROUP\n")
    import os
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root)
    return env


def test_effect_entry_points_are_loaded(tmp_path):
    import json
    env = _effects_distribution(tmp_path)
    r = subprocess.run([sys.executable, "-c", _EP_CHECK], capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["names"] == ["function", "list", "module", "object"]
    assert got["again"] == []                         # loaded once per process
    assert got["added"] == ["ep_function", "ep_list_a", "ep_list_b", "ep_module", "ep_object"]
    assert got["builtins_first"]
    assert got["candidates"] == ["ep_object", "ep_module"]
    # and the CLI finds one: a what-if run with the published effect is the run with its key
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for out, extra in ((a, ["--effect", "ep_object=area_m2=2e-5"]),
                       (b, ["--set", "valves.exh_area_m2=2e-5"])):
        r = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles", "1",
                            "--out", str(out), "--quiet", *extra], capture_output=True,
                           text=True, env=env, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stderr
    assert a.read_bytes() == b.read_bytes()
    r = hiflpc("simulate", "--cycles", "1", "--quiet", "--effect", "ep_object=area_m2=2e-5")
    assert r.returncode == 2 and "unknown effect 'ep_object'" in r.stderr   # not installed here


RES_SENSOR_VALUES = {"sensor_offset_jump": {"spark_step_pa": 1e4, "inj_step_pa": -5.5e3, "tau_s": 1.35},
                     "sensor_gain": {"gain": 0.91, "offset_pa": 3.5e3},
                     "sensor_lag": {"tau_s": 0.014}}


@pytest.mark.parametrize("eid", sorted(RES_SENSOR_VALUES))
def test_a_reservoir_sensor_effect_at_its_true_values_reproduces_the_data(eid):
    """The replay reads the run's initial reservoir pressure from the reservoir sensor, so a
    reservoir sensor effect must undo itself there too. An offset jump steps at the fuel
    injector's opening at sample 0, inside the readings the level is averaged over: the level
    read 5.5 kPa low and the true effect at its true values left a gap (held-out shrink 0.967,
    the reservoir/combustion cell at 115 floors, noise-free: seed-3863 and 6151 run 1, a
    reservoir gain named beside the true jump). Noise-free, the model at the true values is the
    data to within the integrator's tolerance."""
    e = fx.get_effect(eid)
    vals = e.check(RES_SENSOR_VALUES[eid], CFG, "reservoir")
    block = synth.simulate_run(6, [fx.ActiveEffect(e, vals, "reservoir")], CFG, noise={}, c2c=0.0)
    ctx = prepare(synth.as_run(block), CFG)
    cols = ctx.set_cols([(fx.Candidate(e, "reservoir"), vals)])
    i = SENSOR_NAMES.index("reservoir")
    assert np.abs(cols[:, 2] - block.measured[:, i]).max() < 20.0      # Pa (noise: 100 Pa)
    assert np.abs(cols[:, :2] - block.measured[:, :2]).max() < 500.0   # as without the effect


def test_configured_reservoir_offset_steps_are_undone_in_the_initial_state():
    """The same through the config (`--emit-config` writes the fitted steps as sensors.* keys):
    the replay of a run made with configured reservoir offset steps, on that config, starts
    the reservoir where the run did."""
    cfg = CFG.with_values({"sensors.reservoir_jump_spark_pa": 1e4,
                           "sensors.reservoir_jump_inj_pa": -5.5e3,
                           "sensors.reservoir_jump_tau_s": 1.35})
    block = synth.simulate_run(6, [], cfg, noise={}, c2c=0.0)
    ctx = prepare(synth.as_run(block), cfg)
    assert ctx.replay.p_res0 == pytest.approx(cfg["initial.p_res_pa"], abs=1.0)
    i = SENSOR_NAMES.index("reservoir")
    assert np.abs(ctx.nominal_cols[:, 2] - block.measured[:, i]).max() < 20.0
