"""Cycles and their phases, from the recorded commands and the pump valve's physical events.

A cycle starts at the first injector opening after a spark (or the first of the run, as in
core.performance.CycleTracker) and ends where the next one starts. Within it:

    injection   first injector opening -> spark (rising edge)
    combustion  spark -> pump check valve opens  (burn, expansion, compression of the pump charge)
    pumping     pump check valve open -> closed   (delivery into the reservoir)
    return      pump check valve closed -> next cycle (exhaust, piston return, intake)

The valve events are the nominal model's (its check-valve lift during the replay of the
recorded commands): the rig has no lift sensor, and a segmentation taken from the model is the
same for the data and for every candidate, so that the phases compare like with like. A cycle
whose model valve never opens has no pumping phase (combustion runs until the exhaust opens).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.channels import C

PHASES = ("injection", "combustion", "pumping", "return")


@dataclass(frozen=True)
class Cycle:
    index: int
    start: int
    spark: int
    pump_open: int
    pump_close: int
    end: int
    complete: bool

    @property
    def length(self) -> int:
        return self.end - self.start

    def bounds(self) -> tuple[int, int, int, int, int]:
        return self.start, self.spark, self.pump_open, self.pump_close, self.end


def _rising(x: np.ndarray) -> np.ndarray:
    on = x > 0
    return np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))


def cycle_starts(commands: np.ndarray) -> list[int]:
    inj = (commands[:, C["air_inj"]] > 0) | (commands[:, C["fuel_inj"]] > 0)
    edges = sorted([(int(i), 1) for i in _rising(inj.astype(float))]
                   + [(int(i), 0) for i in _rising(commands[:, C["spark"]])])
    starts, armed = [], True
    for i, is_inj in edges:
        if is_inj and armed:
            starts.append(i)
            armed = False
        elif not is_inj:
            armed = True
    return starts


def segment(commands: np.ndarray, x_check: np.ndarray) -> list[Cycle]:
    """The cycles of a run; `x_check` is the (nominal model's) pump check valve lift."""
    n = commands.shape[0]
    starts = cycle_starts(commands)
    spark_edges = _rising(commands[:, C["spark"]])
    exh_edges = _rising(commands[:, C["exhaust"]])
    bounds = starts + [n]
    lengths = np.diff(bounds)
    typical = float(np.median(lengths[:-1])) if len(lengths) > 1 else float(lengths[0]) if len(lengths) else 0.0
    out = []
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        sp = spark_edges[(spark_edges >= a) & (spark_edges < b)]
        s = int(sp[0]) if sp.size else b
        lift = np.flatnonzero(x_check[s:b] > 0.0)
        if lift.size:
            po = s + int(lift[0])
            shut = np.flatnonzero(x_check[po:b] <= 0.0)
            pc = po + int(shut[0]) if shut.size else b
        else:
            ex = exh_edges[(exh_edges >= s) & (exh_edges < b)]
            po = pc = int(ex[0]) if ex.size else b
        complete = (b - a) >= 0.9 * typical and sp.size > 0
        out.append(Cycle(i, a, s, po, pc, b, bool(complete)))
    return out


def labels(cycles: list[Cycle], n: int) -> np.ndarray:
    """Phase index (PHASES) of every sample; -1 before the first cycle."""
    lab = np.full(n, -1, dtype=np.int8)
    for c in cycles:
        a, s, po, pc, b = c.bounds()
        lab[a:s] = 0
        lab[s:po] = 1
        lab[po:pc] = 2
        lab[pc:b] = 3
    return lab


def aligned_labels(cycles: list[Cycle], lab: np.ndarray, length: int) -> np.ndarray:
    """One phase label per sample offset from cycle start, by majority over `cycles`."""
    stack = np.stack([lab[c.start:c.start + length] for c in cycles])
    counts = np.stack([(stack == p).sum(axis=0) for p in range(len(PHASES))])
    return counts.argmax(axis=0).astype(np.int8)
