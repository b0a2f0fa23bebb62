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
    p.add_argument("--quiet", action="store_true", help="no progress display")


def run(args) -> int:
    from ..core.config import ConfigError, load_config, parse_set_args
    from ..diagnosis import effects as fx
    from ..diagnosis.data import DataError, load_run
    from ..diagnosis.engine import default_workers, diagnose
    from ..io.files import AtomicFile, OutputError, check_output_path, describe_write_error
    try:
        check_output_path(args.json, "--json")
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
        run_data = load_run(args.data)
    except (ConfigError, DataError, OutputError) as exc:
        print(f"hiflpc diagnose: {exc}", file=sys.stderr)
        return 2
    workers = args.workers or default_workers()
    if args.plugin:
        workers = 1  # plugin effects live in this process only
    try:
        result = diagnose(run_data, cfg, ids, progress=None if not args.quiet else False,
                          workers=workers, keep=args.report is not None)
    except DataError as exc:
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
    print(summary_text(result))
    return 0


def summary_text(result: dict) -> str:
    v, w = result["verdict"], result["where"]
    lines = []
    if w.get("sensor"):
        lines.append(f"where: {w['sensor']} sensor, {w['phase']} phase (held-out gap "
                     f"{w['nrmse']:.3g}, noise floor {w['floor']:.2g})")
    else:
        lines.append("where: nowhere beyond the noise")
    name = v["effect"] + (f":{v['sensor']}" if v.get("sensor") else "")
    extra = ""
    if v["effect"] not in ("none", "unexplained"):
        extra = (f", shrink {v['shrink']:.2f}, explains {100 * v['explained']:.0f} %"
                 f"{'' if v.get('confident') else ' (not confident)'}")
    lines.append(f"verdict: {name}{extra} - {v.get('reason', '')}")
    for c in result["candidates"][:3]:
        ps = ", ".join(f"{k}={val:.4g}" for k, val in c["params"].items())
        lines.append(f"  {c['label']:<34} shrink {c['shrink']:6.3f}  explained "
                     f"{c['explained']:6.3f}  ({ps})")
    lines.append(f"{len(result['candidates'])} candidates in {result['runtime_s']:.1f} s")
    return "\n".join(lines)
