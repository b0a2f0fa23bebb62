"""The controller's side of the lockstep: answer each plant request with the commands of the
span asked for, optionally with a guarded look-ahead (see the package docstring).

`ControllerLogic` is `core.controller.Controller` (the RTW schedule and the closed loop) plus
what the protocol needs: repeats answered from a cache, restarts and jumps of the plant, and
a snapshot of the controller at every look-ahead boundary to re-plan from where a guard failed.
"""
from __future__ import annotations

from collections import OrderedDict

from ..core.controller import Controller
from ..core.protocol import CommandBatch, Event, Guard, Request


class ControllerLogic(Controller):
    """The one controller, answering the plant's lockstep requests."""

    def reset(self, k: int) -> None:
        """Back to the start-up state, the plant being at sample k."""
        super().reset(k)
        self.next_k = k
        self._cache: OrderedDict[tuple[int, int], CommandBatch] = OrderedDict()
        self._snapshots: dict[int, tuple] = {}

    def _snapshot(self) -> tuple:
        return (self.regulator.open, self.remaining, self.next_slot, self.busy_until,
                list(self.pending), self.fired, len(self.decisions))

    def _restore(self, snap: tuple, k: int) -> None:
        (self.regulator.open, self.remaining, self.next_slot, self.busy_until, pending,
         self.fired, n_dec) = snap
        self.pending = list(pending)
        del self.decisions[n_dec:]
        self.next_k = k

    # the lockstep ----------------------------------------------------------------------------
    def respond(self, req: Request, lookahead: int = 0) -> tuple[CommandBatch, str]:
        """The commands answering a plant request, and how it was handled: 'new', 'repeat'
        (asked again: the same answer), 'guard' (the plant stopped a look-ahead at a failed
        guard: re-planned from there), 'jump' (the plant is ahead of this controller) or
        'restart' (the plant went back: the controller starts over).

        With lookahead = n > 0 the answer also holds the next n periods (of the request's
        length) as planned with no sensor news, each guarded by the readings under which the
        controller's decision at its start would be exactly that (the `commands` layout: io.codec)."""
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
