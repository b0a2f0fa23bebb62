"""A study's outputs: the JSON contract, the CSV table and the plot in the seed's form.

Writers take the dict `run.run_study` returns. Non-finite numbers (a point whose piston never
came back has no stroke time) are written as JSON null and as empty CSV cells.
"""
from __future__ import annotations

import csv
import io
import json
import math

from .run import CONTRACT, DIAGNOSTICS
from .sweep import PRESETS


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def json_text(result: dict) -> str:
    return json.dumps(_clean(result), indent=1, allow_nan=False) + "\n"


def columns(result: dict) -> list[str]:
    keys = [s["key"] for s in result["sweeps"]]
    return ["point"] + keys + list(CONTRACT) + list(DIAGNOSTICS)


def csv_text(result: dict) -> str:
    cols = columns(result)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    rows = [("prototype", result["prototype"])] + [(i, p) for i, p in enumerate(result["points"])]
    for name, p in rows:
        row = []
        for c in cols:
            v = name if c == "point" else p.get(c, "")
            if isinstance(v, float):
                v = "" if not math.isfinite(v) else repr(v)
            row.append(v)
        w.writerow(row)
    return buf.getvalue()


def axis(result: dict):
    """(key, x label, factor from the key's SI value to the plotted unit)."""
    key = result["sweeps"][0]["key"]
    preset = PRESETS.get(result.get("preset") or "")
    if preset is None or preset.key != key:  # a --sweep of a preset's key: the preset's axis
        preset = next((p for p in PRESETS.values() if p.key == key), None)
    if preset is not None:
        if preset.scale is None:  # relative to the prototype's value
            return key, preset.axis, 1.0 / result["prototype_values"][key]
        return key, preset.axis, preset.scale
    return key, key, 1.0


def table(result: dict) -> str:
    """A plain-text summary, one line per point (the CLI prints it)."""
    key, label, f = axis(result)
    lines = [f"{label:>14.14}  full  inj    E_adb J  eff_adb %  pump ms  ret ms  f_max Hz  "
             f"mass kg  PD W/kg  backflow mg  friction J"]
    rows = [("proto", result["prototype"], result["prototype_values"][key])]
    rows += [(f"{i}", p, p[key]) for i, p in enumerate(result["points"])]
    for name, p, x in rows:
        lines.append(
            f"{x * f:14.5g}  {'yes' if p['fully_pumped'] else 'NO ':4} {p['inj_scale']:5.3f} "
            f"{p['e_adb_j']:9.3f} {_pct(p['eff_adb']):10} {_ms(p['pump_stroke_s']):>8} "
            f"{_ms(p['return_stroke_s']):>7} {_num(p['f_max_hz'], 9, 2)} {p['mass_kg']:8.3f} "
            f"{_num(p['power_density_w_kg'], 7, 2)} {p['backflow_kg'] * 1e6:12.2f} "
            f"{p['friction_j']:11.2f}" + (f"  [{name}]" if name == "proto" else ""))
    return "\n".join(lines)


def _pct(v):
    return f"{100 * v:10.2f}" if v is not None and math.isfinite(v) else f"{'-':>10}"


def _ms(v):
    return f"{1e3 * v:.1f}" if v is not None and math.isfinite(v) else "-"


def _num(v, w, d):
    return f"{v:{w}.{d}f}" if v is not None and math.isfinite(v) else f"{'-':>{w}}"


def plot(result: dict, path: str, title: str | None = None) -> None:
    """The seed's Fig 6-14..6-16 form: max power density [W/kg] and adiabatic efficiency [%]
    against the swept value on one axis, the prototype marked; below, what explains the drops:
    backflow through the pump check valve and piston friction per cycle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    key, label, f = axis(result)
    pts = sorted(result["points"], key=lambda p: p[key])
    x = [p[key] * f for p in pts]
    pd = [_nan(p["power_density_w_kg"]) for p in pts]
    eff = [100 * _nan(p["eff_adb"]) for p in pts]
    full = [p["fully_pumped"] for p in pts]
    proto = result["prototype"]
    xp = result["prototype_values"][key] * f
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 7.5), sharex=True,
                                  gridspec_kw={"height_ratios": [2.2, 1]}, constrained_layout=True)
    ax.plot(x, eff, "-", color="tab:blue", label="Efficiency (adiabatic), %")
    ax.plot(x, pd, "--", color="tab:red", label="Power density, W/kg")
    for xs, ys, c in ((x, eff, "tab:blue"), (x, pd, "tab:red")):
        ax.scatter([a for a, ok in zip(xs, full) if ok], [b for b, ok in zip(ys, full) if ok],
                   s=14, color=c, zorder=3)
        ax.scatter([a for a, ok in zip(xs, full) if not ok],
                   [b for b, ok in zip(ys, full) if not ok], s=30, facecolors="none",
                   edgecolors=c, zorder=3)
    rep = [p["settled"] and p["reservoir_held"] for p in pts]
    if not all(rep):  # figures not from a repeating cycle (docs/design_study.md)
        xs = [a for a, ok in zip(x, rep) if not ok]
        ax.scatter(xs + xs, [b for b, ok in zip(eff, rep) if not ok]
                   + [b for b, ok in zip(pd, rep) if not ok], marker="x", s=40, color="0.25",
                   zorder=4, label="no repeating cycle (reservoir not held or not settled)")
    ax.plot([xp, xp], [100 * _nan(proto["eff_adb"]), _nan(proto["power_density_w_kg"])], "ks",
            ms=8, mfc="none", label="Prototype design point")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_ylabel("Power density, W/kg;  Efficiency, %")
    if not all(full):
        ax.scatter([], [], s=30, facecolors="none", edgecolors="0.3",
                   label="not fully pumped (hollow)")
    ax.legend(loc="best", fontsize=9)
    ax.set_title(title or f"Maximum power density and efficiency versus {label}", fontsize=11)
    ax.grid(alpha=0.3)
    ax2.plot(x, [p["backflow_kg"] * 1e6 for p in pts], "-o", ms=3, color="tab:purple",
             label="backflow through the pump check valve, mg")
    ax2.set_ylabel("backflow, mg", color="tab:purple")
    ax3 = ax2.twinx()
    ax3.plot(x, [p["friction_j"] for p in pts], "-^", ms=3, color="tab:brown",
             label="piston friction loss, J/cycle")
    ax3.set_ylabel("friction loss, J/cycle", color="tab:brown")
    ax2.axvline(xp, color="k", lw=0.6, ls=":")
    ax2.set_xlabel(label)
    ax2.grid(alpha=0.3)
    h1, l1 = ax2.get_legend_handles_labels()
    h2, l2 = ax3.get_legend_handles_labels()
    ax2.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _nan(v):
    return math.nan if v is None else v
