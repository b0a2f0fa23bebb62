"""`hiflpc study`: the JSON contract, the CSV and plot, an existing cluster, refusals (exit 2,
nothing written), and the study's own rules (derived inertance and mass, presets relative to
the prototype, repeatable state, figures converged in solver tolerance)."""
import dataclasses
import json
import subprocess
import sys

import pytest

from hiflpc_ros.core.config import ConfigError, load_config
from hiflpc_ros.study import CONTRACT, PRESETS, StudyRules, Sweep, evaluate, preset_sweep
from hiflpc_ros.study.sweep import derived, device_mass, parse_sweep

FIELDS = set(CONTRACT) | {"piston.a2_m2"}


def hiflpc(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=600, **kw)


def test_json_csv_and_plot_of_a_two_point_sweep(tmp_path):
    js, csv, png = tmp_path / "s.json", tmp_path / "s.csv", tmp_path / "s.png"
    r = hiflpc("study", "--sweep", "piston.a2_m2=4e-4:5e-4:2", "--workers", "0", "--quiet",
               "--json", str(js), "--out", str(csv), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    d = json.loads(js.read_text())
    assert {"points", "prototype", "wall_s", "workers"} <= set(d)
    assert isinstance(d["wall_s"], float) and d["workers"] == 1
    assert [p["piston.a2_m2"] for p in d["points"]] == [4e-4, 5e-4]
    for p in d["points"] + [d["prototype"]]:
        assert FIELDS <= set(p)
        assert isinstance(p["fully_pumped"], bool)
        assert p["power_density_w_kg"] == pytest.approx(
            p["e_adb_j"] * p["f_max_hz"] / p["mass_kg"])
        assert p["f_max_hz"] == pytest.approx(1 / (p["pump_stroke_s"] + p["return_stroke_s"]))
        assert p["eff_adb"] == pytest.approx(p["e_adb_j"] / (p["fuel_kg"] * 46.35e6))
        assert p["backflow_kg"] >= 0
    assert d["prototype"]["piston.a2_m2"] == load_config()["piston.a2_m2"]
    assert d["prototype"]["mass_kg"] == pytest.approx(2.6)
    rows = csv.read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("point,piston.a2_m2,fully_pumped,inj_scale")
    assert rows[1].startswith("prototype,")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2 points (2 fully pumped)" in r.stdout


def test_a_study_on_an_existing_cluster_matches_the_in_process_one(tmp_path):
    from distributed import LocalCluster
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        r = hiflpc("study", "--sweep", "piston.l2_m=1.5:1.5:1", "--quiet", "--json", str(a),
                   "--scheduler", cluster.scheduler_address)
        assert r.returncode == 0, r.stderr
    r = hiflpc("study", "--sweep", "piston.l2_m=1.5:1.5:1", "--quiet", "--json", str(b),
               "--workers", "0")
    assert r.returncode == 0, r.stderr
    da, db = json.loads(a.read_text()), json.loads(b.read_text())
    assert da["scheduler"].startswith("tcp://") and db["scheduler"] == "in-process"
    assert da["points"] == db["points"] and da["prototype"] == db["prototype"]


@pytest.mark.parametrize("args, needle", [
    (["--sweep", "piston.nope=1:2:3"], "unknown parameter 'piston.nope'"),
    (["--sweep", "piston.a2_m2=1e-4:5e-2:3"], "outside its allowed range"),
    (["--sweep", "piston.a2_m2=1e-4:5e-4"], "expected KEY=START:STOP:N"),
    (["--sweep", "piston.a2_m2=1e-4:5e-4:0"], "N must be at least 1"),
    (["--sweep", "piston.a2_m2=1e-4:5e-4:x"], "not a whole number"),
    (["--sweep", "piston.a2_m2=1e-4:5e-4:1"], "one point needs START = STOP"),
    (["--sweep", "piston.a2_m2=a:5e-4:3"], "is not a number"),
    (["--sweep", "piston.a2_m2=1e-4:5e-4:2", "--sweep", "piston.a2_m2=1e-4:5e-4:2"],
     "swept twice"),
    # the derived inertance of a thin long tube leaves its range: caught before any work
    (["--sweep", "piston.a2_m2=1e-5:1e-5:1", "--set", "piston.l2_m=5"],
     "'piston.inertance_kg_m4'"),
    (["--preset", "fig6-14", "--points", "1"], "at least 2 points"),
    (["--sweep", "piston.l2_m=1:2:2", "--points", "4"], "--points goes with --preset"),
    (["--preset", "fig6-14", "--workers", "-1"], "--workers -1"),
    (["--preset", "fig6-14", "--scheduler", "nohost"], "not of the form tcp://HOST:PORT"),
    (["--preset", "fig6-14", "--p-res", "5"], "'initial.p_res_pa'"),
])
def test_bad_input_is_refused_with_exit_2_and_nothing_written(tmp_path, args, needle):
    out = [tmp_path / "s.json", tmp_path / "s.csv", tmp_path / "s.png"]
    r = hiflpc("study", *args, "--json", str(out[0]), "--out", str(out[1]), "--plot", str(out[2]))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert not any(p.exists() for p in out) and list(tmp_path.iterdir()) == []


def test_an_unreachable_scheduler_exits_2_and_writes_nothing(tmp_path):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    js = tmp_path / "s.json"
    r = hiflpc("study", "--sweep", "piston.l2_m=1:1:1", "--scheduler", f"tcp://127.0.0.1:{port}",
               "--json", str(js), "--quiet")
    assert r.returncode == 2
    assert "cannot reach the dask scheduler" in r.stderr
    assert not js.exists()


def test_usage_errors_exit_2():
    assert hiflpc("study").returncode == 2                        # neither --sweep nor --preset
    assert hiflpc("study", "--preset", "fig6-99").returncode == 2
    r = hiflpc("study", "--preset", "fig6-14", "--workers", "1", "--scheduler", "tcp://a:1")
    assert r.returncode == 2 and "not allowed with" in r.stderr


def test_inertance_and_mass_follow_the_piston_geometry():
    base = load_config()
    rho, a2, l2, inert = (base[k] for k in ("piston.rho_kg_m3", "piston.a2_m2", "piston.l2_m",
                                            "piston.inertance_kg_m4"))
    ends = inert - rho * l2 / a2
    assert 0 < ends < 0.01 * inert  # the hemispherical ends: a small share
    ov = derived(base, {"piston.a2_m2": 2 * a2})
    assert ov["piston.inertance_kg_m4"] == pytest.approx(ends + rho * l2 / (2 * a2), rel=1e-12)
    ov = derived(base, {"piston.l2_m": 3 * l2})
    assert ov["piston.inertance_kg_m4"] == pytest.approx(ends + rho * 3 * l2 / a2, rel=1e-12)
    assert "piston.inertance_kg_m4" not in derived(base, {"diaphragm.stiffness_scale": 0.5})
    cfg = base.with_values(derived(base, {"piston.a2_m2": 2 * a2}))
    liquid = rho * a2 * l2
    assert liquid == pytest.approx(0.519, abs=0.005)  # ch. 6.3: 0.52 kg of piston liquid
    assert device_mass(base, cfg, 2.6) == pytest.approx(2.6 + liquid)
    assert device_mass(base, base, 2.6) == 2.6


def test_presets_are_the_seeds_ranges_relative_to_the_prototype():
    base = load_config()
    a2 = preset_sweep("fig6-14", base)
    assert a2.key == "piston.a2_m2" and a2.values[0] == pytest.approx(100e-6)
    assert a2.values[-1] == pytest.approx(2500e-6)
    l2 = preset_sweep("fig6-15", base, 5)
    assert l2.key == "piston.l2_m" and len(l2.values) == 5 and l2.values[-1] == pytest.approx(6.0)
    soft = base.with_values({"diaphragm.stiffness_scale": 0.4})
    k = preset_sweep("fig6-16", soft)
    assert k.values[0] == pytest.approx(0.04) and k.values[-1] == pytest.approx(0.72)
    assert set(PRESETS) == {"fig6-14", "fig6-15", "fig6-16"}
    assert parse_sweep("piston.l2_m=1:2:3", base) == Sweep("piston.l2_m", (1.0, 1.5, 2.0))
    with pytest.raises(ConfigError):
        parse_sweep("piston.l2_m=1:2:3:4", base)


@pytest.fixture(scope="module")
def prototype():
    return evaluate(load_config(), StudyRules())


def test_the_reported_cycle_is_a_repeatable_state(prototype):
    """More cycles from rest give the same figures: they are those of the settled cycle, not of
    the first cycles from rest (which differ by ~15 %)."""
    p = prototype
    assert p["settled"] and p["reservoir_held"] and p["cycles"] >= 4
    rules = dataclasses.replace(StudyRules(), min_cycles=p["cycles"] + 6)
    q = evaluate(load_config(), rules)
    for k in ("e_adb_j", "fuel_kg", "pump_stroke_s", "return_stroke_s", "inj_scale"):
        assert q[k] == pytest.approx(p[k], rel=2e-3), k
    first = evaluate(load_config(), dataclasses.replace(StudyRules(), min_cycles=1, max_cycles=1))
    assert abs(first["e_adb_j"] / p["e_adb_j"] - 1) > 0.02  # the rule does something


def test_the_figures_do_not_move_with_solver_tolerance(prototype):
    """The study runs at rtol 1e-9 and steps of at most 30 us (StudyRules); a ten times looser
    rtol and a three times smaller step move no figure by more than 1 % (measured: 0.1 %).
    At the kernel's default 1 ms step the prototype's gain is 1.5 % higher, at 1000 mm^2 3 %."""
    p = prototype
    q = evaluate(load_config(), dataclasses.replace(StudyRules(), rtol=1e-8, h_max_s=1e-5))
    for k in ("e_adb_j", "e_iso_j", "fuel_kg", "pump_stroke_s", "return_stroke_s", "inj_scale"):
        assert q[k] == pytest.approx(p[k], rel=1e-2), k
