"""`hiflpc demo`: the seed's measured run (4 Hz, 14 cycles from 542 kPa) on the ROS graph.

Starts the plant (fast mode), the controller and the recorder as separate processes, records
the run to `out/demo_bag`, prints the per-cycle report as heard on `cycle_report`, then the
prototype's measured figures (seed ch. 6) next to the model's, checks the graph run against
the core run (`core.runner.run_open_loop`: same samples) and writes `out/demo.png`
(pressures and chamber volumes, from the bag). `--no-graph` runs the core only.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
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
    p.add_argument("--no-graph", action="store_true",
                   help="run the core only (no ROS nodes, no bag)")
    p.add_argument("--timeout", type=float, default=180.0,
                   help="give up on the graph run after this many seconds")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _remove_old_bag(path: Path) -> None:
    """out/demo_bag is the demo's own output: replace it, but never anything else."""
    if not path.exists():
        return
    entries = {p.name for p in path.iterdir()}
    if entries and not (entries <= {"metadata.yaml", f"{path.name}_0.mcap", f"{path.name}.mcap"}):
        raise RuntimeError(f"{path} exists and does not look like a demo bag; remove it")
    shutil.rmtree(path)


def graph_run(cfg, cycles: int, out: Path, timeout: float) -> tuple[list[dict], dict]:
    """plant + controller + recorder as processes; the cycles heard on cycle_report."""
    from ..core.channels import SAMPLE_DT_S
    from ..core.controller import CycleTiming
    from ..tools.launcher import Graph, Listener
    from ..core.plots import cycle_table

    end_s = cycles * CycleTiming.from_config(cfg).period * SAMPLE_DT_S
    bag = out / "demo_bag"
    _remove_old_bag(bag)
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 101 + 1))  # private to this demo
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    listener = Listener("demo_listener", coalesce_s=0.005)
    header = cycle_table([]).splitlines()[0]
    printed = []

    def show(c):
        if not printed:
            print("per-cycle report, as heard on cycle_report:")
            print(header)
        printed.append(c)
        print(cycle_table([c]).splitlines()[1], flush=True)
    listener.on_cycle = show
    t0 = time.monotonic()
    with Graph(out / "demo_logs", env=env) as g:
        rec = g.start("recorder", {"output": str(bag)})
        ctl = g.start("controller", {"wait_for_subscribers": 2})
        plant = g.start("plant", {"mode": "fast", "end_s": end_s, "wait_for_subscribers": 2})
        _say(f"demo: plant (fast), controller, recorder started (ROS_DOMAIN_ID "
             f"{env['ROS_DOMAIN_ID']}); recording {bag}")
        ok = listener.spin_until(lambda: plant.poll() is not None, timeout)
        listener.spin_for(0.2)
        # the plant exits once every subscriber has acknowledged its messages: Ctrl-C the
        # recorder, which writes what it has received and closes the bag
        if not ok or plant.poll() != 0 or rec.stop() != 0:
            listener.close()
            raise RuntimeError("the graph run failed:\n" + g.logs()[-4000:])
        status = dict(listener.status or {})
        heard = {"samples": listener.n_samples, "gaps": listener.gaps,
                 "repeats": listener.repeats, "wall_s": time.monotonic() - t0}
        ctl.stop()
    listener.close()
    plant_log = (out / "demo_logs" / "plant.log").read_text(errors="replace")
    line = next((ln for ln in plant_log.splitlines() if "run complete" in ln), "")
    heard["plant"] = line.split("]: ", 1)[-1]
    heard["status"] = status
    return printed, heard


def run(args) -> int:
    import numpy as np

    from ..core.config import load_config
    from ..core.model import SampleBlock
    from ..core.plots import cycle_table, plot_run, trace_rows
    from ..core.runner import run_open_loop
    from ..core.performance import mean_cycle

    cfg = load_config()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _say("demo: core run (also fills the compiled kernel's cache on a first run)")
    blocks = []
    res = run_open_loop(cfg, args.cycles, on_block=lambda b, _e: blocks.append(b))
    cycles, trace = res.cycles, None
    if args.no_graph:
        print(cycle_table(res.cycles, res.mean))
        trace = np.concatenate([trace_rows(b) for b in blocks])
    else:
        try:
            heard, info = graph_run(cfg, args.cycles, out, args.timeout)
        except RuntimeError as exc:
            print(f"hiflpc demo: {exc}", file=sys.stderr)
            return 1
        if heard:
            print(cycle_table([], mean_cycle(heard)).splitlines()[-1])
        from ..io.bag import bag_samples
        cols = bag_samples(out / "demo_bag")
        trace = np.column_stack([cols["t_s"], cols["p_comb_pa"], cols["p_comp_pa"],
                                 cols["p_res_pa"], cols["v_comb_m3"], cols["v_comp_m3"]])
        ref_trace = trace_rows(SampleBlock.concat(blocks))
        same = (trace.shape == ref_trace.shape and np.array_equal(trace, ref_trace)
                and heard == res.cycles)
        print(f"\ngraph run: {info['samples']} samples heard on pressures "
              f"({info['gaps']} gaps, {info['repeats']} repeats), {len(heard)} cycle reports; "
              f"bag {out / 'demo_bag'}: {cols['t_s'].size} samples")
        print(f"plant: {info['plant']}")
        print("same samples and cycle figures as the core run (hiflpc simulate): "
              + ("yes" if same else "NO"))
        if not heard:
            print("hiflpc demo: no cycle report heard", file=sys.stderr)
            return 1
        cycles = heard
    m = mean_cycle(cycles)
    f = cfg["controller.freq_hz"]
    print("\nmodel vs the prototype (seed ch. 6):")
    model = (f"{cycles[-1]['p_res_end_pa'] / 1e3:.1f} kPa", f"{m['fuel_kg']:.3e} kg",
             f"{100 * m['eff_adb']:.2f} % / {100 * m['eff_iso']:.2f} %",
             f"{m['e_adb_j'] * f:.1f} W / {m['e_iso_j'] * f:.1f} W",
             f"{m['peak_comb_pa'] / 1e6:.2f} MPa / {m['peak_comp_pa'] / 1e6:.2f} MPa")
    for (name, seed), mine in zip(SEED_FIGURES, model):
        print(f"  {name:<40} measured {seed:<24} model {mine}")
    plot_run(trace, cycles, str(out / "demo.png"))
    _say(f"\n{res.sim_s:.2f} s simulated; plot: {out / 'demo.png'}")
    return 0
