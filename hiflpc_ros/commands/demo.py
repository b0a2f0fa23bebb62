"""`hiflpc demo`: the seed's measured run (4 Hz, 14 cycles from 542 kPa) with its report.

Runs the model on the default config, prints the per-cycle report next to the prototype's
measured figures (seed ch. 6) and writes `out/demo.png` (pressures and chamber volumes).
"""
from __future__ import annotations

import sys
from pathlib import Path

SEED_FIGURES = (
    ("reservoir after 14 cycles", "589 kPa"),
    ("propane per cycle", "1.562e-6 kg"),
    ("mean efficiency adiabatic / isothermal", "3.35 % / 6.26 %"),
    ("mean power adiabatic / isothermal", "9.6 W / 17.9 W"),
    ("peak combustion / compression", "about 2 MPa / 1-1.4 MPa"),
)


def add_arguments(p) -> None:
    p.add_argument("--cycles", type=int, default=14)
    p.add_argument("--out-dir", default="out")


def run(args) -> int:
    from ..core.config import load_config
    import numpy as np

    from ..core.plots import cycle_table, plot_run, trace_rows
    from ..core.runner import run_open_loop

    cfg = load_config()
    trace = []
    res = run_open_loop(cfg, args.cycles, on_block=lambda b, _e: trace.append(trace_rows(b)))
    print(cycle_table(res.cycles, res.mean))
    m = res.mean
    f = cfg["controller.freq_hz"]
    print("\nmodel vs the prototype (seed ch. 6):")
    model = (f"{res.cycles[-1]['p_res_end_pa'] / 1e3:.1f} kPa", f"{m['fuel_kg']:.3e} kg",
             f"{100 * m['eff_adb']:.2f} % / {100 * m['eff_iso']:.2f} %",
             f"{m['e_adb_j'] * f:.1f} W / {m['e_iso_j'] * f:.1f} W",
             f"{m['peak_comb_pa'] / 1e6:.2f} MPa / {m['peak_comp_pa'] / 1e6:.2f} MPa")
    for (name, seed), mine in zip(SEED_FIGURES, model):
        print(f"  {name:<40} measured {seed:<24} model {mine}")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_run(np.concatenate(trace), res.cycles, str(out / "demo.png"))
    print(f"\n{res.sim_s:.2f} s simulated in {res.wall_s:.2f} s; plot: {out / 'demo.png'}",
          file=sys.stderr)
    return 0
