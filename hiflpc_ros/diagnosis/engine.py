"""The diagnosis: where the model misses, which candidate effect explains it, how far it closes.

Steps (docs/diagnosis.md):
1. Replay the model with the run's commands and initial pressures (replay.py).
2. Segment cycles into phases (phases.py). The first cycle starts from rest and is a warm-up:
   it is used by nothing. Of the rest, alternate cycles are *fit* cycles (1, 3, 5, ...) and
   *held-out* cycles (2, 4, 6, ...); every gap reported is on held-out cycles.
3. Gap map of the nominal model (gap.py), its noise floor, and `where` (the largest cell).
4. Every candidate of the library (each sensor effect once per sensor) is fitted on the fit
   cycles (fit.py) and scored on the held-out ones: gap_after, shrink = 1 - after / before.
5. The verdict: a set of effects, by forward selection and a backward pass (selection.py).
"""
from __future__ import annotations

import math
import os
import sys
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
import hashlib
from dataclasses import dataclass

import numpy as np

from ..core.channels import O, SAMPLE_DT_S, SENSOR_INDEX
from ..core.config import Config, load_config
from ..core.sensors import static_inverse
from . import effects as fx
from . import selection, sets
from .data import DataError, RunData, describe
from .gap import GAP_SENSORS, GapModel, compare_figures, cycle_figures
from .phases import PHASES, labels as phase_labels, segment
from .replay import Replay, replay_for

# --- the decision rule's thresholds (docs/diagnosis.md) ---------------------------------------------------
SIGNIFICANT_Z = 2.5        # a cell's gap is significant if > SIGNIFICANT_Z x its noise floor
SIGNIFICANT_MIN = 2e-3     # ... and above 0.2 % of the sensor's swing (numerical agreement)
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
    band: object = None          # the DAQ's band limit applied to every model column (daq.py)

    P0_STEP = 500.0   # Pa: node spacing of the initial-reservoir-pressure interpolation
    SIM_CACHE = 16    # model runs kept (an effect set's fit revisits its plant parameters)

    def _sim(self, overrides: tuple, node: int) -> list:
        """[true, sensor columns before the band limit, the same after it (or None)] of the
        plant with config `overrides` (sorted key/value pairs) from the replay's initial
        reservoir pressure + node x P0_STEP; the last SIM_CACHE runs are kept."""
        if not overrides and node == 0:
            return [self.true, self._raw_nominal(), self.nominal_cols]
        cache = self.__dict__.setdefault("_sims", OrderedDict())
        key = (overrides, node)
        hit = cache.get(key)
        if hit is not None:
            cache.move_to_end(key)
            return hit
        b = self.replay.simulate(dict(overrides) or None,
                                 p_res0=(self.replay.p_res0 + node * self.P0_STEP) if node else None)
        raw = np.ascontiguousarray(b.measured[:, _GAP_IDX])
        hit = cache[key] = [b.true, raw, None if self.band is not None else raw]
        if len(cache) > self.SIM_CACHE:
            cache.popitem(last=False)
        return hit

    def _raw_nominal(self) -> np.ndarray:
        raw = self.__dict__.get("_raw")
        return self.nominal_cols if raw is None else raw

    def _base(self, p_res0: float, overrides: tuple = ()) -> list:
        """[true, sensor columns before the band limit, after it or None] of the plant (with
        config `overrides`) from another initial reservoir pressure (a reservoir sensor effect
        reads the recorded one differently): linear interpolation between replays on a 500 Pa
        grid (0.1 % of the reservoir pressure)."""
        if abs(p_res0 - self.replay.p_res0) < 1.0:
            return self._sim(overrides, 0)
        spec = self.cfg.specs["initial.p_res_pa"]
        p0 = min(max(p_res0, spec.min), spec.max)
        i = math.floor((p0 - self.replay.p_res0) / self.P0_STEP)
        w = (p0 - self.replay.p_res0) / self.P0_STEP - i
        (t0, c0, _), (t1, c1, _) = self._sim(overrides, i), self._sim(overrides, i + 1)
        return [_blend(t0, t1, w), _blend(c0, c1, w), None]

    def set_cols(self, members) -> np.ndarray:
        """The model's sensor columns (n, 3) with a set of effects switched on: `members` is a
        list of (Candidate, values). Plant effects' config values together in one model run;
        then each sensor's effects in their order along the sensor chain (Effect.order); a
        reservoir sensor effect also changes the initial state the replay reads from that
        sensor; then the DAQ's band limit (if any, daq.py) on every column."""
        plant = [(c, v) for c, v in members if c.effect.kind == "plant"]
        sens = sorted(((c, v) for c, v in members if c.effect.kind == "sensor"),
                      key=lambda m: (m[0].effect.order, m[0].label))
        ov: dict = {}
        for c, v in plant:
            ov.update(c.effect.overrides(v, self.cfg))
        key = tuple(sorted(ov.items()))
        on_res = [(c, v) for c, v in sens if c.sensor == "reservoir"]
        if on_res:
            x, n0 = self.replay.level_res0, self.replay.res0_samples
            for c, v in reversed(on_res):
                x = c.effect.initial_level(v, self.cfg, x, self.commands, n0)
            entry = self._base(static_inverse(self.cfg, "reservoir", x, self.commands, n0), key)
        else:
            entry = self._sim(key, 0)
        true, raw = entry[0], entry[1]
        if entry[2] is None:
            entry[2] = raw if self.band is None else self.band(raw)
        if not sens:
            return entry[2]
        out = entry[2].copy()
        for j in sorted({GAP_SENSORS.index(c.sensor) for c, _ in sens}):
            x = raw[:, j]
            for c, v in sens:
                if GAP_SENSORS.index(c.sensor) == j:
                    x = c.effect.apply(v, self.cfg, x, true, self.commands, self.t_s)
            out[:, j] = x if self.band is None else self.band(x[:, None])[:, 0]
        return out

    def cols(self, cand: fx.Candidate, values: dict) -> np.ndarray:
        return self.set_cols([(cand, values)])

    MEMO = 8          # derived quantities kept (the units of one selection step share them)

    def memo(self, key, make):
        """`make()`, kept under the hashable `key` with the last MEMO others (a quantity every
        unit of a step needs alike, computed once per process: sets.base_directions)."""
        cache = self.__dict__.setdefault("_memo", OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        out = cache[key] = make()
        if len(cache) > self.MEMO:
            cache.popitem(last=False)
        return out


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
    """Fit a candidate on each fold's fit cycles; its held-out gap map over the folds (FitResult
    objects and the model's columns per fold: sets.unit_single)."""
    out = sets.unit_single(ctx, (cand.effect.id, cand.sensor), keep_cols=True)
    out["candidate"] = cand
    return out


def significant(gapmap: dict, sensor: str, phase: str) -> bool:
    g = gapmap["gap"][sensor][phase]
    return bool(g > SIGNIFICANT_MIN and g > SIGNIFICANT_Z * gapmap["floor"][sensor][phase])


def cell_z(gapmap: dict, sensor: str, phase: str) -> float:
    """A cell's gap in units of its noise floor."""
    return gapmap["gap"][sensor][phase] / max(gapmap["floor"][sensor][phase], 1e-12)


def locate(gapmap: dict) -> tuple[str, str]:
    """`where`: the cell with the largest (noise-corrected, normalised) gap."""
    _, s, p = max((gapmap["gap"][s][p], s, p) for s in GAP_SENSORS for p in PHASES)
    return s, p


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """(1 - w) a + w b, with one temporary array rather than three."""
    out = np.multiply(a, 1.0 - w)
    out += w * b
    return out


def _round(x, n=5):
    if isinstance(x, dict):
        return {k: _round(v, n) for k, v in x.items()}
    if isinstance(x, float):
        return float(f"{x:.{n}g}") if math.isfinite(x) else None
    return x


# Fewer cycles than this in a run: refused (DataError, exit 2), as the README says: the warm-up
# cycle, then at least three, so that both folds fit on one cycle and score on another.
MIN_CYCLES = 4


def prepare(run: RunData, cfg: Config | None = None) -> Context:
    cfg = cfg if cfg is not None else load_config()
    replay, nominal = replay_for(run, cfg)
    cycles = segment(run.commands, nominal.true[:, O["x_check_m"]])
    lab = phase_labels(cycles, run.n)
    # the first cycle is the warm-up, unless the model ran its own (the pre-roll: replay.py)
    first = 0 if replay.preroll else 1
    usable = [c.index for c in cycles[first:] if c.complete]
    if len(usable) < MIN_CYCLES - 1:
        after = " after the first (warm-up) cycle" if first else ""
        raise DataError(f"{run.source}: {len(cycles)} cycle(s) found, {len(usable)} complete"
                        f"{after}; the diagnosis needs at least {MIN_CYCLES} cycles (the "
                        f"warm-up, then fit and held-out cycles in two folds; 16 recommended)")
    odd, even = usable[0::2], usable[1::2]
    gm = GapModel(run.measured, cycles, lab, [(odd, even), (even, odd)])
    cols = np.ascontiguousarray(nominal.measured[:, _GAP_IDX])
    ctx = Context(replay, replay.cfg, nominal.true, nominal.commands,
                  np.arange(run.n) * SAMPLE_DT_S, cols, gm)
    return _band_limited(ctx, run)


def _band_limited(ctx: Context, run: RunData) -> Context:
    """A run resampled from a DAQ's own rate (daq.py) compares against the model through
    the same band limit as the data: every model column is filtered alike."""
    spec = run.meta.get("band")
    if spec:
        from .daq import BandLimit
        ctx.band = BandLimit(spec, float(run.t_s[0]))
        ctx._raw = ctx.nominal_cols
        ctx.nominal_cols = ctx.band(ctx.nominal_cols)
    return ctx


def _where(before: dict) -> dict:
    """The largest cell of the gap map and every significant one, largest first."""
    ws, wp = locate(before)
    cells = sorted(({"sensor": s, "phase": p, "nrmse": before["gap"][s][p],
                     "z": cell_z(before, s, p)}
                    for s in GAP_SENSORS for p in PHASES if significant(before, s, p)),
                   key=lambda c: -c["nrmse"])
    return {"sensor": ws, "phase": wp, "nrmse": before["gap"][ws][wp],
            "floor": before["floor"][ws][wp], "significant": significant(before, ws, wp),
            "significant_cells": cells}


# --- where the units of work run (the task engine, parallel.run_tasks) -------------------------

_WORKER_CONTEXTS: OrderedDict = OrderedDict()   # per worker process: the runs it has prepared


def _payload(run: RunData, cfg: Config) -> dict:
    """A run and a config as plain data for a task (arrays, floats, strings)."""
    data = {"source": run.source, "t_s": run.t_s, "measured": run.measured,
            "commands": run.commands, "has_buf_valve": run.has_buf_valve,
            "has_draw": run.has_draw, "meta": run.meta}
    h = hashlib.sha1()
    for a in (run.t_s, run.measured, run.commands):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(sorted(cfg.as_dict().items())).encode())
    h.update(repr(sorted((k, repr(v)) for k, v in run.meta.items())).encode())
    return {"run": data, "cfg": cfg.as_dict(), "key": h.hexdigest()}


def run_unit_task(task: dict) -> dict:
    """The task engine's function: one unit of work (sets.run_unit) on the run the task
    carries; each worker prepares a run once (replay, segmentation) and keeps it."""
    key = task["key"]
    ctx = _WORKER_CONTEXTS.get(key)
    if ctx is None:
        d = task["run"]
        run = RunData(d["source"], np.asarray(d["t_s"]), np.asarray(d["measured"]),
                      np.asarray(d["commands"]), d["has_buf_valve"], d["has_draw"],
                      dict(d["meta"]))
        ctx = prepare(run, load_config().with_values(task["cfg"]))
        _WORKER_CONTEXTS[key] = ctx
        while len(_WORKER_CONTEXTS) > 2:
            _WORKER_CONTEXTS.popitem(last=False)
    unit = {k: v for k, v in task.items() if k not in ("run", "cfg", "key")}
    return sets.run_unit(ctx, unit)


def _members_of(unit: dict) -> list:
    if unit["op"] == "single":
        return [unit["member"]]
    if unit["op"] in ("conditional", "screen"):
        return list(unit["base"]) + [unit["member"]]
    return list(unit["members"])


class Runner:
    """Runs units of work: those that need a model run per evaluation (plant effects) on the
    task engine (a local Dask cluster kept for the whole diagnosis, or an existing one by
    address), the cheap sensor-only ones here meanwhile; in this process alone for workers
    <= 1 (or for effects registered by a plugin, which only this process knows). Results
    come back in the order of the units and do not depend on where they ran."""

    def __init__(self, ctx: Context, run: RunData, cfg: Config, workers: int = 1,
                 scheduler: str | None = None, show=None, effort: int = 1):
        self.ctx = ctx
        self.effort = int(effort)   # every unit's fit effort (sets module docstring)
        self.remote = scheduler is not None or workers > 1
        self.workers, self.scheduler = workers, scheduler
        self.show = show or (lambda *a: None)
        self._payload = _payload(run, cfg) if self.remote else None
        self._stack = None
        self.address = scheduler
        self.stats = {"units": 0, "remote_units": 0}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._stack is not None:
            self._stack.__exit__(*exc)
            self._stack = None
        return False

    def _remote_ok(self, unit) -> bool:
        builtin = set(fx.BUILTIN_IDS)
        mem = _members_of(unit)
        return all(m[0] in builtin for m in mem) and sets.needs_model_runs(mem)

    def run(self, units: list[dict]) -> list[dict]:
        from ..parallel import local_cluster, run_tasks
        units = [u if self.effort == 1 else dict(u, effort=self.effort) for u in units]
        out: list = [None] * len(units)
        self.stats["units"] += len(units)
        far = [i for i, u in enumerate(units) if self.remote and self._remote_ok(u)]
        near = [i for i in range(len(units)) if i not in set(far)]
        fut = None
        if far:
            if self.address is None:
                self._stack = local_cluster(self.workers)
                self.address = self._stack.__enter__()
            tasks = [dict(units[i], **self._payload) for i in far]
            pool = ThreadPoolExecutor(1)
            fut = pool.submit(run_tasks, run_unit_task, tasks, scheduler=self.address,
                              progress=False)
            self.stats["remote_units"] += len(far)
        for i in near:
            out[i] = sets.run_unit(self.ctx, units[i])
        if fut is not None:
            for i, r in zip(far, fut.result()):
                out[i] = r
            pool.shutdown()
        return out


def _candidate_row(r: dict, before: dict, where: dict) -> dict:
    """One candidate's line of the JSON contract (private `_after`, `_unit` for the caller)."""
    c = sets.candidate(r["members"][0])
    fits, after = r["fits"], r["after"]
    g0, ga = before["total"], after["total"]
    ws, wp, wv = where["sensor"], where["phase"], where["nrmse"]
    mean, sig = sets.mean_params(fits)
    row = {"effect": c.effect.id}
    if c.sensor:
        row["sensor"] = c.sensor
    row.update({
        "kind": c.effect.kind, "label": c.label,
        "params": mean, "uncertainty": sig,
        "params_by_fold": [{k: float(v) for k, v in f["values"].items()} for f in fits],
        "gap_before": g0, "gap_after": ga,
        "shrink": (1.0 - ga / g0) if g0 > 0 else 0.0,
        "shrink_where": (1.0 - after["gap"][ws][wp] / wv) if wv > 0 else 0.0,
        "misfit": after["total_misfit"],
        "explained": (1.0 - after["total_misfit"] / g0) if g0 > 0 else 0.0,
        "misfit_significant": [f"{s}/{p}" for s in GAP_SENSORS for p in PHASES
                               if after["misfit"][s][p] > SIGNIFICANT_MIN
                               and after["misfit"][s][p] > selection.RESIDUAL_Z * after["floor"][s][p]],
        "gap_after_map": after["gap"],
        "evaluations": r["evaluations"], "wall_s": r["wall_s"],
        "_after": after, "_unit": r,
    })
    return row


def _figures(run: RunData, ctx: Context, best: dict | None) -> dict:
    """Cycle figures of the data, the nominal model and (held-out cycles) the accepted set
    (`best["_cols"]`: its model columns per fold)."""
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


def phase_resolution_s(run: RunData) -> float:
    """The resolution of the run's cycle phase: 0 where the commands were recorded, the
    inferred timing's (daq.infer_cycle_starts) where they were not."""
    timing = run.meta.get("timing")
    if isinstance(timing, dict) and timing.get("timing") == "inferred":
        return float(timing.get("phase_resolution_ms", 0.0)) * 1e-3
    return 0.0


def diagnose(run: RunData, cfg: Config | None = None, effect_ids=None, progress=None,
             workers: int = 1, keep: bool = False, scheduler: str | None = None,
             fit_effort: int = 1) -> dict:
    """The diagnosis of `run` as the JSON contract (a dict). keep=True adds '_internal' with
    the traces the HTML report draws. workers > 1 (or a `scheduler` address) runs the units of
    work that need model runs on the task engine (Runner); the result does not depend on it.
    fit_effort N > 1: every fit with N times its evaluation budget and tolerances of 1e-12
    (the convergence check: the verdict and its figures should not move)."""
    if int(fit_effort) < 1:
        raise ValueError("fit_effort must be at least 1")
    t0 = time.perf_counter()
    cfg = cfg if cfg is not None else load_config()
    from .daq import start_at_first_cycle
    run = start_at_first_cycle(run, cfg)   # mid-operation: at its first cycle
    ctx = prepare(run, cfg)
    gm = ctx.gm
    before = gm.gap_map(ctx.nominal_cols)
    where = _where(before)
    cands = fx.candidates(effect_ids)
    members = [(c.effect.id, c.sensor) for c in cands]
    show = _progress(progress)
    with Runner(ctx, run, ctx.cfg, workers, scheduler, effort=fit_effort) as runner:
        show(0, len(cands), "fitting every candidate")
        results = runner.run([{"op": "single", "member": list(m)} for m in members])
        show(len(cands), len(cands), "fitted")
        rows = [_candidate_row(r, before, where) for r in results]
        # best first: least misfit (the signed mean square, so that candidates which both leave
        # only noise are still ordered by how far below the noise they get), then least gap_after
        rows.sort(key=lambda r: (r["_after"]["signed_ms"]["misfit"],
                                 r["_after"]["signed_ms"]["gap"], r["label"]))
        sig_cells = where["significant_cells"]
        sel = {"set": None, "steps": [], "backward": [], "swaps": [], "shares": []}
        if sig_cells and rows:
            sel = selection.select([r["_unit"] for r in rows], before["total"], members,
                                   runner.run, lambda msg: show(len(cands), len(cands), msg),
                                   phase_resolution_s(run))
        runtime_engine = dict(runner.stats)
    verdict = selection.verdict(sel, before["total"], sig_cells, ctx.cfg)
    S = sel["set"] if verdict["effect"] not in ("none", "unexplained") else None
    set_cols = sets.set_columns(ctx, S.members, S.values) if S is not None else None
    if verdict["effect"] == "none":
        where = {"sensor": None, "phase": None, "nrmse": where["nrmse"], "floor": where["floor"],
                 "significant": False, "significant_cells": [],
                 "largest": {"sensor": where["sensor"], "phase": where["phase"]}}
    out = {
        "data": describe(run),
        "replay": ctx.replay.describe(),
        "cycles": {"total": len(gm.cycles),
                   "warm_up": [] if ctx.replay.preroll else [gm.cycles[0].index],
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
        "cycle_figures": _figures(run, ctx, {"_cols": set_cols} if set_cols else None),
        "candidates": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
        "verdict": verdict,
        "selection": _selection_record(sel),
        "runtime_s": time.perf_counter() - t0,
        "engine": {"workers": workers if (workers > 1 or scheduler) else 1,
                   "scheduler": scheduler or ("local" if workers > 1 else "in-process"),
                   "fit_effort": int(fit_effort),
                   **runtime_engine},
    }
    out = _round(out)
    if keep:
        first = None
        if S is not None:
            lab = S.labels[0]
            first = next((r for r in rows if r["label"] == lab), None)
        best_cols = None
        if S is None and rows:
            u = rows[0]["_unit"]
            best_cols = sets.set_columns(ctx, u["members"], [[f["values"]] for f in u["fits"]])[0]
        out["_internal"] = {"ctx": ctx, "before": before, "rows": rows, "set": S,
                            "set_cols": set_cols, "first": first, "best_cols": best_cols}
    return out


def _selection_record(sel: dict) -> dict:
    """The selection's trace for the JSON: each forward step, the backward pass, the stop."""
    return {"steps": sel.get("steps", []), "backward": sel.get("backward", []),
            "exchanges": sel.get("exchanges", []), "merges": sel.get("merges", []),
            "stop": sel.get("stop"),
            "restarts": [{"start": r["start"], "set": r["set"], "taken": r["taken"],
                          "clean": r["clean"]} for r in sel.get("restarts", [])],
            "taken_over_capped": sel.get("taken_over_capped"),
            "thresholds": {"max_effects": selection.MAX_EFFECTS, "shortlist": selection.SHORTLIST,
                           "restarts": selection.RESTARTS,
                           "restart_min_explained": selection.RESTART_MIN_EXPLAINED,
                           "add_min_shrink": selection.ADD_MIN, "drop_min_share": selection.DROP_MIN,
                           "drop_min_share_incomplete": selection.DROP_MIN_INCOMPLETE,
                           "cell_add": selection.CELL_ADD,
                           "spent_unexplained": selection.SPENT,
                           "clean_restart": selection.CLEAN_RESTART,
                           "explain_name": selection.EXPLAIN_NAME,
                           "name_shrink": selection.NAME_SHRINK,
                           "explain_confident": selection.EXPLAIN_CONFIDENT,
                           "margin": selection.MARGIN, "swap_gain": selection.SWAP_GAIN,
                           "residual_z": selection.RESIDUAL_Z}}


def cfg_crack(cfg: Config) -> float:
    """The pump check valve's cracking pressure difference (spring preload / piston area)."""
    return cfg["check_valve.k_n_per_m"] * cfg["check_valve.preload_m"] / cfg["check_valve.piston_area_m2"]


def default_workers() -> int:
    return 2 if (os.cpu_count() or 1) >= 2 else 1
