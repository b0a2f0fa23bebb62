"""Both sides of the lockstep in one process, exactly as the graph runs them, and the closed
loop's setpoint error measured that way (no ROS)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..core.channels import SAMPLE_DT_S, SENSOR_INDEX, sample_index
from ..core.config import Config, load_config
from ..core.controller import ClosedLoopSettings
from ..core.model import SampleBlock
from ..core.protocol import Request
from .controller import ControllerLogic
from .gate import CommandGate, counting_tokens
from .plant import PlantLogic, Step

@dataclass
class LockstepResult:
    cycles: list[dict]
    blocks: list[SampleBlock] = field(default_factory=list)
    fired: int = 0
    decisions: list = field(default_factory=list)
    requests: int = 0


def plant_request(plant: PlantLogic, gate: CommandGate) -> Request:
    """The plant's next request, as its `sample_hold` carries it: span, sensors, token, the
    controller in charge, the actuators' levels."""
    k_from, k_until = plant.request()
    m = plant.last_measured
    return Request(k_from, k_until, None if m is None else tuple(float(x) for x in m),
                   gate.issue(k_from, k_until), gate.paired or 0,
                   tuple(float(x) for x in plant.last_levels))


def run_lockstep(cfg: Config, end_k: int, controller: ControllerLogic | None = None, *,
                 seed: int = 0, batch_samples: int = 100, lookahead: int = 0,
                 draws: Sequence[tuple[float, float]] = (),
                 on_step: Callable[[Step], None] | None = None,
                 keep_blocks: bool = False) -> LockstepResult:
    """PlantLogic + ControllerLogic exchanging requests and commands as the graph does.

    `draws`: (t_s, kg_s) reservoir draws, each applied (like a `reservoir/draw` message)
    once the plant has simulated to t_s, i.e. from the first sample it holds no commands for.
    """
    plant = PlantLogic(cfg, seed=seed, batch_samples=batch_samples, end_k=end_k)
    ctl = controller or ControllerLogic(cfg)
    gate = CommandGate(tokens=counting_tokens())
    pending_draws = sorted(draws)
    res = LockstepResult([])
    res.requests = 0
    while not plant.finished:
        while pending_draws and sample_index(pending_draws[0][0]) <= plant.sim.next_sample:
            plant.push_draw(pending_draws.pop(0)[1])
        if not plant.can_step():
            req = plant_request(plant, gate)
            batch, _ = ctl.respond(req, lookahead)
            batch = gate.admit(batch)
            if batch is not None and plant.accept(batch):
                gate.taken(batch)
            res.requests += 1
            continue
        step = plant.step()
        res.cycles += step.cycles
        if keep_blocks:
            res.blocks.append(step.block)
        if on_step is not None:
            on_step(step)
    res.fired = ctl.fired
    res.decisions = list(ctl.decisions)
    return res


# --- the closed loop's setpoint error, measured without ROS ---------------------------------

DRAW_PROFILE = ((0.0, 0.0), (10.0, 2.0e-5), (20.0, 4.0e-5), (30.0, 1.0e-5))


def setpoint_error(t_s: np.ndarray, p_res: np.ndarray, setpoint: float, settle_s: float,
                   draws: Sequence[tuple[float, float]] = DRAW_PROFILE) -> dict:
    """Error statistics of the reservoir sensor against the setpoint after `settle_s`, overall
    and per draw segment (each segment from 2 s after its draw change)."""
    e = p_res - setpoint
    m = t_s >= settle_s
    out = {"setpoint_pa": setpoint, "settle_s": settle_s,
           "rms_pa": float(np.sqrt(np.mean(e[m] ** 2))), "mean_pa": float(e[m].mean()),
           "max_abs_pa": float(np.abs(e[m]).max()), "segments": []}
    bounds = [t for t, _ in draws] + [float(t_s[-1]) + 1e-9]
    for (t0, kg_s), t1 in zip(draws, bounds[1:]):
        s = (t_s >= max(t0 + 2.0, settle_s)) & (t_s < t1)
        if s.any():
            out["segments"].append({"from_s": t0, "to_s": t1, "draw_kg_s": kg_s,
                                    "rms_pa": float(np.sqrt(np.mean(e[s] ** 2))),
                                    "mean_pa": float(e[s].mean())})
    return out


def closed_loop_experiment(cfg: Config | None = None, *, setpoint_pa: float = 4.5e5,
                           p_res0: float = 4.0e5, duration_s: float = 40.0,
                           settle_s: float = 5.0, draws=DRAW_PROFILE,
                           lookahead: int = 9) -> dict:
    """The closed-loop controller in lockstep with the Simulator under a changing draw."""
    cfg = (cfg or load_config()).with_values({"initial.p_res_pa": p_res0})
    ctl = ControllerLogic(cfg, mode="closed_loop", closed=ClosedLoopSettings(setpoint_pa))
    p = []
    res = run_lockstep(cfg, sample_index(duration_s), ctl, lookahead=lookahead, draws=draws,
                       on_step=lambda s: p.append(s.block.measured[:, SENSOR_INDEX["reservoir"]]))
    p_res = np.concatenate(p)
    out = setpoint_error(np.arange(p_res.size) * SAMPLE_DT_S, p_res, setpoint_pa, settle_s, draws)
    out.update(cycles_fired=res.fired, duration_s=duration_s, p_res0_pa=p_res0)
    return out
