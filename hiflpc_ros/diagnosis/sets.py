"""Effect sets: several effects switched on together, fitted jointly, and the units of work the
selection (selection.py) hands to the task engine.

A *member* is an (effect id, sensor or None) pair; a set's parameters are one flat vector
(`label|name`) so that fit.py fits them jointly. Every unit of work is a plain dict in and a
plain dict out (floats, lists, dicts: no arrays, no model objects), so the same unit runs in this
process or on a Dask worker (engine.run_unit) with bit-identical results:

    {"op": "single", "member": [eid, sensor]}
        one candidate alone, fitted on each fold's fit cycles (grid, then Brent or least squares)
    {"op": "conditional", "base": [[eid, sensor], ...], "base_values": [fold][member]{...},
     "member": [eid, sensor]}
        a candidate on top of a set held at its fitted values (the selection's screening)
    {"op": "screen", "base": [...], "base_values": [member]{...}, "member": [eid, sensor]}
        the same fitted on every used cycle at once, judged by its in-sample cost (cheap)
    {"op": "joint", "members": [...], "start": [fold][member]{...}}
        every parameter of a set refitted together from a start near its optimum (fit.refine)

Each returns, per fold, the fitted values and their uncertainty, and the held-out gap map of
the resulting model over both folds (gap.GapModel.gap_map). A unit may carry "effort": N (an
integer, default 1): every fit it makes then gets N times its evaluation budget and tolerances
of 1e-12 (`hiflpc diagnose --fit-effort N`, the check that the verdict's figures are converged:
docs/diagnosis.md).
"""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from . import effects as fx
from .fit import FitResult, fit, jacobian, refine
from .gap import GAP_SENSORS

SEP = "|"
SCREEN_BASE_FREE = True     # unit_screen: the base follows to first order (False: held fixed)
TIGHT_TOL = 1e-12           # a fit's tolerances at an effort above 1


def _budget(max_nfev: int, tol: float, effort: int) -> dict:
    """A fit's evaluation budget and tolerance at `effort` (module docstring)."""
    if effort <= 1:
        return {"max_nfev": max_nfev, "tol": tol}
    return {"max_nfev": max_nfev * int(effort), "tol": min(tol, TIGHT_TOL)}


def candidate(member) -> fx.Candidate:
    eid, sensor = member
    return fx.Candidate(fx.get_effect(eid), sensor)


def label(member) -> str:
    return member[0] + (f":{member[1]}" if member[1] else "")


def needs_model_runs(members) -> bool:
    """True if evaluating the set needs a model run per evaluation (a plant effect, or a
    reservoir sensor effect, which changes the replay's initial state): such units go to the
    task engine's workers."""
    return any(fx.get_effect(e).kind == "plant" or s == "reservoir" for e, s in members)


def fit_columns(members):
    """The sensor columns the fit vector needs: all of them when the model is rerun, else only
    the sensors the set's sensor effects touch (the other columns do not move)."""
    if needs_model_runs(members):
        return None
    return sorted({GAP_SENSORS.index(s) for _, s in members})


def flat_specs(ctx, cands):
    out = []
    for c in cands:
        for p in c.effect.param_specs(ctx.cfg, c.sensor):
            out.append(replace(p, name=c.label + SEP + p.name))
    return tuple(out)


def flatten(cands, values: list[dict]) -> dict:
    return {c.label + SEP + k: float(v) for c, vals in zip(cands, values) for k, v in vals.items()}


def unflatten(cands, flat: dict) -> list[dict]:
    out = []
    for c in cands:
        pre = c.label + SEP
        out.append({k[len(pre):]: float(v) for k, v in flat.items() if k.startswith(pre)})
    return out


def _fitres(res: FitResult, cands=None) -> dict:
    vals, sig = dict(res.values), dict(res.sigma)
    if cands is not None:
        vals = unflatten(cands, vals)
        sig = [{k: v for k, v in d.items()} for d in unflatten_sigma(cands, sig)]
    return {"values": vals, "sigma": sig, "cost": res.cost, "cost_start": res.cost_nominal,
            "nfev": res.nfev, "message": res.message}


def unflatten_sigma(cands, flat: dict) -> list[dict]:
    out = []
    for c in cands:
        pre = c.label + SEP
        out.append({k[len(pre):]: (None if v is None else float(v)) for k, v in flat.items()
                    if k.startswith(pre)})
    return out


def _plain(after: dict) -> dict:
    """A gap map as plain floats (JSON-able, picklable cheaply)."""
    def conv(x):
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        return float(x)
    return conv(after)


# --- the units of work ---------------------------------------------------------------------

def unit_single(ctx, member, keep_cols: bool = False, effort: int = 1) -> dict:
    """One candidate fitted alone on each fold's fit cycles; its held-out gap map."""
    t0 = time.perf_counter()
    cand = candidate(member)
    eff, cfg, gm = cand.effect, ctx.cfg, ctx.gm
    specs = eff.param_specs(cfg, cand.sensor)
    nominal = eff.nominal(cfg, cand.sensor)
    cache: dict[tuple, np.ndarray] = {}   # model traces, shared by the folds

    def cols_of(values):
        if eff.kind == "sensor":      # cheap (or cached in ctx): recomputed
            return ctx.cols(cand, values)
        key = tuple(values[p.name] for p in specs)
        if key not in cache:
            cache[key] = ctx.cols(cand, values)
        return cache[key]
    sensors = fit_columns([member])
    fits, cols = [], []
    for fold in range(len(gm.folds)):
        def residual(values, fold=fold):
            return gm.fit_matrix(cols_of(values), fold, sensors)
        if eff.kind == "sensor":
            res = fit(specs, nominal, residual, grid=9, **_budget(120, 1e-12, effort))
        else:
            # tol 1e-10: Brent to 1e-5 of the box; at 2e-4 the joint refits that start from
            # here settled up to 0.2 sigma away (docs/diagnosis.md, step 5)
            res = fit(specs, nominal, residual, grid=7, **_budget(25, 1e-10, effort))
        fits.append(res)
        cols.append(cols_of(res.values))
    out = {"op": "single", "members": [list(member)], "fits": fits,
           "after": _plain(gm.gap_map(cols)),
           "evaluations": sum(f.nfev for f in fits) if eff.kind == "sensor" else len(cache),
           "wall_s": time.perf_counter() - t0}
    if keep_cols:
        out["cols"] = cols
    return out


def unit_conditional(ctx, base, base_values, member, effort: int = 1) -> dict:
    """`member` fitted on each fold's fit cycles with the set `base` held at that fold's
    values; the held-out gap map of base + member."""
    t0 = time.perf_counter()
    gm = ctx.gm
    bc = [candidate(m) for m in base]
    cand = candidate(member)
    eff = cand.effect
    specs = eff.param_specs(ctx.cfg, cand.sensor)
    nominal = eff.nominal(ctx.cfg, cand.sensor)
    sensors = fit_columns([member])   # the base's columns do not move with the candidate
    fits, cols, n_runs = [], [], 0
    for fold in range(len(gm.folds)):
        held = list(zip(bc, base_values[fold]))

        def residual(values, held=held, fold=fold):
            return gm.fit_matrix(ctx.set_cols(held + [(cand, values)]), fold, sensors)
        if eff.kind == "sensor":
            res = fit(specs, nominal, residual, grid=9, **_budget(60, 1e-10, effort))
        else:
            res = fit(specs, nominal, residual, grid=7, **_budget(15, 1e-8, effort))
        n_runs += res.nfev
        fits.append(_fitres(res))
        cols.append(ctx.set_cols(held + [(cand, res.values)]))
    return {"op": "conditional", "members": [list(m) for m in base] + [list(member)],
            "fits": fits, "after": _plain(gm.gap_map(cols)), "evaluations": n_runs,
            "wall_s": time.perf_counter() - t0}


def base_directions(ctx, base, base_values, cycles, sensors) -> np.ndarray:
    """An orthonormal basis (n, r) of the directions in which the set `base`'s parameters move
    its cycle-mean residual at `base_values` (their Jacobian's column space, on `sensors`); the
    same for every candidate screened on that base, so computed once per process (ctx.memo)."""
    key = ("base_directions", tuple(tuple(m) for m in base),
           tuple(tuple(sorted(v.items())) for v in base_values), tuple(cycles),
           None if sensors is None else tuple(sensors))
    return ctx.memo(key, lambda: _base_directions(ctx, base, base_values, cycles, sensors))


def _base_directions(ctx, base, base_values, cycles, sensors) -> np.ndarray:
    cands = [candidate(m) for m in base]
    specs = flat_specs(ctx, cands)
    J = jacobian(specs, flatten(cands, base_values),
                 lambda flat: ctx.gm.fit_matrix_on(ctx.set_cols(list(zip(cands, unflatten(cands, flat)))),
                                                   cycles, sensors))
    norms = np.linalg.norm(J, axis=0)
    J = J[:, norms > 0] / norms[norms > 0]
    if J.shape[1] == 0:
        return J
    U, sv, _ = np.linalg.svd(J, full_matrices=False)
    return U[:, sv > 1e-8 * sv[0]]


def unit_screen(ctx, base, base_values, member, effort: int = 1) -> dict:
    """The selection's screening: `member` fitted on every used cycle (both folds' fit cycles)
    on top of the set `base` at `base_values` (its fold-mean values), the base free to follow
    to first order: the residual's components along the base's own directions
    (base_directions) are left out, as a joint refit would take them up. Two effects can
    overlap (a sensor recess fitted alone takes up part of a residual piston motion's
    compression trace): held fixed, the base turns the second effect's true value into a
    worse fit (seed-5501's seed-pair run: residual motion screened at 0 reduction; 0.96 with
    the base free). Returns its in-sample cost reduction (relative to the base's full cost: a
    cheap ranking; the shortlist is then refitted jointly and judged on held-out cycles)."""
    t0 = time.perf_counter()
    gm = ctx.gm
    held = list(zip([candidate(m) for m in base], base_values))
    cand = candidate(member)
    eff = cand.effect
    specs = eff.param_specs(ctx.cfg, cand.sensor)
    nominal = eff.nominal(ctx.cfg, cand.sensor)
    cycles = gm.used_cycles
    if SCREEN_BASE_FREE:
        # the columns the joint refit sees: the base's directions are those of its whole
        # residual, not of the candidate's columns alone (an ignition delay moves the
        # compression trace much as a compression sensor lag does, but the combustion
        # trace pins it: on the compression column alone the lag's signature would be
        # projected out)
        sensors = fit_columns(list(base) + [member])
        Q = base_directions(ctx, base, base_values, cycles, sensors)
    else:
        sensors, Q = fit_columns([member]), None

    def residual(values):
        E = gm.fit_matrix_on(ctx.set_cols(held + [(cand, values)]), cycles, sensors)
        return E if Q is None or Q.shape[1] == 0 else E - (E @ Q) @ Q.T
    if eff.kind == "sensor":
        res = fit(specs, nominal, residual, grid=9, **_budget(60, 1e-10, effort))
    else:
        res = fit(specs, nominal, residual, grid=7, **_budget(8, 1e-6, effort))
    E = gm.fit_matrix_on(ctx.set_cols(held), cycles, None).mean(axis=0)
    full = float(E @ E)               # the base's cost over every column
    # a fit may see fewer columns than `full` (a sensor effect on a sensor-only base: the
    # other columns do not move): its cost *reduction* is the same on every column, so
    # candidates are ranked by the reduction (relative to `full`)
    return {"op": "screen", "members": [list(m) for m in base] + [list(member)],
            "values": {k: float(v) for k, v in res.values.items()},
            "reduction": (res.cost_nominal - res.cost) / max(full, 1e-300),
            "cost_base": full, "evaluations": res.nfev, "wall_s": time.perf_counter() - t0}


def unit_joint(ctx, members, start, effort: int = 1) -> dict:
    """Every parameter of the set refitted together on each fold's fit cycles, from `start`
    ([fold][member] values); the held-out gap map."""
    t0 = time.perf_counter()
    gm = ctx.gm
    cands = [candidate(m) for m in members]
    specs = flat_specs(ctx, cands)
    sensors = fit_columns(members)
    heavy = needs_model_runs(members)
    fits, cols, n = [], [], 0
    for fold in range(len(gm.folds)):
        def residual(flat, fold=fold):
            return gm.fit_matrix(ctx.set_cols(list(zip(cands, unflatten(cands, flat)))), fold,
                                 sensors)
        s0 = flatten(cands, start[fold])
        res = refine(specs, s0, residual, **_budget(10 if heavy else 60,
                                                    1e-8 if heavy else 1e-10, effort))
        n += res.nfev
        fits.append(_fitres(res, cands))
        cols.append(ctx.set_cols(list(zip(cands, fits[-1]["values"]))))
    return {"op": "joint", "members": [list(m) for m in members], "fits": fits,
            "after": _plain(gm.gap_map(cols)), "evaluations": n,
            "wall_s": time.perf_counter() - t0}


def run_unit(ctx, unit: dict) -> dict:
    """Execute one unit of work on a context (this process or a worker)."""
    op = unit["op"]
    effort = int(unit.get("effort", 1))
    if op == "single":
        out = unit_single(ctx, tuple(unit["member"]), effort=effort)
        out["fits"] = [_fitres(f) for f in out["fits"]]
        return out
    if op == "conditional":
        return unit_conditional(ctx, [tuple(m) for m in unit["base"]], unit["base_values"],
                                tuple(unit["member"]), effort=effort)
    if op == "screen":
        return unit_screen(ctx, [tuple(m) for m in unit["base"]], unit["base_values"],
                           tuple(unit["member"]), effort=effort)
    if op == "joint":
        return unit_joint(ctx, [tuple(m) for m in unit["members"]], unit["start"], effort=effort)
    raise ValueError(f"unknown unit of work {op!r}")


def set_columns(ctx, members, values_by_fold) -> list[np.ndarray]:
    """The model's columns of a set, one array per fold (each fold's own fitted values)."""
    cands = [candidate(m) for m in members]
    return [ctx.set_cols(list(zip(cands, vals))) for vals in values_by_fold]


def mean_params(fits: list[dict], index: int | None = None) -> tuple[dict, dict]:
    """Fold-mean parameters and their uncertainty (sqrt(sum sigma^2) / folds, as a single
    candidate's) of one member (`index` into a set's fits, None for a single fit)."""
    vals = [f["values"] if index is None else f["values"][index] for f in fits]
    sigs = [f["sigma"] if index is None else f["sigma"][index] for f in fits]
    mean = {k: float(np.mean([v[k] for v in vals])) for k in vals[0]}
    sig = {}
    for k in vals[0]:
        ss = [s.get(k) for s in sigs]
        sig[k] = None if any(x is None for x in ss) else float(math.sqrt(sum(x * x for x in ss)) / len(ss))
    return mean, sig
