"""The plant's and the controller's side of the lockstep protocol, without ROS.

The ROS nodes (hiflpc_ros.nodes.plant / .controller) are thin wrappers around `PlantLogic`
and `ControllerLogic`; `run_lockstep` wires the two together in one process exactly as the
graph does, period by period:

  1. the plant asks for commands for the next controller period [k_from, k_until) and sends
     what the four sensors read at its last sample (`sample_hold`);
  2. the controller plans that period from the sensor sample (`commands`);
  3. the plant integrates the period (never past the commands it holds) and goes to 1.

This is the order `core.runner.run_open_loop` uses, so an open-loop run gives the same samples
here, on the graph in `fast` mode, on the graph in `realtime` mode and in `hiflpc simulate`.

Guarded look-ahead (`ControllerLogic.respond(req, lookahead=n)`): the answer may also hold the
next n periods as the controller would plan them if no reading changed its decisions, each
guarded by the readings under which that is so (the buffer regulator's no-change band, the
closed loop's no-fire band). The plant uses them period by period while the guards hold at
each boundary and otherwise asks again from there; the controller keeps its state at every
boundary and re-plans from the one asked for. The commands are exactly those of a one-period
lockstep, with one round trip per n + 1 periods.

The controller has two modes: `open_loop` (the seed's Real-Time Workshop diagram: the cycle's
timed pulses at a fixed frequency plus the buffer tank's on/off regulator) and `closed_loop`
(beyond the seed: hold a reservoir pressure setpoint by choosing, every controller period,
whether to start a cycle, and scaling the injection durations with the error).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from .core.channels import SAMPLE_DT_S, SENSOR_NAMES, STATE_NAMES
from .core.config import Config, ConfigError
from .core.controller import BufferRegulator, CycleTiming
from .core.model import CommandError, SampleBlock, Simulator, pack_params, sample_index
from .core.performance import CycleTracker
from .ros_io import (FLOW_SOURCES, CommandBatch, Event, Guard, MessageError, Request,
                     check_event)

_SI = {n: i for i, n in enumerate(SENSOR_NAMES)}

# --- which parameters each node owns, and which can change while it runs ------------------

SYNC_KEY = "controller.period_s"  # the plant's integration/sync grid (the plant owns it)


def plant_keys(cfg: Config) -> list[str]:
    """Config keys the plant declares: everything but the controller's, plus the sync grid."""
    return [k for k in cfg if not k.startswith("controller.") or k == SYNC_KEY]


def controller_keys(cfg: Config) -> list[str]:
    return [k for k in cfg if k.startswith("controller.") and k != SYNC_KEY]


# Plant keys that change the state's meaning or the sample grid: set at start-up only.
PLANT_RESTART_PREFIXES = ("gas.", "chambers.", "initial.")
PLANT_RESTART_KEYS = frozenset({"buffer.v_m3", "combustion.ignition_delay_s", SYNC_KEY})


def plant_restart_only(key: str) -> bool:
    return key in PLANT_RESTART_KEYS or key.startswith(PLANT_RESTART_PREFIXES)


# --- plant ----------------------------------------------------------------------------------

@dataclass
class Batch:
    """Consecutive samples to publish together (one `pressures` / `state` message)."""
    k0: int
    true: np.ndarray
    measured: np.ndarray
    commands: np.ndarray
    flows: np.ndarray  # (n, len(FLOW_SOURCES)) period-mean mass flows

    @property
    def n(self) -> int:
        return self.true.shape[0]

    @property
    def k_end(self) -> int:
        return self.k0 + self.n

    @property
    def t_s(self) -> np.ndarray:
        return (self.k0 + np.arange(self.n)) * SAMPLE_DT_S


@dataclass
class Step:
    """What one integrated controller period produced."""
    block: SampleBlock
    batches: list[Batch]
    cycles: list[dict]
    finished: bool


_ACC = np.array([STATE_NAMES.index(n) for n, _ in FLOW_SOURCES], dtype=np.int64)


def accumulators(sim: Simulator) -> np.ndarray:
    """The mass accumulators (FLOW_SOURCES) at the end of the integrated span."""
    return sim.y[_ACC].copy()


class PlantOutputs:
    """Turns consecutive SampleBlocks into what the plant publishes: batches of
    `batch_samples` samples (with period-mean mass flows) and completed cycles."""

    def __init__(self, cfg: Config, batch_samples: int = 100, acc0: np.ndarray | None = None,
                 k0: int = 0):
        self.tracker = CycleTracker(cfg)
        self.batch_samples = int(batch_samples)
        self._acc = np.zeros(len(_ACC)) if acc0 is None else np.array(acc0, dtype=float)
        self._acc_k = k0
        self._flows = np.zeros(len(_ACC))
        self._pending: list[Batch] = []
        self._pending_n = 0

    def feed(self, block: SampleBlock, acc: np.ndarray, acc_k: int,
             final: bool = False) -> Step:
        """`acc`: accumulators at sample `acc_k` (the end of the span integrated so far)."""
        if acc_k != self._acc_k:
            self._flows = (acc - self._acc) / ((acc_k - self._acc_k) * SAMPLE_DT_S)
            self._acc, self._acc_k = np.array(acc, dtype=float), acc_k
        cycles = self.tracker.feed(block)
        self._pending.append(Batch(block.k0, block.true, block.measured, block.commands,
                                   np.broadcast_to(self._flows, (block.n, len(_ACC)))))
        self._pending_n += block.n
        if final:
            cycles = cycles + self.tracker.finish()
        return Step(block, self._take_batches(final), cycles, final)

    def _take_batches(self, flush: bool) -> list[Batch]:
        n_b = self.batch_samples
        if self._pending_n < n_b and not (flush and self._pending_n):
            return []
        p = self._pending
        whole = p[0] if len(p) == 1 else Batch(
            p[0].k0, np.concatenate([b.true for b in p]), np.concatenate([b.measured for b in p]),
            np.concatenate([b.commands for b in p]), np.concatenate([b.flows for b in p]))
        out = []
        a = 0
        while whole.n - a >= n_b or (flush and whole.n - a > 0):
            b = min(a + n_b, whole.n)
            out.append(Batch(whole.k0 + a, whole.true[a:b], whole.measured[a:b],
                             whole.commands[a:b], whole.flows[a:b]))
            a = b
        rest = Batch(whole.k0 + a, whole.true[a:], whole.measured[a:], whole.commands[a:],
                     whole.flows[a:])
        self._pending = [rest] if rest.n else []
        self._pending_n = rest.n
        return out


class PlantLogic:
    """The Simulator behind the lockstep: holds commands, integrates, batches the output."""

    def __init__(self, cfg: Config, seed: int = 0, batch_samples: int = 100,
                 end_k: int | None = None):
        self.cfg = cfg
        self.sim = Simulator(cfg, seed=seed)
        self.outputs = PlantOutputs(cfg, batch_samples, accumulators(self.sim), self.sim.k)
        self.horizon = 0               # commands are complete for samples < horizon
        self.end_k = end_k if end_k and end_k > 0 else None
        self.finished = False
        self.last_measured: np.ndarray | None = None
        self._spec = None              # look-ahead: (k_spec, events, guards)
        self.lookahead_used = 0        # look-ahead periods taken
        self.lookahead_dropped = 0     # look-aheads ended by a guard

    @property
    def batch_samples(self) -> int:
        return self.outputs.batch_samples

    @batch_samples.setter
    def batch_samples(self, n: int) -> None:
        self.outputs.batch_samples = int(n)

    # lockstep -------------------------------------------------------------------------------
    def request(self) -> tuple[int, int]:
        """The span [k_from, k_until) the plant needs commands for next."""
        k = self.sim.next_sample
        end = self.sim.period_end()
        if self.end_k is not None:
            end = min(end, self.end_k)
        return k, end

    def can_step(self) -> bool:
        """Whether the next period's commands are held (taking the next period of a
        look-ahead if its guards hold: then its commands are applied)."""
        if self.finished:
            return False
        k, end = self.request()
        if end <= k:
            return False
        if self.horizon >= end:
            return True
        if self._spec is not None and k == self.horizon:
            self._take_lookahead(k, end)
        return self.horizon >= end

    def _take_lookahead(self, k: int, end: int) -> None:
        spec_end, events, guards = self._spec
        ok = spec_end >= end and self.last_measured is not None
        if ok:
            for kg, sensor, lo, hi in guards:
                if k < kg < end:
                    ok = False  # a guard inside this period: the grids do not match
                    break
                if kg == k and not lo <= self.last_measured[_SI[sensor]] <= hi:
                    ok = False
                    break
        if not ok:
            self._spec = None
            self.lookahead_dropped += 1
            return
        now = [e for e in events if e[0] < end]
        for kk, ch, v in now:
            self.sim.push(kk, ch, v)
        self.horizon = end
        rest = [e for e in events if e[0] >= end]
        self._spec = (spec_end, rest, [g for g in guards if g[0] >= end]) if spec_end > end else None
        self.lookahead_used += 1

    def accept(self, batch: CommandBatch) -> bool:
        """Take a validated `commands` message. False: a repeat of commands already held;
        MessageError: it does not continue the held commands (nothing is applied)."""
        if batch.k_until <= self.horizon:
            return False
        if batch.k_from != self.horizon:
            raise MessageError(
                f"commands for [{batch.k_from * SAMPLE_DT_S:.4f}, {batch.k_until * SAMPLE_DT_S:.4f}) s "
                f"do not continue the commands held through {self.horizon * SAMPLE_DT_S:.4f} s")
        for k, ch, v in batch.events + batch.spec_events:
            check_event(ch, v)
        try:
            for k, ch, v in batch.events:
                self.sim.push(k, ch, v)
        except CommandError as exc:  # pre-checked above; would mean a core rule changed
            raise MessageError(str(exc)) from None
        self.horizon = batch.k_until
        self._spec = None
        if batch.k_spec is not None and batch.k_spec > batch.k_until:
            self._spec = (batch.k_spec, list(batch.spec_events), list(batch.guards))
        return True

    def push_draw(self, kg_s: float) -> int:
        """Apply a reservoir draw from the first sample the plant holds no commands for."""
        k = max(self.horizon, self.sim.k)
        check_event("draw_kg_s", float(kg_s))
        self.sim.push(k, "draw_kg_s", float(kg_s))
        return k

    def integrate(self) -> SampleBlock:
        """Integrate the next period (only when `can_step()`); `outputs_of` it next. Split
        from `step` so that the next request can go out before the output is assembled."""
        k, end = self.request()
        if not self.can_step():
            raise RuntimeError("the plant holds no commands for the next period")
        block = self.sim.advance(end - k)
        self.last_measured = block.measured[-1].copy()
        if self.end_k is not None and self.sim.next_sample >= self.end_k:
            self.finished = True
        self._acc_now = accumulators(self.sim), self.sim.k
        return block

    def outputs_of(self, block: SampleBlock) -> Step:
        acc, acc_k = self._acc_now
        return self.outputs.feed(block, acc, acc_k, self.finished)

    def step(self) -> Step:
        """Integrate the next period and assemble what it publishes."""
        return self.outputs_of(self.integrate())

    # run-time parameters ------------------------------------------------------------------
    def apply_config(self, new: Config, changed: Iterable[str]) -> None:
        """Use `new` from the next period on; ConfigError for keys that need a restart."""
        changed = [k for k in changed if new[k] != self.cfg[k]]
        for k in changed:
            if plant_restart_only(k):
                raise ConfigError(f"'{k}' can only be set at start-up (restart the plant)", k)
        if not changed:
            return
        physics = [k for k in changed if not k.startswith("sensors.")]
        params = pack_params(new) if physics else None  # may raise ConfigError
        s = self.sim.sensors
        for i, name in enumerate(SENSOR_NAMES):
            s.noise[i] = new[f"sensors.{name}_noise_pa"]
            fc = new[f"sensors.{name}_bandwidth_hz"]
            s.alpha[i] = math.exp(-2.0 * math.pi * fc * SAMPLE_DT_S) if fc > 0 else 0.0
        if params is not None:
            self.sim.params = params
        self.sim.cfg = new
        self.cfg = new


# --- controller -----------------------------------------------------------------------------

MODES = ("open_loop", "closed_loop")


@dataclass(frozen=True)
class ClosedLoopSettings:
    """Closed-loop firing: fire when the reservoir reads below the setpoint and the previous
    cycle is over; injection durations x clip(1 + gain * error / setpoint, min, max), where
    max is lowered (with the cycle timing) as far as needed for the cycle to fit its period."""
    setpoint_pa: float = 5.0e5
    gain: float = 4.0
    scale_min: float = 0.8
    scale_max: float = 1.5

    def check(self) -> None:
        if not 1e5 <= self.setpoint_pa <= 1.5e6:
            raise ConfigError(f"'setpoint_pa' = {self.setpoint_pa} is outside its allowed range "
                              "[100000, 1.5e+06]", "setpoint_pa")
        if not 0.0 <= self.gain <= 100.0:
            raise ConfigError(f"'injection_gain' = {self.gain} is outside [0, 100]", "injection_gain")
        if not 0.1 <= self.scale_min <= self.scale_max <= 3.0:
            raise ConfigError("need 0.1 <= injection_scale_min <= injection_scale_max <= 3",
                              "injection_scale_max")


class ControllerLogic:
    """The RTW controller as the lockstep's planner; start/stop on demand; closed loop."""

    def __init__(self, cfg: Config, *, mode: str = "open_loop", cycles: int | None = None,
                 autostart: bool = True, closed: ClosedLoopSettings | None = None):
        if mode not in MODES:
            raise ConfigError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}", "mode")
        self.mode = mode
        self.closed = closed or ClosedLoopSettings()
        self.closed.check()
        self._initial = (cycles, autostart)
        self.set_config(cfg)
        self.reset(0)

    # configuration ----------------------------------------------------------------------------
    def set_config(self, cfg: Config) -> None:
        """New controller timings for cycles that start from now on (ConfigError if invalid)."""
        timing = CycleTiming.from_config(cfg)
        reg = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
        cap = self._scale_cap(cfg, self.closed)
        old = getattr(self, "regulator", None)
        if old is not None:
            reg.open = old.open
        self.cfg, self.timing, self.regulator = cfg, timing, reg
        self.scale_cap = cap
        self._scaled: dict[float, CycleTiming] = {}

    def set_mode(self, mode: str, closed: ClosedLoopSettings | None = None) -> None:
        if mode not in MODES:
            raise ConfigError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}", "mode")
        closed = closed or self.closed
        closed.check()
        self.scale_cap = self._scale_cap(self.cfg, closed)
        self.mode, self.closed = mode, closed
        self._scaled = {}

    def _scale_cap(self, cfg: Config, closed: ClosedLoopSettings) -> float:
        """The largest injection scale <= scale_max whose cycle still fits the period."""
        hi = closed.scale_max
        while hi > 1.0:
            try:
                self._timing_for(cfg, hi)
                return hi
            except ConfigError:
                hi = round(hi - 0.05, 2)
        return 1.0

    @staticmethod
    def _timing_for(cfg: Config, scale: float) -> CycleTiming:
        if scale == 1.0:
            return CycleTiming.from_config(cfg)
        return CycleTiming.from_config(cfg.with_values({
            "controller.fuel_dur_s": min(cfg.specs["controller.fuel_dur_s"].max,
                                         cfg["controller.fuel_dur_s"] * scale),
            "controller.air_dur_s": min(cfg.specs["controller.air_dur_s"].max,
                                        cfg["controller.air_dur_s"] * scale)}))

    def reset(self, k: int) -> None:
        """Back to the start-up state, the plant being at sample k."""
        cycles, autostart = self._initial
        self.regulator.open = False
        self.remaining = cycles if cycles else None   # None: unlimited
        self.next_slot: int | None = k if autostart else None
        self.busy_until = k            # the running cycle's slot ends here
        self.pending: list[Event] = []
        self._fire: list[int] = []
        self.next_k = k
        self._cache: OrderedDict[tuple[int, int], CommandBatch] = OrderedDict()
        self._snapshots: dict[int, tuple] = {}
        self.fired = 0
        self.decisions: list[tuple[int, float | None, float]] = []  # (k0, p_res, scale)

    def _snapshot(self) -> tuple:
        return (self.regulator.open, self.remaining, self.next_slot, self.busy_until,
                list(self.pending), self.fired, len(self.decisions))

    def _restore(self, snap: tuple, k: int) -> None:
        (self.regulator.open, self.remaining, self.next_slot, self.busy_until, pending,
         self.fired, n_dec) = snap
        self.pending = list(pending)
        del self.decisions[n_dec:]
        self.next_k = k

    # requests from the robot -------------------------------------------------------------------
    def fire(self, n: int) -> None:
        """n > 0: fire n cycles; 0: stop; n < 0: fire until stopped (from the next period
        planned)."""
        self._fire.append(int(n))

    # the lockstep ----------------------------------------------------------------------------
    def respond(self, req: Request, lookahead: int = 0) -> tuple[CommandBatch, str]:
        """The commands answering a plant request, and how it was handled: 'new', 'repeat'
        (asked again: the same answer), 'guard' (the plant stopped a look-ahead at a failed
        guard: re-planned from there), 'jump' (the plant is ahead of this controller) or
        'restart' (the plant went back: the controller starts over).

        With lookahead = n > 0 the answer also holds the next n periods (of the request's
        length) as planned with no sensor news, each guarded by the readings under which the
        controller's decision at its start would be exactly that (see ros_io commands)."""
        key = (req.k_from, req.k_until)
        if key in self._cache:
            return self._cache[key], "repeat"
        status = "new"
        if req.k_from != self.next_k and req.k_from in self._snapshots:
            self._restore(self._snapshots[req.k_from], req.k_from)
            status = "guard"
        elif req.k_from < self.next_k:
            self.reset(req.k_from)
            status = "restart"
        elif req.k_from > self.next_k:
            status = "jump"
            self.pending = [e for e in self.pending if e[0] >= req.k_from]
            if self.next_slot is not None and self.next_slot < req.k_from:
                if self.mode == "open_loop":
                    T = self.timing.period
                    self.next_slot += -(-(req.k_from - self.next_slot) // T) * T
                else:
                    self.next_slot = req.k_from
        self._snapshots = {}
        events, _ = self._plan(req.k_from, req.k_until, req.sensor("buffer"),
                               req.sensor("reservoir"), speculative=False)
        k, n = req.k_until, req.k_until - req.k_from
        spec: list[Event] = []
        guards: list[Guard] = []
        for _ in range(max(0, int(lookahead))):
            self._snapshots[k] = self._snapshot()
            ev, g = self._plan(k, k + n, None, None, speculative=True)
            spec += ev
            guards += g
            k += n
        self.next_k = k
        batch = CommandBatch(req.k_from, req.k_until, tuple(events),
                             k if k > req.k_until else None, tuple(spec), tuple(guards))
        self._cache[key] = batch
        while len(self._cache) > 32:
            self._cache.popitem(last=False)
        return batch, status

    def plan(self, k_from: int, k_to: int, p_buf: float | None,
             p_res: float | None) -> list[Event]:
        """Commands taking effect in [k_from, k_to), in time order (cf. RtwController.plan)."""
        return self._plan(k_from, k_to, p_buf, p_res, speculative=False)[0]

    def _plan(self, k_from: int, k_to: int, p_buf: float | None, p_res: float | None,
              speculative: bool) -> tuple[list[Event], list[Guard]]:
        """One period. Speculative: as planned without the readings at k_from, plus the
        guards under which the decisions with them would be the same."""
        ev: list[Event] = []
        guards: list[Guard] = []
        if speculative:  # the regulator leaves the valve as it is iff ...
            r = self.regulator
            guards.append((k_from, "buffer", -math.inf, r.p_off) if r.open
                          else (k_from, "buffer", r.p_on, math.inf))
        elif p_buf is not None:
            v = self.regulator.decide(p_buf)
            if v is not None:
                ev.append((k_from, "buf_valve", v))
        for n in self._fire:
            if n == 0:
                self.next_slot = None
            else:
                self.remaining = n if n > 0 else None
                if self.next_slot is None:
                    self.next_slot = max(k_from, self.busy_until)
        self._fire = []
        if self.mode == "open_loop":
            self._slots_open_loop(k_to)
        else:
            g = self._slot_closed_loop(k_from, k_to, p_res, speculative)
            if g is not None:
                guards.append(g)
        ev += [e for e in self.pending if k_from <= e[0] < k_to]
        self.pending = [e for e in self.pending if e[0] >= k_to]
        return sorted(ev, key=lambda e: e[0]), guards

    def _start_cycle(self, k0: int, timing: CycleTiming) -> None:
        self.pending += timing.events(k0)
        self.fired += 1
        self.busy_until = k0 + timing.period
        if self.remaining is not None:
            self.remaining -= 1

    def _slots_open_loop(self, k_to: int) -> None:
        while self.next_slot is not None and self.next_slot < k_to:
            if self.remaining is not None and self.remaining <= 0:
                self.next_slot = None
                break
            k0 = self.next_slot
            self._start_cycle(k0, self.timing)
            self.next_slot = k0 + self.timing.period

    def _slot_closed_loop(self, k_from: int, k_to: int, p_res: float | None,
                          speculative: bool) -> Guard | None:
        """Fire a cycle in this period if the reservoir reads below the setpoint. Speculative:
        no cycle, guarded by the reservoir staying at or above the setpoint."""
        if self.next_slot is None:
            return None
        if self.remaining is not None and self.remaining <= 0:
            self.next_slot = None
            return None
        k0 = max(self.next_slot, k_from)
        if k0 >= k_to:
            return None
        sp = self.closed.setpoint_pa
        if speculative:
            return (k_from, "reservoir", sp, math.inf)
        if p_res is not None and p_res >= sp:
            return None  # above the setpoint: no cycle this period; look again next period
        if p_res is None:
            scale = 1.0
        else:
            s = self.closed
            hi = self.scale_cap
            scale = min(hi, max(min(s.scale_min, hi), 1.0 + s.gain * (sp - p_res) / sp))
            scale = round(scale, 2)
        timing = self._scaled.get(scale)
        if timing is None:
            timing = self._scaled[scale] = self._timing_for(self.cfg, scale)
        self.decisions.append((k0, p_res, scale))
        self._start_cycle(k0, timing)
        self.next_slot = k0 + timing.period
        return None


# --- both sides in one process ------------------------------------------------------------

@dataclass
class LockstepResult:
    cycles: list[dict]
    blocks: list[SampleBlock] = field(default_factory=list)
    fired: int = 0
    decisions: list = field(default_factory=list)
    requests: int = 0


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
    pending_draws = sorted(draws)
    res = LockstepResult([])
    res.requests = 0
    while not plant.finished:
        while pending_draws and sample_index(pending_draws[0][0]) <= plant.sim.next_sample:
            plant.push_draw(pending_draws.pop(0)[1])
        if not plant.can_step():
            k_from, k_until = plant.request()
            m = plant.last_measured
            req = Request(k_from, k_until, None if m is None else tuple(float(x) for x in m))
            batch, _ = ctl.respond(req, lookahead)
            plant.accept(batch)
            res.requests += 1
            continue
        step = plant.step()
        res.cycles += step.cycles
        if keep_blocks:
            res.blocks.append(step.block)
        if on_step is not None:
            on_step(step)
    res.fired = ctl.fired
    res.decisions = ctl.decisions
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
    from .core.config import load_config
    cfg = (cfg or load_config()).with_values({"initial.p_res_pa": p_res0})
    ctl = ControllerLogic(cfg, mode="closed_loop", closed=ClosedLoopSettings(setpoint_pa))
    p = []
    res = run_lockstep(cfg, sample_index(duration_s), ctl, lookahead=lookahead, draws=draws,
                       on_step=lambda s: p.append(s.block.measured[:, _SI["reservoir"]]))
    p_res = np.concatenate(p)
    out = setpoint_error(np.arange(p_res.size) * SAMPLE_DT_S, p_res, setpoint_pa, settle_s, draws)
    out.update(cycles_fired=res.fired, duration_s=duration_s, p_res0_pa=p_res0)
    return out


def _print_error(label: str, e: dict) -> None:
    print(f"{label}: setpoint {e['setpoint_pa'] / 1e3:.0f} kPa, after {e['settle_s']:g} s: "
          f"rms error {e['rms_pa'] / 1e3:.2f} kPa, mean {e['mean_pa'] / 1e3:+.2f} kPa, "
          f"max |error| {e['max_abs_pa'] / 1e3:.2f} kPa; {e.get('cycles_fired', '?')} cycles")
    for s in e["segments"]:
        print(f"  draw {s['draw_kg_s']:.1e} kg/s ({s['from_s']:g}-{s['to_s']:.0f} s): rms "
              f"{s['rms_pa'] / 1e3:.2f} kPa, mean {s['mean_pa'] / 1e3:+.2f} kPa")


if __name__ == "__main__":  # python -m hiflpc_ros.lockstep: the closed loop, ROS-free
    import argparse
    import json
    ap = argparse.ArgumentParser(description="closed-loop setpoint error under a changing draw")
    ap.add_argument("--setpoint", type=float, default=4.5e5)
    ap.add_argument("--p-res0", type=float, default=4.0e5)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    r = closed_loop_experiment(setpoint_pa=a.setpoint, p_res0=a.p_res0, duration_s=a.duration)
    print(json.dumps(r, indent=1)) if a.json else _print_error("closed loop (ROS-free)", r)
