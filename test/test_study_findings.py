"""The seed's design-study findings (ch. 6.6, Figs 6-14..6-16, as issue 9 states them), checked
on a few coarse points of each sweep. The figures come from whatever model the config holds, so
the tests hold the findings, not today's numbers; where the model disagrees with the seed the
test says so and checks the model's own finding (docs/design_study.md: seed vs model).

Margins: each bound sits well inside what the model achieves at the time of writing (numbers in
the comments), so a recalibration that keeps a finding passes and one that loses it fails.
"""
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.study import Sweep, run_study

MM2, MM = 1e-6, 1e-3


def _study(key, values):
    base = load_config()
    r = run_study(base, [Sweep(key, tuple(values))], workers=0, progress=False)
    return {round(p[key], 12): p for p in r["points"]}, r["prototype"]


@pytest.fixture(scope="module")
def a2():
    return _study("piston.a2_m2", [v * MM2 for v in (200, 400, 600, 800, 1000)])


@pytest.fixture(scope="module")
def l2():
    return _study("piston.l2_m", [v * MM for v in (500, 1250, 2500, 4000)])


@pytest.fixture(scope="module")
def stiffness():
    k0 = load_config()["diaphragm.stiffness_scale"]
    pts, proto = _study("diaphragm.stiffness_scale", [k0 * f for f in (0.25, 0.75, 1.75)])
    return {round(k / k0, 6): p for k, p in pts.items()}, proto


def _at(points, x, scale):
    return points[round(x * scale, 12)]


def test_every_point_is_fully_pumped_from_a_repeatable_state(a2, l2, stiffness):
    """The study's premise: each point's injection pumps the charge (at most 2 % left) and its
    reservoir starts every cycle at the study pressure. Off (injection not adjusted), the
    prototype leaves ~17 % of its charge in the chamber."""
    for points, proto in (a2, l2, stiffness):
        for p in list(points.values()) + [proto]:
            assert p["fully_pumped"] and p["min_frac"] <= 0.02, p
            assert p["reservoir_held"], p
    assert a2[1]["inj_scale"] > 1.05  # the tested injection (scale 1) does not fully pump


def test_a2_power_density_and_efficiency_peak_together_between_400_and_800_mm2(a2):
    points, proto = a2
    best_pd = max(points, key=lambda k: points[k]["power_density_w_kg"])
    best_eff = max(points, key=lambda k: points[k]["eff_adb"])
    assert 400 * MM2 <= best_pd <= 800 * MM2   # model: 400 of {200..1000} (14.2 W/kg)
    assert 400 * MM2 <= best_eff <= 800 * MM2  # model: 400 (5.2 %)
    peak = points[best_pd]
    # both above the prototype's (model: +19 % power density, 5.2 vs 4.1 % efficiency)
    assert peak["power_density_w_kg"] > 1.08 * proto["power_density_w_kg"]
    assert points[best_eff]["eff_adb"] > 1.08 * proto["eff_adb"]


def test_a2_small_area_loses_to_friction(a2):
    points, _ = a2
    small, peak = _at(points, 200, MM2), _at(points, 400, MM2)
    assert small["power_density_w_kg"] < 0.7 * peak["power_density_w_kg"]  # model: 5.0 vs 14.2
    assert small["eff_adb"] < 0.7 * peak["eff_adb"]                         # model: 1.5 vs 5.2 %
    # the piston's viscous loss per cycle (Darcy-Weisbach, ~L2 / A2^2.5) is the growing loss
    assert small["friction_j"] > 1.8 * peak["friction_j"]                    # model: 23 vs 9.5 J
    # (the model also shows backflow at 200 mm^2, 19 mg: the slow piston turns back while the
    # check valve is still open; the seed names friction alone)


def test_a2_large_area_loses_to_late_check_valve_closing(a2):
    points, _ = a2
    large, peak = _at(points, 1000, MM2), _at(points, 400, MM2)
    assert large["power_density_w_kg"] < 0.7 * peak["power_density_w_kg"]  # model: 6.2 vs 14.2
    assert large["eff_adb"] < 0.7 * peak["eff_adb"]                         # model: 2.4 vs 5.2 %
    # reservoir air flowing back into the pump chamber before the valve closes
    assert large["backflow_kg"] > 4 * peak["backflow_kg"]                    # model: 7.0 vs 0.45 mg
    assert large["backflow_kg"] > 0.05 * large["charge_kg"]
    assert large["friction_j"] < peak["friction_j"]                          # not friction
    # the seed's second factor: a lower pre-combustion pressure at low inertance
    assert large["p_comb_spark_pa"] < peak["p_comb_spark_pa"]


def test_l2_short_tubes_lose_to_a_slow_check_valve(l2):
    points, proto = l2
    short = _at(points, 500, MM)
    assert short["power_density_w_kg"] < 0.5 * proto["power_density_w_kg"]  # model: 0.9 vs 11.9
    assert short["eff_adb"] < 0.5 * proto["eff_adb"]                         # model: 0.2 vs 4.1 %
    assert short["backflow_kg"] > 5 * proto["backflow_kg"]                   # model: 21 vs 1.6 mg


def test_l2_power_density_falls_for_long_tubes_and_lengthening_does_not_help(l2):
    points, proto = l2
    p2500, p4000 = _at(points, 2500, MM), _at(points, 4000, MM)
    # falls as the tube lengthens (model: 11.9 at 1829 mm, 8.6 at 2500, 7.2 at 4000 W/kg)
    assert p4000["power_density_w_kg"] < p2500["power_density_w_kg"] < proto["power_density_w_kg"]
    assert p4000["power_density_w_kg"] < 0.8 * proto["power_density_w_kg"]
    # and the efficiency gains nothing either (model: 3.3 and 3.7 vs 4.1 %)
    for p in (p2500, p4000):
        assert p["eff_adb"] < proto["eff_adb"]
        assert p["friction_j"] > proto["friction_j"]  # the added viscous loss
    # the pump stroke lengthens with the tube (the slower piston)
    assert p4000["pump_stroke_s"] > p2500["pump_stroke_s"] > proto["pump_stroke_s"]


def test_stiffness_efficiency_falls_as_stiffness_rises(stiffness):
    points, proto = stiffness
    effs = [points[0.25]["eff_adb"], points[0.75]["eff_adb"], proto["eff_adb"],
            points[1.75]["eff_adb"]]                 # model: 6.2, 4.8, 4.1, 2.3 %
    assert all(a > 1.05 * b for a, b in zip(effs, effs[1:]))


def test_stiffness_power_density_rises_to_about_the_prototypes_and_falls_beyond(stiffness):
    points, proto = stiffness
    soft, mid, stiff = points[0.25], points[0.75], points[1.75]
    pd = {0.25: soft["power_density_w_kg"], 0.75: mid["power_density_w_kg"],
          1.0: proto["power_density_w_kg"], 1.75: stiff["power_density_w_kg"]}
    assert pd[0.25] < 0.97 * pd[0.75]                 # model: 11.6 vs 12.3 W/kg
    assert 0.5 <= max(pd, key=pd.get) <= 1.0          # model: 0.75 x the prototype's
    assert pd[1.75] < 0.85 * pd[1.0]                  # model: 8.6 vs 11.9 W/kg
    # the seed's reason for the rise: a stiffer diaphragm returns the piston faster
    assert soft["return_stroke_s"] > proto["return_stroke_s"] > stiff["return_stroke_s"]


def test_stiffness_model_disagrees_full_pumping_is_still_reached_when_stiff(stiffness):
    """Seed: beyond the prototype's stiffness full pumping is no longer possible (the air and
    fuel cannot be injected fast enough). Model: 1.75 x the prototype's is still fully pumped,
    with ~1.7 x the tested injection (the search allows up to 4 x); its power density falls
    because that longer injection lengthens the pump stroke and draws more reservoir air."""
    points, proto = stiffness
    stiff = points[1.75]
    assert stiff["fully_pumped"]
    assert stiff["inj_scale"] > 1.2 * proto["inj_scale"]
    assert stiff["pump_stroke_s"] > proto["pump_stroke_s"]
