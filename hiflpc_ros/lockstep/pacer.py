"""Realtime pacing of the plant's output, without ROS: when each message is due on wall time.

In `fast` mode everything is published as soon as it is integrated. In `realtime` mode
simulated time follows wall time: once anchored, sample k is due at anchor + k * SAMPLE_DT_S
on CLOCK_MONOTONIC (system-wide, so other processes on the host can compare; this VM's wall
clock is slewed against it), a message is published when its due sample is reached, and the
plant integrates a period only when it falls due within `lead_periods` periods, so that an
input (a reservoir draw) takes effect promptly while the batch is still published on time.

The clock is injectable (`clock=`), so the pacing is tested without a graph or real time.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Callable

from ..core.channels import SAMPLE_DT_S

MODES = ("fast", "realtime")


class Pacer:
    """A queue of (due sample, item) in due order and the rule that says what is due now."""

    def __init__(self, mode: str = "realtime", period_samples: int = 100,
                 lead_periods: float = 1.5, clock: Callable[[], float] = time.monotonic,
                 wall_ns: Callable[[], int] = time.time_ns):
        if mode not in MODES:
            raise ValueError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}")
        self.mode = mode
        self.period_s = period_samples * SAMPLE_DT_S
        self.lead_s = lead_periods * self.period_s
        self.clock, self.wall_ns = clock, wall_ns
        self.queue: deque = deque()
        self.anchor: float | None = None      # clock time of sample 0 (realtime, once anchored)
        self.anchor_unix_ns: int | None = None

    # --- mode and anchor -----------------------------------------------------------------------
    @property
    def paced(self) -> bool:
        """Realtime and anchored: messages wait for their due time."""
        return self.mode == "realtime" and self.anchor is not None

    def set_mode(self, mode: str, k_now: int | None = None) -> None:
        """Switch mode; a switch to realtime re-anchors at sample `k_now` (None: at the next
        `anchor_at`)."""
        if mode not in MODES:
            raise ValueError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}")
        self.mode = mode
        self.anchor = None
        if mode == "realtime" and k_now is not None:
            self.anchor_at(k_now)

    def anchor_at(self, k: int) -> None:
        """Sample k is due now."""
        self.anchor = self.clock() - k * SAMPLE_DT_S
        self.anchor_unix_ns = self.wall_ns() - int(k * SAMPLE_DT_S * 1e9)

    @property
    def anchor_monotonic_ns(self) -> int | None:
        return None if self.anchor is None else int(self.anchor * 1e9)

    def due(self, k: int) -> float:
        """The clock time sample k is due (realtime, anchored)."""
        return self.anchor + k * SAMPLE_DT_S

    def late_s(self, k: int) -> float:
        """How far the clock is past sample k's due time (negative: early); 0 unless paced."""
        return self.clock() - self.due(k) if self.paced else 0.0

    # --- the queue ----------------------------------------------------------------------------
    def push(self, k_due: int, item) -> None:
        """Queue an item due at sample k_due (items must come in due order)."""
        self.queue.append((k_due, item))

    def pop_due(self) -> list:
        """The items due now (every queued one unless paced), in order."""
        out = []
        q = self.queue
        if not self.paced:
            while q:
                out.append(q.popleft()[1])
            return out
        now = self.clock()
        while q and self.due(q[0][0]) <= now:
            out.append(q.popleft()[1])
        return out

    def due_soon(self, within_s: float = 0.002) -> bool:
        """Paced and an item falls due within `within_s` (housekeeping can wait)."""
        return self.paced and bool(self.queue) and self.due(self.queue[0][0]) - self.clock() < within_s

    def may_integrate(self, k_next: int) -> bool:
        """Whether the period starting at sample k_next may be integrated now: always unless
        paced; paced, when it falls due within the lead."""
        return not self.paced or self.due(k_next) - self.clock() <= self.lead_s

    def wait_s(self, k_next: int | None) -> float | None:
        """Seconds until the next thing to do: the first queued item falling due, or (k_next:
        a period that could be integrated) its integration time; None if nothing is queued."""
        if not self.queue:
            return None
        if not self.paced:
            return 0.0
        now = self.clock()
        wait = self.due(self.queue[0][0]) - now
        if k_next is not None:
            wait = min(wait, self.due(k_next) - self.lead_s - now)
        return max(0.0, wait)
