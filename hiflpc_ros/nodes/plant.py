"""`ros2 run hiflpc_ros plant`: the HIFLPC model publishing its 10 kHz samples.

A thin rclpy wrapper around `hiflpc_ros.lockstep.PlantLogic`; its messages come from
`lockstep.step_messages` (layouts: `hiflpc_ros.io.codec`).

Lockstep: the plant publishes `sample_hold` (the span it needs commands for next and the
sensors' last sample), the controller answers with `commands` complete through the end of that
span, and only then does the plant integrate it. In `fast` mode it does so at once, so the run
goes as fast as plant and controller allow; in `realtime` mode each batch is published when
wall time reaches its simulated end (simulated time follows wall time) and the plant still
never passes the commands it holds: if the controller lags, the plant waits and says so.
A fast plant also keeps within `recorder_lead_s` of what each recorder reports written on
`recorded` (lockstep.recorders), so that a recorder on a busy host does not pile up a backlog.

One controller in charge (`lockstep.gate.CommandGate`): each request carries a token, and
the plant takes only an answer that carries it, spans the request, and comes from the
controller it is paired with; `commands` are taken as serialized bytes and refused over
`max_commands_bytes` before they are decoded. Health: /diagnostics once a second
(`lockstep.health.plant_status`), and `plant_status` (JSON) for scripts.

Parameters: `mode` (realtime, the default, | fast), `batch_samples` (samples per
`pressures`/`state` message), `seed` (sensor noise), `end_s` (stop at this simulated time,
publish the last cycle's report and exit; 0 = run until shut down), `wait_for_subscribers`
(hold the first sample until `pressures` has that many subscribers, e.g. a recorder, then
0.5 s for their other subscriptions to match), `request_timeout_s`, `controller_timeout_s`,
`max_lookahead_s`, `max_commands_bytes`, `thread_priority`, `recorder_lead_s`,
`recorder_timeout_s`; `config_file` and every model key of
config/hiflpc.yaml by its dotted name.
"""
from __future__ import annotations

import json
import sys
import time
from collections import deque

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node

from ..io import codec
from ..io.cdr import CdrMessages
from ..core.channels import PRESSURE_SENSORS, SAMPLE_DT_S, sample_index
from ..core.config import ConfigError, load_config
from ..lockstep import PlantLogic, plant_keys, plant_restart_only, sensor_noise, step_messages
from ..lockstep.gate import CommandGate, fmt_id
from ..lockstep.health import RECORDER_WARN_S, plant_status
from ..lockstep.pacer import MODES, Pacer
from ..lockstep.recorders import RecorderPace
from .common import (LeanSpinner, RefusalLog, StartupError, accept, check_overrides, declare,
                     declare_config, describe, deserialize, keep_large_buffers, log_refusals,
                     ThreadScheduling, refuse, release_memory, run_main, topic_qos)
from .dds_profile import use_profile


# realtime: the look-ahead the plant takes with an answer (fast mode: max_lookahead_s)
REALTIME_LOOKAHEAD_S = 0.1


TRIM_PERIOD_S = 5.0


class PlantNode(Node):
    def __init__(self):
        super().__init__("plant")
        B = self.B = codec.rclpy_backend()
        keys = plant_keys(load_config())
        self.cfg_keys = set(keys)
        self.cfg = declare_config(self, keys, plant_restart_only)
        declare(self, "mode", "realtime", describe(
            "realtime (default): simulated time follows wall time; fast: as fast as the "
            "lockstep allows"))
        declare(self, "batch_samples", 100, describe(
            "10 kHz samples per pressures/state message", lo=1, hi=100000, integer=True))
        declare(self, "seed", 0, describe("sensor-noise seed", read_only=True))
        declare(self, "end_s", 0.0, describe(
            "stop at this simulated time and exit (0: run until shut down)", read_only=True,
            lo=0.0, hi=1e7))
        declare(self, "wait_for_subscribers", 0, describe(
            "before the first sample, wait until `pressures` has this many subscribers "
            "(then 0.5 s more, for their other subscriptions to match)",
            read_only=True, lo=0, hi=100, integer=True))
        declare(self, "request_timeout_s", 0.5, describe(
            "repeat sample_hold when no commands arrived for this long (wall)", lo=0.01, hi=60.0))
        declare(self, "controller_timeout_s", 1.0, describe(
            "the controller in charge is let go once it leaves a request unanswered this long "
            "(wall); the next controller to answer takes over", read_only=True,
            lo=0.05, hi=600.0))
        declare(self, "max_lookahead_s", 1.0, describe(
            "look-ahead accepted with an answer, simulated seconds (the rest is dropped and "
            f"asked for again); in realtime mode at most {REALTIME_LOOKAHEAD_S:g} s, so that "
            "`fire` and parameter changes reach the plant as promptly as without look-ahead",
            read_only=True, lo=0.0, hi=60.0))
        declare(self, "max_commands_bytes", codec.MAX_BYTES["commands"], describe(
            "a serialized commands message over this size is refused before decoding",
            read_only=True, lo=1024, hi=64 * 2**20, integer=True))
        declare(self, "recorder_lead_s", 1.0, describe(
            "fast mode: publish at most this much simulated time beyond what the slowest "
            "recorder has written (its `recorded` reports), so that its backlog stays "
            "bounded (0: never wait for a recorder); realtime mode never waits",
            read_only=True, lo=0.0, hi=3600.0))
        declare(self, "recorder_timeout_s", 2.0, describe(
            "fast mode: a recorder that reports nothing for this long (wall) while the plant "
            "waits for it is let go until it reports again", read_only=True, lo=0.05, hi=600.0))
        declare(self, "thread_priority", 50, describe(
            "realtime mode: SCHED_FIFO priority of the loop that integrates and publishes "
            "(1-99; 0: the default policy); refused by the OS: a warning, and the default",
            read_only=True, lo=0, hi=99, integer=True))
        p = self.get_parameter
        self.mode = p("mode").value
        if self.mode not in MODES:
            raise StartupError(f"'mode' = {self.mode!r} must be one of {', '.join(MODES)}")
        end_s = float(p("end_s").value)
        self.logic = PlantLogic(self.cfg, seed=int(p("seed").value),
                                batch_samples=int(p("batch_samples").value),
                                end_k=sample_index(end_s) if end_s > 0 else None)
        self.wait_for = int(p("wait_for_subscribers").value)
        self.request_timeout = float(p("request_timeout_s").value)
        self.max_lookahead = float(p("max_lookahead_s").value)
        self.gate = CommandGate(float(p("controller_timeout_s").value), self._lookahead_cap())
        self.max_commands_bytes = int(p("max_commands_bytes").value)
        self.recorders = RecorderPace(sample_index(float(p("recorder_lead_s").value)),
                                      float(p("recorder_timeout_s").value), RECORDER_WARN_S)
        self.status_name = codec.status_name(self.get_name(), self.get_namespace())
        self.refusals = RefusalLog(self.get_logger())
        self.noise = sensor_noise(self.cfg)
        self.cdr = CdrMessages()
        self._warm_up()

        pub = lambda name: self.create_publisher(  # noqa: E731
            B[codec.TOPIC[name].msgtype], name, topic_qos(name))
        self.pub_pressures = pub("pressures")
        self.pubs = {name: pub(name) for name in
                     ("pressures", *(f"{s}/pressure" for s in PRESSURE_SENSORS), "state",
                      "cycle_report", "/clock")}
        self.pub_pressures = self.pubs["pressures"]
        self.pub_request = pub("sample_hold")
        self.pub_status = pub("plant_status")
        self.pub_diag = pub("/diagnostics")
        self.data_pubs = list(self.pubs.values())
        # raw: the size is checked before anything is decoded
        self.sub_commands = self.create_subscription(
            B[codec.FLOAT64_MULTI_ARRAY], "commands", self.on_commands, topic_qos("commands"),
            raw=True)
        self.sub_draw = self.create_subscription(
            B[codec.FLOAT64], "reservoir/draw", self.on_draw, topic_qos("reservoir/draw"))
        self.sub_recorded = self.create_subscription(
            B[codec.FLOAT64_MULTI_ARRAY], codec.RECORDED.name, self.on_recorded,
            topic_qos(codec.RECORDED.name))
        check_overrides(self, self.cfg)
        log_refusals(self, self.cfg_keys)
        # the node is built by the thread that runs its loop (run_main)
        self.scheduling = ThreadScheduling(int(p("thread_priority").value))
        self._schedule()
        self.add_on_set_parameters_callback(self.on_parameters)

        self.started = False
        self._ready_since = None
        self.done = False
        self.pacer = Pacer(self.mode, self.logic.sim.period)  # (due sample, publish thunk)
        self.last_request = None        # (k_from, k_until, measured) last sent
        self.last_request_wall = 0.0
        self.last_status_wall = 0.0
        self.published_k = 0            # samples published so far
        self.t_first = None             # wall time the first commands arrived
        self.cpu_first = 0.0            # process CPU time (all threads) then
        self.t_first_unix_ns = None
        self.busy = {"integrate": 0.0, "outputs": 0.0, "publish": 0.0}  # CPU seconds
        self.latency_ms: deque = deque(maxlen=20000)   # the latest batches' (realtime)
        self.lag_max_s = None           # realtime: the largest lag since the last status
        # when to give freed heap memory back (release_memory): every TRIM_PERIOD_S, and soon
        # after huge messages were refused (keep_large_buffers keeps freed buffers otherwise)
        self.trim_at = time.monotonic() + TRIM_PERIOD_S
        self.counts = {"commands": 0, "commands_refused": 0, "repeats": 0, "draws": 0,
                       "draws_refused": 0, "requests": 0, "requests_repeated": 0,
                       "recorded_refused": 0}
        self.get_logger().info(
            f"plant ready: mode {self.mode}, {self.logic.batch_samples} samples a batch, "
            f"period {self.logic.sim.period} samples"
            + (f", ends at {end_s:g} s" if end_s > 0 else ""))

    def _schedule(self) -> None:
        warning = self.scheduling.apply(self.mode == "realtime")
        if warning:
            self.get_logger().warning(warning)

    def _lookahead_cap(self) -> float:
        return (min(self.max_lookahead, REALTIME_LOOKAHEAD_S) if self.mode == "realtime"
                else self.max_lookahead)

    def _warm_up(self) -> None:
        """Load the compiled kernel now (~0.3 s on its first call), not in the first period."""
        from ..core.model import Simulator
        Simulator(self.cfg).advance(1)

    # --- inputs ------------------------------------------------------------------------------
    def on_commands(self, raw: bytes) -> None:
        batch = None
        try:
            codec.check_size("commands", len(raw), self.max_commands_bytes)
            batch = codec.decode_commands(deserialize(raw, self.B[codec.FLOAT64_MULTI_ARRAY]))
            admitted = self.gate.admit(batch)
            if admitted is not None and self.logic.accept(admitted):
                self.counts["commands"] += 1
                paired = self.gate.taken(admitted)
                if paired:
                    self.get_logger().info(paired)
                if self.t_first is None:
                    self.t_first = time.monotonic()
                    self.t_first_unix_ns = time.time_ns()
                    self.cpu_first = time.process_time()
                if self.pacer.anchor is None and self.mode == "realtime":
                    self._anchor(0)
            else:
                self.counts["repeats"] += 1
        except codec.MessageError as exc:
            self.counts["commands_refused"] += 1
            self.gate.refuse(exc, batch.controller if batch is not None else None)
            self.refusals.log("commands", exc)
            if exc.kind == "too_large":   # once the flood is over (`work`)
                self.trim_at = min(self.trim_at, time.monotonic() + 0.5)

    def on_draw(self, msg) -> None:
        try:
            v = codec.decode_draw(msg)
            k = self.logic.push_draw(v)
            self.counts["draws"] += 1
            self.get_logger().info(f"reservoir draw {v:g} kg/s from t = {k * SAMPLE_DT_S:.4f} s")
        except codec.MessageError as exc:
            self.counts["draws_refused"] += 1
            self.refusals.log("reservoir/draw", exc)

    def on_recorded(self, msg) -> None:
        try:
            samples, ident = codec.decode_recorded(msg)
        except codec.MessageError as exc:
            self.counts["recorded_refused"] += 1
            self.refusals.log(codec.RECORDED.name, exc)
            return
        news = self.recorders.note(ident, samples, time.monotonic())
        if news:
            self.get_logger().info(news)

    def held_by_recorder(self) -> bool:
        """Fast mode: a recorder has not written enough of what was published yet."""
        if self.mode != "fast":
            return False
        now = time.monotonic()
        held, gone = self.recorders.holds(self.published_k, now)
        for text in gone:
            self.get_logger().warning(text)
        if held and self.recorders.warn_due(now):
            self.publish_diagnostics()      # the WARN at once, not at the next period
        return held

    def on_parameters(self, params):
        cfg_changes = {p.name: p.value for p in params if p.name in self.cfg_keys}
        other = {p.name: p.value for p in params if p.name not in self.cfg_keys}
        try:
            new = self.cfg.with_values(cfg_changes) if cfg_changes else self.cfg
            if "mode" in other and other["mode"] not in MODES:
                raise ConfigError(f"'mode' = {other['mode']!r} must be one of "
                                  f"{', '.join(MODES)}", "mode")
            if "batch_samples" in other and not 1 <= int(other["batch_samples"]) <= 100000:
                raise ConfigError("'batch_samples' must lie in [1, 100000]", "batch_samples")
            if "request_timeout_s" in other and not 0.01 <= float(other["request_timeout_s"]) <= 60:
                raise ConfigError("'request_timeout_s' must lie in [0.01, 60]", "request_timeout_s")
            if cfg_changes:
                self.logic.apply_config(new, cfg_changes)
        except (ConfigError, TypeError, ValueError) as exc:
            return refuse(self, str(exc))
        self.cfg = new
        self.noise = sensor_noise(new)
        if "batch_samples" in other:
            self.logic.batch_samples = int(other["batch_samples"])
        if "mode" in other and other["mode"] != self.mode:
            self.mode = other["mode"]
            self.gate.max_lookahead_s = self._lookahead_cap()
            self.pacer.set_mode(self.mode)
            self._schedule()
            if self.mode == "realtime" and self.started:
                self._anchor(self.published_k)
        if "request_timeout_s" in other:
            self.request_timeout = float(other["request_timeout_s"])
        if cfg_changes or other:
            self.get_logger().info(f"parameters set: {', '.join(sorted({**cfg_changes, **other}))}")
        return accept()

    # --- the loop -------------------------------------------------------------------------------
    def _anchor(self, k: int) -> None:
        """Realtime: sample k is due now (lockstep.pacer: CLOCK_MONOTONIC)."""
        self.pacer.anchor_at(k)
        self.publish_status()

    def _send_request(self, repeat: bool = False) -> None:
        k_from, k_until = self.logic.request()
        m = self.logic.last_measured
        self.last_request = (k_from, k_until)
        token = self.gate.issue(k_from, k_until)
        self.pub_request.publish(codec.encode_sample_hold(
            self.B, k_from, k_until, m, token, self.gate.paired or 0, self.logic.last_levels))
        self.last_request_wall = time.monotonic()
        self.counts["requests"] += 1
        if repeat:
            self.counts["requests_repeated"] += 1

    def ready(self) -> bool:
        """A controller listens to sample_hold, and `pressures` has wait_for subscribers
        (then a short settle, for their other subscriptions to match as well)."""
        if self.pub_request.get_subscription_count() < 1:
            return False
        if self.wait_for > 0 and self.pub_pressures.get_subscription_count() < self.wait_for:
            return False
        if self.wait_for > 0:
            if self._ready_since is None:
                self._ready_since = time.monotonic()
            if time.monotonic() - self._ready_since < 0.5:
                return False
        return True

    def work(self) -> float | None:
        """Integrate and publish what is allowed now; the seconds to wait for more."""
        if time.monotonic() >= self.trim_at and not self.pacer.due_soon(0.005):
            self.trim_at = time.monotonic() + TRIM_PERIOD_S
            release_memory()
        if time.monotonic() - self.last_status_wall >= 1.0 and not self.pacer.due_soon():
            self.publish_status()
        if not self.started:
            if not self.ready():
                self.get_logger().info(
                    "waiting for a controller on sample_hold"
                    + (f" and {self.wait_for} subscriber(s) on pressures"
                       if self.wait_for else ""), throttle_duration_sec=5.0)
                return 0.02
            self.started = True
            self._send_request()
        self._publish_due()
        held = False
        while self.logic.can_step() and self.pacer.may_integrate(self.logic.request()[0]):
            held = self.held_by_recorder()
            if held:
                break
            self._step()
            self._publish_due()
        if not held:
            self.recorders.release()
        if self.logic.finished and not self.pacer.queue:
            self.done = True
            return 0.0
        if self.pacer.queue:
            return self.pacer.wait_s(self.logic.request()[0] if self.logic.can_step() else None)
        if held:   # until a recorder's next report wakes the loop, or one is due to be let go
            return self.recorders.wait_s(time.monotonic())
        timeout = self.request_timeout if self.t_first is not None else min(
            0.2, self.request_timeout)  # the very first request may race discovery
        let_go = self.gate.check_silence()
        if let_go:      # ask again at once: a controller standing by takes over
            self.get_logger().warning(let_go)
            self._send_request(repeat=True)
        wait = self.last_request_wall + timeout - time.monotonic()
        if wait <= 0 and not self.logic.finished:
            k_from, k_until = self.last_request
            self.get_logger().warning(
                f"waiting for commands for [{k_from * SAMPLE_DT_S:.4f}, "
                f"{k_until * SAMPLE_DT_S:.4f}) s from the controller", throttle_duration_sec=5.0)
            self._send_request(repeat=True)
            wait = timeout
        return wait

    def _publish_due(self) -> None:
        due = self.pacer.pop_due()
        if not due:
            return
        t0 = time.perf_counter()
        for item in due:
            if callable(item):        # a request due with its batch (realtime)
                item()
                continue
            topic, raw, k_due = item
            self.pubs[topic].publish(raw)
            if topic == "pressures":
                if self.pacer.paced:
                    late = self.pacer.late_s(k_due)
                    self.latency_ms.append(1e3 * late)
                    self.lag_max_s = late if self.lag_max_s is None else max(self.lag_max_s,
                                                                             late)
                self.published_k = k_due
        self.busy["publish"] += time.perf_counter() - t0

    def _step(self) -> None:
        t0 = time.perf_counter()
        block = self.logic.integrate()
        self.busy["integrate"] += time.perf_counter() - t0
        rt = self.pacer.paced
        k_end = block.k0 + block.n
        if rt and self.pacer.late_s(k_end) > 0.005:
            self.get_logger().warning(
                f"controller lags: the samples up to t = {k_end * SAMPLE_DT_S:.4f} s are "
                f"{1e3 * self.pacer.late_s(k_end):.1f} ms late", throttle_duration_sec=2.0)
        if not self.logic.finished and not self.logic.can_step():
            if rt:
                self.pacer.push(k_end, self._send_request)
            else:  # at once: the controller plans while the batch is published
                self._send_request()
        t1 = time.perf_counter()
        step = self.logic.outputs_of(block)
        push = self.pacer.push
        # serialized here (io.cdr) and published as bytes: no message objects on this path
        for k_due, topic, raw in step_messages(self.cdr, step, self.noise):
            push(k_due, (topic, raw, k_due))
        self.busy["outputs"] += time.perf_counter() - t1

    def publish_status(self) -> None:
        self.last_status_wall = time.monotonic()
        lat = np.array(self.latency_ms) if self.latency_ms else None
        status = {
            "mode": self.mode, "t_s": self.published_k * SAMPLE_DT_S,
            "samples": self.published_k, "started": self.started,
            "finished": self.logic.finished,
            "holds_commands_until_s": self.logic.horizon * SAMPLE_DT_S,
            "anchor_unix_ns": self.pacer.anchor_unix_ns if self.mode == "realtime" else None,
            "anchor_monotonic_ns": (self.pacer.anchor_monotonic_ns if self.mode == "realtime"
                                    else None),
            "first_commands_unix_ns": self.t_first_unix_ns,
            "lag_s": (max(0.0, self.pacer.late_s(self.published_k)) if self.pacer.paced
                      else None),
            "publish_latency_ms": None if lat is None else {
                "n": int(lat.size), "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)), "max": float(lat.max())},
            "busy_s": {k: round(v, 4) for k, v in self.busy.items()},
            "lookahead_periods_used": self.logic.lookahead_used,
            "lookaheads_ended_by_guard": self.logic.lookahead_dropped,
            "controller_in_charge": fmt_id(self.gate.paired),
            "refused_by_kind": dict(self.gate.refused),
            "lookaheads_capped": self.gate.capped,
            "scheduling": self.scheduling.state,
            "recorders_waited_for": self.recorders.recorders,
            "waits_for_recorders": self.recorders.waits,
            **self.counts,
        }
        self.pub_status.publish(codec.encode_string(self.B, json.dumps(status)))
        self.publish_diagnostics()

    def publish_diagnostics(self) -> None:
        g = self.gate
        waiting = (time.monotonic() - g.sent_at
                   if g.sent_at is not None and not g.answered and self.started else None)
        lag = max(0.0, self.pacer.late_s(self.published_k)) if self.pacer.paced else None
        st = plant_status(
            *self.status_name, mode=self.mode, started=self.started,
            finished=self.logic.finished, sim_t_s=self.published_k * SAMPLE_DT_S, lag_s=lag,
            lag_max_s=self.lag_max_s if self.pacer.paced else None, waiting_s=waiting,
            gate=g, queue_depth=len(self.pacer.queue),
            horizon_s=self.logic.horizon * SAMPLE_DT_S, counts=self.counts,
            scheduling=self.scheduling.state, recorders=self.recorders.recorders,
            recorder_held_s=(None if self.recorders.held_since is None or self.mode != "fast"
                             else time.monotonic() - self.recorders.held_since))
        self.lag_max_s = None
        self.pub_diag.publish(codec.encode_diagnostics(
            self.B, self.get_clock().now().nanoseconds, [st]))

    def linger(self, timeout_s: float = 3.0) -> None:
        """At the end of a run: until every subscriber has acknowledged everything."""
        self.publish_status()
        deadline = Duration(seconds=timeout_s)
        for p in self.data_pubs + [self.pub_status, self.pub_diag]:
            p.wait_for_all_acked(deadline)


def loop(node: PlantNode, executor) -> int:
    # one `commands` message per wake-up: between two, due batches are published
    spinner = LeanSpinner(node, executor, [(node.sub_commands, node.on_commands, 1),
                                           (node.sub_draw, node.on_draw),
                                           (node.sub_recorded, node.on_recorded)])
    while not node.done:
        wait = node.work()
        if node.done:
            break
        spinner.spin_once(wait)
    wall = time.monotonic() - (node.t_first or time.monotonic())
    cpu = time.process_time() - node.cpu_first
    sim = node.published_k * SAMPLE_DT_S
    node.get_logger().info(
        f"run complete at t = {sim:.4f} s: {wall:.2f} s wall since the first commands "
        f"({sim / max(wall, 1e-9):.1f}x real time); {node.counts['commands']} command "
        f"messages, {node.counts['commands_refused']} refused; busy "
        + ", ".join(f"{k} {v:.2f} s" for k, v in node.busy.items())
        + f"; process CPU {cpu:.2f} s ({1e3 * cpu / max(sim, 1e-9):.1f} ms per simulated s)")
    node.linger()
    return 0


def main(args=None) -> int:
    use_profile("node")   # before rclpy.init: writers that heartbeat every 0.1 s
    keep_large_buffers()
    return run_main("plant", PlantNode, loop, args=args)


if __name__ == "__main__":
    sys.exit(main())
