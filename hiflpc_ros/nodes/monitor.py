"""`ros2 run hiflpc_ros monitor`: the live gap monitor (docs/monitor.md).

Subscribes to a rig's sensor samples (`pressure_input`: `batches`, our `pressures`; or
`per_sensor`, one sensor_msgs/FluidPressure per sample on `combustion/pressure`,
`compression/pressure`, `reservoir/pressure` and, if there is one, `buffer/pressure`) and to what
was commanded (`command_input`: `state`, of which it reads only the command levels as applied,
the rig's solenoid states, and the buffer sensor; `commands`, our controller's batches with the
plant's `sample_hold` requests; or `none`, the timing from the controller config with each
cycle's phase found in the data), runs the model (the packaged nominal config, or
`config_file`) in lockstep with those commands and publishes, at the end of each cycle, `gap`
(std_msgs/String, JSON) and, once a second and on every change, /diagnostics. The logic is
hiflpc_ros.diagnosis.monitor and .monitor_inputs; this node only translates.

Parameters: pressure_input, command_input, window_cycles (8), verdict_every_cycles (8, 0 = no
verdict), verdict_effects (candidate ids, [] = the whole library), config_file, stall_timeout_s
(1.0), behind_limit_s (2.0), timing_every_cycles (8); topic names are remappable
(-r pressures:=/rig/pressures).
"""
from __future__ import annotations

import json
import sys
import time

from rclpy.node import Node

from ..core.channels import COMMAND_NAMES, SAMPLE_DT_S
from ..core.config import ConfigError, load_config
from ..diagnosis.monitor import MonitorCore, jsonable, status_of
from ..diagnosis.monitor_inputs import (CHAMBER_SENSORS, CommandLevels, InferredLevels,
                                        SensorJoin)
from ..io import codec
from .common import (LeanSpinner, StartupError, declare, describe, qos, run_main)
from .dds_profile import use_profile


PRESSURE_INPUTS = ("batches", "per_sensor")
COMMAND_INPUTS = ("state", "commands", "none")


class MonitorNode(Node):
    def __init__(self):
        super().__init__("monitor")
        declare(self, "window_cycles", 8, describe(
            "cycles in the sliding window of the gap", read_only=True, lo=2, hi=1000, integer=True))
        declare(self, "verdict_every_cycles", 8, describe(
            "a diagnosis of the window every so many cycles (0: none)", read_only=True,
            lo=0, hi=1000, integer=True))
        declare(self, "verdict_effects", [""], describe(
            "candidate effect ids for the verdict ([''] = the whole library)", read_only=True))
        declare(self, "config_file", "", describe(
            "the model's parameter overrides (YAML, e.g. from diagnose --emit-config)",
            read_only=True))
        declare(self, "stall_timeout_s", 1.0, describe(
            "ERROR once no data arrived for this long", read_only=True, lo=0.01, hi=1e6))
        declare(self, "behind_limit_s", 2.0, describe(
            "ERROR once the model lags the data by this much", read_only=True, lo=0.01, hi=1e6))
        declare(self, "pressure_input", "batches", describe(
            "the sensors: 'batches' (pressures) or 'per_sensor' (one FluidPressure per sample "
            "on <sensor>/pressure)", read_only=True))
        declare(self, "command_input", "state", describe(
            "what was commanded: 'state' (levels as applied), 'commands' (+ sample_hold) or "
            "'none' (configured timing, phase found in the data)", read_only=True))
        declare(self, "timing_every_cycles", 8, describe(
            "command_input none: infer the cycle phase again every so many cycles",
            read_only=True, lo=1, hi=100000, integer=True))
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.p_in, self.c_in = p("pressure_input"), p("command_input")
        if self.p_in not in PRESSURE_INPUTS:
            raise StartupError(f"parameter 'pressure_input': {self.p_in!r} is not one of "
                               f"{', '.join(PRESSURE_INPUTS)}")
        if self.c_in not in COMMAND_INPUTS:
            raise StartupError(f"parameter 'command_input': {self.c_in!r} is not one of "
                               f"{', '.join(COMMAND_INPUTS)}")
        try:
            cfg = load_config(p("config_file") or None)
        except ConfigError as exc:
            raise StartupError(str(exc)) from None
        ids = [i for i in p("verdict_effects") if i] or None
        every = int(p("verdict_every_cycles"))
        log = self.get_logger().warning
        self.core = MonitorCore(cfg, int(p("window_cycles")), every, verdict=every > 0,
                                effect_ids=ids, log=log, regulate_buffer=self.c_in == "none")
        p_buf0 = cfg["initial.p_buf_pa"]
        self.join = SensorJoin(p_buf0) if self.p_in == "per_sensor" else None
        self.levels = (CommandLevels(p_buf0, log) if self.c_in == "commands" else
                       InferredLevels(cfg, int(p("timing_every_cycles")), log)
                       if self.c_in == "none" else None)
        self.refused = {"message": 0}
        self.stall_after = float(p("stall_timeout_s"))
        self.behind_limit = float(p("behind_limit_s"))
        self.B = codec.rclpy_backend()
        self.pub_gap = self.create_publisher(self.B[codec.STRING], "gap", qos("data"))
        self.pub_diag = self.create_publisher(self.B[codec.DIAGNOSTIC_ARRAY], "/diagnostics",
                                              qos("data"))
        self.status_name = codec.status_name("monitor", self.get_namespace())
        q = qos("data")
        q.depth = max(q.depth, 5000)   # a busy monitor queues; it never slows the rig
        arr = self.B[codec.FLOAT64_MULTI_ARRAY]
        subs = []
        if self.p_in == "batches":
            subs.append(("pressures", arr, self._on_pressures))
        else:
            fp = self.B[codec.FLUID_PRESSURE]
            q.depth = max(q.depth, 50000)         # one message per sample per sensor
            for sensor in CHAMBER_SENSORS + ("buffer",):
                subs.append((f"{sensor}/pressure", fp,
                             lambda msg, s=sensor: self._on_fluid(s, msg)))
        if self.c_in == "state":
            subs.append(("state", arr, self._on_state))
        elif self.c_in == "commands":
            subs.append(("sample_hold", arr, self._on_request))   # a request before its answer
            subs.append(("commands", arr, self._on_commands))
        self.subs = []
        for topic, typ, cb in subs:
            self.subs.append((self.create_subscription(typ, topic, cb, q), cb))
        self.last_data = None
        self.last_gap = None
        self.last_level = None
        self.next_status = 0.0
        self.gaps_published = 0
        self._state_idx = None

    def _on_pressures(self, msg) -> None:
        self.last_data = time.monotonic()
        try:
            rows = codec.decode_pressures(msg)
        except codec.MessageError as exc:
            return self._refuse("pressures", exc)
        self._rows(rows)

    def _rows(self, rows) -> None:
        self.core.add_pressures(rows)
        if self.c_in == "none":
            self._levels(self.levels.add_pressures(rows))

    def _on_fluid(self, sensor: str, msg) -> None:
        self.last_data = time.monotonic()
        st = msg.header.stamp
        try:
            k = codec.t_to_k(st.sec + st.nanosec * 1e-9, f"{sensor}/pressure header.stamp")
        except codec.MessageError as exc:
            return self._refuse(f"{sensor}/pressure", exc)
        if sensor == "buffer":
            self.join.add_buffer(k, msg.fluid_pressure)
            return
        rows = self.join.add(sensor, k, msg.fluid_pressure)
        if rows is not None:
            self._rows(rows)

    def _on_commands(self, msg) -> None:
        try:
            batch = codec.decode_commands(msg)
        except codec.MessageError as exc:
            return self._refuse("commands", exc)
        self._levels(self.levels.add_batch(batch))

    def _on_request(self, msg) -> None:
        try:
            req = codec.decode_sample_hold(msg)
        except codec.MessageError as exc:
            return self._refuse("sample_hold", exc)
        self._levels(self.levels.add_request(req))

    def _levels(self, rows) -> None:
        """Level rows an input adapter has completed (or None) to the core."""
        if rows is not None:
            self.core.add_levels(*rows)

    def _refuse(self, topic: str, exc) -> None:
        self.refused["message"] += 1
        if self.refused["message"] <= 10:
            self.get_logger().warning(f"monitor: {topic}: refused: {exc}")

    def _on_state(self, msg) -> None:
        self.last_data = time.monotonic()
        try:
            names, rows = codec.decode_state(msg)
        except codec.MessageError as exc:
            return self._refuse("state", exc)
        if self._state_idx is None or self._state_idx[0] != names:
            self._state_idx = (names, [names.index(c) for c in COMMAND_NAMES],
                               names.index("p_buf_measured_pa"))
        _, ci, bi = self._state_idx
        self.core.add_levels(rows[:, 0], rows[:, ci], rows[:, bi])

    def step(self) -> None:
        for m in self.core.poll():
            m = jsonable(m)
            if m["kind"] == "gap":
                self.last_gap = m
                self.gaps_published += 1
                v = self.core.last_verdict
                if v is not None:
                    m["last_verdict"] = {k: v.get(k) for k in ("verdict", "at_cycle",
                                                               "window_cycles", "error")}
            self.pub_gap.publish(self.B[codec.STRING](data=json.dumps(m)))
            self._status(force=True)
        self._status()

    def _status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self.next_status:
            return
        self.next_status = now + 1.0
        stalled = None if self.last_data is None else now - self.last_data
        behind = self.core.lag_samples * SAMPLE_DT_S
        level, text, vals = status_of(self.last_gap, jsonable(self.core.last_verdict),
                                      stalled, self.stall_after, behind, self.behind_limit)
        vals.update(restarts=self.core.restarts, verdicts_skipped=self.core.verdicts_skipped,
                    gaps_published=self.gaps_published, pressure_input=self.p_in,
                    command_input=self.c_in, refused_messages=self.refused["message"])
        if self.join is not None:
            vals.update(samples_incomplete=self.join.dropped)
        if isinstance(self.levels, CommandLevels):
            vals.update({f"commands_refused_{k}": v for k, v in self.levels.refused.items()})
        elif isinstance(self.levels, InferredLevels) and self.levels.report is not None:
            r = self.levels.report
            vals.update(timing="inferred", period_ms=r["period_ms"], phase_from=r["phase_from"],
                        spark_rise_offset_ms=r["spark_rise_offset_ms"])
        name, hw = self.status_name
        st = codec.diagnostic_status(name, level, text, vals, hardware_id=hw)
        self.pub_diag.publish(codec.encode_diagnostics(
            self.B, self.get_clock().now().nanoseconds, [st]))

    def close(self) -> None:
        self.core.close()


def loop(node: MonitorNode, executor) -> int:
    import rclpy
    spinner = LeanSpinner(node, executor, node.subs, slow_period_s=0.1)
    while rclpy.ok():
        spinner.spin_once(0.05)
        node.step()
    return 0


def main(args=None) -> int:
    use_profile("node")   # before rclpy.init: writers that heartbeat every 0.1 s
    return run_main("monitor", MonitorNode, loop, args=args)


if __name__ == "__main__":
    sys.exit(main())
