"""`ros2 run hiflpc_ros recorder`: the graph's topics into a rosbag2 bag (MCAP storage).

Subscribes raw (the CDR bytes are written as received, never deserialised) to every topic
of `topics` (default: all of hiflpc_ros.io.codec.TOPICS, resolved in this node's namespace,
and /clock) and writes them with hiflpc_ros.bag.BagWriter: a directory `output` holding
metadata.yaml and `<output>_0.mcap`, as `ros2 bag record -s mcap` lays it out. Log times are
the receipt times on the node's clock (wall time, or /clock with use_sim_time), as
`ros2 bag record` does.

Ctrl-C (SIGINT) or SIGTERM stops it cleanly: messages already received are taken and
written, then the MCAP summary and metadata.yaml are written, so the bag is readable.
Killed (SIGKILL, power kept): every chunk already written survives, and one is written at
least every `flush_s` (wall time, or that much sample time), so at most that much is lost;
`hiflpc bag recover DIR` rebuilds the bag's summary and metadata.yaml. When the plant's run
restarts under it (sample times go back), the bag is closed and the new run goes to
`<output>_run2` (then _run3, ...). A failed write (disk full) closes the bag on its complete
chunks, is logged with the path and the space needed, reported as ERROR on /diagnostics for
`error_linger_s`, and the recorder exits with status 1.

Progress: after each bunch of messages written, `recorded` (samples of `pressures` written,
this recorder's id; -1 once it stops) is published next to each `pressures` topic recorded, and
a fast plant does not run more than its `recorder_lead_s` beyond it (lockstep.recorders).

Memory: each subscription holds up to `queue_depth` messages the recorder has not taken yet
(a backlog; behind a fast plant, about its recorder_lead_s); its DDS readers free a sample once
it is taken (the Fast DDS profile hiflpc_ros/data/fastdds*_recorder.xml, nodes.dds_profile, used
unless the user names a Fast DDS profile of their own or another RMW) and the freed heap is given back every
TRIM_PERIOD_S, so the memory a backlog took comes back once it is drained; the summary's chunk
indexes wait in an unlinked file until the bag is closed (io.bag).

/diagnostics (diagnostic_msgs/DiagnosticArray, 1 Hz): one status "<node>: bag", OK while
recording, WARN when the disk has room for less than a minute at the current rate or the
largest bunch of messages taken in the last second reached half the queue depth, ERROR once a
write failed; values: bag, runs, samples written, messages written, unflushed messages,
largest bunch in the last second (queue depth), disk space left.
`duration_s` stops after that much wall time, `idle_timeout_s` once nothing has arrived for
that long (after the first message). Topics of the list that are not hiflpc topics are
subscribed once they appear on the graph (their type is looked up there).
"""
from __future__ import annotations

import importlib
import sys
import time
from datetime import datetime

import rclpy
from rclpy.node import Node

from ..io import codec
from ..io.bag import BagError, free_bytes
from ..io.runs import RunBags
from ..lockstep.gate import fmt_id, random_tokens
from .common import (LeanSpinner, StartupError, check_overrides, declare, describe, final_log,
                     qos, release_memory, run_main)
from .dds_profile import use_profile

DEFAULT_TOPICS = tuple(t.name for t in codec.TOPICS)
# give the heap's freed pages back this often (the messages of a backlog, taken and written)
TRIM_PERIOD_S = 5.0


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
        declare(self, "flush_s", 0.5, describe(
            "write the pending chunk once it is this old (wall) or spans this much sample "
            "time: the most a killed recorder loses", read_only=True, lo=0.01, hi=60.0))
        declare(self, "error_linger_s", 2.0, describe(
            "after a failed write, keep reporting ERROR on /diagnostics this long, then exit 1",
            read_only=True, lo=0.0, hi=3600.0))
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.queue_depth = int(p("queue_depth"))
        self.error_linger = float(p("error_linger_s"))
        check_overrides(self)
        out = p("output") or datetime.now().strftime("hiflpc_%Y%m%d-%H%M%S")
        try:
            self.bags = RunBags(out, flush_s=float(p("flush_s")), on_new_run=self._new_run)
        except BagError as exc:
            raise StartupError(str(exc)) from None
        self.error: str | None = None
        self.t_error = None
        self.bunches: list = []             # (monotonic time, messages taken at once)
        self._rate = (time.monotonic(), 0)  # for the disk-space estimate
        self.B = codec.rclpy_backend()
        self.ident = next(random_tokens())
        self.progress: dict[str, list] = {}  # pressures topic -> [publisher, samples reported]
        from diagnostic_msgs.msg import DiagnosticArray
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("control"))
        self.create_timer(1.0, self.publish_diagnostics)
        self.duration = float(p("duration_s"))
        self.idle_timeout = float(p("idle_timeout_s"))
        self.t_start = time.monotonic()
        self.last_msg = None
        self.trim_at = time.monotonic() + TRIM_PERIOD_S
        self.sim_time = self.get_clock().ros_time_is_active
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
        self.get_logger().info(f"recording {len(self.counts)} topics to {self.bags.base} "
                               f"(recorder {fmt_id(self.ident)})"
                               + (f" ({len(self.waiting)} more once they appear)"
                                  if self.waiting else ""))

    @property
    def bag(self):
        return self.bags.current

    def _new_run(self, old, new, why) -> None:
        self.get_logger().warning(f"the plant's run restarted ({why}): {old} is complete, "
                                  f"recording the new run to {new}")

    def _subscribe(self, full: str, msgtype: str, qos_kind: str) -> None:
        self.bags.add_topic(full, msgtype, qos_kind)
        clock = self.get_clock()
        bags, counts = self.bags, self.counts
        counts[full] = 0

        def cb(raw: bytes, full=full):
            if self.error is not None:
                return
            # the node's clock: /clock once use_sim_time is on, else the system time (what
            # clock.now() gives then, for 1/60 of its cost; `sim_time` is read once per bunch)
            t_ns = clock.now().nanoseconds if self.sim_time else time.time_ns()
            try:
                bags.write(full, t_ns, raw)
            except BagError as exc:
                self.fail(exc)
                return
            counts[full] += 1
            self.last_msg = time.monotonic()
        q = qos(qos_kind)
        q.depth = max(q.depth, self.queue_depth)  # a lagging recorder must not lose samples
        sub = self.create_subscription(_msg_class(msgtype), full, cb, q, raw=True)
        self.subs.append((sub, cb))
        if bags.kind[full][1]:   # a plant's `pressures`: say how far it is written
            pub = self.create_publisher(_msg_class(codec.RECORDED.msgtype),
                                        codec.recorded_topic(full), qos(codec.RECORDED.qos))
            self.progress[full] = [pub, None]

    def report_progress(self, stopped: bool = False) -> None:
        """`recorded` next to each `pressures` topic whose written samples moved on (or -1
        once stopped), so that a fast plant keeps within its lead of this recorder."""
        for topic, entry in self.progress.items():
            pub, last = entry
            n = -1 if stopped else self.bags.until.get(topic)
            if n is None or n == last:
                continue
            entry[1] = n
            try:
                pub.publish(codec.encode_recorded(self.B, n, self.ident))
            except Exception as exc:  # noqa: BLE001 - a context shutting down
                if self.context.ok():
                    self.get_logger().warning(f"{codec.RECORDED.name} not published: {exc}")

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

    def fail(self, exc: BagError) -> None:
        """A write failed: the bag is closed on its complete chunks (BagWriteError says how);
        close the others, report ERROR, stop recording."""
        self.error = str(exc)
        self.t_error = time.monotonic()
        self.get_logger().error(f"recording stopped: {exc}")
        self.report_progress(stopped=True)      # a fast plant need not wait for this one
        try:
            self.bags.close()
        except BagError:
            pass
        self.publish_diagnostics()

    def note_taken(self, n: int) -> None:
        if n:
            now = time.monotonic()
            self.bunches.append((now, n))
            while self.bunches and now - self.bunches[0][0] > 1.0:
                self.bunches.pop(0)

    def status(self) -> codec.DiagnosticStatus:
        """The /diagnostics status of the recording."""
        bag = self.bags.current
        free = free_bytes(bag.path.parent)
        now = time.monotonic()
        t0, b0 = self._rate
        written = sum(b.bytes_written for b in self.bags.bags)
        rate = (written - b0) / max(now - t0, 1e-3)
        if now - t0 >= 5.0:
            self._rate = (now, written)
        bunch = max((n for t, n in self.bunches if now - t <= 1.0), default=0)
        level, msg = codec.OK, f"recording to {bag.path}"
        if self.error is not None:
            level, msg = codec.ERROR, self.error
        elif free is not None and rate > 0 and free < 60 * rate:
            level, msg = codec.WARN, (f"disk space for {free / rate:.0f} s of recording left "
                                  f"({free / 1e6:.0f} MB)")
        elif bunch >= self.queue_depth // 2:
            level, msg = codec.WARN, (f"falling behind: {bunch} messages taken at once "
                                  f"(queue depth {self.queue_depth})")
        name, hw = codec.status_name(self.get_name(), self.get_namespace())
        return codec.diagnostic_status(
            f"{name}: bag", level, msg,
            {"bag": str(bag.path), "runs": len(self.bags.bags),
             "samples written": self.bags.samples, "messages written": self.bags.messages,
             "unflushed messages": self.bags.pending_messages,
             "queue depth": f"{bunch} of {self.queue_depth}",
             "disk space left (bytes)": "unknown" if free is None else free,
             "recording rate (bytes/s)": f"{rate:.0f}"}, hw)

    def publish_diagnostics(self) -> None:
        try:
            self.diag_pub.publish(codec.encode_diagnostics(
                self.B, self.get_clock().now().nanoseconds, [self.status()]))
        except Exception as exc:  # noqa: BLE001 - a context shutting down: not worth a crash
            if self.context.ok():
                self.get_logger().warning(f"/diagnostics not published: {exc}")

    def should_stop(self) -> bool:
        now = time.monotonic()
        if self.error is not None:
            return now - self.t_error >= self.error_linger
        if self.duration > 0 and now - self.t_start >= self.duration:
            return True
        return (self.idle_timeout > 0 and self.last_msg is not None
                and now - self.last_msg >= self.idle_timeout)

    def close(self) -> None:
        self.report_progress(stopped=True)
        if self.error is not None:
            return
        if not all(b.closed for b in self.bags.bags):
            try:
                self.bags.close()
            except BagError as exc:
                self.error = str(exc)
                _stop["error"] = True
                final_log(self, f"recording stopped: {exc}", error=True)
                return
            total = sum(self.counts.values())
            paths = ", ".join(str(b.path) for b in self.bags.bags)
            final_log(self, f"bag {paths} closed: {total} messages "
                            f"({', '.join(f'{t} {n}' for t, n in self.counts.items())})")


_stop = {"signal": None, "error": False}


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
        node.sim_time = node.get_clock().ros_time_is_active
        node.note_taken(spinner.spin_once(0.05))
        if node.error is None:
            node.report_progress()
        if time.monotonic() >= node.trim_at:
            node.trim_at = time.monotonic() + TRIM_PERIOD_S
            release_memory()
        if node.error is None:
            try:
                node.bags.tick()
            except BagError as exc:
                node.fail(exc)
    if node.error is not None:
        return 1
    if spinner is None:  # stopped before anything could be taken (signal, tiny duration_s)
        return 0
    # drain what has arrived, then close (run_main calls node.close()): after a signal, until
    # 0.1 s of quiet (at most 2 s: what was published before the stop is in the bag); after
    # duration_s or idle_timeout_s, only what is queued already (0.2 s at most), so the bag
    # spans the duration asked for and not the drain
    t_end = time.monotonic() + (2.0 if _stop["signal"] is not None else 0.2)
    last, quiet_since = -1, time.monotonic()
    while rclpy.ok() and time.monotonic() < t_end:
        spinner.spin_once(0.01)
        node.report_progress()
        n = sum(node.counts.values())
        if n != last:
            last, quiet_since = n, time.monotonic()
        elif time.monotonic() - quiet_since > 0.1:
            break
    return 0


def main(args=None) -> int:
    use_profile("recorder")   # before rclpy.init: readers that free what they took
    # Our own SIGINT/SIGTERM handler: stop spinning, take what has arrived, close the bag.
    _stop.update(signal=None, error=False)
    rc = run_main("recorder", RecorderNode, loop, args=args, on_signal=_on_signal)
    return 1 if rc == 0 and _stop["error"] else rc


if __name__ == "__main__":
    sys.exit(main())
