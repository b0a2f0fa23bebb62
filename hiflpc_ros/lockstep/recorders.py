"""A fast plant's side of its recorders: never more than a lead ahead of what they have written.

In `fast` mode the plant runs as fast as its lockstep with the controller allows; a recorder on
a busy host (two cores shared by plant, controller, recorder and the kernel's writeback) falls
behind now and then, and the messages it has not taken yet wait in its DDS readers: its memory
rose by up to 30 MB in the hour's soak and came back once the backlog was drained. Making the
DDS writers wait instead (keep-all writers and a reader at its resource limit) costs the
retransmissions of every refused sample and moves the backlog into the plant's writers.

So each recorder says how far it has written (`recorded`: samples of `pressures` written, next
to the `pressures` it records; codec.encode_recorded), and a fast plant does not integrate a
period while it has published `lead` samples or more beyond the slowest recorder it waits for:
a recorder's backlog stays within the lead plus one period, whatever the host is doing, and no
sample is lost or dropped for it. A recorder that says nothing for `timeout_s` (wall) while it
holds the plant (killed, stopped, its disk stalled) is let go, and waited for again as soon as
it reports; one that stops cleanly says so (-1) and is forgotten at once. One let go again
without having written anything since it reported again is named as receiving nothing (a
recorder stopped for seconds was seen to come back deaf; docs/faults.md). A hold that reaches
`warn_after_s` asks for the plant's status at once (its WARN). In realtime mode the
plant never waits for a recorder (simulated time follows wall time). Without the ROS graph:
`note` takes a recorder's report, `holds` says whether the plant must wait.
"""
from __future__ import annotations

from ..core.channels import SAMPLE_DT_S
from .gate import fmt_id


class RecorderPace:
    def __init__(self, lead: int, timeout_s: float = 2.0, warn_after_s: float | None = None):
        self.lead = int(lead)               # samples; 0: never wait for a recorder
        self.timeout_s = float(timeout_s)
        # a hold this long is worth a status at once (the plant's /diagnostics WARN), not at
        # the next periodic one: a hold shorter than that period would never be seen
        self.warn_after_s = warn_after_s
        self.warned = False                 # this hold's status has been asked for
        self.written: dict[int, int] = {}   # recorder id -> samples it has written
        self.heard: dict[int, float] = {}   # recorder id -> when it last reported (wall)
        self.let_go: set[int] = set()       # recorders given up on (until they report again)
        self.taken_back: dict[int, int] = {}  # recorder id -> samples written when taken back
        self.waits = 0                      # times the plant waited for a recorder
        self.held_since: float | None = None

    def note(self, ident: int, samples: int, now: float) -> str | None:
        """A `recorded` report; the news to log, if any."""
        if samples < 0:
            known = self.written.pop(ident, None) is not None
            self.heard.pop(ident, None)
            self.let_go.discard(ident)
            return f"recorder {fmt_id(ident)} has stopped" if known else None
        news = None
        if ident not in self.written:
            again = ident in self.let_go
            news = (f"recorder {fmt_id(ident)} " + ("reports again" if again
                                                     else "is recording")
                    + f" (written through t = {samples * SAMPLE_DT_S:.4f} s): fast mode keeps "
                    f"within {self.lead * SAMPLE_DT_S:g} s of it")
            self.let_go.discard(ident)
            if again:
                self.taken_back[ident] = samples
        elif samples > self.taken_back.get(ident, samples):
            del self.taken_back[ident]          # it writes again: it hears the plant
        self.written[ident] = max(samples, self.written.get(ident, 0))
        self.heard[ident] = now
        return news

    def holds(self, published: int, now: float) -> tuple[bool, list[str]]:
        """Whether a recorder holds the plant at `published` samples (wait for its next
        report), and the recorders let go now (warnings)."""
        gone = []
        if self.lead <= 0:
            return False, gone
        behind = [i for i, k in self.written.items() if published - k >= self.lead]
        for i in behind:
            if now - self.heard[i] >= self.timeout_s:
                deaf = self.taken_back.pop(i, None) is not None
                gone.append(f"recorder {fmt_id(i)} has written nothing for "
                            f"{now - self.heard[i]:.1f} s, {(published - self.written[i]) * SAMPLE_DT_S:.2f} "
                            "s behind: no longer waited for (until it reports again)"
                            + ("; it has written nothing since it reported again either: it "
                               "seems to receive nothing the plant publishes (seen after a "
                               "recorder was stopped for seconds, e.g. SIGSTOP: restart it; "
                               "docs/faults.md)" if deaf else ""))
                del self.written[i], self.heard[i]
                self.let_go.add(i)
        held = any(published - k >= self.lead for k in self.written.values())
        if held and self.held_since is None:
            self.held_since = now
            self.warned = False
            self.waits += 1
        elif not held:
            self.held_since = None
        return held, gone

    def _warn_at(self) -> float | None:
        """When this hold's status is due (None: no hold, or asked for already)."""
        if self.warn_after_s is None or self.held_since is None or self.warned:
            return None
        return self.held_since + self.warn_after_s

    def warn_due(self, now: float) -> bool:
        """True once per hold, when it has lasted warn_after_s: publish the status now."""
        at = self._warn_at()
        if at is None or now < at:
            return False
        self.warned = True
        return True

    def release(self) -> None:
        """The plant is not waiting for a recorder (it waits for commands, or has finished)."""
        self.held_since = None

    def wait_s(self, now: float) -> float:
        """How long to wait for a report before looking again (the next let-go is due, or
        the hold's status)."""
        if not self.heard:
            return 0.0
        due = min(self.heard.values()) + self.timeout_s
        at = self._warn_at()
        if at is not None:
            due = min(due, at)
        return max(0.0, due - now)

    @property
    def recorders(self) -> int:
        return len(self.written)
