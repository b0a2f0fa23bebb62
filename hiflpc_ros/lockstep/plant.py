"""The plant's side of the lockstep: hold commands, integrate whole periods, batch the output.

`PlantLogic` is what the plant node runs: it asks for the commands of each controller period
(`request`), takes them (`accept`, or a guarded look-ahead period by period), integrates
(`integrate`) and turns the samples into what the plant publishes (`outputs_of`: batches with
period-mean mass flows, completed cycles). `step_messages` builds those messages, the one
generator both the node and the bag sink (`hiflpc simulate --bag`) publish from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np

from ..core.channels import (FLOW_SOURCES, N_COMMANDS, PRESSURE_SENSORS, SAMPLE_DT_S,
                             SENSOR_INDEX, STATE_NAMES)
from ..core.config import Config
from ..core.model import SampleBlock, Simulator
from ..core.performance import CycleTracker
from ..core.protocol import CommandBatch, CommandError, MessageError, check_event
from ..io import codec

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
        t = self.__dict__.get("_t_s")
        if t is None:
            t = self.__dict__["_t_s"] = (self.k0 + np.arange(self.n)) * SAMPLE_DT_S
        return t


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
        self.tracker = CycleTracker(cfg, keep=False)   # each cycle is reported once, then gone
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
        # the command levels held at the last sample integrated (the actuators' state)
        self.last_levels = self.sim.u[:N_COMMANDS].copy()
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
                if kg == k and not lo <= self.last_measured[SENSOR_INDEX[sensor]] <= hi:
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
                f"do not continue the commands held through {self.horizon * SAMPLE_DT_S:.4f} s",
                "out_of_step")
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
        """Apply a reservoir draw from the first sample the plant holds no commands for;
        MessageError if the value breaks the command rules (core.protocol.check_command)."""
        k = max(self.horizon, self.sim.k)
        try:
            self.sim.push(k, "draw_kg_s", kg_s)
        except CommandError as exc:
            raise MessageError(str(exc)) from None
        return k

    def integrate(self) -> SampleBlock:
        """Integrate the next period (only when `can_step()`); `outputs_of` it next. Split
        from `step` so that the next request can go out before the output is assembled."""
        k, end = self.request()
        if not self.can_step():
            raise RuntimeError("the plant holds no commands for the next period")
        block = self.sim.advance(end - k)
        self.last_measured = block.measured[-1].copy()
        self.last_levels = block.commands[-1].copy()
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
        """Use `new` from the next period on; ConfigError (nothing applied) for a value out of
        range or a key that needs a restart (the Simulator's `retune` decides)."""
        self.cfg = self.sim.retune({k: new[k] for k in changed})


def step_messages(enc, step: Step, noise_pa: dict[str, float]
                  ) -> Iterator[tuple[int, str, object]]:
    """(due sample, topic, message) of everything the plant publishes for one integrated
    period, in publication order: each batch's `pressures`, `<sensor>/pressure` and `state`,
    then the completed cycles' `cycle_report`, then each batch's `/clock`. A message is due
    when simulated time reaches its last sample (the sample after it: `k_end`).
    `enc`: codec.ObjectMessages(backend) for message objects, io.cdr.CdrMessages() for
    serialized bytes (the plant node's). `noise_pa`: the configured noise std of each pressure
    sensor (FluidPressure variance)."""
    for b in step.batches:
        yield b.k_end, "pressures", enc.pressures(b.t_s, b.measured)
        last = b.measured[-1]
        for s in PRESSURE_SENSORS:
            yield b.k_end, f"{s}/pressure", enc.fluid_pressure(
                s, b.k_end - 1, last[SENSOR_INDEX[s]], noise_pa[s])
        rows = codec.state_rows(b.t_s, b.true, b.commands, b.measured, b.flows)
        yield b.k_end, "state", enc.state(rows)
    k_end = step.block.k0 + step.block.n
    for c in step.cycles:
        yield k_end, "cycle_report", enc.cycle(c)
    for b in step.batches:
        yield b.k_end, "/clock", enc.clock(b.k_end)


def sensor_noise(cfg: Config) -> dict[str, float]:
    """The configured noise std [Pa] of each pressure sensor (their FluidPressure variance)."""
    return {s: cfg[f"sensors.{s}_noise_pa"] for s in PRESSURE_SENSORS}
