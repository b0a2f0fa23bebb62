"""Calibration of the default config against the prototype's measured run (seed ch. 6).

    python -m hiflpc_ros.tools.calibration            # the current config's figures vs the seed's
    python -m hiflpc_ros.tools.calibration --fit      # re-fit the tuned parameters (Nelder-Mead)

The run: 4 Hz open loop, 14 cycles from a 542 kPa reservoir. The targets are the seed's
measured figures; the objective weighs each by its accepted tolerance (issue 2's table). The
tuned parameters are the ones the seed itself tuned or left ambiguous (docs/calibration.md).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..core.config import load_config
from ..core.runner import run_open_loop

# seed figure: (value, tolerance used as the objective's scale)
TARGETS = {
    "p_res_end_kpa": (589.0, 4.0),
    "fuel_kg": (1.562e-6, 0.1e-6),
    "eff_adb_pct": (3.35, 0.25),
    "eff_iso_pct": (6.26, 0.4),
}
# (key, start, lower, upper)
TUNED = (
    ("combustion.c_hr", 0.874, 0.3, 1.0),
    ("diaphragm.stiffness_scale", 0.29, 0.05, 1.0),
    ("controller.fuel_dur_s", 0.0141, 0.005, 0.03),
    ("chambers.v_comb_min_m3", 8.76e-6, 5e-6, 1.5e-5),
    ("piston.friction_factor", 0.134, 0.02, 0.15),
    ("controller.air_start_s", 0.0176, 0.005, 0.03),
    ("check_valve.cd", 0.0535, 0.02, 0.5),
)


def figures(overrides: dict | None = None) -> dict:
    cfg = load_config(overrides=overrides or {})
    r = run_open_loop(cfg, 14)
    m = r.mean
    f = cfg["controller.freq_hz"]
    peaks = [c["peak_comp_pa"] for c in r.cycles]
    return {"p_res_end_kpa": r.cycles[-1]["p_res_end_pa"] / 1e3, "fuel_kg": m["fuel_kg"],
            "eff_adb_pct": 100 * m["eff_adb"], "eff_iso_pct": 100 * m["eff_iso"],
            "power_adb_w": m["e_adb_j"] * f, "power_iso_w": m["e_iso_j"] * f,
            "peak_comb_mpa": m["peak_comb_pa"] / 1e6, "peak_comp_mpa": m["peak_comp_pa"] / 1e6,
            "peak_comp_median_mpa": float(np.median(peaks)) / 1e6,
            "peak_comp_max_mpa": max(peaks) / 1e6}


def objective(fig: dict) -> float:
    r = sum(((fig[k] - v) / s) ** 2 for k, (v, s) in TARGETS.items())
    # peak pressures: inside the accepted bands, every cycle (no one-off spikes)
    r += max(0.0, (1.7 - fig["peak_comb_mpa"]) / 0.1) ** 2 + max(0.0, (fig["peak_comb_mpa"] - 2.1) / 0.1) ** 2
    r += max(0.0, (0.86 - fig["peak_comp_median_mpa"]) / 0.02) ** 2
    r += max(0.0, (fig["peak_comp_max_mpa"] - 1.45) / 0.05) ** 2
    return r


def fit(maxfev: int = 160) -> dict:
    from scipy.optimize import minimize
    keys = [t[0] for t in TUNED]
    x0 = np.array([t[1] for t in TUNED])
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", action="store_true", help="re-fit the tuned parameters")
    ap.add_argument("--maxfev", type=int, default=160)
    a = ap.parse_args(argv)
    if a.fit:
        print(json.dumps(fit(a.maxfev), indent=1))
        return 0
    fig = figures()
    print(json.dumps({"figures": fig, "objective": objective(fig)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
