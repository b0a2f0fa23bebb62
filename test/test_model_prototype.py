"""The default config against the prototype's measured run (seed ch. 6): 4 Hz open loop,
14 cycles from a 542 kPa reservoir. Ranges from issue 2's acceptance table."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.runner import run_open_loop


@pytest.fixture(scope="module")
def run():
    cfg = load_config()
    assert cfg["initial.p_res_pa"] == 542e3 and cfg["controller.freq_hz"] == 4.0
    return run_open_loop(cfg, 14)


def test_reservoir_after_14_cycles(run):
    assert run.cycles[0]["p_res_start_pa"] == 542e3
    assert 579e3 <= run.cycles[-1]["p_res_end_pa"] <= 599e3


def test_propane_per_cycle(run):
    assert run.mean["fuel_kg"] == pytest.approx(1.562e-6, rel=0.15)


def test_mean_efficiency(run):
    assert 100 * run.mean["eff_adb"] == pytest.approx(3.35, abs=0.5)
    assert 100 * run.mean["eff_iso"] == pytest.approx(6.26, abs=0.85)


def test_mean_power(run):
    assert run.mean["e_adb_j"] * 4.0 == pytest.approx(9.6, abs=1.6)
    assert run.mean["e_iso_j"] * 4.0 == pytest.approx(17.9, abs=3.0)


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
