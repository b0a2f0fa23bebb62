"""The hiflpc nodes as processes, and an rclpy listener to them.

`Graph` starts plant / controller / recorder as separate processes (`python -m
hiflpc_ros.nodes.<name>`, or installed executables) with `--ros-args` parameters, logs each to
a file and stops them by SIGINT (then SIGKILL) by pid. `Listener` is an rclpy node that
subscribes to the plant's topics and checks what it hears (sample continuity, clock, cycle
reports, receipt latency). Used by `hiflpc demo`, `hiflpc_ros.tools.bench_graph` and the
graph tests; ros2 launch is not available from PyPI.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ..io import codec
from ..core.channels import SAMPLE_DT_S


def param_args(params: Mapping[str, object]) -> list[str]:
    """`-p name:=value` for each parameter (YAML values, as rcl parses them)."""
    out = []
    for k, v in params.items():
        if isinstance(v, bool):
            text = "true" if v else "false"
        elif isinstance(v, float):
            text = repr(v)
        elif isinstance(v, (list, tuple)):
            text = "[" + ",".join(f"'{x}'" for x in v) + "]"
        else:
            text = str(v)
        out += ["-p", f"{k}:={text}"]
    return out


def env_for_python(env: Mapping[str, str], python: str) -> dict:
    """`env` for a process of another venv's `python` (e.g. the other ROS 2 distribution's):
    without this venv's library directories on LD_LIBRARY_PATH and without the ROS wheels'
    bootstrap guard, so that the other venv's bootstrapper sets up its own libraries."""
    out = dict(env)
    here = os.path.realpath(sys.prefix)
    if os.path.realpath(os.path.dirname(os.path.dirname(python))) == here:
        return out
    out.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    parts = [p for p in out.get("LD_LIBRARY_PATH", "").split(os.pathsep)
             if p and not os.path.realpath(p).startswith(here + os.sep)
             and os.path.realpath(p) != here]
    if parts:
        out["LD_LIBRARY_PATH"] = os.pathsep.join(parts)
    else:
        out.pop("LD_LIBRARY_PATH", None)
    return out


class NodeProcess:
    def __init__(self, name: str, argv: list[str], env: Mapping[str, str], log: Path,
                 cwd: str | None = None):
        self.name = name
        self.argv = argv
        self.log_path = log
        self._fh = open(log, "wb")
        self.popen = subprocess.Popen(argv, env=dict(env), stdout=self._fh,
                                      stderr=subprocess.STDOUT, cwd=cwd)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self):
        return self.popen.poll()

    def wait(self, timeout: float) -> int | None:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Signal this process (by its pid) and wait; SIGKILL if it does not exit."""
        if self.popen.poll() is None:
            try:
                os.kill(self.popen.pid, sig)
            except ProcessLookupError:
                pass
            if self.wait(timeout) is None:
                self.popen.kill()
                self.popen.wait(10)
        self._fh.close()
        return self.popen.returncode

    def log(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


class Graph:
    """Node processes started together and stopped (in reverse order) together."""

    def __init__(self, log_dir: str | os.PathLike, env: Mapping[str, str] | None = None,
                 python: str | None = None, exe_dir: str | os.PathLike | None = None,
                 namespace: str | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.python = python or sys.executable
        self.env = env_for_python(os.environ if env is None else env, self.python)
        self.exe_dir = Path(exe_dir) if exe_dir else None   # installed lib/hiflpc_ros
        self.namespace = namespace
        self.nodes: list[NodeProcess] = []

    def argv(self, name: str, params: Mapping[str, object], extra=()) -> list[str]:
        head = ([str(self.exe_dir / name)] if self.exe_dir
                else [self.python, "-m", f"hiflpc_ros.nodes.{name}"])
        tail = list(extra) + param_args(params)
        if self.namespace:
            tail += ["-r", f"__ns:=/{self.namespace.strip('/')}"]
        return head + ["--ros-args"] + tail

    def start(self, name: str, params: Mapping[str, object] | None = None,
              label: str | None = None, cwd: str | None = None, extra=()) -> NodeProcess:
        """Start node `name` with `-p` params; `extra`: more --ros-args (e.g. a params file)."""
        label = label or name
        p = NodeProcess(label, self.argv(name, params or {}, extra), self.env,
                        self.log_dir / f"{label}.log", cwd)
        self.nodes.append(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self.nodes):
            p.stop()

    def logs(self) -> str:
        return "\n".join(f"--- {p.name} (pid {p.pid}, rc {p.poll()}) ---\n{p.log()}"
                         for p in self.nodes)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop_all()


# --- listening with rclpy ------------------------------------------------------------------

class Listener:
    """An rclpy node hearing the plant's topics; call `spin_until(pred, timeout)`.

    Checks as it hears: every `pressures` sample follows the previous one (k + 1) - gaps and
    repeats are counted; `/clock` values; `cycle_report` JSON; the FluidPressure topics'
    frames and stamps; receipt time of each batch (CLOCK_MONOTONIC, the clock the plant paces
    realtime mode with, for its latency) and its source timestamp (the writer's system time:
    when the plant published it, whatever the listener's lag).
    """

    def __init__(self, name: str = "hiflpc_listener", keep_samples: bool = False,
                 keep_state: bool = False, topics: tuple[str, ...] | None = None,
                 namespace: str | None = None, depth: int = 20000, coalesce_s: float = 0.0):
        import rclpy
        from rclpy.node import Node

        from ..nodes.common import LeanSpinner, make_executor, topic_qos
        if not rclpy.ok():
            rclpy.init(args=[])
            self._own_init = True
        else:
            self._own_init = False
        self.node = Node(name, namespace=namespace or "")
        self.namespace = self.node.get_namespace()
        self.B = codec.rclpy_backend()
        self.keep_samples, self.keep_state = keep_samples, keep_state
        self.samples: list[np.ndarray] = []
        self.state: list[tuple[tuple[str, ...], np.ndarray]] = []
        self.k_next: int | None = None
        self.k_first: int | None = None
        self.n_samples = 0
        self.gaps = 0
        self.repeats = 0
        self.batches = 0
        self.clock_ns: list[int] = []
        self.samples_at_clock: list[int] = []
        self.cycles: list[dict] = []
        self.fluid: dict[str, list[tuple[int, str, float, float]]] = {}  # stamp, frame, Pa, var
        self.status: dict | None = None
        self.recv: list[tuple[int, int]] = []   # (k_end, receipt time.monotonic_ns)
        self.sent: list[tuple[int, int]] = []   # (k_end, the writer's source timestamp, ns)
        self.commands = 0
        self.on_cycle: Callable[[dict], None] | None = None
        self.diagnostics: list[tuple[int, codec.DiagnosticStatus]] = []  # (receipt ns, status)
        self.requests: list = []                 # decoded sample_hold (codec.Request)
        self.recorded: list[tuple] = []   # recorders' reports (samples, id, source timestamp)
        self.on_request: Callable[[object], None] | None = None
        self.on_state: Callable[[tuple, np.ndarray], None] | None = None
        subs = []
        want = topics or ("pressures", "/clock", "cycle_report", "plant_status", "state",
                          *(f"{s}/pressure" for s in codec.PRESSURE_SENSORS))

        def sub(topic, cb, raw=False):
            q = topic_qos(topic)
            q.depth = max(q.depth, depth)
            s = self.node.create_subscription(self.B[codec.TOPIC[topic].msgtype], topic, cb, q,
                                              raw=raw)
            subs.append((s, cb))
        for t in want:
            if t == "pressures":
                sub(t, self._on_pressures)
            elif t == "/clock":
                sub(t, self._on_clock)
            elif t == "cycle_report":
                sub(t, self._on_cycle)
            elif t == "plant_status":
                sub(t, self._on_status)
            elif t == "state":
                sub(t, self._on_state)
            elif t == "commands":
                sub(t, self._on_commands)
            elif t == "/diagnostics":
                sub(t, self._on_diagnostics)
            elif t == "sample_hold":
                sub(t, self._on_request)
            elif t == "recorded":
                sub(t, self._on_recorded)
            elif t.endswith("/pressure"):
                sub(t, lambda m, s=t.split("/")[0]: self._on_fluid(s, m))
        self.executor = make_executor()
        self.executor.add_node(self.node)
        self.spinner = LeanSpinner(self.node, self.executor, subs, slow_period_s=0.05,
                                   coalesce_s=coalesce_s)
        self.publishers: dict[str, object] = {}

    # callbacks -----------------------------------------------------------------------------
    def _on_pressures(self, msg, info: dict) -> None:
        rows = codec.decode_pressures(msg)
        now = time.monotonic_ns()
        k = np.rint(rows[:, 0] / SAMPLE_DT_S).astype(np.int64)
        if self.k_first is None:
            self.k_first = int(k[0])
            self.k_next = int(k[0])
        if k[0] > self.k_next:
            self.gaps += 1
        elif k[0] < self.k_next:
            self.repeats += 1
        if np.any(np.diff(k) != 1):
            self.gaps += 1
        self.k_next = int(k[-1]) + 1
        self.n_samples += rows.shape[0]
        self.batches += 1
        self.recv.append((int(k[-1]) + 1, now))
        self.sent.append((int(k[-1]) + 1, int(info["source_timestamp"])))
        if self.keep_samples:
            self.samples.append(rows)

    def _on_state(self, msg) -> None:
        if self.keep_state or self.on_state is not None:
            names, rows = codec.decode_state(msg)
            if self.keep_state:
                self.state.append((names, rows))
            if self.on_state is not None:
                self.on_state(names, rows)

    def _on_diagnostics(self, msg) -> None:
        now = time.monotonic_ns()
        self.diagnostics += [(now, s) for s in codec.decode_diagnostics(msg)[1]]

    def _on_recorded(self, msg, info: dict) -> None:
        self.recorded.append((*codec.decode_recorded(msg), int(info["source_timestamp"])))

    def _on_request(self, msg) -> None:
        req = codec.decode_sample_hold(msg)
        self.requests.append(req)
        if self.on_request is not None:
            self.on_request(req)

    def statuses(self, node: str) -> list[codec.DiagnosticStatus]:
        """The /diagnostics statuses heard of node `node` ('plant', '/plant') in this
        listener's namespace (/diagnostics is one topic for every namespace)."""
        name, _ = codec.status_name(node.lstrip("/"), self.namespace)
        return [s for _, s in self.diagnostics if s.name == name]

    def _on_clock(self, msg) -> None:
        self.clock_ns.append(codec.stamp_to_ns(msg.clock))
        self.samples_at_clock.append(self.n_samples)

    def _on_cycle(self, msg) -> None:
        c = codec.decode_cycle(msg)
        self.cycles.append(c)
        if self.on_cycle is not None:
            self.on_cycle(c)

    def _on_status(self, msg) -> None:
        self.status = json.loads(msg.data)

    def _on_fluid(self, sensor: str, msg) -> None:
        self.fluid.setdefault(sensor, []).append(
            (codec.stamp_to_ns(msg.header.stamp), msg.header.frame_id, msg.fluid_pressure,
             msg.variance))

    def _on_commands(self, msg) -> None:
        self.commands += 1

    # use -------------------------------------------------------------------------------------
    def publisher(self, topic: str):
        if topic not in self.publishers:
            from ..nodes.common import topic_qos
            self.publishers[topic] = self.node.create_publisher(
                self.B[codec.TOPIC[topic].msgtype], topic, topic_qos(topic))
        return self.publishers[topic]

    def spin_until(self, pred: Callable[[], bool], timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while not pred():
            left = t_end - time.monotonic()
            if left <= 0:
                return False
            self.spinner.spin_once(min(left, 0.05))
        return True

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def all_samples(self) -> np.ndarray:
        return np.concatenate(self.samples) if self.samples else np.empty((0, 4))

    def close(self) -> None:
        import rclpy
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        if self._own_init and rclpy.ok():
            rclpy.shutdown()
