"""The default config against the prototype's measured run (seed ch. 6.4), like for like: each
seed figure beside the model's figure over the same cycles (hiflpc_ros.tools.calibration,
docs/calibration.md). 4 Hz open loop, 14 cycles from a 542 kPa reservoir.

Two kinds of bound: the issue-8 targets around the seed's figures (10 %, efficiencies 0.3
points, 5 kPa on the reservoir) and, tighter, the figures this calibration achieves with a 2 %
margin (0.1 points on efficiencies), so that a changed coefficient shows even where the model
would still be inside the seed's band."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.tools.calibration import LIKE_FOR_LIKE, band, like_for_like
from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.runner import run_open_loop

# what the calibrated default config gives (python -m hiflpc_ros.tools.calibration)
ACHIEVED = {
    "eff_adb_10_pct": 3.267, "eff_iso_10_pct": 6.287, "power_adb_10_w": 9.472,
    "power_iso_10_w": 18.229, "one_gain_kpa": 3.442, "one_e_adb_j": 2.503,
    "one_e_iso_j": 4.819, "one_fuel_kg": 1.583e-6, "one_eff_adb_pct": 3.412,
    "one_eff_iso_pct": 6.568, "p_res_14_kpa": 587.64,
}
MARGIN_REL = 0.02
MARGIN_PTS = 0.1  # efficiencies, percentage points
MARGIN_KPA = 2.0  # the reservoir after 14 cycles


@pytest.fixture(scope="module")
def run():
    cfg = load_config()
    assert cfg["initial.p_res_pa"] == 542e3 and cfg["controller.freq_hz"] == 4.0
    return run_open_loop(cfg, 14)


@pytest.fixture(scope="module")
def fig(run):
    return like_for_like(run.cycles)


@pytest.mark.parametrize("name", list(LIKE_FOR_LIKE))
def test_like_for_like_figure_within_the_seed_target(fig, name):
    lo, hi = band(name)
    assert lo <= fig[name] <= hi


@pytest.mark.parametrize("name", list(LIKE_FOR_LIKE))
def test_like_for_like_figure_as_calibrated(fig, name):
    if name.endswith("_pct"):
        tol = MARGIN_PTS
    elif name == "p_res_14_kpa":
        tol = MARGIN_KPA
    else:
        tol = MARGIN_REL * abs(ACHIEVED[name])
    assert fig[name] == pytest.approx(ACHIEVED[name], abs=tol)


def test_the_spans_are_the_seeds(run, fig):
    """Ten cycles with the buffer valve shut (Eq 13 valid in every one), the first refill in
    the eleventh; the single-cycle example is the cycle that starts nearest 558.63 kPa."""
    assert run.cycles[0]["p_res_start_pa"] == 542e3
    assert fig["refilled_cycles_0_9"] == []
    assert [c["fuel_method"] for c in run.cycles[:10]] == ["eq13"] * 10
    assert run.cycles[10]["fuel_method"] == "flow"
    assert fig["one_cycle_index"] == 4
    assert abs(fig["one_p_res_start_kpa"] - 558.63) < 2.0


def test_peak_pressures(run):
    assert 1.5e6 <= run.mean["peak_comb_pa"] <= 2.3e6
    assert 0.8e6 <= run.mean["peak_comp_pa"] <= 1.5e6
    for c in run.cycles:  # every cycle fires and pumps, none blows past the ranges
        assert 1.2e6 <= c["peak_comb_pa"] <= 2.6e6
        assert c["peak_comp_pa"] > c["p_res_start_pa"]


def test_every_cycle_pumps_and_the_figures_hang_together(run):
    assert len(run.cycles) == 14
    for c in run.cycles:
        assert c["p_res_end_pa"] > c["p_res_start_pa"]
        assert c["e_fuel_j"] == pytest.approx(c["fuel_kg"] * 46.35e6)
        assert c["eff_adb"] == pytest.approx(c["e_adb_j"] / c["e_fuel_j"])
        assert 0 < c["e_adb_j"] < c["e_iso_j"]
    starts = [c["p_res_start_pa"] for c in run.cycles[1:]]
    ends = [c["p_res_end_pa"] for c in run.cycles[:-1]]
    assert starts == ends


def test_summary_json_contract(tmp_path):
    out = tmp_path / "s.json"
    subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles", "2",
                    "--summary", str(out), "--quiet"], check=True, capture_output=True)
    s = json.loads(out.read_text())
    keys = {"index", "p_res_start_pa", "p_res_end_pa", "fuel_kg", "e_fuel_j", "e_adb_j",
            "e_iso_j", "eff_adb", "eff_iso", "peak_comb_pa", "peak_comp_pa"}
    assert {"cycles", "mean", "sim_s", "wall_s"} <= set(s)
    assert len(s["cycles"]) == 2 and all(keys <= set(c) for c in s["cycles"])
    assert keys <= set(s["mean"])
    assert s["sim_s"] == pytest.approx(0.5)
    assert np.isfinite([s["mean"][k] for k in keys]).all()
