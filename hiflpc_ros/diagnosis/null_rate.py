"""How often the diagnosis sees a gap where there is none: its false-alarm rate on null runs.

A null run is the harness's (synth.py): the nominal model with the rig's sensor noise and a
2 % cycle-to-cycle variation of the combustion energy, 16 cycles, as the 10 kHz CSV or written
through one of the study's DAQ forms (`--form N`, harness.DAQ_FORMS). Its nominal
gap map has a significant cell (engine.significant: gap > SIGNIFICANT_Z x its noise floor and
> 0.2 % of the swing) only by chance; the fraction of null runs with one is the rate at which
`diagnose` leaves `none` on data that needs no effect (a significant cell sends it into the
selection). The validation study's null runs (`harness.py`, ten a study) cannot measure a rate of
a few in a thousand; this runs hundreds, on the task engine (a local Dask pool, or a cluster by
address; the result does not depend on the number of workers).

    python -m hiflpc_ros.diagnosis.null_rate --runs 400 --seed 11 --workers 2
    python -m hiflpc_ros.diagnosis.null_rate --runs 100 --seed 12 --form 5

Each null run's seed is `seed * 100000 + i`. Prints and (with --out) writes the rate, its 95 %
upper bound (Clopper-Pearson) and the quantiles of each run's largest cell z.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile

import numpy as np

from ..core.config import load_config
from . import synth
from .engine import cell_z, prepare, significant
from .gap import GAP_SENSORS
from .phases import PHASES


def null_alarm(task: dict) -> dict:
    """One run (`seed`, `cycles`; `form`: a DAQ_FORMS entry to write it through; `members`:
    effects to switch on, for checks): its largest cell z and its significant cells
    (engine.significant) against the nominal model."""
    from .harness import active_effects, load_form
    cfg = load_config()
    effects = active_effects(task.get("members", []), cfg)
    block = synth.simulate_run(int(task.get("cycles", 16)), effects, cfg, seed=int(task["seed"]))
    if task.get("form"):
        with tempfile.TemporaryDirectory() as d:
            run = load_form(block, task["form"], d, cfg)
    else:
        run = synth.as_run(block)
    ctx = prepare(run, cfg)
    g = ctx.gm.gap_map(ctx.nominal_cols)
    z = {(s, p): cell_z(g, s, p) for s in GAP_SENSORS for p in PHASES}
    cells = [[s, p, z[s, p]] for s, p in z if significant(g, s, p)]
    return {"seed": int(task["seed"]), "z_max": float(max(z.values())), "significant_cells": cells,
            "gap": g["gap"], "floor": g["floor"]}


def upper_bound(k: int, n: int, conf: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound of a rate seen k times in n."""
    from scipy.stats import beta
    return 1.0 if k >= n else float(beta.ppf(conf, k + 1, n - k))


def null_rate(runs: int, seed: int = 1, cycles: int = 16, workers: int | None = 2,
              scheduler: str | None = None, progress=None, form: int | None = None) -> dict:
    from ..parallel import run_tasks
    from .harness import DAQ_FORMS
    f = None if form is None else dict(DAQ_FORMS[form])
    tasks = [{"seed": seed * 100000 + i, "cycles": cycles, "form": f} for i in range(runs)]
    res = run_tasks(null_alarm, tasks, workers=workers, scheduler=scheduler, progress=progress)
    alarms = [{k: r[k] for k in ("seed", "z_max", "significant_cells")}
              for r in res if r["significant_cells"]]
    z = np.array([r["z_max"] for r in res])
    # each cell's mean over the runs, in % of the sensor's swing: where a form adds scatter
    cells = {s: {p: {"gap_pct": 100 * float(np.mean([r["gap"][s][p] for r in res])),
                     "floor_pct": 100 * float(np.mean([r["floor"][s][p] for r in res]))}
                 for p in PHASES} for s in GAP_SENSORS}
    return {"runs": runs, "cycles": cycles, "seed": seed,
            "form": "10 kHz Pa CSV" if f is None else f["name"], "alarms": len(alarms),
            "rate": len(alarms) / max(runs, 1), "rate_upper_95": upper_bound(len(alarms), runs),
            "z_max_quantiles": {q: float(np.percentile(z, q)) for q in (50, 90, 99)},
            "alarm_runs": alarms, "cells_mean": cells}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hiflpc_ros.diagnosis.null_rate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cycles", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="an existing Dask cluster (tcp://HOST:PORT)")
    ap.add_argument("--form", type=int, default=None,
                    help="write each run through harness.DAQ_FORMS[N] (default: the 10 kHz CSV)")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    a = ap.parse_args(argv)
    out = null_rate(a.runs, a.seed, a.cycles, a.workers, a.scheduler, form=a.form)
    print(f"{out['runs']} null runs of {out['cycles']} cycles, {out['form']} (seed {out['seed']}): "
          f"{out['alarms']} with a significant cell ({100 * out['rate']:.2f} %, 95 % upper bound "
          f"{100 * out['rate_upper_95']:.2f} %); largest cell z, median / 90 % / 99 %: "
          + " / ".join(f"{v:.2f}" for v in out["z_max_quantiles"].values()))
    print("mean over the runs, % of the swing (gap / noise floor):")
    for s_, row in out["cells_mean"].items():
        print(f"  {s_:12s}" + "  ".join(f"{p_} {c['gap_pct']:.2f} / {c['floor_pct']:.2f}"
                                        for p_, c in row.items()))
    for r in out["alarm_runs"]:
        print(f"  seed {r['seed']}: z {r['z_max']:.2f} in "
              + ", ".join(f"{s}/{p}" for s, p, _ in r["significant_cells"]))
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
