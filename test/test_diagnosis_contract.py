"""`hiflpc diagnose`: the output contract, the HTML report, `none` on agreeing data, and bad
input refused with exit 2 and nothing written."""
import base64
import html as html_lib
import io
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import synth
from hiflpc_ros.diagnosis.engine import diagnose
from hiflpc_ros.diagnosis.gap import GAP_SENSORS
from hiflpc_ros.diagnosis.phases import PHASES

CFG = load_config()
SUBSET = "sensor_gain,sensor_lag,reservoir_leak,friction_factor"


def hiflpc(*args):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def diagnosed(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    csv = d / "run.csv"
    e = fx.get_effect("sensor_gain")
    synth.make_run(csv, cycles=8, effects=[fx.ActiveEffect(e, {"gain": 1.08, "offset_pa": -4000.0},
                                                           "compression")], cfg=CFG, seed=11)
    out, rep = d / "out.json", d / "out.html"
    r = hiflpc("diagnose", str(csv), "--json", str(out), "--report", str(rep),
               "--effects", SUBSET, "--quiet")
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text()), rep.read_text(), r.stdout


def test_output_contract(diagnosed):
    res, _, stdout = diagnosed
    assert set(res["gap"]) == set(GAP_SENSORS)
    for s in GAP_SENSORS:
        assert set(res["gap"][s]) == set(PHASES)
        assert all(v >= 0 for v in res["gap"][s].values())
    assert set(res["where"]) >= {"sensor", "phase"}
    assert res["where"]["sensor"] == "compression"
    labels = [c["effect"] + (":" + c["sensor"] if c.get("sensor") else "") for c in res["candidates"]]
    assert len(labels) == 3 + 3 + 1 + 1 and labels[0] == "sensor_gain:compression"
    for c in res["candidates"]:
        assert {"effect", "params", "gap_before", "gap_after", "shrink"} <= set(c)
        assert c["shrink"] == pytest.approx(1 - c["gap_after"] / c["gap_before"], abs=1e-3)
        if fx.get_effect(c["effect"]).kind == "sensor":
            assert c["sensor"] in GAP_SENSORS
    v = res["verdict"]
    assert v["effect"] == "sensor_gain" and v["sensor"] == "compression" and v["shrink"] > 0.7
    assert res["candidates"][0]["params"]["gain"] == pytest.approx(1.08, abs=0.01)
    assert "verdict: sensor_gain:compression" in stdout
    held = {c for f in res["cycles"]["folds"] for c in f["held_out"]}
    for f in res["cycles"]["folds"]:
        assert not set(f["fit"]) & set(f["held_out"])
    assert held == {c for f in res["cycles"]["folds"] for c in f["fit"]}
    assert "scale_pa" in res["normalisation"]


def _png_rgb(b64: str) -> np.ndarray:
    import matplotlib.image as mpimg
    return mpimg.imread(io.BytesIO(base64.b64decode(b64)), format="png")[:, :, :3]


def _near(img: np.ndarray, colour: str, tol: float) -> np.ndarray:
    from matplotlib.colors import to_rgb
    return np.all(np.abs(img - np.array(to_rgb(colour))) < tol, axis=2)


def _runs(idx: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive indices."""
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if idx.size else []


def _gap_map_cells(img: np.ndarray):
    """Read the gap-map image back: for each panel (nominal, with the best candidate) the
    'Reds' colour fraction of every sensor x phase cell and the cell framed as `where`.

    The cells are the reddish pixels (the colormap, Reds(0) = #fff5f0 included; text is grey);
    the panels and the colour bar are the runs of columns holding them. Each cell's colour is
    sampled below its printed value, and mapped back through the colormap's 256 colours."""
    import matplotlib
    lut = matplotlib.colormaps["Reds"](np.linspace(0.0, 1.0, 256))[:, :3]
    reddish = (img[:, :, 0] > img[:, :, 1] + 0.02) & (img[:, :, 0] > 0.3)
    frame = _near(img, "#1f4e9e", 0.06)
    panels = []
    runs = _runs(np.flatnonzero(reddish.any(axis=0)))
    assert len(runs) == 3, [(r[0], r[-1]) for r in runs]   # two maps and the colour bar
    for run in runs[:2]:
        x0, x1 = run[0], run[-1] + 1
        rows = np.flatnonzero(reddish[:, x0:x1].any(axis=1))
        y0, y1 = rows[0], rows[-1] + 1
        w, h = (x1 - x0) / len(PHASES), (y1 - y0) / len(GAP_SENSORS)
        frac = np.empty((len(GAP_SENSORS), len(PHASES)))
        for i in range(len(GAP_SENSORS)):
            for j in range(len(PHASES)):
                cx, cy = int(x0 + (j + 0.5) * w), int(y0 + (i + 0.8) * h)
                c = img[cy - 2:cy + 3, cx - 2:cx + 3].reshape(-1, 3).mean(axis=0)
                d = np.sqrt(((lut - c) ** 2).sum(axis=1))
                assert d.min() < 0.02, (i, j, c)               # a colour of the map
                frac[i, j] = np.argmin(d) / 255.0
        ys, xs = np.nonzero(frame[:, x0:x1])
        framed = None
        if ys.size:
            framed = (int((ys.mean() - y0) // h), int(xs.mean() // w))
        panels.append((frac, framed))
    return panels


def test_report_has_the_gap_map_and_traces(diagnosed):
    res, page, _ = diagnosed
    imgs = re.findall(r"<img alt='([^']+)' src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert [a for a, _ in imgs] == ["gap map", "traces"]
    text = html_lib.unescape(re.sub(r"<[^>]+>", " ", page))
    text = re.sub(r"\s+", " ", text)
    v, where, best = res["verdict"], res["where"], res["candidates"][0]
    # the verdict and where, as the JSON gives them
    assert f"Verdict: {v['effect']} ({v['sensor']} sensor)" in text
    assert v["effect"] == "sensor_gain" and v["sensor"] == "compression"
    assert (f"Where: {where['sensor']} sensor, {where['phase']} phase "
            f"(gap {where['nrmse']:.3g}, noise floor {where['floor']:.2g})") in text
    # the candidate table: the JSON's ranking and figures, row by row
    rows = re.findall(r"<tr><td>(\d+)</td><td>([\w]+)</td><td>([\w-]+)</td><td>[^<]*</td>"
                      r"<td>([^<]+)</td><td>([^<]+)</td><td>([^<]+)</td><td>([^<]+)</td></tr>",
                      page)
    assert len(rows) == len(res["candidates"]) == 8
    for (i, eff, sensor, before, after, shrink, _), c in zip(rows, res["candidates"]):
        assert (eff, sensor) == (c["effect"], c.get("sensor") or "-"), (i, c["label"])
        assert (float(before), float(after), float(shrink)) == pytest.approx(
            (c["gap_before"], c["gap_after"], c["shrink"]), rel=2e-3, abs=1e-3)
    # held-out cycle of the traces: one of the first fold's held-out cycles
    held = int(re.search(r"Held-out cycle (\d+):", page).group(1))
    assert held in res["cycles"]["folds"][0]["held_out"]

    # the gap map, read back from its pixels: left the nominal model's map (the JSON's `gap`),
    # right the best candidate's (`gap_after_map`), one colour scale up to the largest cell;
    # each cell within 2 of the colormap's 256 steps (8-bit PNG colours), the `where` cell framed
    gap_map = _png_rgb(imgs[0][1])
    before, after = res["gap"], best["gap_after_map"]
    vmax = max(x for m in (before, after) for row in m.values() for x in row.values())
    want_frame = (GAP_SENSORS.index(where["sensor"]), PHASES.index(where["phase"]))
    for (frac, framed), m in zip(_gap_map_cells(gap_map), (before, after)):
        want = np.array([[m[s][ph] for ph in PHASES] for s in GAP_SENSORS]) / vmax
        np.testing.assert_allclose(frac, want, rtol=0, atol=2 / 255)
        assert framed == want_frame
    # nominal -> with the candidate: the compression sensor's pumping cell falls ~10 x
    assert after["compression"]["pumping"] < 0.2 * before["compression"]["pumping"]

    # the traces: three panels (combustion, compression, reservoir) framed by black spines,
    # each with the measured (grey), nominal (red, dashed) and augmented (blue) trace drawn in
    # that order; the candidate changes the compression sensor only, so only there does the
    # nominal trace show from under the augmented one (measured: 95 red pixels, 0 elsewhere)
    tr = _png_rgb(imgs[1][1])
    spines = np.flatnonzero(np.all(tr < 0.2, axis=2).sum(axis=1) > 0.5 * tr.shape[1])
    edges = [int(r.mean()) for r in _runs(spines)]
    assert len(edges) == 6, edges
    red, blue = _near(tr, "#d62728", 0.12), _near(tr, "#1f77b4", 0.12)
    grey = _near(tr, "#555555", 0.08)
    counts = {}
    for s, top, bottom in zip(GAP_SENSORS, edges[0::2], edges[1::2]):
        band = slice(top + 2, bottom - 1)
        counts[s] = (int(red[band].sum()), int(blue[band].sum()), int(grey[band].sum()))
    for s, (n_red, n_blue, n_grey) in counts.items():
        assert n_blue > 300 and n_grey > 150, counts     # measured >= 668 and >= 352
        assert (n_red > 40) if s == best["sensor"] else (n_red <= 5), counts


def test_agreeing_data_says_none(diagnosed):
    from hiflpc_ros.commands.diagnose import summary_text
    run = synth.make_run(cycles=6, cfg=CFG, seed=2)
    from hiflpc_ros.diagnosis.report import render
    res = diagnose(run, CFG, ["sensor_gain", "reservoir_leak"], progress=False, keep=True)
    assert res["verdict"]["effect"] == "none"
    assert res["where"]["sensor"] is None
    # the candidates' figures on a gap within the noise are said to be of noise (a shrink of
    # 1.000 beside `none` read as an effect that explains the run), not where there is a gap
    caveat = "on a gap within the noise"
    assert caveat in summary_text(res) and caveat not in diagnosed[2]
    said = "The gap is within the noise: what a candidate closes of it is noise too"
    assert said in render(res) and said not in diagnosed[1]


@pytest.mark.parametrize("args, pattern", [
    (["nope.csv"], "no such file"),
    (["RUN", "--set", "piston.nosuch=1"], "unknown parameter"),
    (["RUN", "--effects", "nosuch"], "unknown effect"),
    (["RUN", "--plugin", "no_such_module_xyz"], "cannot import"),
    (["SHORT"], "needs at least 4 cycles"),
])
def test_bad_input_exit_2_nothing_written(tmp_path, args, pattern):
    run = tmp_path / "run.csv"
    synth.make_run(run, cycles=4, cfg=CFG, seed=1)
    short = tmp_path / "short.csv"
    synth.make_run(short, cycles=3, cfg=CFG, seed=1)
    args = [str(run) if a == "RUN" else str(short) if a == "SHORT" else a for a in args]
    out, rep = tmp_path / "o.json", tmp_path / "o.html"
    r = hiflpc("diagnose", *args, "--json", str(out), "--report", str(rep), "--quiet")
    assert r.returncode == 2, r.stderr
    assert re.search(pattern, r.stderr), r.stderr
    assert not out.exists() and not rep.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]
