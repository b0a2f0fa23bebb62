"""`hiflpc simulate`: an open-loop run of plant + RTW controller without a ROS graph.

Outputs are written only after the run succeeds (to a temporary name, then renamed), so a bad
parameter or an interrupted run never leaves a half-written file behind. Every output's
directory is checked before anything is written (exit 2); a write that fails during the run
(disk full, file size limit) exits 1 naming the path and the space the output needs, with
nothing left behind (no CSV, no bag, no hidden temporary directory). Outputs get the
permissions the umask gives (0666 & ~umask).
"""
from __future__ import annotations

import json
import os
import sys
from contextlib import ExitStack

import numpy as np

from ..core.config import ConfigError, load_config, parse_set_args
from ..io.files import (AtomicFile, OutputError, check_output_path, csv_rows,
                        describe_write_error, write_csv_header, write_csv_rows)


def add_arguments(p) -> None:
    p.add_argument("--cycles", type=int, required=True, help="number of cycles to fire")
    p.add_argument("--p-res0", type=float, default=None, metavar="PA",
                   help="initial reservoir pressure [Pa] (default: initial.p_res_pa)")
    p.add_argument("--config", default=None, metavar="YAML", help="parameter overrides file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one parameter by its dotted key (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--out", default=None, metavar="FILE.csv", help="every 10 kHz sample as CSV")
    p.add_argument("--summary", default=None, metavar="FILE.json", help="per-cycle figures")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="pressure/volume plot")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--bag", default=None, metavar="DIR",
                   help="also write the run as a rosbag2 bag (MCAP) of the ROS graph's topics "
                        "(hiflpc_ros.io.bag; no ROS needed)")
    p.add_argument("--effect", action="append", default=[], metavar="ID[:SENSOR]=PARAMS",
                   help="switch on a candidate effect of the gap diagnosis for a what-if run, "
                        "e.g. sensor_gain:compression=gain=1.05,offset_pa=2000 or "
                        "reservoir_leak=area_m2=2e-7 (repeatable; hiflpc_ros.diagnosis.effects)")


def config_from_args(args):
    """The validated Config of a command line, or raise ConfigError."""
    overrides = parse_set_args(args.set)
    cfg = load_config(args.config, overrides)
    if args.p_res0 is not None:
        cfg = cfg.with_values({"initial.p_res_pa": args.p_res0})
    return cfg


def progress_printer(label: str, quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None

    def show(done, total):
        frac = done / total
        bar = "#" * int(30 * frac)
        print(f"\r{label} [{bar:<30}] {100 * frac:5.1f} %", end="" if done < total else "\n",
              file=sys.stderr, flush=True)
    return show


def check_outputs(args) -> None:
    """Every output can be written (its directory exists and is writable, a bag's directory
    does not exist yet): OutputError before anything is written."""
    if args.bag and os.path.exists(args.bag):
        raise OutputError(f"--bag {args.bag}: exists already (a bag is never overwritten)")
    for opt, path in (("--out", args.out), ("--summary", args.summary), ("--plot", args.plot),
                      ("--bag", args.bag)):
        if path:
            check_output_path(path, opt)
    if args.plot:
        from ..core.plots import PLOT_FORMATS
        ext = os.path.splitext(args.plot)[1].lower().lstrip(".")
        if ext not in PLOT_FORMATS:
            raise OutputError(f"--plot {args.plot}: '.{ext}' is not an image format "
                              f"(use one of {', '.join('.' + f for f in PLOT_FORMATS)})")


def _free(path) -> int | None:
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
        return st.f_bavail * st.f_frsize
    except OSError:
        return None


def _commit_all(outputs) -> None:
    """Commit each (path, commit) in turn; if one fails (OutputError), remove those already
    committed: all outputs or none."""
    import shutil
    from ..io.bag import BagError
    written = []
    try:
        for path, commit in outputs:
            try:
                commit()
            except OSError as exc:
                raise OutputError(describe_write_error(exc, path, None, _free(path))) from None
            except BagError as exc:              # BagWriteError at the bag's close
                raise OutputError(str(exc)) from None
            written.append(path)
    except OutputError:
        for path in written:
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.exists(path):
                os.unlink(path)
        raise


def run(args) -> int:
    try:
        return _run(args)
    except OutputError as exc:
        print(f"hiflpc simulate: {exc}", file=sys.stderr)
        return 1


def _run(args) -> int:
    from ..core.plots import trace_rows
    from ..core.runner import run_open_loop
    try:
        if args.cycles <= 0:
            raise ConfigError("--cycles must be a positive number")
        if args.seed < 0 or args.seed >= 2 ** 63:
            raise ConfigError(f"--seed {args.seed}: must be an integer in [0, 2**63)")
        cfg = config_from_args(args)
        effects = []
        if args.effect:  # diagnosis candidate effects: plant ones are config values
            from ..diagnosis.effects import parse_effect_arg
            effects = [parse_effect_arg(e, cfg) for e in args.effect]
            for e in effects:
                cfg = cfg.with_values(e.overrides(cfg))
        from ..core.controller import CycleTiming
        period = CycleTiming.from_config(cfg).period  # refuse an impossible timing first
        check_outputs(args)
    except (ConfigError, OutputError) as exc:
        print(f"hiflpc simulate: {exc}", file=sys.stderr)
        return 2
    total = args.cycles * period            # samples the run will produce
    done = {"k": 0}
    keep_plot = args.plot is not None
    trace: list[np.ndarray] = []
    with ExitStack() as stack:
        csv = None
        if args.out:
            csv = AtomicFile(args.out)
            stack.callback(csv.abort)
            write_csv_header(csv.fh)
        sim = bag_rec = bag = None
        if args.bag:  # the graph's messages for every period (hiflpc_ros.bag)
            from ..io.bag import AtomicBag, BagError
            from ..lockstep.bagsink import RunBagRecorder
            from ..core.model import Simulator
            sim = Simulator(cfg, seed=args.seed)
            try:
                bag = AtomicBag(args.bag)
            except BagError as exc:
                raise OutputError(str(exc)) from None
            stack.callback(bag.abort)
            bag_rec = RunBagRecorder(bag, cfg, sim, total)
        if any(e.effect.kind == "sensor" for e in effects):  # SensorBank transforms
            if sim is None:
                from ..core.model import Simulator
                sim = Simulator(cfg, seed=args.seed)
            for e in effects:
                e.install(sim)

        def need(written: int) -> int | None:
            return int(written / done["k"] * total) if done["k"] and written else None

        def on_block(block, _events):
            if bag_rec is not None:
                from ..io.bag import BagWriteError
                try:
                    bag_rec(block, _events)
                except BagWriteError as exc:
                    w = bag._store.good_end + bag._store.pending_bytes()
                    raise OutputError(describe_write_error(
                        exc.oserror or OSError(str(exc)), args.bag, need(w), _free(args.bag))
                        + "; nothing written") from None
            if csv is not None:
                try:
                    write_csv_rows(csv.fh, csv_rows(block))
                except OSError as exc:
                    raise OutputError(describe_write_error(
                        exc, args.out, need(csv.bytes_hint()), _free(args.out))
                        + "; nothing written") from None
            if keep_plot:
                trace.append(trace_rows(block))
            done["k"] = block.k0 + block.n

        result = run_open_loop(cfg, args.cycles, seed=args.seed, on_block=on_block, sim=sim,
                               progress=progress_printer("simulate", args.quiet))
        outputs = []
        if csv is not None:
            outputs.append((args.out, csv.commit))
        if bag is not None:
            outputs.append((args.bag, bag.close))
        if args.summary:
            def write_summary():
                js = AtomicFile(args.summary)
                stack.callback(js.abort)
                json.dump(result.summary(), js.fh, indent=1)
                js.commit()
            outputs.append((args.summary, write_summary))
        if keep_plot:
            def write_plot():
                from ..core.plots import plot_run
                plot_run(np.concatenate(trace), result.cycles, args.plot)
            outputs.append((args.plot, write_plot))
        _commit_all(outputs)
    m = result.mean
    print(f"{len(result.cycles)} cycles, {result.sim_s:.2f} s simulated in {result.wall_s:.2f} s "
          f"({result.sim_s / max(result.wall_s, 1e-9):.1f}x real time); reservoir "
          f"{result.cycles[0]['p_res_start_pa'] / 1e3:.1f} -> {result.cycles[-1]['p_res_end_pa'] / 1e3:.1f} kPa; "
          f"mean propane {m['fuel_kg']:.3e} kg, efficiency {100 * m['eff_adb']:.2f} % adiabatic / "
          f"{100 * m['eff_iso']:.2f} % isothermal")
    return 0
