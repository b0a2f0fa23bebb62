"""Which `commands` the plant takes: one controller in charge, answering the outstanding request.

Without this, the plant took any well-formed `commands` that continued what it held: with two
controllers it took whichever answered first (their plans interleaved and cycles misfired),
and one rogue message, empty and claiming to be complete through 100 s, stopped the
compressor. `CommandGate` is the plant's rule, ROS-free (the clock and the token source are
injectable, so it is tested without a graph):

- every request (`sample_hold`) carries a fresh random token (`issue`; a repeated request for
  the same span keeps it) and the answer must carry it and span exactly the request's
  [k_from, k_until): an answer to no outstanding request is refused (`stale`);
- the first controller whose answer is taken is paired with the plant (`controller in
  charge`, sent back in each `sample_hold`); answers from any other controller id are refused
  (`second_controller`) until the paired one has left an outstanding request unanswered for
  `timeout_s`, after which the next controller to answer takes over;
- the look-ahead is capped at `max_lookahead_s`: rows past the cap are dropped (the plant
  asks again from there), so no answer makes the plant hold more than that on trust;
- a copy of an answer already taken (the controller answers a repeated request with the same
  message) is ignored, as before.

What this does and does not protect against: docs/faults.md (fault 4). It stops mistakes (a
second controller started by accident, a stale controller, a node answering out of turn);
it is no authentication: any node on the domain can read the token and the controller id
from the topics and forge an answer. SROS2 (DDS security) is what keeps other nodes off.
"""
from __future__ import annotations

import secrets
import time
from collections import deque
from dataclasses import replace
from typing import Callable, Iterator

from ..core.channels import SAMPLE_DT_S
from ..core.protocol import ID_LIMIT, REFUSAL_KINDS, CommandBatch, MessageError


def random_tokens() -> Iterator[int]:
    """Unpredictable tokens (and controller ids) in [1, 2^48)."""
    while True:
        yield 1 + secrets.randbelow(ID_LIMIT - 1)


def counting_tokens(start: int = 1) -> Iterator[int]:
    """1, 2, 3, ...: deterministic tokens for runs without a graph (`hiflpc simulate --bag`)."""
    k = start
    while True:
        yield k
        k += 1


def fmt_id(ident: int | None) -> str:
    return "none" if not ident else f"{ident:012x}"


class CommandGate:
    """The plant's side of "one controller in charge" (see the module docstring)."""

    def __init__(self, timeout_s: float = 1.0, max_lookahead_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 tokens: Iterator[int] | None = None):
        self.timeout_s = float(timeout_s)
        self.max_lookahead_s = float(max_lookahead_s)
        self.clock = clock
        self.tokens = tokens if tokens is not None else random_tokens()
        self.token = 0
        self.span: tuple[int, int] | None = None
        self.sent_at: float | None = None    # when the outstanding request was first issued
        self.answered = False                # the outstanding request has its answer
        self.paired: int | None = None       # the controller in charge
        self.paired_at: float | None = None
        self.recent: deque = deque(maxlen=16)  # tokens of answers taken (their copies: repeats)
        self.refused = {k: 0 for k in REFUSAL_KINDS}
        self.last_refused: dict[str, float] = {}
        self.others: dict[int, float] = {}    # refused controller id -> last refusal time
        self.capped = 0                       # look-aheads cut at max_lookahead_s
        self.handovers = 0                    # times a silent controller was unpaired

    # --- requests ---------------------------------------------------------------------------
    def issue(self, k_from: int, k_until: int) -> int:
        """The token of the request for [k_from, k_until): new for a new span."""
        if (k_from, k_until) != self.span:
            self.token = next(self.tokens)
            self.span = (k_from, k_until)
            self.sent_at = self.clock()
            self.answered = False
        elif self.sent_at is None:
            self.sent_at = self.clock()
        return self.token

    # --- answers ----------------------------------------------------------------------------
    def admit(self, batch: CommandBatch) -> CommandBatch | None:
        """The answer to apply (look-ahead capped), None for a copy of one already taken;
        MessageError (its `kind`: stale, second_controller) for one the plant refuses."""
        if self.paired is not None and batch.controller != self.paired:
            raise MessageError(
                f"commands from controller {fmt_id(batch.controller)} refused: controller "
                f"{fmt_id(self.paired)} is in charge (a second controller, or a node answering "
                "out of turn)", "second_controller")
        if batch.token in self.recent:
            return None
        if self.span is None or batch.token != self.token:
            raise MessageError(
                f"commands with token {fmt_id(batch.token)} answer no outstanding request "
                f"(the plant's is {fmt_id(self.token)})", "stale")
        if (batch.k_from, batch.k_until) != self.span:
            a, b = self.span
            raise MessageError(
                f"commands for [{batch.k_from * SAMPLE_DT_S:.4f}, "
                f"{batch.k_until * SAMPLE_DT_S:.4f}) s do not answer the request for "
                f"[{a * SAMPLE_DT_S:.4f}, {b * SAMPLE_DT_S:.4f}) s", "stale")
        return self._cap(batch)

    def _cap(self, batch: CommandBatch) -> CommandBatch:
        if batch.k_spec is None:
            return batch
        cap = batch.k_until + int(round(self.max_lookahead_s / SAMPLE_DT_S))
        if batch.k_spec <= cap:
            return batch
        self.capped += 1
        k_spec = cap if cap > batch.k_until else None
        return replace(batch, k_spec=k_spec,
                       spec_events=tuple(e for e in batch.spec_events if e[0] < cap),
                       guards=tuple(g for g in batch.guards if g[0] < cap))

    def taken(self, batch: CommandBatch) -> str | None:
        """The plant applied `batch`; a message to log if that paired a controller."""
        self.recent.append(batch.token)
        if batch.token == self.token:
            self.answered = True
        if self.paired is None:
            self.paired, self.paired_at = batch.controller, self.clock()
            return f"controller {fmt_id(batch.controller)} is in charge"
        return None

    def refuse(self, exc: MessageError, controller: int | None = None) -> None:
        """Count a refused message (any kind, decoding errors included)."""
        now = self.clock()
        self.refused[exc.kind] = self.refused.get(exc.kind, 0) + 1
        self.last_refused[exc.kind] = now
        if exc.kind == "second_controller" and controller:
            self.others[controller] = now

    # --- the controller going silent --------------------------------------------------------
    def check_silence(self) -> str | None:
        """Unpair the controller in charge once it has left the outstanding request
        unanswered for timeout_s; a message to log when it does."""
        if (self.paired is None or self.answered or self.sent_at is None
                or self.clock() - self.sent_at < self.timeout_s):
            return None
        old, self.paired, self.paired_at = self.paired, None, None
        self.handovers += 1
        return (f"controller {fmt_id(old)} has not answered for {self.timeout_s:g} s: no "
                "controller in charge; the next one to answer takes over")

    def others_within(self, seconds: float) -> list[int]:
        """Controllers refused as second controllers within the last `seconds`."""
        now = self.clock()
        return sorted(c for c, t in self.others.items() if now - t <= seconds)

    def refused_within(self, seconds: float) -> dict[str, int]:
        now = self.clock()
        return {k: self.refused[k] for k, t in self.last_refused.items() if now - t <= seconds}
