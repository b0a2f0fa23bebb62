"""`hiflpc diagnose DATA`: where the model misses a recorded run, which candidate effect
explains it, and how far the gap shrinks once it is added (hiflpc_ros.diagnosis).

DATA is a rosbag2 bag of the graph (a directory) or the rig DAQ's CSV in the `hiflpc simulate
--out` format. Outputs are written only after the diagnosis succeeds; bad input (a missing or
malformed file, an unknown parameter, effect or plugin, fewer than 4 cycles, a bag that was
never closed or holds two runs, an output whose directory does not exist) exits with status 2
and writes nothing; every output is checked before the diagnosis runs, and written only if all
can be (a failed write exits 1 and leaves none of them).
"""
from __future__ import annotations

import json
import os
import sys


def add_arguments(p) -> None:
    p.add_argument("data", metavar="DATA", help="recorded run: a rosbag2 bag directory or a CSV")
    p.add_argument("--config", default=None, metavar="YAML", help="the model's parameter overrides")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one model parameter by its dotted key (repeatable)")
    p.add_argument("--json", required=True, metavar="OUT.json", help="the diagnosis (JSON contract)")
    p.add_argument("--report", default=None, metavar="OUT.html", help="HTML report with plots")
    p.add_argument("--effects", default=None, metavar="ID,ID,...",
                   help="candidate effects to try (default: the whole library)")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                   help="import a module (dotted name or .py path) that registers effects "
                        "(repeatable; see hiflpc_ros.diagnosis.effects)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for the plant candidates (default: 2 on a 2-core machine)")
    p.add_argument("--fit-effort", type=int, default=1, metavar="N",
                   help="every fit with N times its evaluation budget and tolerances of 1e-12: "
                        "a check that the verdict's figures are converged (they should not move; "
                        "about 1-2x the time at N=4)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--map", default=None, metavar="MAP.yaml",
                   help="read DATA as a rig's DAQ wrote it: column or topic names, units, gauge "
                        "readings, time column or sample rate, command channels (any subset, "
                        "or none); see hiflpc_ros.diagnosis.daq")
    p.add_argument("--emit-config", default=None, metavar="FILE.yaml",
                   help="write the accepted set as config overrides (plant effects as their "
                        "keys, sensor effects as sensors.* keys, each with its fitted value and "
                        "source) for `hiflpc simulate --config` and the plant node")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the model-run work on an existing Dask cluster (tcp://HOST:PORT) "
                        "instead of a local one")


def run(args) -> int:
    from ..core.config import ConfigError, load_config, parse_set_args
    from ..diagnosis import effects as fx
    from ..diagnosis.data import DataError
    from ..diagnosis.daq import load_run
    from ..diagnosis.engine import default_workers, diagnose
    from ..io.files import AtomicFile, OutputError, check_output_path, describe_write_error
    from ..parallel import SchedulerUnreachable, check_address
    try:
        check_output_path(args.json, "--json")
        if getattr(args, "emit_config", None):
            check_output_path(args.emit_config, "--emit-config")
        if args.report:
            check_output_path(args.report, "--report")
            if args.report == args.json:
                raise OutputError("--report and --json name the same file")
        for plug in args.plugin:
            fx.load_plugin(plug)
        cfg = load_config(args.config, parse_set_args(args.set))
        ids = None
        if args.effects:
            ids = [i.strip() for i in args.effects.split(",") if i.strip()]
            for i in ids:
                fx.get_effect(i)
        if args.workers is not None and args.workers < 1:
            raise ConfigError("--workers must be at least 1")
        if args.fit_effort < 1:
            raise ConfigError("--fit-effort must be at least 1")
        run_data = load_run(args.data, args.map, cfg)
        if args.scheduler is not None:
            check_address(args.scheduler)
    except (ConfigError, DataError, OutputError, SchedulerUnreachable) as exc:
        print(f"hiflpc diagnose: {exc}", file=sys.stderr)
        return 2
    workers = args.workers or default_workers()
    if args.plugin:
        workers = 1  # plugin effects live in this process only
    try:
        result = diagnose(run_data, cfg, ids, progress=None if not args.quiet else False,
                          workers=workers, keep=args.report is not None,
                          scheduler=args.scheduler, fit_effort=args.fit_effort)
        emitted = _emit(args, result, cfg)
    except (DataError, ConfigError, SchedulerUnreachable) as exc:
        print(f"hiflpc diagnose: {exc}", file=sys.stderr)
        return 2
    html = None
    if args.report:
        from ..diagnosis.report import render
        html = render(result)
        result.pop("_internal", None)
    # both outputs complete under temporary names, then both renamed: all or none
    files, committed = [], []
    try:
        out = AtomicFile(args.json)
        files.append(out)
        json.dump(result, out.fh, indent=1)
        out.fh.flush()
        if html is not None:
            rep = AtomicFile(args.report)
            files.append(rep)
            rep.fh.write(html)
            rep.fh.flush()
        for f in files:
            f.commit()
            committed.append(f.path)
    except OSError as exc:
        for f in files:
            f.abort()
        for p in committed:
            os.unlink(p)
        where = files[-1].path if files else args.json
        print(f"hiflpc diagnose: {describe_write_error(exc, where)}; nothing written",
              file=sys.stderr)
        return 1
    if emitted is not None:
        with AtomicFile(args.emit_config) as em:
            em.fh.write(emitted)
    print(summary_text(result))
    return 0


def _emit(args, result: dict, cfg):
    """The --emit-config file's text (None without the option); ConfigError if a fitted value
    is outside its key's range."""
    if not args.emit_config:
        return None
    from ..diagnosis.emit import render
    return render(result, cfg, args.data)


def summary_text(result: dict) -> str:
    v, w = result["verdict"], result["where"]
    lines = []
    if w.get("sensor"):
        lines.append(f"where: {w['sensor']} sensor, {w['phase']} phase (held-out gap "
                     f"{w['nrmse']:.3g}, noise floor {w['floor']:.2g})")
    else:
        lines.append("where: nowhere beyond the noise")
    effects = v.get("effects") or []
    if effects:
        names = " + ".join(m["label"] for m in effects)
        lines.append(f"verdict: {names}, held-out shrink {v['shrink']:.2f} "
                     f"({'confident' if v.get('confident') else 'not confident'}) - {v['reason']}")
        for m in effects:
            ps = ", ".join(f"{k}={val:.4g}" + (f" +- {m['uncertainty'][k]:.2g}"
                                                if m["uncertainty"].get(k) else "")
                           for k, val in m["params"].items())
            lines.append(f"  {m['label']:<34} share {m['share']:6.3f}  "
                         f"{'confident' if m['confident'] else 'not confident':<13} ({ps})")
        if v.get("runner_up_set"):
            r = v["runner_up_set"]
            lines.append(f"  runner-up set: {' + '.join(r['effects'])} (held-out shrink "
                         f"{r['shrink']:.2f}, misfit {r['margin']:.1f}x the set's)")
        left = v.get("remaining_where") or []
        lines.append("  remaining gap: " + (", ".join(f"{c['sensor']}/{c['phase']} (z = "
                                                      f"{c['z']:.1f})" for c in left[:4])
                                            if left else "within the noise"))
    else:
        lines.append(f"verdict: {v['effect']} - {v.get('reason', '')}")
    if v["effect"] == "none":
        # a gap within the noise: what a candidate closes of it is noise too (a shrink of 1
        # only says that it fits the noise away)
        lines.append("single candidates, best first, on a gap within the noise (their shrink "
                     "and explained are of noise and name nothing):")
    else:
        lines.append("single candidates, best first (explained: the part of the gap both folds "
                     "agree they close, the ranking):")
    for c in result["candidates"][:3]:
        ps = ", ".join(f"{k}={val:.4g}" for k, val in c["params"].items())
        lines.append(f"  {c['label']:<34} shrink {c['shrink']:6.3f}  explained "
                     f"{c['explained']:6.3f}  ({ps})")
    lines.append(f"{len(result['candidates'])} candidates in {result['runtime_s']:.1f} s")
    return "\n".join(lines)
