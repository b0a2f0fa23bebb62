"""The task engine for independent simulations: Dask, ROS-free.

    from hiflpc_ros.parallel import run_tasks
    results = run_tasks(fn, [task0, task1, ...], workers=2)          # a LocalCluster here
    results = run_tasks(fn, tasks, scheduler="tcp://10.0.0.5:8786")   # an existing cluster

`fn` is a module-level function of the package (workers import it by name, so every worker needs
the package installed), called once per task with a plain dict (config values and the like,
never a simulator object) and returning a picklable result, e.g. a dict of floats. Results come
back in the order of `tasks`. A task's result depends on its dict alone: the same tasks give
bit-identical results with 1, 2 or 50 workers, provided the workers run the same code on the
same kind of CPU (numba compiles for the host CPU; `NUMBA_CPU_NAME=generic` on every machine
makes a mixed cluster agree as well).

- `workers=None`: one worker process per core of this machine (threads_per_worker=1, so numba
  code never competes with itself for a core); `workers=N`: N processes; `workers=0`: no Dask,
  the tasks run one after another in this process (debugging, profiling).
- `scheduler="tcp://HOST:PORT"`: submit to a running dask.distributed scheduler instead; its
  workers are started by the cluster's owner (`dask scheduler`, `dask worker ADDRESS`).
- `setup`: a module-level function run once in every worker before its first task (default:
  `warm_kernel`, which compiles the simulator's numba kernel or loads it from numba's on-disk
  cache), so no task pays for compilation and none is timed with it.
- Every worker is set to reuse the memory it frees (`keep_freed_memory`: dask's own default
  makes a worker map and fault in every large array afresh, twice the time of this process).
- `progress`: True for a progress bar of tasks done on stderr (tqdm), False for none, a callable
  `progress(done, total)` for one's own display, None for a bar only when stderr is a terminal.

Errors: `SchedulerUnreachable` when the scheduler address cannot be reached (the CLI exits 2),
`TaskFailed` (naming the task's index) when a task raises; the cluster is shut down either way,
also on Ctrl-C.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

DEFAULT_CONNECT_TIMEOUT_S = 10.0


class SchedulerUnreachable(ConnectionError):
    """The dask scheduler at the given address does not answer."""


class TaskFailed(RuntimeError):
    """A task raised; `index` is its position in the task list, `__cause__` the exception."""

    def __init__(self, index: int, exc: BaseException):
        super().__init__(f"task {index} failed: {type(exc).__name__}: {exc}")
        self.index = index


def cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def warm_kernel() -> None:
    """Compile (or load from numba's cache) the simulator kernel: one controller period."""
    from .core.config import load_config
    from .core.model import Simulator
    sim = Simulator(load_config())
    sim.advance(sim.period)


# glibc's malloc parameters (mallopt): freed memory kept for reuse up to TRIM_KEEP_B per arena,
# and blocks below MMAP_ABOVE_B served from the heap rather than mapped afresh
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
TRIM_KEEP_B = 256 << 20
MMAP_ABOVE_B = 32 << 20          # glibc's largest mmap threshold on 64-bit


def keep_freed_memory() -> bool:
    """Let a worker reuse the memory it frees (glibc only; elsewhere nothing is done, False).

    A dask Nanny starts its worker with MALLOC_TRIM_THRESHOLD_=65536 (distributed's
    `nanny.pre-spawn-environ`, against fragmentation), which also switches off glibc's
    adaptive mmap threshold: every array above 128 kB (one sensor trace of a 16-cycle run is
    0.3 MB, the model's state history 6 MB) is then mapped afresh and its pages faulted in,
    and freeing anything returns it to the kernel. Measured on the gap diagnosis' units: twice
    the time in the worker than in this process, half of it system time (README, speed). Raising
    both thresholds in the worker (mallopt, at setup) gives the in-process speed back; a worker
    then keeps at most TRIM_KEEP_B of freed memory per arena."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    return bool(mallopt(_M_TRIM_THRESHOLD, TRIM_KEEP_B)) and bool(mallopt(_M_MMAP_THRESHOLD,
                                                                          MMAP_ABOVE_B))


def reuse_faults(task: dict) -> float:
    """Page faults of one allocate-fill-free cycle of a `task["bytes"]` array in the calling
    thread, the median of 20 (a probe of keep_freed_memory: about 0 where freed memory is
    reused, bytes / 4096 where each array is mapped afresh)."""
    import resource

    import numpy as np
    n = int(task.get("bytes", 1 << 20)) // 8
    counts = []
    for _ in range(21):
        f0 = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        a = np.empty(n)
        a.fill(1.0)
        del a
        counts.append(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - f0)
    return float(np.median(counts[1:]))


def check_address(address: str) -> str:
    """A scheduler address as dask takes it (`tcp://HOST:PORT`, or HOST:PORT for tcp)."""
    addr = address.strip()
    if "://" not in addr:
        addr = "tcp://" + addr
    proto, _, rest = addr.partition("://")
    host, sep, port = rest.rpartition(":")
    if not proto or not host or not sep or not port.isdigit():
        raise SchedulerUnreachable(f"scheduler address '{address}' is not of the form tcp://HOST:PORT")
    return addr


def _make_progress(progress, total: int):
    """(update(n), close()) for the progress option."""
    if callable(progress):
        state = {"done": 0}

        def update(n=1):
            state["done"] += n
            progress(state["done"], total)
        return update, lambda: None
    show = sys.stderr.isatty() if progress is None else bool(progress)
    if not show:
        return (lambda n=1: None), (lambda: None)
    from tqdm import tqdm
    bar = tqdm(total=total, unit="task", file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    return bar.update, bar.close


def _serial(fn, tasks, setup, update):
    if setup is not None:
        setup()
    out = []
    for i, t in enumerate(tasks):
        try:
            out.append(fn(t))
        except Exception as exc:  # noqa: BLE001 - re-raised with the task's index
            raise TaskFailed(i, exc) from exc
        update(1)
    return out


try:
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - distributed is a pinned dependency
    _WorkerPlugin = object


class _Setup(_WorkerPlugin):
    """A worker plugin that runs `fn` once when a worker joins (picklable by reference)."""

    idempotent = True  # registering it twice on a shared cluster does not run it twice

    def __init__(self, fn):
        self.fn = fn

    def setup(self, worker=None):
        self.fn()

    def teardown(self, worker=None):
        pass


def run_tasks(fn: Callable[[dict], Any], tasks: Sequence[dict], *, workers: int | None = None,
              scheduler: str | None = None, setup: Callable[[], None] | None = warm_kernel,
              progress=None, connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
              stats: dict | None = None) -> list:
    """Run fn(task) for every task on Dask; the results in the order of `tasks` (module doc).

    `stats`, if given, is filled with `workers` (how many ran the tasks), `scheduler` (its
    address, "local" for a LocalCluster, "in-process" for workers=0) and `compute_wall_s`
    (from the first task submitted to the last result, without cluster start-up).
    """
    stats = {} if stats is None else stats
    tasks = list(tasks)
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0, not {workers}")
    if workers is not None and scheduler is not None:
        raise ValueError("give workers (a local cluster) or scheduler (an existing one), not both")
    update, close = _make_progress(progress, len(tasks))
    try:
        if workers == 0:
            stats.update(workers=1, scheduler="in-process")
            t0 = time.perf_counter()
            out = _serial(fn, tasks, setup, update)
            stats["compute_wall_s"] = time.perf_counter() - t0
            return out
        if not tasks:
            stats.update(workers=0, scheduler=None, compute_wall_s=0.0)
            return []
        return _on_dask(fn, tasks, workers, scheduler, setup, update, connect_timeout_s, stats)
    finally:
        close()


def _on_dask(fn, tasks, workers, scheduler, setup, update, connect_timeout_s, stats):
    from distributed import Client, LocalCluster, as_completed

    cluster = client = None
    futures = []
    try:
        if scheduler is not None:
            address = check_address(scheduler)
            try:
                client = Client(address, timeout=f"{connect_timeout_s}s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise SchedulerUnreachable(
                    f"cannot reach the dask scheduler at {address} within {connect_timeout_s:g} s "
                    f"({type(exc).__name__}: {exc}); is `dask scheduler` running there and the "
                    f"port open?") from None
        else:
            n = cores() if workers is None else workers
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.CRITICAL)
            client = Client(cluster, set_as_default=False)
        _register(client, _worker_plugin(keep_freed_memory))
        if setup is not None:
            _register(client, _worker_plugin(setup))
        where = address if scheduler is not None else "local"
        stats.update(workers=len(client.scheduler_info(n_workers=-1)["workers"]), scheduler=where)
        if stats["workers"] == 0:
            raise SchedulerUnreachable(f"the dask scheduler at {where} has no workers")
        t0 = time.perf_counter()
        futures = client.map(fn, tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list = [None] * len(tasks)
        for fut in as_completed(futures, loop=client.loop):
            i = index[fut.key]
            if fut.status == "error":
                exc = fut.exception()
                raise TaskFailed(i, exc) from exc
            results[i] = fut.result()
            update(1)
        stats["compute_wall_s"] = time.perf_counter() - t0
        return results
    finally:
        if client is not None:
            if futures:
                client.cancel(futures)
            client.close()
        if cluster is not None:
            cluster.close()


@contextmanager
def local_cluster(workers: int | None = None) -> Iterator[str]:
    """A LocalCluster kept up for several `run_tasks(..., scheduler=address)` calls (a caller
    that submits work in rounds, e.g. the gap diagnosis' forward selection, pays for the
    cluster's start-up once): yields its scheduler address; shut down on exit, also on error."""
    from distributed import LocalCluster
    n = cores() if workers is None else workers
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.CRITICAL)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def _worker_plugin(setup):
    p = _Setup(setup)
    p.name = f"hiflpc-setup-{setup.__module__}.{setup.__qualname__}"
    return p


def _register(client, plugin):
    if hasattr(client, "register_plugin"):
        client.register_plugin(plugin, name=plugin.name)
    else:  # older distributed
        client.register_worker_plugin(plugin, name=plugin.name)


__all__ = ["run_tasks", "SchedulerUnreachable", "TaskFailed", "warm_kernel", "cores",
           "check_address", "local_cluster", "keep_freed_memory", "reuse_faults"]
