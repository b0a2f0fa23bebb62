"""Bench of the design study and of the integrator (issue 9, section 3). Measures, asserts nothing.

    python -m hiflpc_ros.tools.bench_study            # the full bench (a few minutes)
    python -m hiflpc_ros.tools.bench_study --quick    # 5 points a preset, fewer solver settings

1. Study: the three presets (hiflpc study --preset fig6-14|15|16) with 1 and with 2 workers on
   a LocalCluster: wall time (cluster start-up included), compute time (first task to last
   result), points per second, the scaling 1 -> 2 workers, and whether the two runs gave
   bit-identical points.
2. Integrator: the hand-written Rosenbrock-W kernel (core/kernel.advance) against CVODE
   (SUNDIALS BDF through scikit-sundae, tools/cvode_ref.py) on the same right-hand side, the
   same commands and the same end stops: four prototype cycles at 4 Hz (every 10 kHz sample
   produced). Accuracy is the largest error of a cycle's reservoir gain (E_adb) against CVODE at
   rtol 1e-11, relative to the mean gain; each solver's fastest setting within 0.5 % and within
   0.1 % is compared.
Prints a table and writes out/bench_study.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

TARGETS = (5e-3, 1e-3)


def bench_presets(quick: bool, worker_counts=(1, 2)) -> dict:
    from ..core.config import load_config
    from ..study import preset_sweep, run_study
    base = load_config()
    out = {}
    for name in ("fig6-14", "fig6-15", "fig6-16"):
        sweep = preset_sweep(name, base, 5 if quick else None)
        runs = {}
        for w in worker_counts:
            r = run_study(base, [sweep], workers=w, progress=False, preset=name)
            n = len(r["points"]) + 1  # the prototype is a task too
            runs[w] = {"wall_s": r["wall_s"], "compute_wall_s": r["compute_wall_s"], "tasks": n,
                       "points_per_s": n / r["compute_wall_s"],
                       "points_per_s_with_startup": n / r["wall_s"],
                       "fully_pumped": sum(p["fully_pumped"] for p in r["points"]),
                       "_points": json.dumps(r["points"], sort_keys=True)}
            print(f"  {name}: {n} tasks, {w} worker(s): {r['wall_s']:.1f} s wall "
                  f"({r['compute_wall_s']:.1f} s computing), "
                  f"{runs[w]['points_per_s']:.2f} points/s", file=sys.stderr, flush=True)
        first, last = worker_counts[0], worker_counts[-1]
        same = len({runs[w].pop("_points") for w in worker_counts}) == 1
        out[name] = {"points": len(sweep.values), "runs": {str(w): runs[w] for w in worker_counts},
                     "scaling": runs[first]["compute_wall_s"] / runs[last]["compute_wall_s"],
                     "scaling_with_startup": runs[first]["wall_s"] / runs[last]["wall_s"],
                     "bit_identical": same}
    return out


def _gain_error(out: np.ndarray, ref: np.ndarray, tracker, period: int) -> float:
    from ..core.channels import O

    def gains(o):
        p = np.append(o[::period, O["p_res_pa"]], o[-1, O["p_res_pa"]])
        return np.array([tracker.e_adb(b) - tracker.e_adb(a) for a, b in zip(p[:-1], p[1:])])
    g, gr = gains(out), gains(ref)
    return float(np.max(np.abs(g - gr)) / np.mean(np.abs(gr)))


def bench_integrators(quick: bool, cycles: int = 4) -> dict:
    from ..core.config import load_config
    from ..core.controller import CycleTiming
    from ..core.performance import CycleTracker
    from .cvode_ref import run_cvode, run_kernel
    base = load_config()
    period = CycleTiming.from_config(base).period
    tracker = CycleTracker(base)
    ref, ref_wall, _ = run_cvode(base, cycles, 1e-11)
    rows = []
    kernel_grid = [(rt, hm) for hm in ((1e-3, 1e-4, 3e-5) if quick else (1e-3, 1e-4, 3e-5, 1e-5))
                   for rt in ((1e-4, 1e-9) if quick else (1e-4, 1e-6, 1e-9))]
    run_kernel(base, 1)  # compile / load the kernel before timing
    for rt, hm in kernel_grid:
        cfg = load_config(overrides={"numerics.rtol": rt, "numerics.h_max_s": hm})
        walls = []
        for _ in range(3):
            o, w, st = run_kernel(cfg, cycles)
            walls.append(w)
        rows.append({"solver": "kernel", "rtol": rt, "h_max_s": hm, "wall_s": min(walls),
                     "error": _gain_error(o, ref, tracker, period), "stats": st})
        print(f"  kernel rtol {rt:g} h_max {hm:g}: {1e3 * min(walls):.1f} ms, "
              f"error {rows[-1]['error']:.2e}", file=sys.stderr, flush=True)
    for rt in ((1e-4, 1e-6, 1e-8) if quick else (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)):
        o, w, st = run_cvode(base, cycles, rt)
        rows.append({"solver": "cvode", "rtol": rt, "h_max_s": base["numerics.h_max_s"],
                     "wall_s": w, "error": _gain_error(o, ref, tracker, period), "stats": st})
        print(f"  cvode rtol {rt:g}: {1e3 * w:.0f} ms, error {rows[-1]['error']:.2e}",
              file=sys.stderr, flush=True)
    best = {}
    for target in TARGETS:
        pick = {}
        for solver in ("kernel", "cvode"):
            ok = [r for r in rows if r["solver"] == solver and r["error"] <= target]
            pick[solver] = min(ok, key=lambda r: r["wall_s"]) if ok else None
        ratio = (pick["cvode"]["wall_s"] / pick["kernel"]["wall_s"]
                 if pick["kernel"] and pick["cvode"] else None)
        best[f"{target:g}"] = {"kernel": pick["kernel"], "cvode": pick["cvode"],
                               "cvode_over_kernel": ratio}
    return {"cycles": cycles, "sim_s": cycles * period * 1e-4, "reference": "cvode rtol 1e-11",
            "reference_wall_s": ref_wall, "rows": rows, "at_same_accuracy": best}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 points a preset, fewer settings")
    ap.add_argument("--no-study", action="store_true", help="the integrator comparison only")
    a = ap.parse_args(argv)
    from ..parallel import cores
    t0 = time.perf_counter()
    results = {"cores": cores(), "load_avg_start": os.getloadavg()}
    if not a.no_study:
        print("study presets (1 and 2 workers):", file=sys.stderr)
        results["study"] = bench_presets(a.quick)
    print("integrators (same right-hand side, same events):", file=sys.stderr)
    results["integrators"] = bench_integrators(a.quick)
    results["bench_wall_s"] = time.perf_counter() - t0
    results["load_avg_end"] = os.getloadavg()
    print(report(results))
    out = Path("out")
    out.mkdir(exist_ok=True)
    (out / "bench_study.json").write_text(json.dumps(results, indent=1))
    print("results: out/bench_study.json")
    return 0


def report(results: dict) -> str:
    lines = []
    if "study" in results:
        load = ""
        if "load_avg_start" in results:
            load = (f", load average {results['load_avg_start'][0]:.1f} at start, "
                    f"{results['load_avg_end'][0]:.1f} at end")
        lines.append(f"design study on {results['cores']} core(s){load}: wall s (computing s), "
                     f"points/s")
        lines.append(f"{'preset':9} {'points':>6}  {'1 worker':>17} {'2 workers':>17}  "
                     f"{'pts/s 1':>7} {'pts/s 2':>7}  scaling  identical")
        for name, s in results["study"].items():
            r1, r2 = s["runs"]["1"], s["runs"]["2"]
            lines.append(
                f"{name:9} {s['points']:6d}  {r1['wall_s']:7.1f} ({r1['compute_wall_s']:6.1f}) "
                f"{r2['wall_s']:7.1f} ({r2['compute_wall_s']:6.1f})  {r1['points_per_s']:7.2f} "
                f"{r2['points_per_s']:7.2f}  {s['scaling']:6.2f}x  {s['bit_identical']}")
    ig = results["integrators"]
    lines.append(f"integrators: {ig['cycles']} prototype cycles ({ig['sim_s']:.1f} s simulated, "
                 f"10 kHz samples); error = worst cycle gain vs {ig['reference']}")
    for r in ig["rows"]:
        lines.append(f"  {r['solver']:6} rtol {r['rtol']:7.0e} h_max {r['h_max_s']:7.0e}: "
                     f"{1e3 * r['wall_s']:9.1f} ms  error {r['error']:.2e}")
    for target, b in ig["at_same_accuracy"].items():
        k, c = b["kernel"], b["cvode"]
        desc = lambda r: (f"{1e3 * r['wall_s']:.1f} ms (rtol {r['rtol']:.0e}, h_max "  # noqa: E731
                          f"{r['h_max_s']:.0e})" if r else "not reached")
        verdict = (f"kernel faster by {b['cvode_over_kernel']:.0f}x" if b["cvode_over_kernel"]
                   else "no comparison")
        lines.append(f"  within {float(target) * 100:g} %: kernel {desc(k)}, cvode {desc(c)}: "
                     f"{verdict}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
