"""rclpy helpers shared by the hiflpc nodes: QoS, config parameters, executors, main()."""
from __future__ import annotations

import os
import sys
from typing import Callable, Iterable

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..io import codec
from ..core.config import Config, ConfigError, load_config


class StartupError(Exception):
    """A node cannot start (bad parameter, unreadable config): logged, exit status 2."""


def qos(kind: str) -> QoSProfile:
    """The rclpy QoSProfile of a codec.QOS kind."""
    q = codec.QOS[kind]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST if q["history"] == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=q["depth"],
        reliability=(ReliabilityPolicy.RELIABLE if q["reliability"] == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.VOLATILE if q["durability"] == "volatile"
                    else DurabilityPolicy.TRANSIENT_LOCAL))


def topic_qos(name: str) -> QoSProfile:
    return qos(codec.TOPIC[name].qos)


def make_executor():
    # rclpy's experimental EventsExecutor busy-loops in these wheels; the standard one it is.
    return SingleThreadedExecutor()


class LeanSpinner:
    """Spins a node with its high-rate subscriptions on a wait set of their own.

    rclpy's executor rebuilds a wait set over every entity of the node (parameter services,
    QoS event handlers of every publisher, ...) on each spin_once: ~0.1-0.3 ms of Python per
    message. For the lockstep and the recorder that is the bottleneck, so the subscriptions
    given here are waited on alone and drained (every queued message taken) in one go; the
    executor still runs every `slow_period_s` for everything else (parameters, timers, other
    subscriptions). rclpy's SIGINT guard condition wakes the wait, as in rclpy.wait_for_message.
    """

    def __init__(self, node: Node, executor, subscriptions, slow_period_s: float = 0.02,
                 coalesce_s: float = 0.0):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.signals import SignalHandlerGuardCondition
        self.node, self.executor = node, executor
        self.ctx = node.context
        # (subscription, handler(msg)[, most messages taken per wake-up]): a limit keeps a
        # burst of costly messages (the plant's `commands` flood) from holding up the caller.
        # A handler that takes two arguments gets (msg, message info), as rclpy's executor
        # gives a subscription callback of two (it may run these callbacks too, each slow period)
        self.subs = list(subscriptions)
        self.with_info = [_takes_message_info(s[1]) for s in self.subs]
        self.slow = slow_period_s
        self.coalesce = coalesce_s   # after a wake-up, let more messages arrive (throughput)
        self.next_slow = 0.0
        self.gc = SignalHandlerGuardCondition(context=self.ctx)
        self.ws = _rclpy.WaitSet(len(self.subs), 1, 0, 0, 0, 0, self.ctx.handle)
        self.taken = 0

    def _take_all(self, ready) -> int:
        n = 0
        for (sub, handler, *limit), with_info in zip(self.subs, self.with_info):
            if ready is not None and sub.handle.pointer not in ready:
                continue
            left = limit[0] if limit else -1
            while left:
                with sub.handle:
                    info = sub.handle.take_message(sub.msg_type, sub.raw)
                if info is None:
                    break
                if with_info:
                    handler(*info)
                else:
                    handler(info[0])
                n += 1
                left -= 1
        self.taken += n
        return n

    def spin_once(self, timeout_s: float | None) -> int:
        """Wait up to timeout_s (None: the slow period) for the subscriptions; run handlers
        of every message taken; returns their number."""
        import time
        now = time.monotonic()
        # the executor's turn, unless the caller is due within 3 ms (but never postponed
        # by more than 0.1 s)
        if now >= self.next_slow and (timeout_s is None or timeout_s > 0.003
                                      or now >= self.next_slow + 0.1):
            # The executor may run any callback, one of ours included: return without waiting
            # so that the caller sees its effect at once.
            self.next_slow = now + self.slow
            self.executor.spin_once(timeout_sec=0.0)
            if not self.ctx.ok():
                raise ExternalShutdownException()
            return self._take_all(None)
        wait = self.next_slow - time.monotonic()
        if timeout_s is not None:
            wait = min(wait, timeout_s)
        with ExitStackOf([s[0].handle for s in self.subs] + [self.gc.handle, self.ctx.handle]):
            self.ws.clear_entities()
            for sub, *_ in self.subs:
                self.ws.add_subscription(sub.handle)
            self.ws.add_guard_condition(self.gc.handle)
            self.ws.wait(max(0, int(wait * 1e9)))
            ready = self.ws.get_ready_entities("subscription")
        if not self.ctx.ok():
            raise ExternalShutdownException()
        if ready and self.coalesce > 0:
            time.sleep(self.coalesce)
            return self._take_all(None)
        return self._take_all(set(ready)) if ready else 0


def _takes_message_info(handler) -> bool:
    """Whether `handler` is called (msg, message info), by rclpy's rule for a subscription
    callback: one that cannot be called with the message alone but can with two arguments."""
    import inspect
    sig = inspect.signature(handler)
    try:
        sig.bind(object())
        return False
    except TypeError:
        sig.bind(object(), object())
        return True


class ExitStackOf:
    """Enter several rclpy handles (as the executor does while it uses them)."""

    def __init__(self, handles):
        from contextlib import ExitStack
        self.handles = handles
        self.stack = ExitStack()

    def __enter__(self):
        for h in self.handles:
            self.stack.enter_context(h)
        return self

    def __exit__(self, *exc):
        return self.stack.__exit__(*exc)


def _libc():
    import ctypes
    import ctypes.util
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def keep_large_buffers(limit_bytes: int = 64 * 2**20) -> None:
    """glibc: serve buffers up to `limit_bytes` from the heap and keep freed ones there, so
    that taking a huge message (refused at once) does not map, fault in and unmap fresh
    pages each time (a 10 MiB take: ~4 ms instead of 15-50); `release_memory` gives them
    back once such a burst is over. No-op elsewhere."""
    libc = _libc()
    try:
        libc.mallopt(-3, int(limit_bytes))          # M_MMAP_THRESHOLD
        libc.mallopt(-1, int(2 * limit_bytes))      # M_TRIM_THRESHOLD
    except AttributeError:
        pass


def release_memory() -> None:
    """Give freed heap memory back to the system (glibc malloc_trim), e.g. after a huge
    message was refused: the allocator would otherwise keep its pages. No-op elsewhere."""
    libc = _libc()
    try:
        libc.malloc_trim(0)
    except AttributeError:
        pass


class ThreadScheduling:
    """The scheduling policy of the thread that runs a node's realtime loop (the caller's).

    While `realtime`, SCHED_FIFO at `priority` (1-99), as ros2_control's controller_manager
    asks for its update loop: the loop then runs as soon as it wakes, whatever else the host
    is busy with (a monitor replaying the model, a burst of messages); it sleeps between
    batches, and the kernel's real-time throttling keeps a share of each CPU for the rest.
    Otherwise (fast mode, priority 0) the default policy. Threads started earlier (the DDS
    threads) keep theirs. Where the OS refuses (no CAP_SYS_NICE and no RLIMIT_RTPRIO, or not
    Linux) the thread stays as it was and `state` says why; `apply` returns a warning the
    first time."""

    def __init__(self, priority: int):
        self.priority = int(priority)
        self.state = "default (SCHED_OTHER)"
        self._warned = False

    def apply(self, realtime: bool) -> str | None:
        want = realtime and self.priority > 0
        if not hasattr(os, "sched_setscheduler"):
            if want:
                self.state = "default: this OS has no sched_setscheduler"
            return None
        try:
            if want:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.state = f"SCHED_FIFO {self.priority}"
            elif self.state.startswith("SCHED_FIFO"):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                self.state = "default (SCHED_OTHER)"
        except OSError as exc:
            self.state = f"default (SCHED_FIFO {self.priority} refused: {exc.strerror})"
            if not self._warned:
                self._warned = True
                return (f"could not run the realtime loop at SCHED_FIFO priority "
                        f"{self.priority} ({exc.strerror}): its latency will suffer when the "
                        "host is busy; allow it with CAP_SYS_NICE or an rtprio limit "
                        "(/etc/security/limits.conf), or set thread_priority:=0 to silence this")
        return None


def deserialize(raw: bytes, cls):
    """A raw (serialized) message as a `cls` message; MessageError if it is not one."""
    from rclpy.serialization import deserialize_message
    try:
        return deserialize_message(raw, cls)
    except Exception as exc:  # noqa: BLE001 - rclpy raises RuntimeError/TypeError/...
        raise codec.MessageError(f"not a valid {cls.__name__} ({exc})") from None


class RefusalLog:
    """Logs refused input with its reason, at most once a second per topic and kind (with the
    number refused in between), so a flood cannot flood the log."""

    def __init__(self, logger, period_s: float = 1.0):
        import time
        self.logger, self.period, self.clock = logger, period_s, time.monotonic
        self.last: dict[tuple[str, str], float] = {}
        self.skipped: dict[tuple[str, str], int] = {}

    def log(self, topic: str, exc: Exception) -> None:
        key = (topic, getattr(exc, "kind", "malformed"))
        now = self.clock()
        if now - self.last.get(key, -1e9) < self.period:
            self.skipped[key] = self.skipped.get(key, 0) + 1
            return
        n = self.skipped.pop(key, 0)
        self.last[key] = now
        self.logger.warning(f"{topic} refused ({key[1]}): {exc}"
                            + (f" [{n} more refused for this reason since the last report]"
                               if n else ""))


def describe(text: str, *, read_only: bool = False, lo=None, hi=None, integer=False,
             dynamic=False) -> ParameterDescriptor:
    d = ParameterDescriptor(description=text, read_only=read_only, dynamic_typing=dynamic)
    if lo is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


def declare(node: Node, name: str, default, desc: ParameterDescriptor):
    """declare_parameter; a float parameter also takes an integer value (`-p end_s:=20`);
    a refused override becomes a StartupError naming the parameter."""
    if isinstance(default, float):
        desc.dynamic_typing = True
    try:
        value = node.declare_parameter(name, default, desc).value
    except Exception as exc:  # noqa: BLE001 - rclpy's Invalid/ParameterType exceptions
        raise StartupError(f"parameter '{name}': {exc}") from None
    if isinstance(default, float):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise StartupError(f"parameter '{name}': {value!r} is not a number") from None
        r = desc.floating_point_range
        if r and not r[0].from_value <= value <= r[0].to_value:
            raise StartupError(f"parameter '{name}' = {value} is outside "
                               f"[{r[0].from_value:g}, {r[0].to_value:g}]")
    return value


def declare_config(node: Node, keys: Iterable[str],
                   restart_only: Callable[[str], bool]) -> Config:
    """Declare `config_file` and the config keys as ROS parameters (dotted names, ranges
    from the packaged specs, defaults from the config file); returns the validated Config.

    A key that needs a restart is read-only. Values may be given as integers too
    (dynamic typing); the on-set callback validates them with Config.with_values.
    """
    node.declare_parameter("config_file", "", describe(
        "YAML file of parameter overrides (section: {key: value}); '' = packaged defaults",
        read_only=True))
    path = node.get_parameter("config_file").value or None
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        raise StartupError(str(exc)) from None
    keys = list(keys)
    for k in keys:
        spec = cfg.specs[k]
        text = (f"{spec.source}; range [{spec.min:g}, {spec.max:g}]"
                + ("; set at start-up only" if restart_only(k) else "; can change at run time"))
        try:
            node.declare_parameter(k, cfg[k], describe(text, read_only=restart_only(k),
                                                       lo=spec.min, hi=spec.max, dynamic=True))
        except Exception as exc:  # noqa: BLE001 - InvalidParameterValueException & co.
            raise StartupError(f"parameter '{k}': {exc}") from None
    try:
        return cfg.with_values({k: node.get_parameter(k).value for k in keys})
    except ConfigError as exc:
        raise StartupError(str(exc)) from None


def check_overrides(node: Node, cfg: Config | None = None) -> None:
    """A `-p` / params-file value for a parameter no hiflpc node has is an error (rclpy
    would silently ignore it): StartupError naming it, with a hint."""
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    # a config key the other node owns (e.g. from a shared /** params file) is not an error
    unknown = sorted(n for n in overrides if not node.has_parameter(n)
                     and not n.startswith("qos_overrides.") and n not in (cfg or {}))
    if unknown:
        hints = []
        for n in unknown:
            close = [k for k in (cfg or {}) if k.split(".")[-1] == n.split(".")[-1]]
            hints.append(f"'{n}'" + (f" (did you mean {', '.join(close)}?)" if close else ""))
        raise StartupError(f"unknown parameter{'s' if len(unknown) > 1 else ''} "
                           f"{', '.join(hints)} for node '{node.get_name()}'")


def log_refusals(node: Node, cfg_keys) -> None:
    """Log parameter changes rclpy itself refuses (undeclared, read-only, outside the
    descriptor's range) with the reason; the node's on-set callback logs its own refusals."""
    def pre(params):
        for p in params:
            if not node.has_parameter(p.name):
                node.get_logger().warning(f"parameter change refused: unknown parameter "
                                          f"'{p.name}'")
                continue
            d = node.describe_parameter(p.name)
            if d.read_only:
                node.get_logger().warning(f"parameter change refused: '{p.name}' can only be "
                                          "set at start-up (restart the node)")
            elif d.floating_point_range and isinstance(p.value, float):
                r = d.floating_point_range[0]
                if not r.from_value <= p.value <= r.to_value:
                    node.get_logger().warning(
                        f"parameter change refused: '{p.name}' = {p.value} is outside its "
                        f"allowed range [{r.from_value:g}, {r.to_value:g}]")
        return params
    node.add_pre_set_parameters_callback(pre)


def refuse(node: Node, reason: str) -> SetParametersResult:
    node.get_logger().warning(f"parameter change refused: {reason}")
    return SetParametersResult(successful=False, reason=reason)


def accept() -> SetParametersResult:
    return SetParametersResult(successful=True)


class _Signals:
    """The node's own SIGINT / SIGTERM handling (run_main). While the node runs, the first
    signal raises KeyboardInterrupt in the main thread (or calls the node's `on_signal`); once
    its teardown has begun, a signal is only noted, so that nothing interrupts the close and
    the destruction of the node's entities."""

    def __init__(self, on_signal: Callable | None):
        self.on_signal, self.received, self.tearing_down = on_signal, None, False

    def __call__(self, signum, frame):
        first = self.received is None
        self.received = signum
        if self.on_signal is not None:
            self.on_signal(signum, frame)
        elif first and not self.tearing_down:
            raise KeyboardInterrupt

    def install(self) -> None:
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self)


def run_main(name: str, factory: Callable[[], Node], loop: Callable | None = None,
             args=None, on_signal: Callable | None = None, **init_kw) -> int:
    """init / build the node / spin (or `loop(node, executor)`) / close, destroy, shutdown.
    Ctrl-C (SIGINT), SIGTERM and an external shutdown end the node quietly (exit status 0); a
    StartupError is logged and gives exit status 2. A crash in native code (a segmentation
    fault) prints every thread's Python stack to stderr, the node's log, before the process
    dies (faulthandler).

    Signals are the node's own (_Signals), not rclpy's: rclpy's handler shuts the context down
    from a thread of its own, beside a main thread that may be destroying the node's publishers
    at that moment, and a plant stopped so crashed in a publisher's destroy (rc -11; the stack
    is in docs/faults.md, Signals). Here the main thread alone ends the node, in order: the loop
    ends, `node.close()`, the node's entities are destroyed while the context is valid, then the
    context is shut down. A loop must wake at least every ~0.1 s (LeanSpinner does, every slow
    period) for the signal to be seen. `on_signal(signum, frame)`: a node's own handler instead
    of the KeyboardInterrupt (the recorder's: stop taking, drain, close the bag)."""
    import faulthandler
    from rclpy.signals import SignalHandlerOptions
    faulthandler.enable()
    signals = _Signals(on_signal)
    signals.install()
    init_kw["signal_handler_options"] = SignalHandlerOptions.NO
    try:
        # Kilted's rclpy.init returns a context manager, Jazzy's None: shut down by hand
        rclpy.init(args=args, **init_kw)
        try:
            try:
                node = factory()
            except (StartupError, ConfigError) as exc:
                rclpy.logging.get_logger(name).error(f"cannot start: {exc}")
                return 2
            executor = make_executor()
            executor.add_node(node)
            try:
                if loop is not None:
                    rc = loop(node, executor)
                else:
                    while True:
                        executor.spin_once(timeout_sec=0.1)
            except (KeyboardInterrupt, ExternalShutdownException):
                rc = 0
            except Exception:
                # an external shutdown (rclpy.shutdown by the embedding process) while the
                # node was publishing: "publisher's context is invalid" (an RCLError) is that
                # shutdown, not a failure. Anything else while the context lives is.
                if node.context.ok():
                    raise
                rc = 0
            finally:
                signals.tearing_down = True
                close = getattr(node, "close", None)
                if close is not None:
                    close()
                executor.remove_node(node)
                node.destroy_node()
            return int(rc or 0)
        finally:
            signals.tearing_down = True
            rclpy.try_shutdown()
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0


def final_log(node: Node, text: str, error: bool = False) -> None:
    """Log at shutdown: through rclpy while the context lives, else straight to stderr."""
    if node.context.ok():
        (node.get_logger().error if error else node.get_logger().info)(text)
    else:
        print(f"[{'ERROR' if error else 'INFO'}] [{node.get_name()}]: {text}", file=sys.stderr,
              flush=True)
