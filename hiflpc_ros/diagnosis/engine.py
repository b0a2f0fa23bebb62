"""The diagnosis: where the model misses, which candidate effect explains it, how far it closes.

Steps (docs/diagnosis.md):
1. Replay the model with the run's commands and initial pressures (replay.py).
2. Segment cycles into phases (phases.py). The first cycle starts from rest and is a warm-up:
   it is used by nothing. Of the rest, alternate cycles are *fit* cycles (1, 3, 5, ...) and
   *held-out* cycles (2, 4, 6, ...); every gap reported is on held-out cycles.
3. Gap map of the nominal model (gap.py), its noise floor, and `where` (the largest cell).
4. Every candidate of the library (each sensor effect once per sensor) is fitted on the fit
   cycles (fit.py) and scored on the held-out ones: gap_after, shrink = 1 - after / before.
5. Verdict (the decision rule, `decide`).
"""
from __future__ import annotations

import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..core.channels import O, SAMPLE_DT_S, SENSOR_INDEX
from ..core.config import Config, load_config
from . import effects as fx
from .data import DataError, RunData, describe
from .fit import fit
from .gap import GAP_SENSORS, GapModel, compare_figures, cycle_figures
from .phases import PHASES, labels as phase_labels, segment
from .replay import Replay

# --- the decision rule's thresholds (docs/diagnosis.md) ---------------------------------------------------
SIGNIFICANT_Z = 2.5        # a cell's gap is significant if > SIGNIFICANT_Z x its noise floor
SIGNIFICANT_MIN = 2e-3     # ... and above 0.2 % of the sensor's swing (numerical agreement)
EXPLAIN_NAME = 0.5         # the best candidate is named if it explains >= half of the gap,
EXPLAIN_CONFIDENT = 0.85   # and called confident if it explains >= 85 %,
MARGIN = 2.0               # the runner-up (another effect or sensor) leaves >= 2x its misfit,
                           # and no cell of its misfit is significant (RESIDUAL_Z x floor)
RESIDUAL_Z = 2.5
_GAP_IDX = [SENSOR_INDEX[s] for s in GAP_SENSORS]


@dataclass
class Context:
    """Everything a candidate evaluation needs; picklable for worker processes."""
    replay: Replay
    cfg: Config
    true: np.ndarray
    commands: np.ndarray
    t_s: np.ndarray
    nominal_cols: np.ndarray     # (n, 3): the model's noise-free sensor readings
    gm: GapModel

    P0_STEP = 500.0   # Pa: node spacing of the initial-reservoir-pressure interpolation

    def _base(self, p_res0: float):
        """(true, sensor columns) of the nominal plant from another initial reservoir
        pressure (a reservoir sensor effect reads the recorded one differently): linear
        interpolation between replays on a 500 Pa grid (0.1 % of the reservoir pressure)."""
        if abs(p_res0 - self.replay.p_res0) < 1.0:
            return self.true, self.nominal_cols
        cache = self.__dict__.setdefault("_p0_cache", {})
        if len(cache) > 48:
            cache.clear()
        spec = self.cfg.specs["initial.p_res_pa"]
        p0 = min(max(p_res0, spec.min), spec.max)
        i = math.floor((p0 - self.replay.p_res0) / self.P0_STEP)
        w = (p0 - self.replay.p_res0) / self.P0_STEP - i
        nodes = []
        for j in (i, i + 1):
            if j not in cache:
                b = self.replay.simulate(p_res0=self.replay.p_res0 + j * self.P0_STEP) if j else None
                cache[j] = (self.true, self.nominal_cols) if j == 0 else (
                    b.true, np.ascontiguousarray(b.measured[:, _GAP_IDX]))
            nodes.append(cache[j])
        (t0, c0), (t1, c1) = nodes
        return (1 - w) * t0 + w * t1, (1 - w) * c0 + w * c1

    def cols(self, cand: fx.Candidate, values: dict) -> np.ndarray:
        eff = cand.effect
        if eff.kind == "sensor":
            j = GAP_SENSORS.index(cand.sensor)
            true, base = self.true, self.nominal_cols
            if cand.sensor == "reservoir":
                p0 = eff.initial_level(values, self.cfg, self.replay.p_res0)
                true, base = self._base(p0)
            out = base.copy()
            out[:, j] = eff.apply(values, self.cfg, base[:, j], true, self.commands, self.t_s)
            return out
        block = self.replay.simulate(eff.overrides(values, self.cfg))
        return np.ascontiguousarray(block.measured[:, _GAP_IDX])


def _progress(enabled: bool | None):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return lambda *a, **k: None
    t0 = time.perf_counter()

    def show(i, n, label):
        frac = i / max(n, 1)
        bar = "#" * int(30 * frac)
        end = "\n" if i >= n else ""
        print(f"\rdiagnose [{bar:<30}] {i}/{n} {label:<40.40} {time.perf_counter() - t0:5.1f} s",
              end=end, file=sys.stderr, flush=True)
    return show


def _fit_one(ctx: Context, cand: fx.Candidate) -> dict:
    """Fit a candidate on each fold's fit cycles; its held-out gap map over the folds."""
    t0 = time.perf_counter()
    eff, cfg, gm = cand.effect, ctx.cfg, ctx.gm
    specs = eff.param_specs(cfg, cand.sensor)
    nominal = eff.nominal(cfg, cand.sensor)
    cache: dict[tuple, np.ndarray] = {}   # model traces, shared by the folds

    def cols_of(values):
        if eff.kind == "sensor":      # cheap (or cached in ctx): recomputed
            cache[None] = None
            return ctx.cols(cand, values)
        key = tuple(values[p.name] for p in specs)
        if key not in cache:
            cache[key] = ctx.cols(cand, values)
        return cache[key]
    # a sensor effect changes one column, except on the reservoir sensor, whose reading also
    # sets the replay's initial state (Context.cols): then every column is refitted
    sensors = ([GAP_SENSORS.index(cand.sensor)]
               if eff.kind == "sensor" and cand.sensor != "reservoir" else None)
    fits, cols = [], []
    for fold in range(len(gm.folds)):
        def residual(values, fold=fold):
            return gm.fit_matrix(cols_of(values), fold, sensors)
        if eff.kind == "sensor":
            res = fit(specs, nominal, residual, grid=9, max_nfev=120, tol=1e-12)
        else:
            res = fit(specs, nominal, residual, grid=7, max_nfev=25)
        fits.append(res)
        cols.append(cols_of(res.values))
    after = gm.gap_map(cols)
    return {"candidate": cand, "fits": fits, "after": after, "cols": cols,
            "evaluations": sum(f.nfev for f in fits) if eff.kind == "sensor" else len(cache),
            "wall_s": time.perf_counter() - t0}


def _worker_fit(args):
    ctx, eid, sensor = args
    cand = fx.Candidate(fx.get_effect(eid), sensor)
    out = _fit_one(ctx, cand)
    out["candidate"] = (eid, sensor)
    return out


def significant(gapmap: dict, sensor: str, phase: str) -> bool:
    g = gapmap["gap"][sensor][phase]
    return bool(g > SIGNIFICANT_MIN and g > SIGNIFICANT_Z * gapmap["floor"][sensor][phase])


def locate(gapmap: dict) -> tuple[str, str]:
    """`where`: the cell with the largest (noise-corrected, normalised) gap."""
    _, s, p = max((gapmap["gap"][s][p], s, p) for s in GAP_SENSORS for p in PHASES)
    return s, p


def _round(x, n=5):
    if isinstance(x, dict):
        return {k: _round(v, n) for k, v in x.items()}
    if isinstance(x, float):
        return float(f"{x:.{n}g}") if math.isfinite(x) else None
    return x


def decide(before: dict, ranked: list[dict]) -> dict:
    """The verdict from the nominal held-out gap map and the ranked candidates.

    none         no cell of the nominal gap is significant (gap > 2.5 x floor and > 0.2 %)
    <effect>     the best candidate explains >= 50 % of the total held-out gap
                 (explained = 1 - misfit / gap_before); `confident` when it explains >= 85 %,
                 the runner-up (the best other effect, or the same effect on another sensor)
                 leaves at least twice its misfit, and no cell of its misfit is significant
    unexplained  otherwise (`where` is still reported)
    """
    sig = [(s, p) for s in GAP_SENSORS for p in PHASES if significant(before, s, p)]
    if not sig:
        return {"effect": "none", "shrink": 0.0, "confident": True,
                "reason": "every cell of the held-out gap is within its noise floor"}
    if not ranked:
        return {"effect": "unexplained", "shrink": 0.0, "confident": False,
                "reason": "no candidates were evaluated"}
    best = ranked[0]
    e = best["explained"]
    runner = ranked[1] if len(ranked) > 1 else None
    if e < EXPLAIN_NAME:
        return {"effect": "unexplained", "shrink": best["shrink"], "explained": e,
                "confident": False, "best_candidate": best["label"],
                "reason": f"the best candidate ({best['label']}) explains only "
                          f"{100 * max(e, 0):.0f} % of the held-out gap"}
    out = {"effect": best["effect"]}
    if best.get("sensor"):
        out["sensor"] = best["sensor"]
    out.update({"shrink": best["shrink"], "explained": e})
    left = best["misfit_significant"]
    margin = ((1.0 - runner["explained"]) / max(1.0 - e, 1e-9)) if runner else math.inf
    reasons = []
    if e < EXPLAIN_CONFIDENT:
        reasons.append(f"explains {100 * e:.0f} % (< {100 * EXPLAIN_CONFIDENT:.0f} %)")
    if margin < MARGIN:
        reasons.append(f"the runner-up {runner['label']} leaves only {margin:.2f}x its misfit")
    if left:
        reasons.append("its misfit is still significant in " + ", ".join(left))
    out["confident"] = not reasons
    out["runner_up"] = runner["label"] if runner else None
    out["margin"] = min(margin, 1e3)
    out["reason"] = "; ".join(reasons) if reasons else (
        f"explains {100 * e:.0f} % of the held-out gap (the runner-up, {runner['label']}, "
        f"{100 * max(runner['explained'], 0):.0f} %), and what is left is noise"
        if runner else f"explains {100 * e:.0f} % of the held-out gap, and what is left is noise")
    return out


# Fewer cycles than this in a run: refused (DataError, exit 2), as the README says: the warm-up
# cycle, then at least three, so that both folds fit on one cycle and score on another.
MIN_CYCLES = 4


def prepare(run: RunData, cfg: Config | None = None) -> Context:
    cfg = cfg if cfg is not None else load_config()
    replay = Replay(run, cfg)
    nominal = replay.simulate()
    cycles = segment(run.commands, nominal.true[:, O["x_check_m"]])
    lab = phase_labels(cycles, run.n)
    usable = [c.index for c in cycles[1:] if c.complete]
    if len(usable) < MIN_CYCLES - 1:
        raise DataError(f"{run.source}: {len(cycles)} cycle(s) found, {len(usable)} complete after "
                        f"the first (warm-up) cycle; the diagnosis needs at least {MIN_CYCLES} "
                        f"cycles (the warm-up, then fit and held-out cycles in two folds; 16 "
                        f"recommended)")
    odd, even = usable[0::2], usable[1::2]
    gm = GapModel(run.measured, cycles, lab, [(odd, even), (even, odd)])
    cols = np.ascontiguousarray(nominal.measured[:, _GAP_IDX])
    return Context(replay, replay.cfg, nominal.true, nominal.commands,
                   np.arange(run.n) * SAMPLE_DT_S, cols, gm)


def _where(before: dict) -> dict:
    """The largest cell of the gap map and every significant one, largest first."""
    ws, wp = locate(before)
    cells = sorted(({"sensor": s, "phase": p, "nrmse": before["gap"][s][p],
                     "z": before["gap"][s][p] / max(before["floor"][s][p], 1e-12)}
                    for s in GAP_SENSORS for p in PHASES if significant(before, s, p)),
                   key=lambda c: -c["nrmse"])
    return {"sensor": ws, "phase": wp, "nrmse": before["gap"][ws][wp],
            "floor": before["floor"][ws][wp], "significant": significant(before, ws, wp),
            "significant_cells": cells}


def _fit_all(ctx: Context, cands: list, workers: int, show) -> list[dict]:
    """Every candidate fitted on both folds; plant candidates (a model run per evaluation) in
    worker processes when there are several (built-in effects only: plugins live here)."""
    results = []
    show(0, len(cands), "fitting")
    plant = [c for c in cands if c.effect.kind == "plant"]
    sensor = [c for c in cands if c.effect.kind == "sensor"]
    done = 0
    builtin = set(fx.BUILTIN_IDS)
    if workers > 1 and len(plant) > 1 and all(c.effect.id in builtin for c in plant):
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(_worker_fit, (ctx, c.effect.id, c.sensor)) for c in plant]
            for c in sensor:
                results.append(_fit_one(ctx, c))
                done += 1
                show(done, len(cands), c.label)
            for c, f in zip(plant, futs):
                r = f.result()
                r["candidate"] = c
                results.append(r)
                done += 1
                show(done, len(cands), c.label)
    else:
        for c in sensor + plant:
            results.append(_fit_one(ctx, c))
            done += 1
            show(done, len(cands), c.label)
    return results


def _candidate_row(r: dict, before: dict, where: dict) -> dict:
    """One candidate's line of the JSON contract (private `_after`, `_cols` for the caller)."""
    c, fits, after = r["candidate"], r["fits"], r["after"]
    g0, ga = before["total"], after["total"]
    ws, wp, wv = where["sensor"], where["phase"], where["nrmse"]
    names = list(fits[0].values)
    mean = {k: float(np.mean([f.values[k] for f in fits])) for k in names}
    sig = {}
    for k in names:
        ss = [f.sigma[k] for f in fits]
        sig[k] = None if any(x is None for x in ss) else float(math.sqrt(sum(x * x for x in ss)) / len(ss))
    row = {"effect": c.effect.id}
    if c.sensor:
        row["sensor"] = c.sensor
    row.update({
        "kind": c.effect.kind, "label": c.label,
        "params": mean, "uncertainty": sig,
        "params_by_fold": [{k: float(v) for k, v in f.values.items()} for f in fits],
        "gap_before": g0, "gap_after": ga,
        "shrink": (1.0 - ga / g0) if g0 > 0 else 0.0,
        "shrink_where": (1.0 - after["gap"][ws][wp] / wv) if wv > 0 else 0.0,
        "misfit": after["total_misfit"],
        "explained": (1.0 - after["total_misfit"] / g0) if g0 > 0 else 0.0,
        "misfit_significant": [f"{s}/{p}" for s in GAP_SENSORS for p in PHASES
                               if after["misfit"][s][p] > SIGNIFICANT_MIN
                               and after["misfit"][s][p] > RESIDUAL_Z * after["floor"][s][p]],
        "gap_after_map": after["gap"],
        "evaluations": r["evaluations"], "wall_s": r["wall_s"],
        "_after": after, "_cols": r["cols"],
    })
    return row


def _figures(run: RunData, ctx: Context, best: dict | None) -> dict:
    """Cycle figures of the data, the nominal model and (held-out cycles) the best fit."""
    gm = ctx.gm
    crack = cfg_crack(ctx.cfg)
    figs_meas = cycle_figures(run.measured[:, _GAP_IDX], gm.cycles, crack)
    models = {"nominal": cycle_figures(ctx.nominal_cols, gm.cycles, crack)}
    if best is not None:
        # each held-out cycle with the fit of the fold that held it out
        aug = []
        for cols, (_, held) in zip(best["_cols"], gm.folds):
            aug += [f for f in cycle_figures(cols, gm.cycles, crack) if f["cycle"] in held]
        models["augmented"] = aug
    return compare_figures(figs_meas, models, gm.used_cycles)


NORMALISATION = ("gap[s][phase] = sqrt(max(0, <m^2> - <v>/|H|)) / scale_s on the held-out "
                 "cycles H (m: cycle-mean of measured - model, v: its cycle-to-cycle "
                 "variance); scale_s = median within-cycle range of sensor s (reservoir: "
                 "relative to each cycle's first 5 ms); two folds (odd/even cycles); total = "
                 "RMS of the 12 cells")


def diagnose(run: RunData, cfg: Config | None = None, effect_ids=None, progress=None,
             workers: int = 1, keep: bool = False) -> dict:
    """The diagnosis of `run` as the JSON contract (a dict). keep=True adds '_internal' with
    the traces the HTML report draws."""
    t0 = time.perf_counter()
    ctx = prepare(run, cfg)
    gm = ctx.gm
    before = gm.gap_map(ctx.nominal_cols)
    where = _where(before)
    results = _fit_all(ctx, fx.candidates(effect_ids), workers, _progress(progress))
    rows = [_candidate_row(r, before, where) for r in results]
    # best first: least misfit (the signed mean square, so that candidates which both leave
    # only noise are still ordered by how far below the noise they get), then least gap_after
    rows.sort(key=lambda r: (r["_after"]["signed_ms"]["misfit"], r["_after"]["signed_ms"]["gap"],
                             r["label"]))
    verdict = decide(before, rows)
    if verdict["effect"] == "none":
        where = {"sensor": None, "phase": None, "nrmse": where["nrmse"], "floor": where["floor"],
                 "significant": False, "significant_cells": [],
                 "largest": {"sensor": where["sensor"], "phase": where["phase"]}}
    out = {
        "data": describe(run),
        "replay": ctx.replay.describe(),
        "cycles": {"total": len(gm.cycles), "warm_up": [gm.cycles[0].index],
                   "folds": [{"fit": f, "held_out": h} for f, h in gm.folds],
                   "samples_per_cycle": gm.length},
        "normalisation": {
            "scale_pa": gm.scales,
            "definition": NORMALISATION,
            "cell_weight": {s: {p: float(gm.cell_weight[i, j]) for j, p in enumerate(PHASES)}
                            for i, s in enumerate(GAP_SENSORS)},
        },
        "gap": before["gap"],
        "noise_floor": before["floor"],
        "gap_raw": before["raw"],
        "gap_total": before["total"],
        "where": where,
        "cycle_figures": _figures(run, ctx, rows[0] if rows else None),
        "candidates": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
        "verdict": verdict,
        "runtime_s": time.perf_counter() - t0,
    }
    out = _round(out)
    if keep:
        out["_internal"] = {"ctx": ctx, "before": before, "rows": rows}
    return out


def cfg_crack(cfg: Config) -> float:
    """The pump check valve's cracking pressure difference (spring preload / piston area)."""
    return cfg["check_valve.k_n_per_m"] * cfg["check_valve.preload_m"] / cfg["check_valve.piston_area_m2"]


def default_workers() -> int:
    return 2 if (os.cpu_count() or 1) >= 2 else 1
