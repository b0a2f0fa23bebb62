"""A rosbag2 bag of the graph as a recorded run, through the project's bag reader.

`hiflpc_ros.bag.bag_samples` assembles the plant's `pressures` and `state` topics into
per-sample columns. The diagnosis takes from them only what a rig records: the three chamber
sensors, the buffer sensor (`p_buf_measured_pa`) and the command levels as applied; a bag also
carries the buffer regulating valve and the robot's draw, so neither has to be reconstructed.
The model's own states in the bag (the emulator's truth) are never used.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.channels import C, COMMAND_NAMES, N_COMMANDS
from .data import DataError, RunData


def read_bag(path: str | os.PathLike, namespace: str | None = None) -> RunData:
    try:
        from ..bag import BagError, bag_samples
    except ImportError as exc:  # pragma: no cover - the bag module ships with the package
        raise DataError(f"{path}: cannot read bags: {exc}") from None
    p = Path(path)
    if p.is_file() and p.suffix in (".mcap", ".db3"):
        p = p.parent  # a bag's storage file: the bag is its directory
    try:
        cols = bag_samples(p, namespace)
    except BagError as exc:
        raise DataError(str(exc)) from None
    need = ("t_s", "p_comb_pa", "p_comp_pa", "p_res_pa", "p_buf_measured_pa") + COMMAND_NAMES
    missing = [c for c in need if c not in cols]
    if missing:
        raise DataError(f"{p}: the bag lacks {', '.join(missing)}")
    t = np.asarray(cols["t_s"], float)
    if t.size == 0:
        raise DataError(f"{p}: the bag holds no samples")
    measured = np.column_stack([cols["p_comb_pa"], cols["p_comp_pa"], cols["p_res_pa"],
                                cols["p_buf_measured_pa"]]).astype(float)
    cmds = np.zeros((t.size, N_COMMANDS))
    for c in COMMAND_NAMES:
        cmds[:, C[c]] = cols[c]
    return RunData(str(p), t, measured, cmds, has_buf_valve=True, has_draw=True,
                   meta={"format": "rosbag2"})
