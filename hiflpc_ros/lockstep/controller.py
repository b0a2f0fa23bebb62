"""The controller's side of the lockstep: answer each plant request with the commands of the
span asked for, optionally with a guarded look-ahead (see the package docstring).

`ControllerLogic` is `core.controller.Controller` (the RTW schedule and the closed loop) plus
what the protocol needs: repeats answered from a cache, restarts and jumps of the plant, a
snapshot of the controller at every look-ahead boundary to re-plan from where a guard failed,
its id and the request's token on every answer, and the take-over of a running plant.

Take-over (docs/faults.md, fault 3): a controller that starts on a running plant, or that
comes into charge after another controller, does not know what the previous one left under
way. It starts from what the plant reports in the request (its actuators' levels and the
sensors): injectors and spark off at once; the exhaust as the cycle needs (a vent under way
runs to the schedule's close; a charge or burnt gas in the chamber is vented, on the
schedule's grid where it fits, else for a full exhaust_dur from now); the buffer regulator
continues from the valve's state; and the first cycle starts at the next slot once the
chamber is vented. The schedule's grid is that of a controller started at t = 0 (open loop);
the closed loop, which has no grid, goes by the actuators and the combustion sensor alone.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import replace

from ..core.controller import Controller
from ..core.protocol import CommandBatch, Event, Guard, Request

# the combustion chamber reads above this multiple of p_atm: a charge or burnt gas is in it
PRESSURISED = 1.5


class ControllerLogic(Controller):
    """The one controller, answering the plant's lockstep requests.

    `ident`: this controller's id, sent with every answer (the plant takes answers from the
    controller it is paired with only: lockstep.gate)."""

    def __init__(self, cfg, *, ident: int = 1, **kw):
        self.ident = int(ident)
        self.in_charge: bool | None = None   # None: no request heard yet
        self.takeovers: list[tuple[int, list[Event]]] = []   # (sample, commands sent)
        super().__init__(cfg, **kw)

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
        self.decisions.truncate(n_dec)
        self.next_k = k

    # take-over ----------------------------------------------------------------------------
    def _take_over(self, req: Request) -> list[Event]:
        """Start from the plant's reported state at req.k_from (module docstring); returns the
        commands it schedules for the actuators left under way."""
        k = req.k_from
        self.reset(k)
        lv = {n: req.level(n) or 0.0 for n in ("spark", "air_inj", "fuel_inj", "exhaust",
                                               "buf_valve")}
        self.regulator.open = lv["buf_valve"] > 0
        T = self.timing
        ev: list[Event] = [(k, ch, 0.0) for ch in ("spark", "air_inj", "fuel_inj") if lv[ch]]
        vent = T.exh_off - T.exh_on
        p_comb = req.sensor("combustion")
        pressurised = p_comb is not None and p_comb > PRESSURISED * self.cfg["gas.p_atm_pa"]
        grid = self.mode == "open_loop"
        k0 = k - k % T.period
        phase = k - k0
        first_inj = min(T.fuel_on if T.fuel_off > T.fuel_on else T.spark_on,
                        T.air_on if T.air_off > T.air_on else T.spark_on)
        charged = grid and first_inj <= phase < T.exh_off     # on the schedule: not vented yet
        close = None
        if lv["exhaust"]:
            if grid and T.exh_on <= phase < T.exh_off:
                close = k0 + T.exh_off          # a vent under way: to the schedule's close
            elif grid and phase >= T.exh_off and not pressurised:
                close = k                        # open past the schedule, chamber vented
            else:
                close = k + vent                 # open off the schedule: a full vent from now
        elif charged or pressurised:
            open_at = k0 + T.exh_on if grid and phase < T.exh_on else k
            close = k0 + T.exh_off if grid and open_at == k0 + T.exh_on else open_at + vent
            ev.append((open_at, "exhaust", 1.0))
        if close is not None:
            ev.append((close, "exhaust", 0.0))
        resume = max(k, close if close is not None else k)
        self.busy_until = resume
        if self.next_slot is not None:
            self.next_slot = (-(-resume // T.period) * T.period) if grid else resume
        self.pending = sorted(ev, key=lambda e: e[0])
        self.takeovers.append((k, list(self.pending)))
        return list(self.pending)

    # the lockstep ----------------------------------------------------------------------------
    def respond(self, req: Request, lookahead: int = 0) -> tuple[CommandBatch, str]:
        """The commands answering a plant request, and how it was handled: 'new', 'repeat'
        (asked again: the same answer), 'guard' (the plant stopped a look-ahead at a failed
        guard: re-planned from there), 'jump' (the plant is ahead of this controller),
        'restart' (the plant went back: the controller starts over), 'takeover' (this
        controller comes into charge of a running plant: `_take_over`) or 'standby' (another
        controller is in charge: the answer is given, and the plant refuses it).
        The answer carries req.token and this controller's id.

        With lookahead = n > 0 the answer also holds the next n periods (of the request's
        length) as planned with no sensor news, each guarded by the readings under which the
        controller's decision at its start would be exactly that (the `commands` layout: io.codec)."""
        ours = req.controller in (0, self.ident)
        takeover = ours and not self.in_charge and req.k_from > 0 and req.levels is not None
        self.in_charge = ours
        if takeover:
            self._take_over(req)
        batch, status = self._respond(req, lookahead)
        if takeover:
            status = "takeover"
        elif not ours:
            status = "standby"
        return replace(batch, token=req.token, controller=self.ident), status

    def _respond(self, req: Request, lookahead: int) -> tuple[CommandBatch, str]:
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
