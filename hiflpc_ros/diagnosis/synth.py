"""Synthetic recorded runs: the model with an effect switched on, realistic noise and
cycle-to-cycle variation, written in the rig DAQ's CSV format.

Noise (white, std per sensor, through the config's `sensors.<id>_noise_pa`): about 0.5 % of
each sensor's swing in a cycle (combustion 10 kPa of ~1.9 MPa, compression 5 kPa of ~0.8 MPa,
reservoir 100 Pa of ~13 kPa, buffer 200 Pa). Cycle-to-cycle variation: each cycle's combustion
energy is scaled by 1 + 0.02 N(0, 1) (Simulator.push_internal 'energy_scale').
"""
from __future__ import annotations

import numpy as np

from ..core.channels import SENSOR_NAMES, sample_index
from ..core.config import Config, load_config
from ..core.model import SampleBlock, Simulator
from ..core.runner import run_open_loop
from ..io.files import csv_rows, write_csv as write_rows
from .data import RunData, from_arrays, load_csv
from .effects import ActiveEffect

DEFAULT_NOISE_PA = {"combustion": 10e3, "compression": 5e3, "reservoir": 100.0, "buffer": 200.0}
DEFAULT_C2C = 0.02


def simulate_run(cycles: int = 16, effects: list[ActiveEffect] = (), cfg: Config | None = None,
                 seed: int = 0, noise: dict | None = None, c2c: float = DEFAULT_C2C,
                 overrides: dict | None = None, transforms=()) -> SampleBlock:
    """A whole run as one SampleBlock (measured = what the rig's DAQ would log)."""
    cfg = cfg if cfg is not None else load_config()
    noise = DEFAULT_NOISE_PA if noise is None else noise
    vals = {f"sensors.{s}_noise_pa": float(noise.get(s, 0.0)) for s in SENSOR_NAMES}
    for e in effects:
        vals.update(e.overrides(cfg))
    vals.update(overrides or {})
    cfg2 = cfg.with_values(vals)
    sim = Simulator(cfg2, seed=seed)
    for e in effects:
        e.install(sim)
    for fn in transforms:
        sim.sensors.add_transform(fn)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
    period = sample_index(1.0 / cfg2["controller.freq_hz"])
    if c2c > 0:
        for c in range(cycles):
            sim.push_internal(c * period, "energy_scale",
                              float(np.clip(1.0 + c2c * rng.standard_normal(), 0.5, 1.5)))
    blocks: list[SampleBlock] = []
    run_open_loop(cfg2, cycles, sim=sim, on_block=lambda block, _ev: blocks.append(block))
    return SampleBlock.concat(blocks)


def as_run(block: SampleBlock, source: str = "<synthetic>") -> RunData:
    """The block as a recorded run (the CSV's content: no buffer valve, no draw columns)."""
    r = from_arrays(block.t_s, block.measured, block.commands, source, has_buf_valve=False,
                    has_draw=False)
    r.commands[:, 4:] = 0.0
    return r


def write_csv(block: SampleBlock, path) -> None:
    """The block in `hiflpc simulate --out` format."""
    write_rows(path, csv_rows(block))


def make_run(path=None, **kw) -> RunData:
    """simulate_run(**kw), through a CSV file when `path` is given."""
    block = simulate_run(**kw)
    if path is None:
        return as_run(block)
    write_csv(block, path)
    return load_csv(path)


# --- the same run as another DAQ would have written it --------------------------------------

DAQ_UNITS = {"Pa": 1.0, "kPa": 1e3, "bar": 1e5, "psi": 6894.757293168361, "MPa": 1e6}


def write_daq_csv(block: SampleBlock, path, rate_hz: float = 5000.0, units=None,
                  gauge=(), time_unit: str = "ms", commands: bool = True,
                  start_s: float = 0.0, p_atm_pa: float = 101353.0, volts: bool = False,
                  sensors=("combustion", "compression", "reservoir", "buffer")) -> dict:
    """Write `block` as a rig's DAQ would have logged it and return the map (a dict for
    daq.parse_map): renamed columns ("Time [ms]", "P1 [kPa]", ...), pressures in `units`
    (sensor -> unit; kPa by default), `gauge` sensors relative to p_atm_pa, at `rate_hz`
    (below 10 kHz: every k-th sample, as a DAQ without an anti-alias filter samples the signal;
    above: band-limited interpolation of the 10 kHz record), commands as 0/5 V levels (volts)
    or 0/1, or none, from `start_s` on (a run picked up mid-operation), plus a spare column; only
    the `sensors` listed are logged (the buffer is optional to the map)."""
    from scipy.signal import resample_poly
    from fractions import Fraction
    units = dict(units or {})
    t = block.t_s
    x = block.measured
    cmd = block.commands
    ratio = Fraction(rate_hz / 10_000.0).limit_denominator(100)
    if ratio < 1:
        step = int(round(1 / ratio))
        if abs(1 / step - float(ratio)) > 1e-9:
            raise ValueError("below 10 kHz the rate must be 10 kHz / an integer")
        idx = np.arange(0, t.shape[0], step)
        tt, xx, cc = t[idx], x[idx], cmd[idx]
    elif ratio > 1:
        up = int(ratio)
        pad = 200   # the ends mirrored about their values (resample_poly pads with zeros)
        xp = np.concatenate([2 * x[:1] - x[pad:0:-1], x, 2 * x[-1:] - x[-2:-pad - 2:-1]])
        xx = resample_poly(xp, up, 1, axis=0)[pad * up:]
        n = (t.shape[0] - 1) * up + 1
        xx = xx[:n]
        tt = t[0] + np.arange(n) / rate_hz
        cc = np.repeat(cmd, up, axis=0)[:n]
    else:
        tt, xx, cc = t, x, cmd
    keep = tt >= start_s - 1e-12
    tt, xx, cc = tt[keep], xx[keep], cc[keep]
    names = {"combustion": "P1", "compression": "P2", "reservoir": "P3", "buffer": "P4"}
    cols, header, m = [], [], {"sensors": {}, "commands": {}}
    tscale = {"s": 1.0, "ms": 1e3}[time_unit]
    header.append(f"Time [{time_unit}]")
    cols.append(tt * tscale)
    m["time"] = {"column": header[0], "unit": time_unit}
    if gauge:
        m["ambient_pa"] = p_atm_pa
    for i, s in enumerate(("combustion", "compression", "reservoir", "buffer")):
        if s not in sensors:
            continue
        u = units.get(s, "kPa")
        g = s in gauge
        h = f"{names[s]} [{u}{'g' if g else ''}]"
        header.append(h)
        cols.append(((xx[:, i] - (p_atm_pa if g else 0.0)) / DAQ_UNITS[u]))
        m["sensors"][s] = {"column": h, "unit": u, "gauge": g}
    if commands:
        for j, c in enumerate(("spark", "air_inj", "fuel_inj", "exhaust")):
            h = f"DO{j}"
            header.append(h)
            lv = cc[:, j] * (5.0 if volts else 1.0)
            cols.append(lv)
            m["commands"][c] = {"column": h, **({"threshold": 2.5} if volts else {})}
    header.append("Spare [V]")
    cols.append(np.zeros_like(tt))
    a = np.column_stack(cols)
    fmt = ["%.6f" if time_unit == "ms" else "%.9f"] + ["%.6f"] * len(m["sensors"]) + \
          (["%g"] * 4 if commands else []) + ["%g"]
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, a, delimiter=",", fmt=fmt)
    return m
