"""The study's draws: an out-of-library effect a library set represents to within the noise is
redrawn (it is not out of the library for those data), and a pair's members are measured beside
each other, not only alone."""
import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import harness

CYCLES = 16


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_an_out_of_library_draw_the_library_represents_is_redrawn(cfg):
    spec = {"kind": "out_of_library", "effect": "sensor_nonlinearity", "seed": 9010,
            "params": {"draw_seed": 31}}
    ool = harness.OUT_OF_LIBRARY["sensor_nonlinearity"]
    first = ool.draw(np.random.default_rng(31), cfg)
    assert first["sensor"] == "compression" and 0.15 < first["k"] < 0.17
    floor = harness._null_floor(CYCLES, cfg, spec["seed"])
    # a weak quadratic compression term: within the noise of a calibration gain and offset
    # beside one more library effect (seed 4271 run 60: named confident as gain + energy)
    assert harness._beyond_nearest(spec, first, CYCLES, cfg, floor) < 2.5
    v = harness.draw_out_of_library(spec, CYCLES, cfg)
    assert v["draws"] > 1 and v["beyond_nearest_z"] > 2.5, v
    assert harness._beyond_nearest(spec, v, CYCLES, cfg, floor) == pytest.approx(v["beyond_nearest_z"])
    # a strong one is kept as drawn
    strong = {**spec, "params": {"draw_seed": 8}}
    v8 = harness.draw_out_of_library(strong, CYCLES, cfg)
    assert v8["draws"] == 1 and v8["k"] == ool.draw(np.random.default_rng(8), cfg)["k"]


def test_a_member_the_other_hides_is_measured_beside_it(cfg):
    # seed 4271 run 74: a wall heat loss hides a compression recess that alone is significant
    heat = {"effect": "wall_heat_loss", "sensor": None, "params": {"h_w_per_k": 0.85}}
    recess = {"effect": "sensor_dead_volume", "sensor": "compression",
              "params": {"v_seal_m3": 9.87e-6, "squeeze_per_ml": 0.031}}
    floor = harness._null_floor(CYCLES, cfg, 9011)
    ok, z_alone = harness._alone_significant(recess, CYCLES, cfg, 9011, floor)
    assert ok and z_alone > 20
    z_heat, z_recess = harness._pair_z([heat, recess], CYCLES, cfg, 9011)[0]
    assert z_heat > 10 and z_recess < 2.5
    # two effects on different sensors and phases stay apart
    leak = {"effect": "reservoir_leak", "sensor": None, "params": {"area_m2": 8e-8}}
    lag = {"effect": "sensor_lag", "sensor": "combustion", "params": {"tau_s": 1e-3}}
    assert min(harness._pair_z([leak, lag], CYCLES, cfg, 9011)[0]) > 2.5
    # the pair's magnitudes are redrawn until each shows beside the other (draw seed 0: the
    # first draw's recess is hidden, the second's is not)
    spec = {"members": [{"effect": "wall_heat_loss", "sensor": None},
                        {"effect": "sensor_dead_volume", "sensor": "compression"}],
            "seed": 9011, "draw_seed": 0}
    got = harness.draw_pair_magnitudes(spec, CYCLES, cfg)
    assert [m["pair_draws"] for m in got] == [2, 2]
    assert min(m["beside_z"] for m in got) > 2.5 and min(m["alone_z"] for m in got) > 2.5
    assert [m["beside_z"] for m in got] == pytest.approx(
        harness._pair_z(got, CYCLES, cfg, 9011)[0])


def test_a_pair_that_cancels_is_redrawn(cfg):
    # seed 6607 run 63: a diaphragm damping and a friction factor below the nominal one, each
    # significant alone and beside the other, together leave no significant cell (`none`)
    damping = {"effect": "diaphragm_damping", "sensor": None,
               "params": {"damping_pa_s_m3": 52225514.56265933}}
    friction = {"effect": "friction_factor", "sensor": None, "params": {"f": 0.09684973312576353}}
    seed = 6607 * 100003 + 63 + 1
    beside, together = harness._pair_z([damping, friction], CYCLES, cfg, seed)
    assert min(beside) > 10 and together < 2.5
    spec = {"members": [{"effect": "diaphragm_damping", "sensor": None},
                        {"effect": "friction_factor", "sensor": None}],
            "seed": seed, "draw_seed": 36}
    # draw seed 36: the first draw shows each member beside the other, but not the two together
    got = harness.draw_pair_magnitudes(spec, CYCLES, cfg)
    assert [m["pair_draws"] for m in got] == [2, 2]
    assert min(m["together_z"] for m in got) > 2.5 and min(m["beside_z"] for m in got) > 2.5
    assert got[0]["together_z"] == pytest.approx(harness._pair_z(got, CYCLES, cfg, seed)[1])
