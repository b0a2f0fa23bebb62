"""The HTML report of a diagnosis: one self-contained file, plots embedded as base64 PNG.

At a glance: the verdict, the gap map before and after the best candidate (sensor x phase),
and one held-out cycle's measured, nominal and augmented traces of the three sensors with the
phases shaded; then the ranked candidates and the per-cycle figures.
"""
from __future__ import annotations

import base64
import html
import io

import numpy as np

from ..core.channels import SAMPLE_DT_S
from .gap import GAP_SENSORS
from .phases import PHASES

_PHASE_COLOURS = {"injection": "#dbe9f6", "combustion": "#fde0c5", "pumping": "#d9f0d3",
                  "return": "#eeeeee"}


def _png(fig) -> str:
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def gap_map_png(before: dict, after: dict | None, where: dict, title_after: str,
                more: list | None = None) -> str:
    """The gap maps side by side: the nominal model's, then each (title, map) given."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    maps = [("nominal model", before)] + ([(title_after, after)] if after else []) + list(more or [])
    vmax = max(max(v for row in m.values() for v in row.values()) for _, m in maps) or 1.0
    fig, axes = plt.subplots(1, len(maps), figsize=(5.4 * len(maps), 3.0), squeeze=False,
                             constrained_layout=True)
    for k, (ax, (title, m)) in enumerate(zip(axes[0], maps)):
        a = np.array([[m[s][p] for p in PHASES] for s in GAP_SENSORS])
        im = ax.imshow(a, cmap="Reds", vmin=0.0, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(PHASES)), PHASES, fontsize=8)
        ax.set_yticks(range(len(GAP_SENSORS)), GAP_SENSORS if k == 0 else [""] * len(GAP_SENSORS),
                      fontsize=8)
        for i in range(a.shape[0]):
            for j in range(a.shape[1]):
                ax.text(j, i, f"{a[i, j]:.3f}", ha="center", va="center", fontsize=8,
                        color="white" if a[i, j] > 0.6 * vmax else "black")
        if where.get("sensor"):
            i, j = GAP_SENSORS.index(where["sensor"]), PHASES.index(where["phase"])
            ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.5, ec="#1f4e9e"))
        ax.set_title(f"held-out gap: {title}", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="normalised gap")
    return _png(fig)


def traces_png(measured: np.ndarray, nominal: np.ndarray, augmented: np.ndarray | None,
               cycle, label: str, where: dict) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    a, b = cycle.start, cycle.end
    t = (np.arange(a, b) - a) * SAMPLE_DT_S * 1e3
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    bounds = [(PHASES[0], cycle.start, cycle.spark), (PHASES[1], cycle.spark, cycle.pump_open),
              (PHASES[2], cycle.pump_open, cycle.pump_close), (PHASES[3], cycle.pump_close, cycle.end)]
    for j, (ax, s) in enumerate(zip(axes, GAP_SENSORS)):
        for ph, x0, x1 in bounds:
            if x1 > x0:
                ax.axvspan((x0 - a) * 0.1, (x1 - a) * 0.1, color=_PHASE_COLOURS[ph], lw=0,
                           label=ph if j == 0 else None)
        ax.plot(t, measured[a:b, j] / 1e3, color="#555555", lw=0.8, label="measured")
        ax.plot(t, nominal[a:b, j] / 1e3, color="#d62728", lw=1.2, ls="--", label="nominal model")
        if augmented is not None:
            ax.plot(t, augmented[a:b, j] / 1e3, color="#1f77b4", lw=1.2, label=f"with {label}")
        ax.set_ylabel(f"{s} [kPa]", fontweight="bold" if s == where.get("sensor") else "normal")
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel(f"time in held-out cycle {cycle.index} [ms]")
    return _png(fig)


def _fmt(v, unit=""):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}{unit}"
    return html.escape(str(v))


def _members_table(v: dict) -> str:
    members = v.get("effects") or []
    if not members:
        return ""
    h = ["<h2>The accepted set</h2><table><tr><th>effect</th><th>sensor</th>"
         "<th>parameters (&plusmn; 1 sigma)</th><th>share</th><th>confident</th>"
         "<th>runner-up (margin)</th></tr>"]
    for m in members:
        ps = ", ".join(f"{k} = {_fmt(val)}" + (f" &plusmn; {m['uncertainty'][k]:.2g}"
                                               if m["uncertainty"].get(k) else "")
                       for k, val in m["params"].items())
        h.append(f"<tr><td>{html.escape(m['effect'])}</td><td>{_fmt(m.get('sensor'))}</td>"
                 f"<td>{ps}</td><td>{m['share']:.3f}</td>"
                 f"<td>{'yes' if m['confident'] else 'no: ' + html.escape(m['reason'])}</td>"
                 f"<td>{_fmt(m.get('runner_up'))} ({m['margin']:.3g}x)</td></tr>")
    h.append("</table>")
    left = v.get("remaining_where") or []
    h.append("<p>Remaining gap: " + (", ".join(f"{c['sensor']}/{c['phase']} (z = {c['z']:.1f})"
                                               for c in left) if left else
                                     "within the noise in every cell") + ". "
             f"Gap {v['gap_before']:.4g} before, {v['gap_after']:.4g} after "
             "(the headline shrink is 1 - after / before, on held-out cycles).</p>")
    if v.get("runner_up_set"):
        r = v["runner_up_set"]
        h.append(f"<p>Runner-up set: {html.escape(' + '.join(r['effects']))} (held-out shrink "
                 f"{r['shrink']:.2f}, misfit {r['margin']:.3g}x the accepted set's).</p>")
    return "\n".join(h)


def render(result: dict) -> str:
    """The report of a diagnose(..., keep=True) result."""
    internal = result["_internal"]
    ctx, before, rows = internal["ctx"], internal["before"], internal["rows"]
    gm = ctx.gm
    v = result["verdict"]
    where = result["where"]
    S, first = internal.get("set"), internal.get("first")
    named = v["effect"] not in ("none", "unexplained")
    members = v.get("effects") or []
    set_label = " + ".join(m["label"] for m in members)
    if S is not None and first is not None:
        maps = [(f"after {first['label']}", first["_after"]["gap"])]
        if len(S.members) > 1:
            maps.append((f"after the set ({set_label})", S.after["gap"]))
        label = set_label
        cols = internal["set_cols"][0]
    else:
        best = rows[0] if rows else None
        maps = [(f"with {best['label']}", best["_after"]["gap"])] if best else []
        label = best["label"] if best else ""
        cols = internal.get("best_cols")
    imgs = [gap_map_png(before["gap"], None, where, "", maps)]
    held = gm.folds[0][1]
    cyc = {c.index: c for c in gm.cycles}[held[len(held) // 2]]
    meas = ctx.replay.run.measured[:, :3]
    imgs.append(traces_png(meas, ctx.nominal_cols, cols, cyc, label, where))
    vtxt = (" + ".join(m["effect"] + (f" ({m['sensor']} sensor)" if m.get("sensor") else "")
                       for m in members) + f", held-out shrink {v['shrink']:.2f}"
            if members else v["effect"])
    conf = "" if not named else (" &mdash; confident" if v.get("confident") else " &mdash; not confident")
    wtxt = (f"{where['sensor']} sensor, {where['phase']} phase (gap {where['nrmse']:.3g}, noise floor "
            f"{where['floor']:.2g})" if where.get("sensor") else "nowhere beyond the noise")
    h = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>hiflpc diagnose</title>",
         "<style>body{font-family:sans-serif;max-width:1000px;margin:1em auto;color:#222}"
         "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}"
         "th{background:#f3f3f3}.v{font-size:20px;padding:8px;background:#eef4fb;border-left:5px solid #1f4e9e}"
         "</style></head><body>",
         f"<h1>Sim-to-real gap diagnosis</h1><p>{html.escape(result['data']['source'])}: "
         f"{result['cycles']['total']} cycles ({result['data']['samples']} samples); buffer valve "
         f"{html.escape(result['data']['buf_valve'])}.</p>",
         f"<p class='v'><b>Verdict: {html.escape(vtxt)}</b>{conf}<br>Where: {html.escape(wtxt)}<br>"
         f"<small>{html.escape(v.get('reason', ''))}</small></p>",
         _members_table(v),
         "<h2>Gap map (held-out cycles): nominal, after the first member, after the set</h2>",
         f"<img alt='gap map' src='data:image/png;base64,{imgs[0]}'>",
         f"<p><small>{html.escape(result['normalisation']['definition'])}</small></p>",
         f"<h2>Held-out cycle {cyc.index}: measured, nominal and augmented</h2>",
         f"<img alt='traces' src='data:image/png;base64,{imgs[1]}'>",
         "<p><small>The reservoir's gap is taken relative to its level over each cycle's first "
         "5 ms (it integrates the earlier cycles' scatter), so a constant offset between the "
         "reservoir traces is not part of it.</small></p>",
         "<h2>Candidates (best first)</h2><table><tr><th>#</th><th>effect</th><th>sensor</th>"
         "<th>parameters (&plusmn; 1 sigma)</th><th>gap before</th><th>gap after</th>"
         "<th>shrink</th><th>explained</th></tr>"]
    if result["verdict"]["effect"] == "none":
        h.append("<tr><td colspan='8'><small>The gap is within the noise: what a candidate "
                 "closes of it is noise too, and its shrink and explained name nothing."
                 "</small></td></tr>")
    for i, r in enumerate(result["candidates"]):
        ps = ", ".join(f"{k} = {_fmt(val)}" + (f" &plusmn; {r['uncertainty'][k]:.2g}"
                                               if r["uncertainty"].get(k) else "")
                       for k, val in r["params"].items())
        h.append(f"<tr><td>{i + 1}</td><td>{html.escape(r['effect'])}</td><td>{_fmt(r.get('sensor'))}</td>"
                 f"<td>{ps}</td><td>{r['gap_before']:.4g}</td><td>{r['gap_after']:.4g}</td>"
                 f"<td>{r['shrink']:.3f}</td><td>{r['explained']:.3f}</td></tr>")
    h.append("</table><h2>Per-cycle figures (mean over held-out cycles)</h2><table><tr>"
             "<th>figure</th><th>measured</th><th>nominal error</th><th>augmented error</th></tr>")
    for name, row in result["cycle_figures"].items():
        h.append(f"<tr><td>{name}</td><td>{_fmt(row.get('measured'))}</td>"
                 f"<td>{_fmt(row.get('nominal_error'))}</td><td>{_fmt(row.get('augmented_error'))}</td></tr>")
    h.append("</table>")
    if result["replay"].get("warnings"):
        h.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>"
                                                  for w in result["replay"]["warnings"]) + "</ul>")
    h.append(f"<p><small>runtime {result['runtime_s']:.1f} s</small></p></body></html>")
    return "\n".join(h)
