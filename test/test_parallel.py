"""The task engine (hiflpc_ros.parallel): order, bit-identical results with 1 and 2 workers on a
LocalCluster, clear errors, the in-process mode."""
import json
import operator
import socket

import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.parallel import (SchedulerUnreachable, TaskFailed, check_address, cores,
                                 reuse_faults, run_tasks)
from hiflpc_ros.study import Sweep, run_study
from hiflpc_ros.study.report import json_text


def test_results_come_back_in_task_order_on_a_local_cluster():
    tasks = [{"x": i} for i in range(12)]
    stats = {}
    out = run_tasks(operator.itemgetter("x"), tasks, workers=2, setup=None, progress=False,
                    stats=stats)
    assert out == list(range(12))
    assert stats["workers"] == 2 and stats["scheduler"] == "local"
    assert stats["compute_wall_s"] > 0


def test_a_worker_reuses_the_memory_it_frees():
    # dask starts a worker with MALLOC_TRIM_THRESHOLD_=65536: without keep_freed_memory every
    # 1 MB array in a task is mapped afresh and each of its 256 pages faulted in (measured: 256
    # a cycle); with it the freed block is reused (0). In this process glibc adapts by itself.
    mb = {"bytes": 1 << 20}
    assert reuse_faults(mb) < 16
    assert all(f < 16 for f in run_tasks(reuse_faults, [mb, mb], workers=1, setup=None,
                                         progress=False))


def _study(workers):
    base = load_config()
    return run_study(base, [Sweep("piston.a2_m2", (3.0e-4, 6.0e-4))], workers=workers,
                     progress=False)


def test_study_points_are_bit_identical_with_one_and_two_workers():
    one, two = _study(1), _study(2)
    assert one["workers"] == 1 and two["workers"] == 2
    for r in (one, two):  # what differs by design: timing and who ran it
        for k in ("wall_s", "compute_wall_s", "workers"):
            r.pop(k)
    assert json_text(one) == json_text(two)
    assert one["points"][0]["e_adb_j"] != one["points"][1]["e_adb_j"]  # not a constant


def test_in_process_mode_gives_the_same_numbers_as_the_cluster():
    a = _study(0)
    b = _study(2)
    assert json.dumps(a["points"]) == json.dumps(b["points"])
    assert a["workers"] == 1 and a["scheduler"] == "in-process"


def test_a_failing_task_is_named_by_its_index():
    with pytest.raises(TaskFailed, match="task 2 failed: KeyError"):
        run_tasks(operator.itemgetter("x"), [{"x": 1}, {"x": 2}, {"y": 3}], workers=1,
                  setup=None, progress=False)
    with pytest.raises(TaskFailed, match="task 0 failed"):
        run_tasks(operator.itemgetter("x"), [{}], workers=0, setup=None)


def _closed_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_an_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(SchedulerUnreachable, match="cannot reach the dask scheduler at tcp://127"):
        run_tasks(operator.itemgetter("x"), [{"x": 1}],
                  scheduler=f"tcp://127.0.0.1:{_closed_port()}", connect_timeout_s=1.0)


def test_addresses_and_arguments_are_checked():
    assert check_address("127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert check_address("tcp://host.example:8786") == "tcp://host.example:8786"
    for bad in ("tcp://nohost", "tcp://:8786", "host:port"):
        with pytest.raises(SchedulerUnreachable, match="not of the form"):
            check_address(bad)
    with pytest.raises(ValueError):
        run_tasks(operator.itemgetter("x"), [], workers=-1)
    with pytest.raises(ValueError):
        run_tasks(operator.itemgetter("x"), [], workers=1, scheduler="tcp://a:1")
    assert run_tasks(operator.itemgetter("x"), [], workers=2) == []
    assert cores() >= 1


def test_progress_callable_sees_every_task():
    seen = []
    run_tasks(operator.itemgetter("x"), [{"x": i} for i in range(5)], workers=0, setup=None,
              progress=lambda done, total: seen.append((done, total)))
    assert seen == [(i, 5) for i in range(1, 6)]
