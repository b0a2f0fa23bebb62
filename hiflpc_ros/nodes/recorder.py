"""`ros2 run hiflpc_ros recorder`: the graph's topics into a rosbag2 bag (MCAP storage).

Subscribes raw (the CDR bytes are written as received, never deserialised) to every topic
of `topics` (default: all of hiflpc_ros.io.codec.TOPICS, resolved in this node's namespace,
and /clock) and writes them with hiflpc_ros.bag.BagWriter: a directory `output` holding
metadata.yaml and `<output>_0.mcap`, as `ros2 bag record -s mcap` lays it out. Log times are
the receipt times on the node's clock (wall time, or /clock with use_sim_time), as
`ros2 bag record` does.

Ctrl-C (SIGINT) or SIGTERM stops it cleanly: messages already received are taken and
written, then the MCAP summary and metadata.yaml are written, so the bag is readable.
`duration_s` stops after that much wall time, `idle_timeout_s` once nothing has arrived for
that long (after the first message). Topics of the list that are not hiflpc topics are
subscribed once they appear on the graph (their type is looked up there).
"""
from __future__ import annotations

import importlib
import signal
import sys
import time
from datetime import datetime

import rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from ..io import codec
from ..io.bag import BagError, BagWriter
from .common import (LeanSpinner, StartupError, check_overrides, declare, describe, final_log,
                     qos, run_main)

DEFAULT_TOPICS = tuple(t.name for t in codec.TOPICS)


def _msg_class(msgtype: str):
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class RecorderNode(Node):
    def __init__(self):
        super().__init__("recorder")
        declare(self, "output", "", describe(
            "bag directory to create ('' = hiflpc_YYYYmmdd-HHMMSS)", read_only=True))
        declare(self, "topics", list(DEFAULT_TOPICS), describe(
            "topics to record (relative names resolve in this node's namespace)",
            read_only=True))
        declare(self, "duration_s", 0.0, describe(
            "stop after this much wall time (0: until Ctrl-C)", read_only=True, lo=0.0, hi=1e7))
        declare(self, "idle_timeout_s", 0.0, describe(
            "stop once nothing arrived for this long, after the first message (0: never)",
            read_only=True, lo=0.0, hi=1e7))
        declare(self, "queue_depth", 20000, describe(
            "messages each subscription may hold while the recorder lags (reliable, keep last)",
            read_only=True, lo=1, hi=1000000, integer=True))
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.queue_depth = int(p("queue_depth"))
        check_overrides(self)
        out = p("output") or datetime.now().strftime("hiflpc_%Y%m%d-%H%M%S")
        try:
            self.bag = BagWriter(out)
        except BagError as exc:
            raise StartupError(str(exc)) from None
        self.duration = float(p("duration_s"))
        self.idle_timeout = float(p("idle_timeout_s"))
        self.t_start = time.monotonic()
        self.last_msg = None
        self.counts: dict[str, int] = {}
        self.waiting: dict[str, str] = {}   # resolved name -> as given, type still unknown
        self.subs: list = []                # (subscription, callback) for the LeanSpinner
        for name in p("topics"):
            full = self.resolve_topic_name(name)
            t = codec.TOPIC.get(name) or next(
                (t for t in codec.TOPICS if self.resolve_topic_name(t.name) == full), None)
            if t is not None:
                self._subscribe(full, t.msgtype, t.qos)
            else:
                self.waiting[full] = name
        if self.waiting:
            self.create_timer(0.5, self._discover)
            self._discover()
        self.get_logger().info(f"recording {len(self.counts)} topics to {self.bag.path}"
                               + (f" ({len(self.waiting)} more once they appear)"
                                  if self.waiting else ""))

    def _subscribe(self, full: str, msgtype: str, qos_kind: str) -> None:
        conn = self.bag.add_topic(full, msgtype, qos_kind)
        clock = self.get_clock()
        bag, counts = self.bag, self.counts
        counts[full] = 0

        def cb(raw: bytes, conn=conn, full=full):
            bag.write_raw(conn, clock.now().nanoseconds, raw)
            counts[full] += 1
            self.last_msg = time.monotonic()
        q = qos(qos_kind)
        q.depth = max(q.depth, self.queue_depth)  # a lagging recorder must not lose samples
        sub = self.create_subscription(_msg_class(msgtype), full, cb, q, raw=True)
        self.subs.append((sub, cb))

    def _discover(self) -> None:
        if not self.waiting:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self.waiting and types:
                try:
                    self._subscribe(name, types[0], "data")
                    self.get_logger().info(f"recording {name} ({types[0]})")
                except (BagError, ImportError, AttributeError) as exc:
                    self.get_logger().warning(f"cannot record {name}: {exc}")
                del self.waiting[name]

    def should_stop(self) -> bool:
        now = time.monotonic()
        if self.duration > 0 and now - self.t_start >= self.duration:
            return True
        return (self.idle_timeout > 0 and self.last_msg is not None
                and now - self.last_msg >= self.idle_timeout)

    def close(self) -> None:
        if not self.bag.closed:
            self.bag.close()
            total = sum(self.counts.values())
            final_log(self, f"bag {self.bag.path} closed: {total} messages "
                            f"({', '.join(f'{t} {n}' for t, n in self.counts.items())})")


_stop = {"signal": None}


def _on_signal(signum, _frame):
    _stop["signal"] = signum


def loop(node: RecorderNode, executor) -> int:
    spinner = None
    n_subs = -1
    while _stop["signal"] is None and not node.should_stop() and rclpy.ok():
        if len(node.subs) != n_subs:  # topics found by discovery join the wait set
            n_subs = len(node.subs)
            # take messages in bunches: 5 ms after a wake-up (throughput, not latency)
            spinner = LeanSpinner(node, executor, node.subs, slow_period_s=0.1,
                                  coalesce_s=0.005)
        spinner.spin_once(0.05)
    # drain what has arrived, then close (run_main calls node.close())
    t_end = time.monotonic() + 2.0
    last, quiet_since = -1, time.monotonic()
    while rclpy.ok() and time.monotonic() < t_end:
        spinner.spin_once(0.01)
        n = sum(node.counts.values())
        if n != last:
            last, quiet_since = n, time.monotonic()
        elif time.monotonic() - quiet_since > 0.1:
            break
    return 0


def main(args=None) -> int:
    # Our own SIGINT/SIGTERM handlers: stop spinning, take what has arrived, close the bag.
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    return run_main("recorder", RecorderNode, loop, args=args,
                    signal_handler_options=SignalHandlerOptions.NO)


if __name__ == "__main__":
    sys.exit(main())
