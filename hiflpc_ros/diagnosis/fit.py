"""Fitting one candidate effect on the fit cycles, and its uncertainty.

Parameters are mapped onto the unit box (linearly, or logarithmically for parameters declared
`log` with a positive lower bound). A coarse grid over the box finds the basin (candidate
effects are not convex: a sensor recess that never seals, an offset at the wrong time), then
`scipy.optimize.least_squares` (trust-region reflective, bounds = the box) refines it on the
weighted cycle-mean residual of the fit cycles (gap.GapModel.fit_matrix); a single continuous
parameter is refined instead by a bounded Brent search on the cost within the best grid point's
bracket (cost values only, so the adaptive integrator's slight non-smoothness in a parameter does
not stall it on a bad finite-difference gradient). A quantised parameter
(ignition delay, 1e-4 s) is searched on its grid, coarse then fine.

Uncertainty: the fit cycles are the independent units (noise and cycle-to-cycle scatter make
the samples within a cycle strongly correlated), so the covariance is the cycle-clustered
sandwich (the linearised jackknife over fit cycles):

    cov = B^-1 (sum_c g_c g_c^T / (N (N - 1))) B^-1,   B = J^T J,  g_c = J^T (e_c - e_mean)

with J the Jacobian of the cycle-mean residual at the optimum (central differences, parameter
units) and e_c cycle c's residual vector. sigma = sqrt(diag(cov)); None where the data do not
constrain a parameter (a zero Jacobian column).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from .effects import Param


@dataclass
class FitResult:
    values: dict
    sigma: dict
    cost: float           # sum of squares of the fit vector at the optimum
    cost_nominal: float
    nfev: int
    ok: bool = True
    message: str = ""
    extra: dict = field(default_factory=dict)


class _Map:
    """Unit box <-> parameter values."""

    def __init__(self, specs: tuple[Param, ...]):
        self.specs = specs
        self.log = [p.log and p.lo > 0 for p in specs]

    def value(self, u: np.ndarray) -> dict:
        out = {}
        for p, lg, x in zip(self.specs, self.log, np.clip(u, 0.0, 1.0)):
            v = math.exp(math.log(p.lo) + x * (math.log(p.hi) - math.log(p.lo))) if lg \
                else p.lo + x * (p.hi - p.lo)
            out[p.name] = p.clip(v)
        return out

    def unit(self, values: dict) -> np.ndarray:
        u = []
        for p, lg in zip(self.specs, self.log):
            v = min(max(values[p.name], p.lo), p.hi)
            if p.hi == p.lo:
                u.append(0.0)
            elif lg:
                u.append((math.log(v) - math.log(p.lo)) / (math.log(p.hi) - math.log(p.lo)))
            else:
                u.append((v - p.lo) / (p.hi - p.lo))
        return np.array(u)

    def dvalue_du(self, u: np.ndarray) -> np.ndarray:
        d = []
        for p, lg, x in zip(self.specs, self.log, u):
            if lg:
                v = math.exp(math.log(p.lo) + x * (math.log(p.hi) - math.log(p.lo)))
                d.append(v * (math.log(p.hi) - math.log(p.lo)))
            else:
                d.append(p.hi - p.lo)
        return np.array(d)


class _Objective:
    """The fit's cost: residual matrices cached by parameter values; a point where the model
    cannot run costs as a very poor fit."""

    def __init__(self, specs, nominal: dict, residual: Callable[[dict], np.ndarray]):
        self.specs, self.residual = specs, residual
        self.cache: dict[tuple, np.ndarray | None] = {}
        self.nfev = 0
        E0 = self.mat_of(dict(nominal))
        if E0 is None:
            raise RuntimeError("the nominal model could not be evaluated")
        self.r0 = E0.mean(axis=0)
        self.bad = np.full_like(self.r0, 10.0 * (np.sqrt(np.mean(self.r0 ** 2)) + 1.0))
        self.cost0 = float(self.r0 @ self.r0)

    def mat_of(self, values: dict):
        key = tuple(values[p.name] for p in self.specs)
        if key not in self.cache:
            self.nfev += 1
            try:
                E = self.residual(values)
                if not np.all(np.isfinite(E)):
                    E = None
            except (FloatingPointError, ZeroDivisionError, ValueError, OverflowError):
                E = None   # the model cannot run there: treated as a very poor fit
            self.cache[key] = E
        return self.cache[key]

    def res_of(self, values: dict) -> np.ndarray:
        E = self.mat_of(values)
        return self.bad if E is None else E.mean(axis=0)

    def cost(self, values: dict) -> float:
        r = self.res_of(values)
        return float(r @ r)


def _grid_axes(specs, mp: _Map, nominal: dict, grid: int) -> list[list[float]]:
    """The coarse grid in unit coordinates (quantised parameters: their own grid)."""
    axes = []
    for i, p in enumerate(specs):
        if p.step > 0:
            nstep = int(round((p.hi - p.lo) / p.step))
            stride = max(1, nstep // 12)
            axes.append([mp.unit({**nominal, p.name: p.lo + k * p.step})[i]
                         for k in range(0, nstep + 1, stride)])
        else:
            g = grid if len(specs) == 1 else max(3, int(round(grid ** (2.0 / (len(specs) + 1)))))
            axes.append(list(np.linspace(0.0, 1.0, g)))
    return axes


def _refine_quantised(specs, mp: _Map, nominal: dict, obj: _Objective, quant, best_u, best_c):
    """Fine search of each quantised parameter around the best coarse point."""
    for i in quant:
        p = specs[i]
        v0 = mp.value(best_u)[p.name]
        nstep = int(round((p.hi - p.lo) / p.step))
        stride = max(1, nstep // 12)
        for k in range(-stride, stride + 1):
            u = best_u.copy()
            u[i] = mp.unit({**nominal, p.name: p.clip(v0 + k * p.step)})[i]
            c = obj.cost(mp.value(u))
            if c < best_c:
                best_u, best_c = u, c
    return best_u, best_c


def _refine_continuous(mp: _Map, obj: _Objective, cont, axes, best_u, best_c, max_nfev, tol):
    """One continuous parameter: bounded Brent search in the best grid point's bracket (only
    cost values: robust to the small non-smoothness of an adaptive integrator's output);
    several: least squares."""
    if len(cont) == 1:
        i = cont[0]
        step = 1.0 / max(len(axes[i]) - 1, 1)
        lo, hi = max(0.0, best_u[i] - step), min(1.0, best_u[i] + step)
        fixed = best_u.copy()

        def c1(x):
            u = fixed.copy()
            u[i] = x
            return obj.cost(mp.value(u))
        sol = minimize_scalar(c1, bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-5 if tol < 1e-9 else 2e-4, "maxiter": max_nfev})
        if sol.fun <= best_c:
            best_u[i], best_c = sol.x, float(sol.fun)
        return best_u, best_c, f"bounded Brent: {sol.message}"
    fixed = best_u.copy()

    def f(x):
        u = fixed.copy()
        u[cont] = x
        return obj.res_of(mp.value(u))
    try:
        sol = least_squares(f, best_u[cont], bounds=(0.0, 1.0), x_scale=1.0,
                            diff_step=1e-3, max_nfev=max_nfev, method="trf",
                            ftol=tol, xtol=tol, gtol=tol)
        c = float(sol.fun @ sol.fun)
        if c <= best_c:
            best_u[cont], best_c = sol.x, c
        return best_u, best_c, sol.message
    except (ValueError, np.linalg.LinAlgError) as exc:
        return best_u, best_c, f"least_squares failed: {exc}"


def fit(specs: tuple[Param, ...], nominal: dict, residual: Callable[[dict], np.ndarray],
        grid: int = 7, max_nfev: int = 40, tol: float = 1e-8) -> FitResult:
    """Minimise |mean_c E_c(values)|^2 over the parameter box; `residual(values)` returns the
    per-fit-cycle residual matrix E (N, n). Coarse grid, then the quantised parameters on their
    grid, then the continuous ones (module docstring)."""
    mp = _Map(specs)
    obj = _Objective(specs, nominal, residual)
    quant = [i for i, p in enumerate(specs) if p.step > 0]
    cont = [i for i, p in enumerate(specs) if p.step <= 0]
    axes = _grid_axes(specs, mp, nominal, grid)
    best_u, best_c = mp.unit(nominal), obj.cost0
    for u in itertools.product(*axes):
        c = obj.cost(mp.value(np.array(u)))
        if c < best_c:
            best_u, best_c = np.array(u), c
    best_u, best_c = _refine_quantised(specs, mp, nominal, obj, quant, best_u, best_c)
    message = "grid"
    if cont:
        best_u, best_c, message = _refine_continuous(mp, obj, cont, axes, best_u, best_c,
                                                     max_nfev, tol)
    values = mp.value(best_u)
    r = obj.res_of(values)
    sigma = _sigma(specs, mp, best_u, obj.mat_of, obj.res_of)
    return FitResult(values, sigma, float(r @ r), obj.cost0, obj.nfev, True, str(message))


def _jacobian(specs, mp, u, res_of, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The cycle-mean residual's Jacobian (n, k) at unit point u by central differences, in
    parameter units (a quantised parameter: one step either way; 2e-3 of the box else), and
    which columns are nonzero (a parameter that cannot move, or does not move the residual)."""
    k = len(specs)
    J = np.zeros((n, k))
    ok = np.zeros(k, bool)
    du = mp.dvalue_du(u)
    for i, p in enumerate(specs):
        h = (p.step / du[i]) if p.step > 0 else 2e-3
        up, dn = u.copy(), u.copy()
        up[i] = min(1.0, u[i] + h)
        dn[i] = max(0.0, u[i] - h)
        vp, vn = mp.value(up)[p.name], mp.value(dn)[p.name]
        if vp == vn:
            continue
        J[:, i] = (res_of(mp.value(up)) - res_of(mp.value(dn))) / (vp - vn)
        ok[i] = bool(np.any(J[:, i]))
    return J, ok


def jacobian(specs: tuple[Param, ...], values: dict,
             residual: Callable[[dict], np.ndarray]) -> np.ndarray:
    """The Jacobian (n, k) of the cycle-mean residual mean_c E_c at `values` (parameter units;
    zero columns where a parameter cannot move): a fitted set's local directions, which the
    selection's screening lets the set follow (sets.unit_screen)."""
    mp = _Map(specs)
    obj = _Objective(specs, values, residual)
    J, _ = _jacobian(specs, mp, mp.unit(values), obj.res_of, obj.r0.shape[0])
    return J


def _sigma(specs, mp, best_u, mat_of, res_of) -> dict:
    """Cycle-clustered sandwich standard errors at the optimum (module docstring)."""
    sigma = {p.name: None for p in specs}
    E = mat_of(mp.value(best_u))
    if E is None or E.shape[0] < 2:
        return sigma
    J, ok = _jacobian(specs, mp, best_u, res_of, E.shape[1])
    if not ok.any():
        return sigma
    # columns scaled to unit norm first: parameters of very different units (an orifice area
    # of 1e-7 m^2 beside an offset of 1e3 Pa) would otherwise leave B so ill-conditioned that
    # the pseudo-inverse drops the small directions
    scale = np.linalg.norm(J[:, ok], axis=0)
    Jk = J[:, ok] / scale
    N = E.shape[0]
    D = E - E.mean(axis=0)
    G = D @ Jk                                       # (N, k') rows g_c^T
    meat = G.T @ G / (N * (N - 1))
    try:
        Binv = np.linalg.pinv(Jk.T @ Jk)
    except np.linalg.LinAlgError:
        return sigma
    cov = Binv @ meat @ Binv
    d = np.sqrt(np.maximum(np.diag(cov), 0.0)) / scale
    for j, i in enumerate(np.flatnonzero(ok)):
        sigma[specs[i].name] = float(d[j])
    return sigma


def refine(specs: tuple[Param, ...], start: dict, residual: Callable[[dict], np.ndarray],
           max_nfev: int = 12, tol: float = 1e-8, quant_radius: int = 2,
           bracket: float = 0.08) -> FitResult:
    """A local joint refinement from `start` (an effect set refitted after a member is added or
    dropped: every parameter starts near its optimum, so no grid). Quantised parameters are
    searched within +-quant_radius steps, one at a time; then the continuous ones together:
    bounded Brent within +-bracket of the unit box for one, `least_squares` (trust-region
    reflective) for several. `cost_nominal` is the cost at `start`; sigma as for `fit`."""
    mp = _Map(specs)
    obj = _Objective(specs, start, residual)
    quant = [i for i, p in enumerate(specs) if p.step > 0]
    cont = [i for i, p in enumerate(specs) if p.step <= 0]
    best_u, best_c = mp.unit(start), obj.cost0
    for i in quant:
        p = specs[i]
        v0 = mp.value(best_u)[p.name]
        for k in range(-quant_radius, quant_radius + 1):
            if k == 0:
                continue
            u = best_u.copy()
            u[i] = mp.unit({**start, p.name: p.clip(v0 + k * p.step)})[i]
            c = obj.cost(mp.value(u))
            if c < best_c:
                best_u, best_c = u, c
    message = "start"
    if cont:
        if len(cont) == 1:
            i = cont[0]
            lo, hi = max(0.0, best_u[i] - bracket), min(1.0, best_u[i] + bracket)
            fixed = best_u.copy()

            def c1(x):
                u = fixed.copy()
                u[i] = x
                return obj.cost(mp.value(u))
            sol = minimize_scalar(c1, bounds=(lo, hi), method="bounded",
                                  options={"xatol": 1e-5 if tol < 1e-9 else 2e-4,
                                           "maxiter": max(max_nfev, 20)})
            if sol.fun <= best_c:
                best_u[i], best_c = sol.x, float(sol.fun)
            message = f"bounded Brent: {sol.message}"
        else:
            best_u, best_c, message = _refine_continuous(mp, obj, cont, None, best_u, best_c,
                                                         max_nfev, tol)
    values = mp.value(best_u)
    r = obj.res_of(values)
    sigma = _sigma(specs, mp, best_u, obj.mat_of, obj.res_of)
    return FitResult(values, sigma, float(r @ r), obj.cost0, obj.nfev, True, str(message))
