"""Regenerate the design study's committed results: one command for all of them.

    python -m hiflpc_ros.tools.study_docs [--workers N | --scheduler ADDRESS]
    python -m hiflpc_ros.tools.study_docs --bench out/bench_study.json --no-study

Runs the three presets (hiflpc study --preset fig6-14|fig6-15|fig6-16) on the current model,
writes docs/design_study/<preset>.json, .csv and .png, and rewrites the block between the
`<!-- results:begin -->` and `<!-- results:end -->` markers of docs/design_study.md: for each
preset the model's peak, the prototype's point, and the table of points. With --bench, the
block between `<!-- bench:begin -->` and `<!-- bench:end -->` gets that bench run's table
(python -m hiflpc_ros.tools.bench_study writes it).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
BENCH_BEGIN, BENCH_END = "<!-- bench:begin -->", "<!-- bench:end -->"


def _replace_block(text: str, begin: str, end: str, body: str) -> str:
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + begin + "\n" + body + "\n" + end + tail


def _f(v, fmt):
    return format(v, fmt) if v is not None and isinstance(v, (int, float)) and math.isfinite(v) else "-"


def section(name: str, result: dict) -> str:
    from ..study.report import axis
    from ..study.sweep import PRESETS
    preset = PRESETS[name]
    key, label, f = axis(result)
    pts = result["points"]
    proto = result["prototype"]
    ok = [p for p in pts if p["power_density_w_kg"] is not None]
    best_pd = max(ok, key=lambda p: p["power_density_w_kg"])
    best_eff = max(ok, key=lambda p: p["eff_adb"] if p["eff_adb"] is not None else -1)
    unit = label.split("[")[-1].rstrip("]") if "[" in label else "x prototype"
    lines = [f"### {name}: {label}", "",
             f"![{name}](design_study/{name}.png)", "",
             f"Seed: {preset.seed}.", "",
             f"Model: power density peaks at {best_pd[key] * f:g} {unit} "
             f"({best_pd['power_density_w_kg']:.2f} W/kg), efficiency at {best_eff[key] * f:g} "
             f"{unit} ({100 * best_eff['eff_adb']:.2f} %); the prototype "
             f"({result['prototype_values'][key] * f:g} {unit}): "
             f"{proto['power_density_w_kg']:.2f} W/kg, {100 * proto['eff_adb']:.2f} % "
             f"(injection x{proto['inj_scale']:.3f} of the tested one to pump fully). "
             f"{sum(p['fully_pumped'] for p in pts)} of {len(pts)} points fully pumped; "
             f"{len(pts) + 1} tasks in {result['wall_s']:.0f} s on {result['workers']} workers.", "",
             f"| {unit} | full | inj x | E_adb J | E_iso J | eff_adb % | pump ms | return ms "
             f"| f_max Hz | mass kg | PD W/kg | backflow mg | friction J | note |",
             "|" + "---|" * 14]
    rows = [(result["prototype_values"][key], proto, "**prototype**")]
    rows += [(p[key], p, "") for p in pts]
    for x, p, tag in rows:
        flags = ("not fully pumped" if not p["fully_pumped"] else
                 "reservoir not held (pumps less air than it draws)" if not p["reservoir_held"] else
                 f"not settled (spread {100 * p['cycle_spread']:.1f} %)" if not p["settled"] else
                 "period 2" if p["period"] == 2 else "")
        note = " ".join(t for t in (tag, flags) if t)
        lines.append(
            f"| {x * f:g} | {'yes' if p['fully_pumped'] else '**no**'} | {p['inj_scale']:.3f} "
            f"| {_f(p['e_adb_j'], '.3f')} | {_f(p['e_iso_j'], '.3f')} "
            f"| {_f(100 * p['eff_adb'] if p['eff_adb'] is not None else None, '.2f')} "
            f"| {_f(1e3 * p['pump_stroke_s'], '.1f')} | {_f(1e3 * p['return_stroke_s'], '.1f')} "
            f"| {_f(p['f_max_hz'], '.2f')} | {p['mass_kg']:.3f} "
            f"| {_f(p['power_density_w_kg'], '.2f')} | {1e6 * p['backflow_kg']:.2f} "
            f"| {p['friction_j']:.1f} | {note} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None)
    g.add_argument("--scheduler", default=None)
    ap.add_argument("--docs", default="docs", help="docs folder (default: docs)")
    ap.add_argument("--bench", default=None, metavar="JSON", help="a bench_study result to show")
    ap.add_argument("--no-study", action="store_true", help="do not re-run the presets")
    a = ap.parse_args(argv)
    from ..core.config import load_config
    from ..study import preset_sweep, report, run_study
    docs = Path(a.docs)
    page = docs / "design_study.md"
    text = page.read_text()
    if BEGIN not in text or END not in text:
        print(f"{page}: no {BEGIN} ... {END} block", file=sys.stderr)
        return 2
    if a.bench:
        import json
        from .bench_study import report as bench_report
        body = "```\n" + bench_report(json.loads(Path(a.bench).read_text())) + "\n```"
        text = _replace_block(text, BENCH_BEGIN, BENCH_END, body)
        page.write_text(text)
    if a.no_study:
        return 0
    out = docs / "design_study"
    out.mkdir(parents=True, exist_ok=True)
    base = load_config()
    blocks = []
    for name in ("fig6-14", "fig6-15", "fig6-16"):
        print(f"{name} ...", file=sys.stderr, flush=True)
        r = run_study(base, [preset_sweep(name, base)], workers=a.workers, scheduler=a.scheduler,
                      progress=True, preset=name)
        (out / f"{name}.json").write_text(report.json_text(r))
        (out / f"{name}.csv").write_text(report.csv_text(r))
        report.plot(r, str(out / f"{name}.png"))
        blocks.append(section(name, r))
    page.write_text(_replace_block(text, BEGIN, END, "\n\n".join(blocks)))
    print(f"wrote {out}/ and the results block of {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
