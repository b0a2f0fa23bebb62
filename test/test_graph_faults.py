"""Faults of a recording on the real graph (the nodes as processes): the recorder killed
(SIGKILL) and its bag recovered, the recorder's disk full (a file size limit) with
/diagnostics ERROR, the plant restarted under a running recorder, and Ctrl-C while a node
publishes."""
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from hiflpc_ros.io import codec
from hiflpc_ros.io.bag import bag_samples, read_raw
from hiflpc_ros.io.recover import scan_mcap
from hiflpc_ros.tools.launcher import Graph, Listener, NodeProcess, param_args


def ns_for(request):
    return "t_" + request.node.name.replace("[", "_").replace("]", "").replace("-", "_")[:40]


def hiflpc(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def diag_listener(lis, seen):
    from diagnostic_msgs.msg import DiagnosticArray
    from hiflpc_ros.nodes.common import qos
    lis.node.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda m: seen.extend(
                                     {"name": s.name, "level": s.level, "message": s.message,
                                      "values": dict(s.values)}
                                     for s in codec.decode_diagnostics(m)[1]),
                                 qos("control"))


def test_recorder_killed_loses_at_most_its_flush_time(ros_env, tmp_path, request):
    """Recording `pressures` alone (3.3 kB a batch: a 1 MiB chunk would hold 3.3 s), so only
    the flush by time bounds the loss."""
    ns = ns_for(request)
    bag = tmp_path / "bag"
    lis = Listener("kill_listener", topics=("pressures",), namespace=ns)
    seen = []
    diag_listener(lis, seen)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        rec = g.start("recorder", {"output": str(bag), "topics": ["pressures", "/clock"]})
        g.start("controller", {"wait_for_subscribers": 1})
        plant = g.start("plant", {"mode": "realtime", "end_s": 60.0, "wait_for_subscribers": 2})
        assert lis.spin_until(lambda: lis.n_samples >= 30000, 60), g.logs()
        assert lis.spin_until(lambda: any(s["name"].endswith("recorder: bag") for s in seen),
                              5), seen
        k_heard = lis.k_next                      # the listener's last sample + 1
        assert rec.stop(signal.SIGKILL, 10) == -signal.SIGKILL
        plant.stop(signal.SIGINT, 20)
    lis.close()
    st = [s for s in seen if s["name"].endswith("recorder: bag")][-1]
    assert st["level"] == 0 and int(st["values"]["samples written"]) > 0
    assert st["values"]["bag"] == str(bag)
    assert not (bag / "metadata.yaml").exists()
    scan = scan_mcap(bag / "bag_0.mcap")
    assert scan.chunks > 0 and not scan.damaged
    res = hiflpc("bag", "recover", str(bag))
    assert res.returncode == 0, res.stderr
    blocks = [codec.peek_samples("matrix", raw)          # rosbags, contiguous from t = 0
              for _t, _m, _ns, raw in read_raw(bag, [f"/{ns}/pressures"])]
    assert blocks[0][0] == 0
    assert all(b[0] == a[0] + a[1] for a, b in zip(blocks, blocks[1:]))
    lost_s = (k_heard - (blocks[-1][0] + blocks[-1][1])) * 1e-4
    print(f"killed recorder: {lost_s:.3f} s of samples behind the listener")
    assert lost_s <= 1.0, f"{lost_s:.3f} s of samples lost by the killed recorder"
    from mcap.reader import make_reader
    with open(bag / "bag_0.mcap", "rb") as fh:
        assert make_reader(fh, validate_crcs=True).get_summary().statistics.message_count > 0


RLIMITED = textwrap.dedent("""
    import resource, sys
    limit = int(sys.argv.pop(1))
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from hiflpc_ros.nodes.recorder import main
    sys.exit(main())
""")


def test_recorder_disk_full_closes_the_bag_and_reports_error(ros_env, tmp_path, request):
    ns = ns_for(request)
    bag = tmp_path / "full"
    lis = Listener("full_listener", topics=("pressures",), namespace=ns)
    seen = []
    diag_listener(lis, seen)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        argv = [sys.executable, "-c", RLIMITED, "3000000", "--ros-args",
                *param_args({"output": str(bag), "error_linger_s": 3.0}),
                "-r", f"__ns:=/{ns}"]
        rec = NodeProcess("recorder", argv, ros_env, tmp_path / "logs" / "recorder.log")
        g.nodes.append(rec)
        g.start("controller", {"wait_for_subscribers": 2})
        plant = g.start("plant", {"mode": "realtime", "end_s": 60.0, "wait_for_subscribers": 2})
        assert lis.spin_until(lambda: any(s["level"] == 2 and s["name"].endswith("recorder: bag")
                                          for s in seen), 60), \
            (seen, g.logs())
        assert rec.wait(30) == 1, rec.log()
        plant.stop(signal.SIGINT, 20)
        log = rec.log()
    lis.close()
    # the recorder's own status (plant and controller publish on /diagnostics too)
    err = next(s for s in seen if s["level"] == 2 and s["name"].endswith("recorder: bag"))
    assert "file size limit" in err["message"] and str(bag) in err["message"]
    assert "Traceback" not in log and "file size limit" in log and str(bag) in log
    cols = bag_samples(bag)                       # closed and readable: metadata.yaml, summary
    assert cols["t_s"][0] == 0.0 and cols["t_s"].size > 1000
    assert (bag / "full_0.mcap").stat().st_size <= 3000000
    assert sorted(p.name for p in bag.iterdir()) == ["full_0.mcap", "metadata.yaml"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_plant_restarted_under_a_recorder_gives_a_bag_per_run(ros_env, tmp_path, request):
    ns = ns_for(request)
    bag = tmp_path / "rec"
    end_s = 1.0                                   # 4 cycles at 4 Hz
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        rec = g.start("recorder", {"output": str(bag)})
        for run in (1, 2):
            ctl = g.start("controller", {"wait_for_subscribers": 2}, label=f"controller{run}")
            plant = g.start("plant", {"mode": "fast", "end_s": end_s, "wait_for_subscribers": 1},
                            label=f"plant{run}")
            assert plant.wait(120) == 0, g.logs()
            ctl.stop()
        assert rec.stop(signal.SIGINT, 20) == 0, rec.log()
        log = rec.log()
    assert "run restarted" in log and str(tmp_path / "rec_run2") in log, log
    res = hiflpc("simulate", "--cycles", "4", "--quiet", "--out", str(tmp_path / "sim.csv"))
    assert res.returncode == 0, res.stderr
    for b in ("rec", "rec_run2"):
        res = hiflpc("export", str(tmp_path / b), "--out", str(tmp_path / f"{b}.csv"))
        assert res.returncode == 0, res.stderr
        assert (tmp_path / f"{b}.csv").read_bytes() == (tmp_path / "sim.csv").read_bytes()


STOP_WHILE_PUBLISHING = textwrap.dedent("""
    import os, signal, sys, rclpy
    from rclpy.node import Node
    from std_msgs.msg import String
    from hiflpc_ros.nodes.common import run_main

    class N(Node):
        def __init__(self):
            super().__init__("stop_while_publishing")
            self.pub = self.create_publisher(String, "x", 10)

        def destroy_node(self):
            print("context ok at destroy:", self.context.ok(), flush=True)
            super().destroy_node()

    def loop(node, executor):
        how = sys.argv[1]
        if how == "external":
            rclpy.shutdown()                  # the embedding process shuts rclpy down
        else:
            os.kill(os.getpid(), getattr(signal, how))
        while True:                           # a node's loop, publishing until it is ended
            executor.spin_once(timeout_sec=0.05)
            node.pub.publish(String(data="x"))   # external: publisher's context is invalid

    sys.exit(run_main("stop_while_publishing", N, loop, args=[]))
""")


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "external"])
def test_a_stop_while_publishing_is_clean_and_destroys_the_node_before_the_context(ros_env, how):
    """Ctrl-C and SIGTERM end a node publishing in its loop with exit status 0, no traceback,
    and its entities destroyed while the context is still valid: the main thread alone tears
    the node down (nodes.common.run_main). With rclpy's own signal handler the context is shut
    down from rclpy's signal thread, beside the node's teardown (the rc -11 of docs/faults.md,
    Signals), and this prints False. An external rclpy.shutdown() is a clean stop too."""
    res = subprocess.run([sys.executable, "-c", STOP_WHILE_PUBLISHING, how], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    ok = "external" != how
    assert f"context ok at destroy: {ok}" in res.stdout, res.stdout + res.stderr


def test_a_node_that_crashes_in_native_code_logs_where(ros_env, tmp_path, request):
    """A segmentation fault (sent here as the signal a crash in native code raises) ends the
    node with every thread's Python stack in its log: a crash says where it happened."""
    import time
    with Graph(tmp_path, env=ros_env, namespace=ns_for(request)) as g:
        ctl = g.start("controller", {})
        t0 = time.monotonic()
        while "controller ready" not in ctl.log() and time.monotonic() - t0 < 60:
            assert ctl.poll() is None, ctl.log()
            time.sleep(0.1)
        os.kill(ctl.pid, signal.SIGSEGV)
        assert ctl.wait(20) == -signal.SIGSEGV, ctl.log()
        log = ctl.log()
    assert "Fatal Python error: Segmentation fault" in log, log
    assert "Current thread" in log and 'File "' in log, log


def test_fast_plant_keeps_within_its_lead_of_a_recorder_and_lets_a_stopped_one_go(
        ros_env, tmp_path, request):
    """lockstep.recorders on the graph: a stopped recorder (SIGSTOP) holds a fast plant at
    recorder_lead_s beyond what it has written (/diagnostics WARN says so) until
    recorder_timeout_s; then the plant runs on, takes the recorder back once it reports
    again, and the bag still holds every sample (its DDS queue held the rest).

    The hold is judged by when the plant published (each batch's source timestamp, the
    writer's system time, as the let-go's log line), not by when this process heard it: a
    loaded host delays the hearing, not the publishing. The recorder is stopped for about
    the let-go timeout only (1 s; the WARN is published as the hold reaches 0.5 s): stopped
    for 3 s, it was seen twice in ~40 loaded runs to hear nothing more once let run again
    (docs/faults.md)."""
    import re
    ns = ns_for(request)
    bag = tmp_path / "paced"
    end_s, lead_s, timeout_s = 60.0, 0.3, 1.0
    lis = Listener("pace_listener", topics=("pressures", "recorded"), namespace=ns)
    seen = []
    diag_listener(lis, seen)
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        rec = g.start("recorder", {"output": str(bag)})
        g.start("controller", {"wait_for_subscribers": 2})
        plant = g.start("plant", {"mode": "fast", "end_s": end_s, "wait_for_subscribers": 2,
                                  "recorder_lead_s": lead_s, "recorder_timeout_s": timeout_s})
        assert lis.spin_until(lambda: lis.n_samples >= 50000 and lis.recorded, 60), g.logs()
        assert "is recording" in plant.log(), plant.log()
        os.kill(rec.pid, signal.SIGSTOP)
        assert lis.spin_until(lambda: "no longer waited for" in plant.log(), 10), plant.log()
        # the plant runs on without it; the recorder is let run again at once, while the
        # plant's writers still hold what it has not taken (keep-last 1000 batches, 10 s) and
        # before the plant ends
        k_go = lis.k_next
        assert lis.spin_until(lambda: lis.k_next >= k_go + 2000, 30), g.logs()
        assert plant.poll() is None, "the plant ended before the recorder was let run again"
        os.kill(rec.pid, signal.SIGCONT)
        assert plant.wait(120) == 0, g.logs()
        assert rec.stop(signal.SIGINT, 30) == 0, rec.log()
        log = plant.log()
    lis.close()
    line = next(ln for ln in log.splitlines() if "no longer waited for" in ln)
    t_go = int(line.split("[")[2].split("]")[0].replace(".", ""))   # [WARN] [s.ns] [node]
    held, t_held = max((k, t) for k, t in lis.sent if t < t_go)
    written = max(n for n, _, t in lis.recorded if t < t_go)   # all it said before its stop
    hold_s = (t_go - t_held) * 1e-9
    print(f"written {written * 1e-4:.2f} s, published {held * 1e-4:.2f} s, then held "
          f"{hold_s:.2f} s: {line.split(': ', 1)[1]}")
    assert held - written <= round(lead_s / 1e-4) + 100, "the plant ran past its lead"
    assert re.search(r"reports again \(written through", log), log    # taken back too
    warned = [s for s in seen if s["name"].endswith("plant") and s["level"] == 1
              and "for a recorder" in s["message"]]
    # the WARN is published as the hold reaches 0.5 s; held for ~0.7 s here, unless a loaded
    # host kept the plant from reaching its lead until just before the let-go
    assert warned or hold_s < 0.6, [s["message"] for s in seen if s["name"].endswith("plant")]
    cols = bag_samples(bag)
    n = len(cols["t_s"])
    assert n == int(round(end_s / 1e-4)), f"{n} samples in the bag"
    assert (abs(cols["t_s"][1:] - cols["t_s"][:-1] - 1e-4) < 1e-9).all()
