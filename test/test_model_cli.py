"""`hiflpc simulate`: outputs, determinism, and refusal of bad input (exit 2, nothing written)."""
import re
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.config import ConfigError, load_config
from hiflpc_ros.core.model import CommandError, Simulator


def hiflpc(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, **kw)


# The run CSV as documented (hiflpc_ros/io/files.py, the rig DAQ's format the diagnosis reads):
# time, the four sensors in Pa, the four logged command levels; t_s to 0.1 ms, pressures to
# 1 mPa, commands as 0/1.
CSV_HEADER = "t_s,p_comb_pa,p_comp_pa,p_res_pa,p_buf_pa,spark,air_inj,fuel_inj,exhaust"
CSV_ROW = re.compile(r"\d+\.\d{4}(,-?\d+\.\d{3}){4}(,[01]){4}")


def test_csv_header_rate_and_bit_identical_reruns(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for f in (a, b):
        r = hiflpc("simulate", "--cycles", "1", "--out", str(f), "--seed", "3",
                   "--set", "sensors.combustion_noise_pa=2000", "--quiet")
        assert r.returncode == 0, r.stderr
    assert a.read_bytes() == b.read_bytes()
    lines = a.read_text().splitlines()
    assert lines[0] == CSV_HEADER
    bad = [(i, ln) for i, ln in enumerate(lines[1:], start=2) if not CSV_ROW.fullmatch(ln)]
    assert not bad, bad[:3]
    data = np.loadtxt(a, delimiter=",", skiprows=1)
    assert data.shape == (2500, 9)
    assert np.allclose(np.diff(data[:, 0]), 1e-4)
    assert set(np.unique(data[:, 5:])) <= {0.0, 1.0}
    for col in range(5, 9):  # each command pulses once in the cycle
        assert data[:, col].max() == 1.0


def test_noise_seed_changes_only_the_noise(tmp_path):
    runs = {}
    for name, seed, noise in (("clean", "1", "0"), ("s1", "1", "500"), ("s2", "2", "500")):
        f = tmp_path / f"{name}.csv"
        hiflpc("simulate", "--cycles", "1", "--out", str(f), "--seed", seed,
               "--set", f"sensors.reservoir_noise_pa={noise}", "--quiet", check=True)
        runs[name] = np.loadtxt(f, delimiter=",", skiprows=1)
    clean = runs["clean"]
    res = 3                                            # p_res_pa
    noise = {}
    for name in ("s1", "s2"):
        d = runs[name]
        # every other column (time, the other sensors, the commands) as without noise
        assert np.array_equal(np.delete(d, res, axis=1), np.delete(clean, res, axis=1)), name
        noise[name] = e = d[:, res] - clean[:, res]
        n = e.size                                     # 2500 samples
        # std of the added noise: measured 495.3 Pa (seed 1) and 516.1 Pa (seed 2), -0.9 % and
        # +3.2 % of the configured 500 Pa; bound 5 % (the std of a 2500-sample estimate is
        # 1.4 %, so 3.5 of those); mean and lag-1 correlation within 4 / sqrt(n) of white noise
        # (measured: -8 and -17 Pa of a 40 Pa bound; -0.008 and -0.020 of 0.08)
        assert np.std(e) == pytest.approx(500.0, rel=0.05), name
        assert abs(e.mean()) < 4 * 500.0 / np.sqrt(n), name
        assert abs(np.corrcoef(e[1:], e[:-1])[0, 1]) < 4 / np.sqrt(n), name
    # another seed, other noise: uncorrelated (measured r = -0.037)
    assert abs(np.corrcoef(noise["s1"], noise["s2"])[0, 1]) < 4 / np.sqrt(clean.shape[0])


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
                     "gamma_propane", "afr_stoich", "rtol", "laminar_ratio",
                     *(f"{s}_gain" for s in ("combustion", "compression", "reservoir", "buffer"))}
    units = ("_pa", "_k", "_m", "_m2", "_m3", "_s", "_kg", "_hz", "_j_kg", "_j_kg_k", "_kg_m3",
             "_per_ml",
             "_kg_m4", "_n_per_m", "_w_per_k", "_m3_s", "_pa_s_m3", "_rad_s", "_1_s",
             "_kpa_mm12", "_kpa_mm9", "_kpa_mm6", "_kpa_mm3")
    for key, spec in cfg.specs.items():
        name = key.split(".")[1]
        assert spec.source, key
        assert spec.min <= spec.default <= spec.max, key
        assert name in dimensionless or name.endswith(units), f"{key}: no unit in its name"
    with pytest.raises(ConfigError, match="outside its allowed range"):
        cfg.with_values({"chambers.v_res_m3": 0})


def _line_pixels(img, colour):
    from matplotlib.colors import to_rgb
    return int(np.all(np.abs(img - np.array(to_rgb(colour))) < 0.12, axis=2).sum())


def test_simulate_plot_writes_a_png_of_the_run(tmp_path):
    import matplotlib.image as mpimg
    png = tmp_path / "run.png"
    r = hiflpc("simulate", "--cycles", "2", "--plot", str(png), "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert 2e4 < png.stat().st_size < 2e6              # measured 97 kB
    img = mpimg.imread(png)[:, :, :3]
    assert img.shape == (900, 900, 3)                   # 10 x 10 in at 90 dpi
    # not blank: inked pixels (measured 4.7 %); top third the three sensors over the run
    # (lines C0-C2: measured 144, 131, 79 pixels of their colours), bottom third the two
    # chamber volumes of one cycle (C0, C1 only: 989, 1087)
    assert (img.min(axis=2) < 0.95).mean() > 0.02
    top, bottom = img[:300], img[600:]
    assert min(_line_pixels(top, c) for c in ("C0", "C1", "C2")) > 50
    assert min(_line_pixels(bottom, c) for c in ("C0", "C1")) > 300
    assert _line_pixels(bottom, "C2") == 0


@pytest.mark.parametrize("args", [
    ["--cycles", "0"],
    ["--cycles", "1", "--set", "piston.friction_factor=7"],
    ["--cycles", "1", "--set", "controller.exhaust_dur_s=0.5"],
])
def test_simulate_plot_nothing_written_on_bad_input(tmp_path, args):
    r = hiflpc("simulate", *args, "--plot", str(tmp_path / "run.png"), "--quiet", timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("hiflpc simulate: ") and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []
