"""The recorder's bags: one per run of the plant (`<bag>`, `<bag>_run2`, ...), each written with
the flush-by-time rule (docs/faults.md: the plant restarted under a running recorder)."""
from __future__ import annotations

import os
import time
from pathlib import Path

from ..core.channels import SAMPLE_DT_S
from . import codec
from .bag import BagError, BagWriter


# Topics (leaf names) whose sample times going back mean the plant's run restarted; the
# other topics with a sample time (codec.SAMPLE_TIME_LAYOUT: commands, sample_hold, /clock,
# which any node or another plant may publish) follow into the new bag but never open one.
RUN_TOPICS = ("pressures", "state") + tuple(f"{s}/pressure" for s in codec.PRESSURE_SENSORS)


def _leaf_of(topic: str) -> str | None:
    """The codec.TOPICS name a full topic name ends with (longest match), or None."""
    if topic in codec.SAMPLE_TIME_LAYOUT:
        return topic
    best = None
    for name in codec.SAMPLE_TIME_LAYOUT:
        if not name.startswith("/") and topic.endswith("/" + name):
            if best is None or len(name) > len(best):
                best = name
    return best


def run_bag_path(base: Path, run: int) -> Path:
    """Where the recorder writes run `run` (1-based): the bag itself, then <bag>_run2, ..."""
    return base if run == 1 else base.with_name(f"{base.name}_run{run}")


class RunBags:
    """The bags of a recording: `base` for the plant's first run, `<base>_run2`, ... for each
    restart (the sample times of a RUN_TOPICS topic go back). A message goes to the run its own
    topic is in, so the last messages of a run still in flight when the next one starts land
    in their own bag; a superseded bag is closed `grace_s` after the next one opened.
    Messages without a sample time go to the newest bag. Errors: BagError / BagWriteError
    from the writers."""

    def __init__(self, base: str | os.PathLike, flush_s: float | None = 0.5,
                 grace_s: float = 2.0, on_new_run=None):
        self.base = Path(base)
        self.flush_s, self.grace_s = flush_s, grace_s
        self.on_new_run = on_new_run           # called (old path, new path, why)
        self.bags: list[BagWriter] = [BagWriter(self.base, flush_s)]
        self.opened = [time.monotonic()]
        self.conns: list[dict] = [{}]
        self.topics: dict[str, tuple] = {}     # topic -> (msgtype, qos kind)
        self.layout: dict[str, str | None] = {}
        self.kind: dict[str, tuple[bool, bool]] = {}  # topic -> (a RUN_TOPICS one, pressures)
        self.run_of: dict[str, int] = {}
        self.last_k: dict[str, int] = {}
        self.samples = 0                       # `pressures` samples written, every run
        self.until: dict[str, int] = {}        # topic -> sample index its messages are written to
        self.messages = 0

    @property
    def current(self) -> BagWriter:
        return self.bags[-1]

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None) -> None:
        self.topics[topic] = (msgtype, qos)
        leaf = _leaf_of(topic)
        self.layout[topic] = codec.SAMPLE_TIME_LAYOUT.get(leaf) if leaf else None
        self.kind[topic] = (leaf in RUN_TOPICS, leaf == "pressures"
                            and self.layout[topic] == "matrix")
        for bag, conns in zip(self.bags, self.conns):
            if not bag.closed:
                conns[topic] = bag.add_topic(topic, msgtype, qos)

    def _new_run(self, why: str) -> None:
        run = len(self.bags) + 1
        path = run_bag_path(self.base, run)
        while path.exists():
            run += 1
            path = run_bag_path(self.base, run)
        bag = BagWriter(path, self.flush_s)
        conns = {t: bag.add_topic(t, mt, q) for t, (mt, q) in self.topics.items()}
        old = self.current
        self.bags.append(bag)
        self.conns.append(conns)
        self.opened.append(time.monotonic())
        old.flush()
        if self.on_new_run is not None:
            self.on_new_run(old.path, path, why)

    def write(self, topic: str, t_ns: int, raw) -> None:
        lay = self.layout.get(topic)
        k = None
        if lay is not None:
            try:
                k = codec.peek_samples(lay, raw)
            except codec.MessageError:
                k = None
        newest = len(self.bags) - 1
        r = newest
        if k is not None:
            r = self.run_of.get(topic, newest)
            last = self.last_k.get(topic)
            if last is not None and k[0] < last:
                if r < newest:
                    r += 1
                elif self.kind[topic][0]:
                    self._new_run(f"{topic} went back from t = {last * SAMPLE_DT_S:.4f} s to "
                                  f"t = {k[0] * SAMPLE_DT_S:.4f} s")
                    r = newest = len(self.bags) - 1
            if self.bags[r].closed:
                r = newest
            self.run_of[topic] = r
            self.last_k[topic] = k[0]
            self.until[topic] = k[0] + k[1]
        self.bags[r].write_raw(self.conns[r][topic], t_ns, raw, k)
        self.messages += 1
        if k is not None and self.kind[topic][1]:
            self.samples += k[1]

    def tick(self) -> None:
        """Flush by time; close superseded bags whose grace time is over."""
        now = time.monotonic()
        for i, bag in enumerate(self.bags):
            if bag.closed:
                continue
            if i < len(self.bags) - 1 and now - self.opened[i + 1] >= self.grace_s:
                bag.close()
                for t, r in list(self.run_of.items()):
                    if r == i:
                        del self.run_of[t]
                        self.last_k.pop(t, None)
            else:
                bag.tick()

    @property
    def pending_messages(self) -> int:
        return sum(b.pending_messages for b in self.bags if not b.closed)

    def close(self) -> None:
        """Close every bag (the first error is raised after trying all)."""
        err = None
        for bag in self.bags:
            try:
                bag.close()
            except BagError as exc:
                err = err or exc
        if err is not None:
            raise err
