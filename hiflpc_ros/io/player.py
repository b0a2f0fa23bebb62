"""Playing a rosbag2 bag back with its recorded timing: the ROS-free part of `hiflpc play`.

`BagPlayer(path, topics, rate)` yields the bag's messages as serialized bytes in log-time
order; `run(publish)` calls publish(topic, msgtype, raw, log_ns) for each at wall time
t0 + (log_ns - first_log_ns) / rate. When the bag holds no /clock, `clock_ns` of the
messages' log times lets the caller publish one (the node does, before each message).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Iterator, Sequence

from .bag import BagError, open_reader


class BagPlayer:
    def __init__(self, path: str | os.PathLike, topics: Sequence[str] | None = None,
                 rate: float = 1.0):
        if not rate > 0:
            raise BagError(f"--rate {rate}: must be > 0")
        self.path = Path(path)
        self.rate = float(rate)
        reader = open_reader(Path(self.path))
        try:
            self.topics = {c.topic: c.msgtype for c in reader.connections}
        finally:
            reader.close()
        if topics:
            want = ["/" + t.lstrip("/") for t in topics]
            missing = [t for t in want if t not in self.topics]
            if missing:
                raise BagError(f"{self.path}: no topic {', '.join(missing)} (it holds "
                               f"{', '.join(sorted(self.topics))})")
            self.topics = {t: self.topics[t] for t in want}
        self.has_clock = "/clock" in self.topics

    def messages(self) -> Iterator[tuple[str, str, bytes, int]]:
        reader = open_reader(Path(self.path))
        try:
            conns = [c for c in reader.connections if c.topic in self.topics]
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, bytes(raw), int(t_ns)
        finally:
            reader.close()

    def run(self, publish: Callable[[str, str, bytes, int], None],
            now: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
            should_stop: Callable[[], bool] = lambda: False) -> int:
        """Publish every message at its recorded time (scaled by the rate); returns the count."""
        t0 = first = None
        n = 0
        for topic, msgtype, raw, t_ns in self.messages():
            if first is None:
                first, t0 = t_ns, now()
            due = t0 + (t_ns - first) * 1e-9 / self.rate
            while True:
                left = due - now()
                if left <= 0 or should_stop():
                    break
                sleep(min(left, 0.05))
            if should_stop():
                break
            publish(topic, msgtype, raw, t_ns)
            n += 1
        return n
