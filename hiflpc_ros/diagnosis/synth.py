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
