"""`hiflpc study`: the seed's model-based design study (ch. 6.6) on Dask.

    hiflpc study --preset fig6-14 --json out/a2.json --plot out/a2.png
    hiflpc study --sweep piston.l2_m=0.5:4:8 --sweep piston.a2_m2=3e-4:6e-4:4 --out grid.csv
    hiflpc study --preset fig6-16 --scheduler tcp://HOST:8786 --json s.json

Every input is checked before a worker starts: an unknown key, a value outside its range, a bad
sweep, an unreachable scheduler exit 2 with nothing written. Outputs are written only after the
whole study has run (to temporary names, then renamed). docs/design_study.md has the details.
"""
from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

from ..core.config import ConfigError, load_config, parse_set_args


def add_arguments(p) -> None:
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--sweep", action="append", default=[], metavar="KEY=START:STOP:N",
                      help="sweep a config key over N evenly spaced values (repeatable: the "
                           "product of the sweeps), e.g. piston.a2_m2=1e-4:2.5e-3:25")
    what.add_argument("--preset", choices=("fig6-14", "fig6-15", "fig6-16"),
                      help="the seed's study: fig6-14 A2 100-2500 mm^2, fig6-15 L2 250-6000 mm, "
                           "fig6-16 diaphragm stiffness 0.1-1.8 x the prototype's")
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help="number of points of a preset (default: the preset's own)")
    p.add_argument("--config", default=None, metavar="YAML", help="base config overrides file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one base-config parameter (repeatable)")
    p.add_argument("--p-res", type=float, default=None, metavar="PA",
                   help="reservoir pressure every study cycle starts from (default 558630 Pa, "
                        "the seed's Fig 6-11 cycle)")
    p.add_argument("--mass-kg", type=float, default=None, metavar="KG",
                   help="device mass as tested, with the prototype's piston liquid (default 2.6)")
    p.add_argument("--out", default=None, metavar="FILE.csv", help="one row per point")
    p.add_argument("--json", default=None, metavar="FILE.json", help="the study's JSON")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="plot in the seed's form")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local Dask cluster of N worker processes (default: one per core; "
                            "0: no Dask, in this process)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on an existing dask.distributed cluster, tcp://HOST:PORT")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table")


def _prepare(args):
    """(base config, sweeps, rules) or ConfigError."""
    from ..study.point import StudyRules
    from ..study.sweep import parse_sweep, preset_sweep
    base = load_config(args.config, parse_set_args(args.set))
    if args.points is not None and not args.preset:
        raise ConfigError("--points goes with --preset (a --sweep gives its own N)")
    if args.preset:
        sweeps = [preset_sweep(args.preset, base, args.points)]
    else:
        sweeps = [parse_sweep(s, base) for s in args.sweep]
    rules = StudyRules()
    if args.p_res is not None:
        base.check("initial.p_res_pa", args.p_res)
        rules = dataclasses.replace(rules, p_res_pa=float(args.p_res))
    if args.mass_kg is not None:
        if not args.mass_kg > 0:
            raise ConfigError(f"--mass-kg {args.mass_kg}: must be positive")
        rules = dataclasses.replace(rules, device_mass_kg=float(args.mass_kg))
    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers {args.workers}: must be 0 or more")
    for opt in ("out", "json", "plot"):
        path = getattr(args, opt)
        if path is not None:
            parent = Path(path).resolve().parent
            if parent.exists() and not os.access(parent, os.W_OK):
                raise ConfigError(f"--{opt} {path}: cannot write into {parent}")
            if Path(path).is_dir():
                raise ConfigError(f"--{opt} {path}: is a directory")
    return base, sweeps, rules


def run(args) -> int:
    from ..parallel import SchedulerUnreachable, TaskFailed, check_address
    from ..study.run import build_tasks, run_study
    from ..study import report
    try:
        base, sweeps, rules = _prepare(args)
        build_tasks(base, sweeps, rules)  # every point's config validated before any work
        if args.scheduler is not None:
            check_address(args.scheduler)
    except (ConfigError, SchedulerUnreachable) as exc:
        print(f"hiflpc study: {exc}", file=sys.stderr)
        return 2
    try:
        result = run_study(base, sweeps, rules, workers=args.workers, scheduler=args.scheduler,
                           progress=False if args.quiet else True, preset=args.preset)
    except SchedulerUnreachable as exc:
        print(f"hiflpc study: {exc}", file=sys.stderr)
        return 2
    except TaskFailed as exc:
        print(f"hiflpc study: {exc}", file=sys.stderr)
        return 1
    from ..io.files import AtomicFile
    pending = []
    try:
        for path, text in ((args.json, report.json_text(result) if args.json else None),
                           (args.out, report.csv_text(result) if args.out else None)):
            if path:
                f = AtomicFile(path)
                pending.append(f)
                f.fh.write(text)
        if args.plot:
            tmp = Path(args.plot).with_name(f".{Path(args.plot).name}.tmp.png")
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
            report.plot(result, str(tmp))
            os.replace(tmp, args.plot)
        for f in pending:
            f.commit()
    except BaseException:
        for f in pending:
            f.abort()
        raise
    if not args.quiet:
        print(report.table(result))
    n_full = sum(p["fully_pumped"] for p in result["points"])
    print(f"{len(result['points'])} points ({n_full} fully pumped) in {result['wall_s']:.1f} s on "
          f"{result['workers']} worker(s) [{result['scheduler']}]")
    return 0
