"""The gap between a recorded run and a model: normalised, per sensor and phase, on chosen cycles.

Normalisation (docs/diagnosis.md)
---------------------------------------------------
For sensor s, the residual r = measured - model is cut into cycles and aligned on the cycle
start (offset tau = 0 .. L-1, L the shortest cycle used). Over a set H of cycles (the held-out
ones, unless stated otherwise):

    m(tau)  = mean_c r_c(tau)                   the repeatable part of the residual
    v(tau)  = var_c r_c(tau)                    its cycle-to-cycle scatter (noise, cycle spread)

and for each phase P (the offsets the majority of the run's cycles label P):

    gap[s][P]   = sqrt(max(0, <m^2>_P - <v>_P / |H|)) / scale_s
    floor[s][P] = sqrt(<v>_P / |H|) / scale_s

<v>/|H| is the part of <m^2> that noise and cycle-to-cycle spread alone would leave, so `gap` is
an unbiased estimate of the systematic (repeatable) error, and `floor` is how large the random
part of the cycle-mean is. scale_s is the sensor's swing: the median over the run's complete
cycles of the within-cycle range (max - min) of the measured trace, smoothed over 1 ms.
The reservoir integrates everything before: its residual in each cycle is taken relative to
its mean over the cycle's first 5 ms (ANCHOR_SAMPLES; the reservoir is still then), so that the
random walk left by earlier cycles' scatter does not count as a model gap; what the reservoir
residual measures is each cycle's own gain, dip and decay.
`raw[s][P]` = RMS(measured - model) over all of P's samples of H / scale_s (noise included).
With two folds (fit on odd cycles, hold out even ones, and the reverse), each cell's squares
are averaged over the two folds' held-out sets. The total gap of a model is the root mean
square of the 12 cells (3 sensors x 4 phases), every cell weighted alike whatever its phase's
length, so a short phase (pumping) counts as much as a long one (return); it is taken from the
cells' unclipped squares (<m^2> - <v>/|H| can be negative in a cell where only noise is left),
so that a total made of noise-only cells is not biased upwards. The fits minimise the same mean
square on their fit cycles. (`GapModel.set_weights` can weigh the cells by their precision
instead; the diagnosis does not: a cell's cycle-to-cycle scatter includes the unmodelled
effect's own variation, e.g. the recess spike, and would hide the very cell it lives in.)
"""
from __future__ import annotations

import math

import numpy as np

from ..core.channels import PRESSURE_SENSORS, SAMPLE_DT_S, SENSOR_INDEX
from .phases import PHASES, Cycle, aligned_labels

GAP_SENSORS = PRESSURE_SENSORS   # the three chamber sensors the rig logged at 10 kHz
_SI = [SENSOR_INDEX[s] for s in GAP_SENSORS]
_RES = GAP_SENSORS.index("reservoir")
ANCHOR_SAMPLES = 50   # the reservoir residual is taken relative to its first 5 ms in each cycle
FLOOR_MIN = 1e-3      # floor added in quadrature in the cell weights (0.1 % of the swing)


def smooth(x: np.ndarray, w: int = 11) -> np.ndarray:
    """Centred moving average over w samples (edges: shorter windows)."""
    if w <= 1:
        return x
    k = np.ones(w) / w
    num = np.convolve(x, k, mode="same")
    den = np.convolve(np.ones_like(x), k, mode="same")
    return num / den


def sensor_scales(measured: np.ndarray, cycles: list[Cycle]) -> dict[str, float]:
    out = {}
    for s, i in zip(GAP_SENSORS, _SI):
        x = smooth(measured[:, i])
        swings = [float(x[c.start:c.end].max() - x[c.start:c.end].min()) for c in cycles]
        out[s] = max(float(np.median(swings)), 1.0)
    return out


class GapModel:
    """Measured data cut into aligned cycles; evaluates model traces against it.

    `folds` is a list of (fit cycles, held-out cycles) pairs. The diagnosis uses two folds,
    (odd, even) and (even, odd): each usable cycle is held out once, and never by a fold that
    fitted it. Phase labels are common to all sets (majority over every cycle used).
    """

    def __init__(self, measured: np.ndarray, cycles: list[Cycle], labels: np.ndarray,
                 folds: list[tuple[list[int], list[int]]], scales: dict | None = None):
        self.cycles = cycles
        by_index = {c.index: c for c in cycles}
        self.folds = [(list(f), list(h)) for f, h in folds]
        ids = sorted({i for f, h in self.folds for i in f + h})
        used = [by_index[i] for i in ids]
        self.used_cycles = ids
        self.length = L = min(c.length for c in used)
        self.scales = scales or sensor_scales(measured, used)
        self.scale_vec = np.array([self.scales[s] for s in GAP_SENSORS])
        self.lab = aligned_labels(used, labels, L)                          # (L,)
        self.masks = [self.lab == p for p in range(len(PHASES))]
        self.counts = np.array([m.sum() for m in self.masks])
        self.idx = {c.index: c.start + np.arange(L) for c in used}
        self._meas = measured[:, _SI]
        self._stack_memo: dict = {}    # cycle ids -> (their rows, flat; the data on them)
        self.set_weights(None)

    def set_weights(self, floor: dict | None) -> None:
        """Cell weights of the totals and of the fits: 1 / (floor^2 + FLOOR_MIN^2), normalised
        to a mean of 1 (all 1 without a floor map). A cell made uncertain by cycle-to-cycle
        scatter (the reservoir's steep rise while pumping) then does not swamp the total with
        its estimation noise; noise-free data weigh every cell alike."""
        w = np.ones((len(GAP_SENSORS), len(PHASES)))
        if floor is not None:
            for j, s in enumerate(GAP_SENSORS):
                for p, name in enumerate(PHASES):
                    w[j, p] = 1.0 / (floor[s][name] ** 2 + FLOOR_MIN ** 2)
        live = self.counts > 0
        w[:, ~live] = 0.0
        w /= w[:, live].mean()
        self.cell_weight = w
        cnt = np.maximum(self.counts, 1)
        n_cells = len(GAP_SENSORS) * int(live.sum())
        per = 1.0 / np.sqrt(cnt[self.lab] * max(n_cells, 1))                # (L,)
        # fit vector: its sum of squares is the weighted mean over cells of each cell's MS
        self.fit_weight = (per[:, None] * np.sqrt(w[:, self.lab].T)) / self.scale_vec[None, :]

    @property
    def fit_cycles(self) -> list[int]:
        return self.folds[0][0]

    @property
    def held_cycles(self) -> list[int]:
        return self.folds[0][1]

    # --- residual statistics ---------------------------------------------------------------
    def stack(self, model_cols: np.ndarray, cycle_ids: list[int]) -> np.ndarray:
        """Residuals (|H|, L, 3) of the cycles, aligned; reservoir anchored per cycle."""
        flat, meas = self._stacked(tuple(cycle_ids))
        R = meas - np.take(model_cols, flat, axis=0).reshape(meas.shape)
        R[:, :, _RES] -= R[:, :ANCHOR_SAMPLES, _RES].mean(axis=1, keepdims=True)
        return R

    def _stacked(self, cycle_ids: tuple) -> tuple[np.ndarray, np.ndarray]:
        """(the cycles' sample rows, flat; the measured data on them, (|H|, L, 3)), kept per
        set of cycles: the data are the same for every model trace a fit tries."""
        hit = self._stack_memo.get(cycle_ids)
        if hit is None:
            idx = np.array([self.idx[i] for i in cycle_ids])
            hit = self._stack_memo[cycle_ids] = (idx.ravel(), self._meas[idx])
        return hit

    def fit_matrix(self, model_cols: np.ndarray, fold: int = 0,
                   sensors: list[int] | None = None) -> np.ndarray:
        """Weighted residual of each fit cycle of a fold, (N_fit, n); its mean over cycles is
        the least-squares residual vector, whose sum of squares is the mean over cells of the
        cycle-mean residual's mean square."""
        E = self.stack(model_cols, self.folds[fold][0]) * self.fit_weight[None]
        if sensors is not None:
            E = E[:, :, sensors]
        return E.transpose(0, 2, 1).reshape(E.shape[0], -1)

    def fit_matrix_on(self, model_cols: np.ndarray, cycle_ids: list[int],
                      sensors: list[int] | None = None) -> np.ndarray:
        """fit_matrix on given cycles (the selection's screening fits on every used cycle)."""
        E = self.stack(model_cols, cycle_ids) * self.fit_weight[None]
        if sensors is not None:
            E = E[:, :, sensors]
        return E.transpose(0, 2, 1).reshape(E.shape[0], -1)

    def set_stats(self, model_cols: np.ndarray, cycle_ids: list[int]):
        """(cycle-mean residual m (L, 3), its random variance v/|H| (L, 3), raw MS (L, 3))."""
        R = self.stack(model_cols, cycle_ids)
        n = R.shape[0]
        v = R.var(axis=0, ddof=1) / n if n > 1 else np.zeros(R.shape[1:])
        return R.mean(axis=0), v, (R ** 2).mean(axis=0)

    def gap_map(self, cols_by_fold) -> dict:
        """The held-out gap map over the folds: {'gap', 'floor', 'raw', 'misfit',
        'estimation'}: {sensor: {phase: value}}, plus totals.

        `cols_by_fold`: one model trace array per fold (a fitted candidate differs by fold),
        or one array for all. For each cell, gap^2, floor^2 and raw^2 are the means over the
        folds of each fold's held-out values (module docstring).

        The held-out gap of a fitted model has two parts: what the model cannot represent
        (misfit, the same in both folds) and the error of parameters learnt from one fold's
        few fit cycles (estimation, which the other fold's held-out cycles see with the
        opposite sign: each fold's parameter error comes from the other fold's held-out
        noise). With m_f the held-out cycle-mean residual of fold f and, to first order,
        gap^2 = mis^2 + est^2 and <m_1 m_2> = mis^2 - 2 est^2:

            misfit^2     = (2 gap^2 + <m_1 m_2>) / 3,   estimation^2 = (gap^2 - <m_1 m_2>) / 3

        (each clipped at zero). For the nominal model, which learns nothing, both estimate the
        same systematic gap.
        """
        if isinstance(cols_by_fold, np.ndarray):
            cols_by_fold = [cols_by_fold] * len(self.folds)
        stats = [self.set_stats(c, h) for c, (_, h) in zip(cols_by_fold, self.folds)]
        keys = ("gap", "floor", "raw", "misfit", "estimation")
        sq = {k: {} for k in keys}          # signed mean squares, normalised
        for j, s in enumerate(GAP_SENSORS):
            sc2 = self.scale_vec[j] ** 2
            for k in keys:
                sq[k][s] = {}
            for p, mask in enumerate(self.masks):
                name = PHASES[p]
                if not mask.any():
                    for k in keys:
                        sq[k][s][name] = 0.0
                    continue
                g2 = f2 = r2 = 0.0
                for m, v, ms in stats:
                    g2 += float(np.mean(m[mask, j] ** 2) - np.mean(v[mask, j]))
                    f2 += float(np.mean(v[mask, j]))
                    r2 += float(np.mean(ms[mask, j]))
                n = len(stats)
                g2, f2, r2 = g2 / n, f2 / n, r2 / n
                cross = float(np.mean(stats[0][0][mask, j] * stats[1][0][mask, j])) if n >= 2 else g2
                sq["gap"][s][name] = g2 / sc2
                sq["floor"][s][name] = f2 / sc2
                sq["raw"][s][name] = r2 / sc2
                sq["misfit"][s][name] = (2.0 * g2 + cross) / 3.0 / sc2
                sq["estimation"][s][name] = (g2 - cross) / 3.0 / sc2
        out = {k: {s: {p: math.sqrt(max(v, 0.0)) for p, v in row.items()} for s, row in sq[k].items()}
               for k in keys}
        # totals from the signed cell values: clipping each cell first would bias a total
        # made of noise-only cells upwards
        out["signed_ms"] = {}     # the totals' signed mean squares (ranking ties below noise)
        w = self.cell_weight
        for k in ("gap", "floor", "misfit", "estimation"):
            a = np.array([[sq[k][s][p] for p in PHASES] for s in GAP_SENSORS])
            ms = float((w * a).sum() / w.sum())
            out["signed_ms"][k] = ms
            out["total" if k == "gap" else f"total_{k}"] = math.sqrt(max(ms, 0.0))
        a = np.array([[sq["gap"][s][p] for p in PHASES] for s in GAP_SENSORS])
        live = self.counts > 0
        out["total_unweighted"] = math.sqrt(max(float(a[:, live].mean()), 0.0))
        return out


def total(cells: dict) -> float:
    vals = [v for row in cells.values() for v in row.values()]
    return math.sqrt(sum(v * v for v in vals) / len(vals)) if vals else 0.0


def argmax_cell(cells: dict, weights: dict | None = None) -> tuple[str, str, float]:
    best = (None, None, -1.0)
    for s, row in cells.items():
        for p, v in row.items():
            if v > best[2]:
                best = (s, p, v)
    return best


# --- per-cycle figures, computed the same way on measured and modelled traces ---------------

def cycle_figures(cols: np.ndarray, cycles: list[Cycle], crack_pa: float) -> list[dict]:
    """Engine-practice figures of each cycle from three sensor columns (comb, comp, res):
    peak pressures and their timing after the spark, the pump valve opening time (compression
    above reservoir by the valve's cracking pressure) and the reservoir gain over the cycle."""
    comb, comp, res = (smooth(cols[:, j], 5) for j in range(3))
    out = []
    for c in cycles:
        a, s, b = c.start, c.spark, c.end
        if s >= b:
            continue
        pc = s + int(np.argmax(comb[s:b]))
        pp = s + int(np.argmax(comp[s:b]))
        over = np.flatnonzero(comp[s:pp + 1] - res[s:pp + 1] > crack_pa)
        k = min(50, max(1, (b - a) // 20))
        out.append({
            "cycle": c.index,
            "peak_comb_pa": float(comb[pc]), "t_peak_comb_ms": (pc - s) * SAMPLE_DT_S * 1e3,
            "peak_comp_pa": float(comp[pp]), "t_peak_comp_ms": (pp - s) * SAMPLE_DT_S * 1e3,
            "pump_open_ms": float((over[0]) * SAMPLE_DT_S * 1e3) if over.size else None,
            "res_gain_pa": float(np.mean(res[b - k:b]) - np.mean(res[a:a + k])),
        })
    return out


FIGURES = ("peak_comb_pa", "t_peak_comb_ms", "peak_comp_pa", "t_peak_comp_ms", "pump_open_ms",
           "res_gain_pa")


def compare_figures(measured: list[dict], models: dict[str, list[dict]], cycles_used) -> dict:
    """Mean of each figure over `cycles_used` for the data, and each model's mean error."""
    use = set(cycles_used)
    meas = {f["cycle"]: f for f in measured if f["cycle"] in use}
    out = {}
    for name in FIGURES:
        row = {}
        mv = [meas[c][name] for c in meas if meas[c][name] is not None]
        row["measured"] = float(np.mean(mv)) if mv else None
        for label, figs in models.items():
            errs = [f[name] - meas[f["cycle"]][name] for f in figs
                    if f["cycle"] in meas and f[name] is not None and meas[f["cycle"]][name] is not None]
            row[f"{label}_error"] = float(np.mean(errs)) if errs else None
        out[name] = row
    return out
