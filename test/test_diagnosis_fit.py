"""Fitting: a known parameter is recovered, with an uncertainty that covers the error."""
import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import synth
from hiflpc_ros.diagnosis.engine import _fit_one, prepare
from hiflpc_ros.diagnosis.fit import fit

CFG = load_config()


def test_fit_recovers_a_line_with_clustered_errors():
    rng = np.random.default_rng(3)
    x = np.linspace(0, 1, 200)
    noise = rng.normal(0, 0.05, (12, 1)) + rng.normal(0, 0.02, (12, 200))  # per-cycle offsets

    def residual(v):
        return (2.0 * x + 0.5) + noise - (v["a"] * x + v["b"])
    specs = (fx.Param("a", 0.0, 5.0), fx.Param("b", -2.0, 2.0))
    r = fit(specs, {"a": 0.0, "b": 0.0}, residual)
    assert r.values["a"] == pytest.approx(2.0, abs=0.05)
    assert r.values["b"] == pytest.approx(0.5 + noise.mean(), abs=0.01)
    # the cycle-clustered sigma of b sees the per-cycle offsets: ~0.05 / sqrt(12)
    assert 0.005 < r.sigma["b"] < 0.03


def _fit(eid, sensor, vals, noise=None, cycles=8, c2c=0.0, seed=4):
    e = fx.get_effect(eid)
    block = synth.simulate_run(cycles, [fx.ActiveEffect(e, e.check(vals, CFG, sensor), sensor)],
                               CFG, seed=seed, noise=noise if noise is not None else {}, c2c=c2c)
    ctx = prepare(synth.as_run(block), CFG)
    return _fit_one(ctx, fx.Candidate(e, sensor))


def test_sensor_gain_recovered_exactly_on_clean_data():
    r = _fit("sensor_gain", "compression", {"gain": 1.07, "offset_pa": 3000.0})
    for f in r["fits"]:
        assert f.values["gain"] == pytest.approx(1.07, rel=1e-3)
        assert f.values["offset_pa"] == pytest.approx(3000.0, abs=100.0)
    assert r["after"]["total"] < 1e-3


def test_plant_parameter_recovered_with_noise_and_cycle_spread():
    true = 8e-8
    # the rig-like sensor noise of synthetic runs (synth.DEFAULT_NOISE_PA) and a 2 % spread
    # of the combustion energy from cycle to cycle
    r = _fit("reservoir_leak", None, {"area_m2": true}, noise=synth.DEFAULT_NOISE_PA,
             cycles=12, c2c=0.02)
    assert len(r["fits"]) == 2                       # one per fold
    for f in r["fits"]:
        est, sig = f.values["area_m2"], f.sigma["area_m2"]
        # measured (seed 4, converged model of issue 8): errors -13.4 % and -3.5 % of the true
        # area, sigma 11.7 % and 15.3 % (one noise realisation: the error is a 1-sigma draw)
        assert sig is not None and 0 < sig < 0.2 * true
        assert abs(est - true) < 0.18 * true         # 13.4 % measured, a 35 % margin
        assert abs(est - true) < 2 * sig             # covered by 2 sigma (1.15 sigma measured)


def test_quantised_ignition_delay_found_on_its_grid():
    r = _fit("ignition_delay", None, {"delay_s": 2.3e-3})
    for f in r["fits"]:
        assert f.values["delay_s"] == pytest.approx(2.3e-3, abs=1e-9)
