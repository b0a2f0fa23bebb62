"""`hiflpc simulate`: outputs, determinism, and refusal of bad input (exit 2, nothing written)."""
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.channels import CSV_COLUMNS
from hiflpc_ros.core.config import ConfigError, load_config
from hiflpc_ros.core.model import CommandError, Simulator


def hiflpc(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, **kw)


def test_csv_header_rate_and_bit_identical_reruns(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for f in (a, b):
        r = hiflpc("simulate", "--cycles", "1", "--out", str(f), "--seed", "3",
                   "--set", "sensors.combustion_noise_pa=2000", "--quiet")
        assert r.returncode == 0, r.stderr
    assert a.read_bytes() == b.read_bytes()
    lines = a.read_text().splitlines()
    assert lines[0] == ",".join(CSV_COLUMNS)
    data = np.loadtxt(a, delimiter=",", skiprows=1)
    assert data.shape == (2500, len(CSV_COLUMNS))
    assert np.allclose(np.diff(data[:, 0]), 1e-4)
    assert set(np.unique(data[:, 5:])) <= {0.0, 1.0}
    for col in range(5, 9):  # each command pulses once in the cycle
        assert data[:, col].max() == 1.0


def test_noise_seed_changes_only_the_noise(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for f, seed in ((a, "1"), (b, "2")):
        hiflpc("simulate", "--cycles", "1", "--out", str(f), "--seed", seed,
               "--set", "sensors.reservoir_noise_pa=500", "--quiet", check=True)
    da = np.loadtxt(a, delimiter=",", skiprows=1)
    db = np.loadtxt(b, delimiter=",", skiprows=1)
    assert np.array_equal(da[:, 1], db[:, 1])          # combustion: ideal, identical
    diff = da[:, 3] - db[:, 3]
    assert 500 < np.std(diff) / np.sqrt(2) * 1.0 < 1000 or np.std(diff) == pytest.approx(
        500 * np.sqrt(2), rel=0.1)


def test_samples_do_not_depend_on_how_they_are_requested():
    cfg = load_config()
    from hiflpc_ros.core.controller import Controller

    def run(chunk):
        sim, ctl = Simulator(cfg), Controller(cfg)
        for e in ctl.plan(0, 2500, None):  # the whole cycle's commands up front
            sim.push(*e)
        out = []
        while sim.next_sample < 2500:
            out.append(sim.advance(min(chunk, 2500 - sim.next_sample)).true)
        return np.concatenate(out)
    assert np.array_equal(run(2500), run(37))


@pytest.mark.parametrize("args,needle", [
    (["--set", "piston.friction_factor=7"], "'piston.friction_factor' = 7 is outside its allowed range [0, 1]"),
    (["--set", "piston.no_such_thing=1"], "unknown parameter 'piston.no_such_thing'"),
    (["--set", "combustion.c_hr=abc"], "'combustion.c_hr': 'abc' is not a number"),
    (["--set", "combustion.c_hr"], "expected KEY=VALUE"),
    (["--set", "controller.exhaust_dur_s=0.5"], "controller.exhaust_dur_s"),
])
def test_bad_set_is_refused_and_nothing_is_written(tmp_path, args, needle):
    out, summ = tmp_path / "x.csv", tmp_path / "x.json"
    r = hiflpc("simulate", "--cycles", "1", "--out", str(out), "--summary", str(summ), *args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert not out.exists() and not summ.exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_config_file_names_the_file_and_key(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("piston:\n  friction_factor: -1\n")
    r = hiflpc("simulate", "--cycles", "1", "--config", str(f))
    assert r.returncode == 2 and str(f) in r.stderr and "piston.friction_factor" in r.stderr
    f.write_text("piston: [1, 2\n")
    r = hiflpc("simulate", "--cycles", "1", "--config", str(f))
    assert r.returncode == 2 and "not valid YAML" in r.stderr


def test_commands_are_validated():
    sim = Simulator(load_config())
    sim.advance(100)
    with pytest.raises(CommandError, match="in the past"):
        sim.push(50, "spark", 1)
    with pytest.raises(CommandError, match="unknown command channel 'sparkle'"):
        sim.push(200, "sparkle", 1)
    with pytest.raises(CommandError, match="must be 0 or 1"):
        sim.push(200, "exhaust", 0.5)
    with pytest.raises(CommandError, match="not finite"):
        sim.push(200, "draw_kg_s", float("nan"))
    with pytest.raises(CommandError, match=r"must lie in \[0, 1\]"):
        sim.push(200, "draw_kg_s", -1e-3)
    sim.push(300, "exhaust", 1)
    with pytest.raises(CommandError, match="out of order"):
        sim.push(250, "exhaust", 0)
    sim.advance(300)  # still runs after refusals


def test_every_parameter_has_a_source_and_a_range():
    cfg = load_config()
    dimensionless = {"cd", "zeta", "restitution", "friction_factor", "stiffness_scale", "c_hr",
                     "gamma_propane", "afr_stoich", "rtol", "laminar_ratio"}
    units = ("_pa", "_k", "_m", "_m2", "_m3", "_s", "_kg", "_hz", "_j_kg", "_j_kg_k", "_kg_m3",
             "_kg_m4", "_n_per_m", "_w_per_k", "_m3_s", "_pa_s_m3", "_rad_s", "_1_s",
             "_kpa_mm12", "_kpa_mm9", "_kpa_mm6", "_kpa_mm3")
    for key, spec in cfg.specs.items():
        name = key.split(".")[1]
        assert spec.source, key
        assert spec.min <= spec.default <= spec.max, key
        assert name in dimensionless or name.endswith(units), f"{key}: no unit in its name"
    with pytest.raises(ConfigError, match="outside its allowed range"):
        cfg.with_values({"chambers.v_res_m3": 0})
