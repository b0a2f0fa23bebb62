"""`ros2 run hiflpc_ros controller`: the seed's Real-Time Workshop control, on the graph.

A thin rclpy wrapper around `hiflpc_ros.lockstep.ControllerLogic`. For every `sample_hold`
request of the plant it plans that controller period (Spark, Air Injector, Propane Injector
and Exhaust pulses of each cycle, the buffer tank's on/off regulator) and publishes it on
`commands` as actuation events stamped in simulated time (layout: hiflpc_ros.io.codec).

Parameters: every `controller.*` key of config/hiflpc.yaml (frequency and pulse timings,
buffer thresholds; they apply from the next cycle on) except `controller.period_s` (the
plant's), `config_file`; `mode` (open_loop | closed_loop), `setpoint_pa`, `injection_gain`,
`injection_scale_min`, `injection_scale_max` (closed loop, at run time too); `cycles` (fire
this many, 0 = until stopped) and `autostart` (fire from t = 0, or wait for `fire`);
`wait_for_subscribers` (answer only once `commands` has that many subscribers);
`diagnostics_period_s` (the status period, 1 s).
Topic `fire` (std_msgs/Int32): n > 0 fire n cycles, 0 stop, n < 0 fire until stopped.

Each answer carries the request's token and this controller's id (random, drawn at start-up
and logged). A controller that starts on a running plant, or comes into charge after another
one, takes over from the plant's reported state (`lockstep.ControllerLogic`); while another
controller is in charge it stands by (its answers are refused by the plant) and says so.
`sample_hold` is taken as serialized bytes and refused over its size limit before decoding.
Health: /diagnostics once a second (`diagnostics_period_s`; `lockstep.health.controller_status`),
and at once whenever the controller comes into or out of charge.
"""
from __future__ import annotations

import sys
import time

from rclpy.node import Node

from ..io import codec
from ..core.channels import SAMPLE_DT_S
from ..core.config import ConfigError, load_config
from ..lockstep import MODES, ClosedLoopSettings, ControllerLogic, controller_keys
from ..lockstep.gate import fmt_id, random_tokens
from ..lockstep.health import controller_status
from .common import (LeanSpinner, RefusalLog, StartupError, accept, check_overrides, declare,
                     declare_config, deserialize, describe, final_log, log_refusals, refuse,
                     run_main, topic_qos)
from .dds_profile import use_profile

CLOSED = ("setpoint_pa", "injection_gain", "injection_scale_min", "injection_scale_max")


class ControllerNode(Node):
    def __init__(self):
        super().__init__("controller")
        B = self.B = codec.rclpy_backend()
        keys = controller_keys(load_config())
        self.cfg_keys = set(keys)
        self.cfg = declare_config(self, keys, lambda k: False)
        d = ClosedLoopSettings()
        declare(self, "mode", "open_loop", describe(
            "open_loop: the seed's fixed-frequency firing; closed_loop: hold setpoint_pa"))
        declare(self, "setpoint_pa", d.setpoint_pa, describe(
            "closed loop: reservoir pressure to hold [Pa]", lo=1e5, hi=1.5e6))
        declare(self, "injection_gain", d.gain, describe(
            "closed loop: injection scale per relative pressure error", lo=0.0, hi=100.0))
        declare(self, "injection_scale_min", d.scale_min, describe(
            "closed loop: smallest injection-duration scale", lo=0.1, hi=3.0))
        declare(self, "injection_scale_max", d.scale_max, describe(
            "closed loop: largest injection-duration scale (lowered to fit the cycle)",
            lo=0.1, hi=3.0))
        declare(self, "cycles", 0, describe(
            "cycles to fire (0: until stopped)", read_only=True, lo=0, hi=10**9, integer=True))
        declare(self, "autostart", True, describe(
            "fire from the first sample (false: wait for a `fire` message)", read_only=True))
        declare(self, "lookahead_periods", 49, describe(
            "periods of guarded look-ahead sent with each answer (0: strict one-period "
            "lockstep); fewer round trips, same samples (a realtime plant takes 0.1 s of it)",
            lo=0, hi=1000, integer=True))
        declare(self, "wait_for_subscribers", 0, describe(
            "give the first answer only once `commands` has this many subscribers",
            read_only=True,
            lo=0, hi=100, integer=True))
        declare(self, "diagnostics_period_s", 1.0, describe(
            "period of the /diagnostics status [s]; a change of charge is published at once "
            "besides", read_only=True, lo=0.1, hi=3600.0))
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.ident = next(random_tokens())
        try:
            self.closed = self._closed({})
            self.logic = ControllerLogic(self.cfg, ident=self.ident, mode=p("mode"),
                                         cycles=int(p("cycles")) or None,
                                         autostart=bool(p("autostart")), closed=self.closed,
                                         keep_decisions=False)
        except ConfigError as exc:
            raise StartupError(str(exc)) from None
        self.wait_for = int(p("wait_for_subscribers"))
        self.lookahead = int(p("lookahead_periods"))
        self.pub = self.create_publisher(B[codec.FLOAT64_MULTI_ARRAY], "commands",
                                         topic_qos("commands"))
        self.pub_diag = self.create_publisher(B[codec.DIAGNOSTIC_ARRAY], "/diagnostics",
                                              topic_qos("/diagnostics"))
        # raw: the size is checked before anything is decoded
        self.sub_request = self.create_subscription(
            B[codec.FLOAT64_MULTI_ARRAY], "sample_hold", self.on_request, topic_qos("sample_hold"),
            raw=True)
        self.sub_fire = self.create_subscription(B[codec.INT32], "fire", self.on_fire,
                                                 topic_qos("fire"))
        check_overrides(self, self.cfg)
        log_refusals(self, self.cfg_keys)
        self.add_on_set_parameters_callback(self.on_parameters)
        self.deferred = None
        self.answered = False
        self.timer = self.create_timer(0.02, self.on_timer)
        self.diag_timer = self.create_timer(float(p("diagnostics_period_s")),
                                            self.publish_diagnostics)
        self.counts = {"new": 0, "repeat": 0, "guard": 0, "jump": 0, "restart": 0,
                       "takeover": 0, "standby": 0}
        self.refused = {k: 0 for k in codec.REFUSAL_KINDS}
        self.last_refused = None
        self.last_request = None          # monotonic time of the last request heard
        self.plant_controller = None      # the controller the plant reports in charge
        self.refusals = RefusalLog(self.get_logger())
        self.status_name = codec.status_name(self.get_name(), self.get_namespace())
        self.busy = 0.0
        self.get_logger().info(
            f"controller ready: id {fmt_id(self.ident)}, {self.logic.mode}, "
            f"{self.cfg['controller.freq_hz']:g} Hz, cycle {self.logic.timing.period} samples")

    def _closed(self, changes: dict) -> ClosedLoopSettings:
        v = {n: changes.get(n, self.get_parameter(n).value) for n in CLOSED}
        s = ClosedLoopSettings(float(v["setpoint_pa"]), float(v["injection_gain"]),
                               float(v["injection_scale_min"]), float(v["injection_scale_max"]))
        s.check()
        return s

    def on_request(self, raw: bytes) -> None:
        try:
            codec.check_size("sample_hold", len(raw))
            req = codec.decode_sample_hold(deserialize(raw, self.B[codec.FLOAT64_MULTI_ARRAY]))
        except codec.MessageError as exc:
            self.refused[exc.kind] += 1
            self.last_refused = time.monotonic()
            self.refusals.log("sample_hold", exc)
            return
        self.last_request = time.monotonic()
        self.plant_controller = req.controller or None
        if (self.wait_for > 0 and not self.answered
                and self.pub.get_subscription_count() < self.wait_for):
            self.deferred = req    # only before the first answer (a recorder may leave later)
            return
        self.answer(req)

    def answer(self, req) -> None:
        self.answered = True
        t0 = time.perf_counter()
        was_in_charge = self.logic.in_charge
        batch, status = self.logic.respond(req, self.lookahead)
        self.counts[status] += 1
        if self.logic.in_charge != was_in_charge:
            # a hand-over (or the first request) is on /diagnostics at once, not at the next
            # 1 Hz status: a controller that takes over shortly before the run ends would
            # otherwise never say it was in charge
            self.publish_diagnostics()
        if status in ("jump", "restart"):  # 'guard' is routine: a look-ahead ended
            self.get_logger().warning(
                f"plant request at t = {req.k_from * SAMPLE_DT_S:.4f} s: {status} "
                "(the plant and this controller were not in step)")
        elif status == "takeover":
            k, sent = self.logic.takeovers[-1]
            self.get_logger().warning(
                f"taking over a running plant at t = {k * SAMPLE_DT_S:.4f} s from its reported "
                "state: " + (", ".join(f"{ch} {v:g} at {kk * SAMPLE_DT_S:.4f} s"
                                       for kk, ch, v in sent) or "nothing under way")
                + f"; the first cycle from t = "
                + (f"{self.logic.next_slot * SAMPLE_DT_S:.4f} s" if self.logic.next_slot
                   is not None else "the next `fire`"))
        elif status == "standby":
            self.get_logger().warning(
                f"standby: the plant is run by controller {fmt_id(req.controller)}; this one "
                f"({fmt_id(self.ident)}) is refused until that one is gone",
                throttle_duration_sec=5.0)
        self.pub.publish(codec.encode_command_batch(self.B, batch))
        self.busy += time.perf_counter() - t0

    def publish_diagnostics(self) -> None:
        now = time.monotonic()
        st = controller_status(
            *self.status_name, ident=self.ident, in_charge=self.logic.in_charge,
            plant_controller=self.plant_controller, mode=self.logic.mode,
            fired=self.logic.fired,
            since_request_s=None if self.last_request is None else now - self.last_request,
            answered=self.counts, refused=self.refused,
            last_refused_age_s=None if self.last_refused is None else now - self.last_refused,
            pending=len(self.logic.pending))
        self.pub_diag.publish(codec.encode_diagnostics(
            self.B, self.get_clock().now().nanoseconds, [st]))

    def on_timer(self) -> None:
        if self.deferred is not None and (self.answered or
                                          self.pub.get_subscription_count() >= self.wait_for):
            req, self.deferred = self.deferred, None
            self.answer(req)

    def on_fire(self, msg) -> None:
        n = int(msg.data)
        self.logic.fire(n)
        self.get_logger().info("fire: " + ("stop" if n == 0 else "until stopped" if n < 0
                                           else f"{n} cycles"))

    def on_parameters(self, params):
        cfg_changes = {p.name: p.value for p in params if p.name in self.cfg_keys}
        other = {p.name: p.value for p in params if p.name not in self.cfg_keys}
        try:
            new = self.cfg.with_values(cfg_changes) if cfg_changes else self.cfg
            closed = self._closed(other) if set(other) & set(CLOSED) else self.closed
            mode = other.get("mode", self.logic.mode)
            if mode not in MODES:
                raise ConfigError(f"'mode' = {mode!r} must be one of {', '.join(MODES)}", "mode")
            if "lookahead_periods" in other and not 0 <= int(other["lookahead_periods"]) <= 1000:
                raise ConfigError("'lookahead_periods' must lie in [0, 1000]", "lookahead_periods")
            if cfg_changes:
                self.logic.set_config(new)
            self.logic.set_mode(mode, closed)
            if "lookahead_periods" in other:
                self.lookahead = int(other["lookahead_periods"])
        except (ConfigError, TypeError, ValueError) as exc:
            return refuse(self, str(exc))
        self.cfg, self.closed = new, closed
        self.get_logger().info(f"parameters set: {', '.join(sorted({**cfg_changes, **other}))}")
        return accept()


def loop(node: ControllerNode, executor) -> int:
    spinner = LeanSpinner(node, executor, [(node.sub_request, node.on_request),
                                           (node.sub_fire, node.on_fire)])
    try:
        while True:
            spinner.spin_once(None)
    finally:
        final_log(node, f"answered {sum(node.counts.values())} requests ({node.counts}); "
                        f"busy {node.busy:.3f} s")


def main(args=None) -> int:
    use_profile("node")   # before rclpy.init: writers that heartbeat every 0.1 s
    return run_main("controller", ControllerNode, loop, args=args)


if __name__ == "__main__":
    sys.exit(main())
