"""`ros2 run hiflpc_ros monitor`: the live gap monitor (docs/monitor.md).

Subscribes to a rig's `pressures` (the sensor samples) and `state` (of which it reads only the
command levels as applied, the rig's solenoid states, and the buffer sensor), runs the model
(the packaged nominal config, or `config_file`) in lockstep with those commands and publishes,
at the end of each cycle, `gap` (std_msgs/String, JSON) and, once a second and on every change,
/diagnostics. The logic is hiflpc_ros.diagnosis.monitor; this node only translates.

Parameters: window_cycles (8), verdict_every_cycles (8, 0 = no verdict), verdict_effects
(candidate ids, [] = the whole library), config_file, stall_timeout_s (1.0), behind_limit_s
(2.0); topic names are remappable (-r pressures:=/rig/pressures).
"""
from __future__ import annotations

import json
import sys
import time

from rclpy.node import Node

from ..core.channels import COMMAND_NAMES, SAMPLE_DT_S
from ..core.config import ConfigError, load_config
from ..diagnosis.monitor import MonitorCore, jsonable, status_of
from ..io import codec
from .common import (LeanSpinner, StartupError, declare, describe, qos, run_main)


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
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        try:
            cfg = load_config(p("config_file") or None)
        except ConfigError as exc:
            raise StartupError(str(exc)) from None
        ids = [i for i in p("verdict_effects") if i] or None
        every = int(p("verdict_every_cycles"))
        self.core = MonitorCore(cfg, int(p("window_cycles")), every, verdict=every > 0,
                                effect_ids=ids, log=self.get_logger().warning)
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
        s1 = self.create_subscription(arr, "pressures", self._on_pressures, q)
        s2 = self.create_subscription(arr, "state", self._on_state, q)
        self.subs = [(s1, self._on_pressures), (s2, self._on_state)]
        self.last_data = None
        self.last_gap = None
        self.last_level = None
        self.next_status = 0.0
        self.gaps_published = 0
        self._state_idx = None

    def _on_pressures(self, msg) -> None:
        self.last_data = time.monotonic()
        self.core.add_pressures(codec.decode_pressures(msg))

    def _on_state(self, msg) -> None:
        self.last_data = time.monotonic()
        names, rows = codec.decode_state(msg)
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
        behind = 0.0
        if self.core.sim is not None:
            behind = (self.core.n - self.core._model.n) * SAMPLE_DT_S
        level, text, vals = status_of(self.last_gap, jsonable(self.core.last_verdict),
                                      stalled, self.stall_after, behind, self.behind_limit)
        vals.update(restarts=self.core.restarts, verdicts_skipped=self.core.verdicts_skipped,
                    gaps_published=self.gaps_published)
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
    return run_main("monitor", MonitorNode, loop, args=args)


if __name__ == "__main__":
    sys.exit(main())
