"""Are the diagnosis' figures converged in its fits' budgets and tolerances?

    python -m hiflpc_ros.tools.fit_convergence --seed 8513 --ids 10,15,30,56,63,66,68,87

Runs the chosen runs of a withheld-effect study's plan (harness.plan, the full study's sizes by
default) twice: at the default fit effort and at `--effort` (4: every fit with four times its
evaluation budget and tolerances of 1e-12; engine.diagnose's fit_effort), on the task engine
(`--workers`, or `--scheduler ADDRESS`). Prints, per run, whether the same set is named with
the same confidence, how far the held-out shrink and the members' shares move, and the largest
move of a member's parameter in units of its uncertainty; `--out FILE.json` keeps both
records. Asserts nothing: a figure that moves is a finding for docs/diagnosis.md.
"""
from __future__ import annotations

import argparse
import json
import sys

from ..diagnosis import harness


def compare(a: dict, b: dict) -> dict:
    """How run record b (more effort) differs from a (default)."""
    moves = []
    for pa, pb in zip(a.get("verdict_params", []), b.get("verdict_params", [])):
        for k, x in pa["params"].items():
            sig = pa["uncertainty"].get(k)
            if sig:
                moves.append(abs(pb["params"][k] - x) / sig)
    return {"id": a["id"], "kind": a["kind"], "form": a["form"],
            "verdict": harness.verdict_label(a), "verdict_effort": harness.verdict_label(b),
            "same_set": a["verdict_set"] == b["verdict_set"] and a["verdict"] == b["verdict"],
            "same_confidence": a["members_confident"] == b["members_confident"],
            "shrink_move": abs((a["shrink"] or 0.0) - (b["shrink"] or 0.0)),
            "share_move": max((abs(x - y) for x, y in zip(a["shares"], b["shares"])), default=0.0),
            "param_move_sigma": max(moves, default=0.0),
            "diagnose_s": [a["diagnose_s"], b["diagnose_s"]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, required=True, help="the study's seed (its plan)")
    ap.add_argument("--ids", required=True, help="run ids of the plan, comma-separated")
    ap.add_argument("--effort", type=int, default=4, help="the tighter fit effort (default 4)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--seed-pairs", type=int, default=3)
    ap.add_argument("--daq", type=int, default=28)
    ap.add_argument("--cycles", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS")
    ap.add_argument("--out", default=None, metavar="FILE.json")
    args = ap.parse_args(argv)
    if args.effort < 2:
        ap.error("--effort must be at least 2 (1 is the default it is compared with)")
    plan = harness.plan(args.runs, 2 * args.runs, args.runs, args.seed,
                        pairs_per_type=args.pairs, seed_pairs=args.seed_pairs, daq_forms=args.daq)
    try:
        specs = [plan[int(i)] for i in args.ids.split(",") if i.strip()]
    except (ValueError, IndexError):
        ap.error(f"--ids: run ids of the plan, 0 to {len(plan) - 1}")
    out = {}
    for effort in (1, args.effort):
        print(f"fit effort {effort}: {len(specs)} runs", file=sys.stderr, flush=True)
        out[effort] = harness.study(specs, args.cycles, args.workers, scheduler=args.scheduler,
                                    fit_effort=effort)
    rows = [compare(a, b) for a, b in zip(out[1], out[args.effort])]
    print(f"| run | kind | form | verdict (effort 1) | same set / confidence at effort "
          f"{args.effort} | shrink moves | shares move | parameters move (sigma) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['id']} | {r['kind']} | {r['form'] or 'CSV'} | {r['verdict']} | "
              f"{'yes' if r['same_set'] else 'NO'} / {'yes' if r['same_confidence'] else 'NO'} | "
              f"{r['shrink_move']:.1e} | {r['share_move']:.1e} | {r['param_move_sigma']:.3f} |")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows, "records": {str(k): v for k, v in out.items()}}, fh,
                      indent=1, default=harness.json_default)
    return 0


if __name__ == "__main__":
    sys.exit(main())
