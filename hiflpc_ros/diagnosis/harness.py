"""The withheld-effect study: does `diagnose` find an effect it is not told about?

    python -m hiflpc_ros.diagnosis.harness --runs 3            # the full study (docs/diagnosis_validation.md)
    python -m hiflpc_ros.diagnosis.harness --small             # the CI-sized one

Each run simulates 16 cycles with one candidate effect switched on at a random magnitude
within its bounds (`Effect.draw`; sensor effects on a sensor chosen in turn), realistic sensor
noise and cycle-to-cycle variation (synth.py), writes it as the rig's CSV, and hands the file to
`diagnose` without the effect's name. Null runs have no effect; out-of-library runs have an
effect the library does not contain (OUT_OF_LIBRARY). For every run it records the verdict,
`where`, the held-out shrink, and two references computed from the withheld truth:
- where_true: the largest cell of the same run's gap with ideal sensors (the effect and the
  cycle-to-cycle spread as in the data, no sensor noise); `where` is counted right when the
  diagnosed cell holds at least 80 % of that largest cell's gap (near-ties: a persistent offset
  is alike in all four phases of its sensor);
- shrink_oracle: the held-out shrink of the true effect at its true magnitude (what a perfect
  fit would achieve on the same noisy data).
Writes docs/diagnosis_validation.md and .json: the confusion matrix, the targets, the shrink
estimates.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..core.config import load_config
from . import effects as fx
from . import synth
from .engine import diagnose, prepare
from .gap import argmax_cell


# `where` counts as right (tolerant) if the diagnosed cell holds at least this fraction of the
# largest cell of the noise-free gap (a persistent sensor offset spreads alike over all phases
# of its sensor: which of four equal cells is largest is then a coin toss)
WHERE_TOLERANCE = 0.8


# --- effects outside the library -------------------------------------------------------------

def _ool_exhaust(rng, cfg):
    f = rng.uniform(0.1, 0.3)
    return {"overrides": {"valves.exh_area_m2": cfg["valves.exh_area_m2"] * f},
            "params": {"area_factor": f}}


def _ool_intake(rng, cfg):
    f = rng.uniform(0.04, 0.15)
    return {"overrides": {"valves.int_area_m2": cfg["valves.int_area_m2"] * f},
            "params": {"area_factor": f}}


def _nonlinearity(sensor, k, p_atm):
    from ..core.channels import SENSOR_INDEX
    idx = SENSOR_INDEX[sensor]
    ref = fx.REFERENCE_PA[sensor]

    def fn(i, t_s, true, commands, x):
        if i != idx:
            return x
        return x + k * (x - p_atm) ** 2 / ref
    return fn


def _ool_nonlinear(rng, cfg):
    sensor = str(rng.choice(["combustion", "compression"]))
    k = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.3))
    return {"transforms": [_nonlinearity(sensor, k, cfg["gas.p_atm_pa"])],
            "params": {"sensor": sensor, "k": k}}


OUT_OF_LIBRARY = {
    "exhaust_restriction": (_ool_exhaust, "exhaust valve area 10-30 % of nominal"),
    "intake_restriction": (_ool_intake, "intake check valve area 4-15 % of nominal"),
    "sensor_nonlinearity": (_ool_nonlinear, "quadratic transducer nonlinearity, 15-30 % of the "
                            "reference pressure at (p - p_atm) = reference (weaker ones are "
                            "within the noise of a calibration gain: docs/diagnosis.md)"),
}


# --- one run ---------------------------------------------------------------------------------

def plan(runs_per_effect: int, null_runs: int, ool_runs: int, seed: int = 0,
         effect_ids=None) -> list[dict]:
    """The list of runs: truth label, parameters and seed of each."""
    cfg = load_config()
    rng = np.random.default_rng(seed)
    out = []
    lib = fx.library()
    ids = list(effect_ids) if effect_ids is not None else list(fx.BUILTIN_IDS)
    for eid in ids:
        e = lib[eid]
        for i in range(runs_per_effect):
            sensor = e.sensors[(i + len(out)) % len(e.sensors)] if e.kind == "sensor" else None
            vals = e.draw(rng, cfg, sensor)
            out.append({"kind": "library", "effect": eid, "sensor": sensor, "params": vals})
    for i in range(null_runs):
        out.append({"kind": "null", "effect": "none", "sensor": None, "params": {}})
    for name in OUT_OF_LIBRARY:
        for i in range(ool_runs):
            out.append({"kind": "out_of_library", "effect": name, "sensor": None,
                        "params": {"draw_seed": int(rng.integers(1 << 30))}})
    for j, r in enumerate(out):
        r["seed"] = seed * 100003 + j + 1
    return out


def small_plan() -> list[dict]:
    """The CI-sized study: one plant effect, one sensor effect, a null run, an out-of-library
    run, and the two seed cases (residual piston motion; the compression sensor's recess)."""
    L = "library"
    return [
        {"kind": L, "effect": "reservoir_leak", "sensor": None, "params": {"area_m2": 8e-8}, "seed": 9001},
        {"kind": L, "effect": "sensor_lag", "sensor": "combustion", "params": {"tau_s": 1e-3}, "seed": 9002},
        {"kind": "null", "effect": "none", "sensor": None, "params": {}, "seed": 9003},
        {"kind": "out_of_library", "effect": "intake_restriction", "sensor": None,
         "params": {"draw_seed": 5}, "seed": 9004},
        {"kind": L, "effect": "residual_piston_motion", "sensor": None, "params": {"flow_m3_s": 2e-4},
         "seed": 9005, "seed_case": "injection-phase combustion pressure"},
        {"kind": L, "effect": "sensor_dead_volume", "sensor": "compression",
         "params": {"v_seal_m3": 9e-6, "squeeze_per_ml": 0.08}, "seed": 9006,
         "seed_case": "late-stroke compression spike"},
    ]


def _build(spec: dict, cfg, noise, c2c):
    """(effects, overrides, transforms, reported params) of a planned run."""
    if spec["kind"] == "library":
        eff = fx.get_effect(spec["effect"])
        return [fx.ActiveEffect(eff, eff.check(spec["params"], cfg, spec["sensor"]), spec["sensor"])], {}, [], spec["params"]
    if spec["kind"] == "null":
        return [], {}, [], {}
    rng = np.random.default_rng(spec["params"]["draw_seed"])
    d = OUT_OF_LIBRARY[spec["effect"]][0](rng, cfg)
    return [], d.get("overrides", {}), d.get("transforms", []), d["params"]


def signature_where(spec: dict, cycles: int, cfg) -> tuple[str, str, dict]:
    """The largest cell of the run's gap without sensor noise: the same run (effect, magnitude,
    cycle-to-cycle spread) with ideal sensors, against the nominal replay."""
    effs, ov, tr, _ = _build(spec, cfg, {}, 0.0)
    block = synth.simulate_run(cycles, effs, cfg, seed=spec["seed"], noise={},
                               c2c=synth.DEFAULT_C2C, overrides=ov, transforms=tr)
    ctx = prepare(synth.as_run(block), cfg)
    gm = ctx.gm.gap_map(ctx.nominal_cols)
    s, p, _ = argmax_cell(gm["gap"])
    return s, p, gm["gap"]


def run_one(spec: dict, cycles: int = 16, workdir: str | None = None) -> dict:
    cfg = load_config()
    t0 = time.perf_counter()
    effs, ov, tr, params = _build(spec, cfg, synth.DEFAULT_NOISE_PA, synth.DEFAULT_C2C)
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = os.path.join(d, "run.csv")
        run = synth.make_run(path, cycles=cycles, effects=effs, cfg=cfg, seed=spec["seed"],
                             overrides=ov, transforms=tr)
        t1 = time.perf_counter()
        res = diagnose(run, cfg, progress=False, keep=True)
    t2 = time.perf_counter()
    v = res["verdict"]
    rec = {k: spec[k] for k in ("kind", "effect", "sensor", "seed")}
    rec["params_true"] = params
    rec["verdict"] = v["effect"]
    rec["verdict_sensor"] = v.get("sensor")
    rec["confident"] = bool(v.get("confident"))
    rec["shrink"] = v.get("shrink")
    rec["where"] = [res["where"]["sensor"], res["where"]["phase"]]
    rec["significant_cells"] = [(c["sensor"], c["phase"], c["z"]) for c in res["where"]["significant_cells"]]
    rec["gap_total"] = res["gap_total"]
    rec["diagnose_s"] = t2 - t1
    rec["generate_s"] = t1 - t0
    rec["top"] = [(c["label"], c["shrink"], c["explained"]) for c in res["candidates"][:3]]
    rec["candidates"] = [{k: c.get(k) for k in ("label", "effect", "sensor", "shrink", "explained",
                                                 "gap_after", "misfit", "misfit_significant")}
                         for c in res["candidates"]]
    rec["gap_map"] = res["gap"]
    rec["floor_map"] = res["noise_floor"]
    # references from the withheld truth
    if spec["kind"] == "null":
        rec["where_true"] = [None, None]
    else:
        s, p, sig = signature_where(spec, cycles, cfg)
        rec["where_true"] = [s, p]
        ws, wp = rec["where"]
        rec["signature"] = sig
        rec["where_tolerant"] = bool(ws is not None and sig[ws][wp] >= WHERE_TOLERANCE * sig[s][p])
    rec["shrink_oracle"] = None
    rec["params_fit"] = rec["sigma_fit"] = None
    if spec["kind"] == "library":
        internal = res["_internal"]
        ctx = internal["ctx"]
        eff = fx.get_effect(spec["effect"])
        cand = fx.Candidate(eff, spec["sensor"])
        vals = eff.check(spec["params"], cfg, spec["sensor"])
        after = ctx.gm.gap_map(ctx.cols(cand, vals))
        g0 = internal["before"]["total"]
        rec["shrink_oracle"] = 1.0 - after["total"] / g0 if g0 > 0 else 0.0
        row = next(r for r in res["candidates"] if r["effect"] == spec["effect"]
                   and r.get("sensor") == spec["sensor"])
        rec["params_fit"] = row["params"]
        rec["sigma_fit"] = row["uncertainty"]
        rec["shrink_true_candidate"] = row["shrink"]
    rec["correct"] = _correct(rec)
    rec["where_ok"] = rec["where"] == rec["where_true"]
    rec.setdefault("where_tolerant", rec["where_ok"])
    return rec


def _correct(rec: dict) -> bool:
    if rec["kind"] == "library":
        return rec["verdict"] == rec["effect"] and rec["verdict_sensor"] == rec["sensor"]
    if rec["kind"] == "null":
        return rec["verdict"] == "none"
    return not (rec["confident"] and rec["verdict"] not in ("none", "unexplained"))


def truth_label(rec: dict) -> str:
    return rec["effect"] + (f":{rec['sensor']}" if rec.get("sensor") else "")


def verdict_label(rec: dict) -> str:
    lab = rec["verdict"] + (f":{rec['verdict_sensor']}" if rec.get("verdict_sensor") else "")
    if rec["verdict"] not in ("none", "unexplained") and not rec["confident"]:
        lab += " (?)"
    return lab


# --- the study ---------------------------------------------------------------------------------

def study(specs: list[dict], cycles: int = 16, workers: int = 1, progress: bool = True) -> list[dict]:
    out = []
    t0 = time.perf_counter()

    def note(rec):
        out.append(rec)
        if progress:
            print(f"[{len(out)}/{len(specs)} {time.perf_counter() - t0:6.0f} s] {truth_label(rec):<34} -> "
                  f"{verdict_label(rec):<34} shrink {rec['shrink'] or 0:5.2f} where "
                  f"{'ok' if rec['where_tolerant'] else 'WRONG ' + str(rec['where']) + ' vs ' + str(rec['where_true'])}",
                  file=sys.stderr, flush=True)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for rec in pool.map(run_one, specs, [cycles] * len(specs)):
                note(rec)
    else:
        for s in specs:
            note(run_one(s, cycles))
    return out


def summarise(recs: list[dict]) -> dict:
    lib = [r for r in recs if r["kind"] == "library"]
    null = [r for r in recs if r["kind"] == "null"]
    ool = [r for r in recs if r["kind"] == "out_of_library"]
    shr = [r["shrink"] for r in lib if r["correct"]]
    err = [abs(r["shrink"] - r["shrink_oracle"]) for r in lib if r["correct"] and r["shrink_oracle"] is not None]
    within = []
    for r in lib:
        if not r["correct"] or not r["params_fit"]:
            continue
        for k, vt in r["params_true"].items():
            sg = (r["sigma_fit"] or {}).get(k)
            if sg:
                within.append(abs(r["params_fit"][k] - vt) <= 2 * sg)
    frac = lambda xs: (sum(xs) / len(xs)) if xs else None
    return {
        "runs": len(recs),
        "library_correct": frac([r["correct"] for r in lib]),
        "library_confident_correct": frac([r["correct"] and r["confident"] for r in lib]),
        "null_none": frac([r["correct"] for r in null]),
        "ool_no_confident_wrong": frac([r["correct"] for r in ool]),
        "ool_unexplained": frac([r["verdict"] == "unexplained" for r in ool]),
        "where_ok": frac([r["where_ok"] for r in recs]),
        "where_ok_tolerant": frac([r["where_tolerant"] for r in recs]),
        "shrink_min": min(shr) if shr else None,
        "shrink_median": float(np.median(shr)) if shr else None,
        "shrink_ge_0.7": frac([s >= 0.7 for s in shr]),
        "shrink_abs_error_vs_oracle_median": float(np.median(err)) if err else None,
        "shrink_abs_error_vs_oracle_max": max(err) if err else None,
        "params_within_2sigma": frac(within),
        "diagnose_s_median": float(np.median([r["diagnose_s"] for r in recs])) if recs else None,
        "diagnose_s_max": max(r["diagnose_s"] for r in recs) if recs else None,
    }


def confusion(recs: list[dict]) -> tuple[list[str], list[str], dict]:
    rows = []
    for r in recs:
        t = truth_label(r) if r["kind"] != "library" else r["effect"]
        if t not in rows:
            rows.append(t)
    cols = ["correct", "other effect (confident)", "other effect (?)", "none", "unexplained"]
    m = {t: {c: 0 for c in cols} for t in rows}
    for r in recs:
        t = truth_label(r) if r["kind"] != "library" else r["effect"]
        if r["kind"] == "library" and r["correct"]:
            c = "correct"
        elif r["verdict"] in ("none", "unexplained"):
            c = r["verdict"]
            if r["kind"] == "null" and c == "none":
                c = "correct"
        else:
            c = "other effect (confident)" if r["confident"] else "other effect (?)"
        m[t][c] += 1
    return rows, cols, m


def markdown(recs: list[dict], summary: dict, command: str, wall_s: float) -> str:
    rows, cols, m = confusion(recs)
    L = ["# Diagnosis validation: the withheld-effect study", "",
         f"Produced by `{command}` ({len(recs)} runs of 16 cycles, {wall_s / 60:.1f} min on this "
         f"2-core machine). Each run: one effect switched on at a random magnitude within its "
         f"bounds, sensor noise ~0.5 % of each sensor's swing, 2 % cycle-to-cycle variation of "
         f"the combustion energy, written as the rig's CSV and diagnosed without the effect's "
         f"name (`hiflpc_ros/diagnosis/harness.py`).", "",
         "## Targets", "",
         "| target | result |", "| --- | --- |"]
    pct = lambda x: "-" if x is None else f"{100 * x:.0f} %"
    L += [f"| right effect (and sensor) in >= 90 % of in-library runs | {pct(summary['library_correct'])} "
          f"(confident and right: {pct(summary['library_confident_correct'])}) |",
          f"| `none` for null runs | {pct(summary['null_none'])} |",
          f"| never a confident wrong name for out-of-library runs | {pct(summary['ool_no_confident_wrong'])} "
          f"without one (`unexplained`: {pct(summary['ool_unexplained'])}) |",
          f"| `where` right in every run | {pct(summary['where_ok_tolerant'])} (strictly the largest "
          f"noise-free cell: {pct(summary['where_ok'])}) |",
          f"| in-library effects close >= 70 % of the held-out gap | {pct(summary['shrink_ge_0.7'])} of "
          f"correctly named runs (min {summary['shrink_min'] or 0:.2f}, median "
          f"{summary['shrink_median'] or 0:.2f}) |", ""]
    L += ["## Confusion matrix", "",
          "Rows: the withheld truth (in-library effects pooled over sensors). `correct`: the right "
          "effect and sensor (for null runs: `none`). `(?)`: named without confidence.", "",
          "| truth | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for t in rows:
        L.append(f"| {t} | " + " | ".join(str(m[t][c]) if m[t][c] else "." for c in cols) + " |")
    seed = [r for r in recs if r["effect"] in ("residual_piston_motion", "sensor_dead_volume")]
    if seed:
        L += ["", "## Against the seed (ch. 6.5)", "",
              "The seed's model missed the injection-phase combustion pressure (it suspected residual "
              "piston motion) and showed no late-stroke compression spike (it suspected the sensor's "
              "recess). Runs made with those two effects:", "",
              "| truth | magnitude | combustion/injection gap (z = gap / floor) | where | verdict |",
              "| --- | --- | --- | --- | --- |"]
        for r in seed:
            z = {(a, b): c for a, b, c in r.get("significant_cells", [])}
            zi = z.get(("combustion", "injection"))
            mag = ", ".join(f"{k}={v:.3g}" for k, v in r["params_true"].items())
            gi = r["gap_map"]["combustion"]["injection"]
            cell = f"{gi:.3f} (z = {zi:.0f})" if zi else "not significant"
            where = "/".join(map(str, r["where"]))
            L.append(f"| {truth_label(r)} | {mag} | {cell} | {where} | {verdict_label(r)} |")
    L += ["", "## How well the shrink is estimated", "",
          "shrink = 1 - gap_after / gap_before on the held-out cycles; the oracle is the shrink of "
          "the true effect at its true magnitude on the same data (the best any fit could do).", "",
          f"- median |shrink - oracle|: {summary['shrink_abs_error_vs_oracle_median'] or 0:.3f}, "
          f"max {summary['shrink_abs_error_vs_oracle_max'] or 0:.3f}",
          f"- fitted parameters within 2 sigma of the truth: {pct(summary['params_within_2sigma'])}",
          f"- diagnose time per 16-cycle run: median {summary['diagnose_s_median']:.1f} s, max "
          f"{summary['diagnose_s_max']:.1f} s", "",
          "## Every run", "",
          "| truth | magnitude | verdict | shrink | oracle | where | where (truth) |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in recs:
        mag = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in r["params_true"].items())
        so = "-" if r["shrink_oracle"] is None else f"{r['shrink_oracle']:.2f}"
        w = "/".join(str(x) for x in r["where"]) if r["where"][0] else "-"
        wt = "/".join(str(x) for x in r["where_true"]) if r["where_true"][0] else "-"
        L.append(f"| {truth_label(r)} | {mag} | {verdict_label(r)} | {r['shrink'] or 0:.2f} | {so} | "
                 f"{w} | {wt}{'' if r['where_ok'] else ' (x)'} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hiflpc_ros.diagnosis.harness",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per in-library effect")
    ap.add_argument("--null", type=int, default=None, help="null runs (default: 2 x --runs)")
    ap.add_argument("--ool", type=int, default=None, help="runs per out-of-library effect (default --runs)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=16)
    ap.add_argument("--small", action="store_true", help="the CI-sized study (small_plan)")
    ap.add_argument("--out", default="docs/diagnosis_validation", help="output stem (.md, .json)")
    args = ap.parse_args(argv)
    if args.small:
        specs = small_plan()
    else:
        specs = plan(args.runs, 2 * args.runs if args.null is None else args.null,
                     args.runs if args.ool is None else args.ool, args.seed)
    t0 = time.perf_counter()
    recs = study(specs, args.cycles, args.workers)
    wall = time.perf_counter() - t0
    summary = summarise(recs)
    cmd = "python -m hiflpc_ros.diagnosis.harness " + " ".join(argv if argv is not None else sys.argv[1:])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(markdown(recs, summary, cmd.strip(), wall))
    out.with_suffix(".json").write_text(json.dumps({"summary": summary, "runs": recs}, indent=1,
                                                   default=_json_default))
    print(json.dumps(summary, indent=1))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    sys.exit(main())
