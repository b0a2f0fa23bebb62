"""Calibration of the default config against the prototype's measured run (seed ch. 6.4),
figure by figure over the cycles the seed itself measured them on.

    python -m hiflpc_ros.tools.calibration            # the like-for-like table (seed, model, target)
    python -m hiflpc_ros.tools.calibration --json     # the same as JSON
    python -m hiflpc_ros.tools.calibration --fit      # re-fit the tuned parameters (Nelder-Mead)

The run: 4 Hz open loop, 14 cycles from a 542 kPa reservoir (Fig 6-10). The seed's figures
come from three spans of it, and the model is compared over the same ones:
- ten cycles, 0 to 2.5 s, buffer valve shut throughout: efficiencies 3.35 / 6.26 % and mean
  powers 9.6 / 17.9 W (ratio of sums: total reservoir gain / total propane energy; power =
  total gain / 2.5 s);
- one cycle (Figs 6-11, 6-12): 558.63 -> 562.08 kPa, 2.5 / 4.8 J, 1.562e-6 kg, 3.45 / 6.63 %;
  the model's cycle is the one that starts nearest 558.63 kPa;
- the whole run: 542 -> 589 kPa after 14 cycles.
Targets (issue 8): every figure within 10 % of the seed, efficiencies within 0.3 points, the
reservoir after 14 cycles within 5 kPa of 589 kPa, no refill of the buffer in cycles 0-9. The
tuned parameters are the ones the seed itself tuned or left ambiguous (docs/calibration.md).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..core.config import load_config
from ..core.runner import run_open_loop

FREQ_HZ = 4.0
ONE_CYCLE_START_PA = 558.63e3
# name: (seed value, span, target half-width, kind) - kind "rel": fraction of the seed value,
# "abs": in the figure's unit
LIKE_FOR_LIKE = {
    "eff_adb_10_pct": (3.35, "cycles 0-9", 0.3, "abs"),
    "eff_iso_10_pct": (6.26, "cycles 0-9", 0.3, "abs"),
    "power_adb_10_w": (9.6, "cycles 0-9", 0.10, "rel"),
    "power_iso_10_w": (17.9, "cycles 0-9", 0.10, "rel"),
    "one_gain_kpa": (562.08 - 558.63, "the cycle starting nearest 558.63 kPa", 0.10, "rel"),
    "one_e_adb_j": (2.5, "the cycle starting nearest 558.63 kPa", 0.10, "rel"),
    "one_e_iso_j": (4.8, "the cycle starting nearest 558.63 kPa", 0.10, "rel"),
    "one_fuel_kg": (1.562e-6, "the cycle starting nearest 558.63 kPa", 0.10, "rel"),
    "one_eff_adb_pct": (3.45, "the cycle starting nearest 558.63 kPa", 0.3, "abs"),
    "one_eff_iso_pct": (6.63, "the cycle starting nearest 558.63 kPa", 0.3, "abs"),
    "p_res_14_kpa": (589.0, "after cycle 13 (3.5 s)", 5.0, "abs"),
}
# the objective weighs each figure by half its target band
WEIGHT = 0.5
# (key, start, lower, upper)
TUNED = (
    ("combustion.c_hr", 0.874, 0.3, 1.2),
    ("diaphragm.stiffness_scale", 0.29, 0.05, 1.0),
    ("controller.fuel_dur_s", 0.0141, 0.005, 0.03),
    ("chambers.v_comb_min_m3", 8.76e-6, 5e-6, 1.5e-5),
    ("piston.friction_factor", 0.134, 0.02, 0.15),
    ("controller.air_start_s", 0.0176, 0.005, 0.03),
    ("check_valve.cd", 0.0535, 0.02, 0.5),
)


def band(name: str) -> tuple[float, float]:
    """The target interval of a like-for-like figure."""
    seed, _, w, kind = LIKE_FOR_LIKE[name]
    half = w * abs(seed) if kind == "rel" else w
    return seed - half, seed + half


def like_for_like(cycles: list[dict], freq_hz: float = FREQ_HZ) -> dict:
    """The model's figures over the seed's spans, from a run's per-cycle figures."""
    ten = cycles[:10]
    e_adb = sum(c["e_adb_j"] for c in ten)
    e_iso = sum(c["e_iso_j"] for c in ten)
    e_fuel = sum(c["e_fuel_j"] for c in ten)
    span_s = len(ten) / freq_hz
    one = min(cycles, key=lambda c: abs(c["p_res_start_pa"] - ONE_CYCLE_START_PA))
    refill = [c["index"] for c in ten if c["fuel_method"] != "eq13"]
    return {
        "eff_adb_10_pct": 100 * e_adb / e_fuel, "eff_iso_10_pct": 100 * e_iso / e_fuel,
        "power_adb_10_w": e_adb / span_s, "power_iso_10_w": e_iso / span_s,
        "one_gain_kpa": (one["p_res_end_pa"] - one["p_res_start_pa"]) / 1e3,
        "one_e_adb_j": one["e_adb_j"], "one_e_iso_j": one["e_iso_j"],
        "one_fuel_kg": one["fuel_kg"], "one_eff_adb_pct": 100 * one["eff_adb"],
        "one_eff_iso_pct": 100 * one["eff_iso"],
        "p_res_14_kpa": cycles[13]["p_res_end_pa"] / 1e3 if len(cycles) > 13 else float("nan"),
        "one_cycle_index": one["index"], "one_p_res_start_kpa": one["p_res_start_pa"] / 1e3,
        "refilled_cycles_0_9": refill,
    }


def figures(overrides: dict | None = None) -> dict:
    """The like-for-like figures of the 14-cycle run, plus the peak pressures."""
    cfg = load_config(overrides=overrides or {})
    r = run_open_loop(cfg, 14)
    fig = like_for_like(r.cycles, cfg["controller.freq_hz"])
    peaks = [c["peak_comp_pa"] for c in r.cycles]
    fig.update({
        "peak_comb_mpa": float(np.mean([c["peak_comb_pa"] for c in r.cycles])) / 1e6,
        "peak_comp_median_mpa": float(np.median(peaks)) / 1e6,
        "peak_comp_max_mpa": max(peaks) / 1e6,
        "gain_per_cycle_kpa": [(c["p_res_end_pa"] - c["p_res_start_pa"]) / 1e3
                               for c in r.cycles],
    })
    return fig


def objective(fig: dict) -> float:
    r = 0.0
    for k in LIKE_FOR_LIKE:
        lo, hi = band(k)
        r += ((fig[k] - 0.5 * (lo + hi)) / (WEIGHT * 0.5 * (hi - lo))) ** 2
    r += 100.0 * len(fig["refilled_cycles_0_9"])
    # peak pressures: inside the accepted bands, every cycle (no one-off spikes)
    r += max(0.0, (1.7 - fig["peak_comb_mpa"]) / 0.1) ** 2 + max(0.0, (fig["peak_comb_mpa"] - 2.1) / 0.1) ** 2
    r += max(0.0, (0.86 - fig["peak_comp_median_mpa"]) / 0.02) ** 2
    r += max(0.0, (fig["peak_comp_max_mpa"] - 1.45) / 0.05) ** 2
    return r


def fit(maxfev: int = 200) -> dict:
    from scipy.optimize import minimize
    keys = [t[0] for t in TUNED]
    cfg = load_config()
    x0 = np.array([cfg[k] for k in keys])
    lo, hi = np.array([t[2] for t in TUNED]), np.array([t[3] for t in TUNED])

    def f(x):
        x = np.clip(x, lo, hi)
        ov = dict(zip(keys, x))
        ov["chambers.v_comb_init_m3"] = ov["chambers.v_comb_min_m3"]  # starts at rest on its stop
        try:
            fig = figures(ov)
        except Exception:  # noqa: BLE001 - an infeasible corner of the box
            return 1e6
        val = objective(fig)
        print(f"{val:10.4f} " + " ".join(f"{k.split('.')[-1]}={v:.5g}" for k, v in zip(keys, x)),
              file=sys.stderr, flush=True)
        return val

    simplex = [x0] + [x0 * np.where(np.arange(len(x0)) == i, 1.08, 1.0) for i in range(len(x0))]
    res = minimize(f, x0, method="Nelder-Mead",
                   options={"maxfev": maxfev, "initial_simplex": simplex, "xatol": 1e-5, "fatol": 1e-3})
    best = dict(zip(keys, np.clip(res.x, lo, hi).tolist()))
    best["chambers.v_comb_init_m3"] = best["chambers.v_comb_min_m3"]
    return {"params": best, "objective": float(res.fun), "figures": figures(best)}


def table(fig: dict) -> str:
    """The like-for-like table: seed, model, span, target, within target."""
    rows = [f"{'figure':17s} {'seed':>10s} {'model':>10s}  {'target':>21s}  ok  span"]
    for k, (seed, span, _, _) in LIKE_FOR_LIKE.items():
        lo, hi = band(k)
        v = fig[k]
        fmt = "{:.4g}" if abs(seed) < 1e-3 else "{:.3f}"
        rows.append(f"{k:17s} {fmt.format(seed):>10s} {fmt.format(v):>10s}  "
                    f"{fmt.format(lo) + ' - ' + fmt.format(hi):>21s}  "
                    f"{'yes' if lo <= v <= hi else 'NO ':3s} {span}")
    rows.append(f"one cycle = cycle {fig['one_cycle_index']} (starts at "
                f"{fig['one_p_res_start_kpa']:.2f} kPa); buffer refilled in cycles 0-9: "
                f"{fig['refilled_cycles_0_9'] or 'none'}")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", action="store_true", help="re-fit the tuned parameters")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--maxfev", type=int, default=200)
    a = ap.parse_args(argv)
    if a.fit:
        print(json.dumps(fit(a.maxfev), indent=1))
        return 0
    fig = figures()
    if a.json:
        print(json.dumps({"figures": fig, "objective": objective(fig)}, indent=1))
    else:
        print(table(fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
