"""An open-loop run without ROS: the RTW controller and the plant, period by period.

This is exactly what the ROS plant and controller nodes do in `fast` mode, period by period:
at the start of each controller period the controller sees the last sample of the previous
period and plans that period's commands; the plant then integrates it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from .channels import SAMPLE_DT_S, SENSOR_INDEX, sample_index
from .config import Config
from .controller import Controller
from .model import SampleBlock, Simulator
from .performance import CycleTracker, mean_cycle

_BUF = SENSOR_INDEX["buffer"]


@dataclass
class RunResult:
    cycles: list[dict]
    mean: dict
    sim_s: float
    wall_s: float
    stats: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"cycles": self.cycles, "mean": self.mean, "sim_s": self.sim_s,
                "wall_s": self.wall_s, "solver": self.stats}


def run_open_loop(cfg: Config, cycles: int, *, p_res0: float | None = None, seed: int = 0,
                  sim: Simulator | None = None, controller: Controller | None = None,
                  on_block: Callable[[SampleBlock, list], None] | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  draws: Sequence[tuple[float, float]] = ()) -> RunResult:
    """Run `cycles` cycles at the configured frequency; `on_block(block, events)` sees every
    controller period's samples and the commands planned for it. `draws`: (t_s, kg_s) of the
    robot's air draw, each from the sample nearest t_s."""
    t0 = time.perf_counter()
    sim = sim or Simulator(cfg, seed=seed, p_res0=p_res0)
    ctl = controller or Controller(cfg, cycles=cycles)
    tracker = CycleTracker(cfg)
    n_total = cycles * ctl.timing.period
    p_buf = None
    done = 0
    draw_events = sorted((sample_index(t), "draw_kg_s", float(v)) for t, v in draws)
    pending: list[SampleBlock] = []  # the tracker takes a cycle's periods at once (same result)
    per_feed = max(1, ctl.timing.period // sim.period)
    push = sim.push
    while sim.next_sample < n_total:
        k = sim.next_sample
        end = min(sim.period_end(), n_total)
        events = ctl.plan(k, end, p_buf)
        if draw_events and draw_events[0][0] < end:
            events = sorted(events + [e for e in draw_events if e[0] < end], key=lambda e: e[0])
            draw_events = [e for e in draw_events if e[0] >= end]
        for e in events:
            push(*e)
        block = sim.advance(end - k)
        pending.append(block)
        if len(pending) >= per_feed:
            tracker.feed(SampleBlock.concat(pending) if len(pending) > 1 else pending[0])
            pending = []
        p_buf = float(block.measured[-1, _BUF])
        if on_block is not None:
            on_block(block, events)
        if progress is not None and end * 20 // n_total > done:
            done = end * 20 // n_total
            progress(end, n_total)
    if pending:
        tracker.feed(SampleBlock.concat(pending) if len(pending) > 1 else pending[0])
    tracker.finish()
    wall = time.perf_counter() - t0
    acc, rej, ign, nfev, impacts = (int(x) for x in sim.stats)
    return RunResult(tracker.cycles, mean_cycle(tracker.cycles), n_total * SAMPLE_DT_S, wall,
                     {"accepted_steps": acc, "rejected_steps": rej, "ignitions": ign,
                      "rhs_evaluations": nfev, "steps_cut_at_stops": impacts})
