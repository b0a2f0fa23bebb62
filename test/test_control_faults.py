"""Faults of control on the graph (docs/faults.md, faults 3-5): the controller killed and
restarted, two controllers and rogue `commands`, huge well-formed messages; and /diagnostics.

The nodes run as processes on the session's domain, a namespace per test, heard with rclpy
from this process. The reference is core.runner.run_open_loop on the same config.
"""
import os
import signal
import time

import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.controller import CycleTiming
from hiflpc_ros.core.runner import run_open_loop
from hiflpc_ros.io import codec
from hiflpc_ros.tools.launcher import Graph, Listener

CYCLES = 6


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def T(cfg):
    return CycleTiming.from_config(cfg)


@pytest.fixture(scope="module")
def ref_peaks(cfg):
    return [c["peak_comb_pa"] for c in run_open_loop(cfg, CYCLES).cycles]


def ns_for(request):
    return "t_" + request.node.name.replace("[", "_").replace("]", "")[:40]


def peaks_within(cycles, ref, rel=0.10):
    got = [c["peak_comb_pa"] for c in cycles]
    bad = [(i, g, r) for i, (g, r) in enumerate(zip(got, ref)) if abs(g - r) > rel * r]
    return got, bad


def levels(lis):
    """The latest `state` sample's levels, by channel name."""
    names, rows = lis.state[-1]
    return dict(zip(names, rows[-1]))


def in_charge_statuses(lis, controller):
    """The /controller statuses heard from that controller process saying it is in charge."""
    return [s for s in lis.statuses("/controller") if s.value("in charge") == "true"
            and f"controller ready: id {s.value('controller id')}," in controller.log()]


def status_of(lis, suffix):
    st = lis.statuses(suffix)
    return st[-1] if st else None


# --- fault 3: the controller killed at an exhaust opening and restarted 2 s later ----------

def test_controller_killed_at_exhaust_opening_and_restarted(cfg, T, ref_peaks, ros_env, tmp_path,
                                                           request):
    ns = ns_for(request)
    lis = Listener("restart_listener", namespace=ns, keep_state=True,
                   topics=("pressures", "state", "cycle_report", "/diagnostics"))
    end = CYCLES * T.period * 1e-4
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        first = g.start("controller", {}, label="controller_1")
        plant = g.start("plant", {"end_s": end, "wait_for_subscribers": 1})   # realtime
        k_open = 1 * T.period + T.exh_on          # the second cycle's exhaust opening

        def exhaust_open():
            return lis.state and lis.k_next is not None and lis.k_next > k_open \
                and levels(lis)["exhaust"] == 1.0
        assert lis.spin_until(exhaust_open, 60), g.logs()[-4000:]
        os.kill(first.pid, signal.SIGKILL)
        k_kill = lis.k_next
        lis.spin_for(2.0)
        second = g.start("controller", {}, label="controller_2")
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()[-4000:]
        lis.spin_for(0.3)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        # its once-a-second status (it may have lived < 1 s so far)
        assert lis.spin_until(lambda: in_charge_statuses(lis, second), 10), \
            lis.statuses("/controller")
        second.stop()
        plant_log, second_log = plant.log(), second.log()
    lis.close()
    assert k_kill < T.period + T.exh_off - 100, "killed too late to test the exhaust's close"
    # nothing lost, every cycle (the one under way at the kill and all later ones) fired
    assert lis.n_samples == int(round(end / 1e-4)) and lis.gaps == 0 and lis.repeats == 0
    got, bad = peaks_within(lis.cycles, ref_peaks)
    assert len(got) == CYCLES and not bad, (got, ref_peaks)
    assert "has not answered for" in plant_log and "waiting for commands" in plant_log
    assert "taking over a running plant" in second_log and "exhaust 0" in second_log
    # the plant reported the stall on /diagnostics, then the new controller in charge
    levels_seen = [s.level for s in lis.statuses("/plant")]
    assert codec.ERROR in levels_seen or codec.WARN in levels_seen
    assert in_charge_statuses(lis, second)[0].value("answered takeover") == "1"


# --- fault 4: two controllers; a rogue commands message ------------------------------------

def test_second_controller_refused_until_the_first_is_gone(cfg, T, ros_env, tmp_path, request):
    ns = ns_for(request)
    lis = Listener("two_listener", namespace=ns,
                   topics=("pressures", "cycle_report", "/diagnostics"))
    cycles = 12
    ref_peaks = [c["peak_comb_pa"] for c in run_open_loop(cfg, cycles).cycles]
    end = cycles * T.period * 1e-4
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        a = g.start("controller", {}, label="controller_a")
        b = g.start("controller", {}, label="controller_b")
        started = lambda: all("controller ready" in c.log() for c in (a, b))  # noqa: E731
        assert lis.spin_until(started, 60), g.logs()[-4000:]
        plant = g.start("plant", {"end_s": end, "wait_for_subscribers": 1})   # realtime
        # both answer; one is in charge, the other refused, and the plant warns
        warned = lambda: any(s.level == codec.WARN and "second controller" in s.message  # noqa
                             for s in lis.statuses("/plant"))
        assert lis.spin_until(warned, 30), g.logs()[-4000:]
        st = [s for s in lis.statuses("/plant") if "second controller" in s.message][-1]
        in_charge = st.value("controller in charge")
        ident = lambda c: f"controller ready: id {c}"  # noqa: E731
        first, second = (a, b) if ident(in_charge) in a.log() else (b, a)
        assert ident(in_charge) in first.log()
        assert ident(st.value("second controllers refused (last 5 s)")) in second.log()
        standby = lambda: any(s.message.startswith("standby")  # noqa: E731
                              and s.level == codec.WARN for s in lis.statuses("/controller"))
        assert lis.spin_until(standby, 5)
        assert plant.poll() is None, "the run ended before the hand-over"
        os.kill(first.pid, signal.SIGKILL)       # the first is gone: the second takes over
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()[-4000:]
        lis.spin_for(0.3)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        # its once-a-second status (it may have lived < 1 s so far)
        assert lis.spin_until(lambda: in_charge_statuses(lis, second), 10), \
            lis.statuses("/controller")
        second.stop()
        plant_log, b_log = plant.log(), second.log()
    lis.close()
    assert "commands refused (second_controller)" in plant_log
    assert "is in charge (a second controller" in plant_log
    assert "taking over a running plant" in b_log
    assert lis.n_samples == int(round(end / 1e-4)) and lis.gaps == 0
    got, bad = peaks_within(lis.cycles, ref_peaks)
    assert len(got) == cycles and not bad, (got, ref_peaks)


def test_a_controller_says_at_once_that_it_came_into_charge(cfg, T, ros_env, tmp_path, request):
    """Its periodic status an hour apart, the controller is still heard on /diagnostics in
    charge during a two-cycle run: the change of charge goes out at once (a controller that
    takes over shortly before a run ends would otherwise never say so)."""
    ns = ns_for(request)
    lis = Listener("charge_listener", namespace=ns, topics=("pressures", "/diagnostics"))
    end = 2 * T.period * 1e-4
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {"diagnostics_period_s": 3600.0})
        plant = g.start("plant", {"end_s": end, "wait_for_subscribers": 1})   # realtime
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()[-4000:]
        lis.spin_for(0.5)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        heard = in_charge_statuses(lis, ctl)
        ctl.stop()
    lis.close()
    assert lis.n_samples == int(round(end / 1e-4))
    assert len(heard) == 1, lis.statuses("/controller")        # once, on the first request


def test_rogue_commands_do_not_stop_the_compressor(cfg, ros_env, tmp_path, request):
    """A node answers every sample_hold first, with the request's token, an empty message
    claiming to be complete through 100 s; the run is the core run, sample for sample."""
    from hiflpc_ros.core.model import SampleBlock
    ns = ns_for(request)
    blocks = []
    run_open_loop(cfg, CYCLES, on_block=lambda b, _e: blocks.append(b))
    ref = SampleBlock.concat(blocks)
    lis = Listener("rogue_listener", namespace=ns, keep_samples=True,
                   topics=("pressures", "cycle_report", "sample_hold"))
    rogue = lis.publisher("commands")
    B = lis.B
    lis.on_request = lambda req: rogue.publish(codec.encode_commands(
        B, req.k_from, req.k_from + 1_000_000, [], token=req.token, controller=0xBAD))
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        plant = g.start("plant", {"mode": "fast", "end_s": ref.n * 1e-4,
                                  "wait_for_subscribers": 1})
        # the rogue is the only one answering the first requests
        assert lis.spin_until(lambda: len(lis.requests) >= 3, 60), g.logs()[-4000:]
        ctl = g.start("controller", {})
        assert lis.spin_until(lambda: plant.poll() is not None, 120), g.logs()[-4000:]
        lis.spin_for(0.3)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        ctl.stop()
        log = plant.log()
    lis.close()
    got = lis.all_samples()
    assert got.shape[0] == ref.n and lis.gaps == 0
    np.testing.assert_array_equal(got[:, 3], ref.measured[:, 2])     # reservoir, bit for bit
    assert len(lis.cycles) == CYCLES
    assert "commands refused (stale)" in log and "do not answer the request" in log
    assert "commands refused (second_controller)" in log


# --- fault 5: a flood of huge well-formed commands ----------------------------------------

def _rss_kb(pid):
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def test_flood_of_huge_commands(cfg, T, ros_env, tmp_path, request):
    """Three floods of ten 10 MiB well-formed `commands` at a realtime plant: each is refused
    by its size before it is decoded, the plant keeps pace (its lag stays bounded by one
    message's take, not the flood's decoding: seconds before), nothing is lost, and its
    memory does not grow with every flood."""
    ns = ns_for(request)
    lis = Listener("flood_listener", namespace=ns,
                   topics=("pressures", "cycle_report", "plant_status", "/diagnostics"))
    pub = lis.publisher("commands")
    end = 10.0                                         # alive through the floods
    n_rows = 10 * 2**20 // 32                          # 10 MiB of well-formed rows:
    rows = np.zeros((n_rows, 4))
    rows[:, 1] = 4.0                                   # buf_valve 0 at t = 0, over and over
    huge = codec._matrix_msg(lis.B, "row", rows, codec.COMMAND_FIELDS_LABEL,
                             offset_data=(0.0, 0.01, 0.01, 1.0, 1.0))
    rss = []
    with Graph(tmp_path / "logs", env=ros_env, namespace=ns) as g:
        ctl = g.start("controller", {})
        plant = g.start("plant", {"end_s": end, "wait_for_subscribers": 1})     # realtime
        healthy = lambda: lis.n_samples >= 5000 and all(  # noqa: E731
            any(s.level == codec.OK for s in lis.statuses(n)) for n in ("/plant", "/controller"))
        assert lis.spin_until(healthy, 60), (g.logs()[-4000:], lis.diagnostics[-4:])
        ok = [s for s in lis.statuses("/plant") if s.level == codec.OK][-1]
        assert ok.value("controller in charge") in ctl.log() and ok.value("mode") == "realtime"
        assert ok.name == f"hiflpc_ros: {ns}/plant" and ok.hardware_id == f"hiflpc_ros/{ns}"
        for key in ("realtime lag ms", "queue depth", "refused too_large", "refused stale",
                    "refused second_controller"):
            assert ok.value(key) is not None, key
        c = [s for s in lis.statuses("/controller") if s.level == codec.OK][-1]
        assert c.message == "in charge of the plant" and c.value("in charge") == "true"
        rss.append(_rss_kb(plant.pid))
        n_diag = len(lis.diagnostics)
        for _ in range(3):
            for _ in range(10):
                pub.publish(huge)
                lis.spin_for(0.02)
            lis.spin_for(1.2)
            assert plant.poll() is None, "the run ended before its memory was read"
            rss.append(_rss_kb(plant.pid))
        assert lis.spin_until(lambda: plant.poll() is not None, 60), g.logs()[-4000:]
        lis.spin_for(0.3)
        assert plant.wait(10) == 0, g.logs()[-4000:]
        ctl.stop()
        log = plant.log()
    lis.close()
    during = [s for _, s in lis.diagnostics[n_diag:] if s.name == f"hiflpc_ros: {ns}/plant"]
    lag = [float(s.value("realtime lag max ms (last 1 s)") or 0) for s in during]
    print(f"flood: plant RSS {[round(r / 1024) for r in rss]} MiB; lag max per second {lag} ms")
    assert lag and max(lag) < 1000.0, lag          # decoding them took ~1 s each, in turn
    assert any("too_large" in s.message and s.level == codec.WARN for s in during)
    assert "commands refused (too_large)" in log and "10485" in log
    assert lis.status["refused_by_kind"]["too_large"] == 30
    assert lis.n_samples == int(round(end / 1e-4)) and lis.gaps == 0     # nothing lost
    # the allocator grows by 20-60 MiB in the first flood or a later one, once or in two steps
    # (measured); a plant that kept what it refused would grow with every flood (100 MiB each)
    assert all(rss) and min(rss[2] - rss[1], rss[3] - rss[2]) < 40 * 1024, rss
