"""Plots a person would rather look at than numbers: pressure traces and chamber volumes."""
from __future__ import annotations

import numpy as np


# the image formats a plot can be written in (matplotlib's Agg backend, by file suffix)
PLOT_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "tif", "tiff", "webp", "eps", "ps")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def trace_rows(block) -> np.ndarray:
    """The columns `plot_run` draws, from a SampleBlock (measured pressures, true volumes)."""
    from .channels import O
    return np.column_stack([block.t_s, block.measured[:, :3], block.true[:, O["v_comb_m3"]],
                            block.true[:, O["v_comp_m3"]]])


def plot_run(trace: np.ndarray, cycles: list[dict], path: str, cycle: int | None = None) -> None:
    """trace columns: t_s, p_comb, p_comp, p_res [Pa], v_comb, v_comp [m^3].

    Top: the three sensors over the whole run. Below: one cycle (the second, or the only one)
    as pressures and the two chamber volumes, to hold against the seed's Fig 5-16 / 6-13.
    """
    plt = _pyplot()
    t = trace[:, 0]
    fig, ax = plt.subplots(3, 1, figsize=(10, 10), constrained_layout=True)
    names = ("combustion", "compression", "reservoir")
    for i, n in enumerate(names):
        ax[0].plot(t, trace[:, 1 + i] / 1e3, lw=0.7, label=n)
    ax[0].set_ylabel("pressure [kPa]")
    ax[0].set_xlabel("time [s]")
    ax[0].set_title("HIFLPC run: the three pressure sensors")
    ax[0].legend(loc="upper right")
    if cycles:
        c = cycle if cycle is not None else (1 if len(cycles) > 1 else 0)
        t0 = cycles[c]["t_start_s"]
        t1 = cycles[c + 1]["t_start_s"] if c + 1 < len(cycles) else t[-1]
        s = (t >= t0) & (t < t0 + min(0.1, t1 - t0))
        tc = (t[s] - t0) * 1e3
        for i, n in enumerate(names):
            ax[1].plot(tc, trace[s, 1 + i] / 1e3, label=n)
        ax[1].set_ylabel("pressure [kPa]")
        ax[1].set_title(f"cycle {c}: pressures (first 100 ms)")
        ax[1].legend(loc="upper right")
        ax[2].plot(tc, trace[s, 4] * 1e9, label="combustion chamber")
        ax[2].plot(tc, trace[s, 5] * 1e9, label="compression chamber")
        ax[2].set_ylabel("volume [mm^3]")
        ax[2].set_xlabel("time from cycle start [ms]")
        ax[2].set_title(f"cycle {c}: chamber volumes")
        ax[2].legend(loc="upper right")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def cycle_table(cycles: list[dict], mean: dict | None = None) -> str:
    """The per-cycle report as aligned text."""
    head = (f"{'cycle':>5} {'P_res start':>11} {'end [kPa]':>9} {'propane [kg]':>12} "
            f"{'E_adb [J]':>9} {'E_iso [J]':>9} {'eff adb':>7} {'eff iso':>7} "
            f"{'peak comb':>9} {'peak comp [kPa]':>15}")
    lines = [head]

    def row(label, c):
        return (f"{label:>5} {c['p_res_start_pa'] / 1e3:11.2f} {c['p_res_end_pa'] / 1e3:9.2f} "
                f"{c['fuel_kg']:12.4e} {c['e_adb_j']:9.3f} {c['e_iso_j']:9.3f} "
                f"{100 * c['eff_adb']:6.2f}% {100 * c['eff_iso']:6.2f}% "
                f"{c['peak_comb_pa'] / 1e3:9.0f} {c['peak_comp_pa'] / 1e3:15.0f}")
    for c in cycles:
        lines.append(row(str(c["index"]), c))
    if mean and mean.get("fuel_kg") is not None:
        lines.append(row("mean", mean))
    return "\n".join(lines)
