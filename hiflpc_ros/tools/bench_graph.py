"""The ROS graph's speed, measured with the nodes as processes (`make bench` calls `run()`).

fast: plant (fast mode) + controller + recorder recording every hiflpc topic, for FAST_SIM_S
  simulated seconds; reported as simulated seconds per wall second, (a) as the plant sees it
  (first commands to last batch published) and (b) end to end (first commands to the last
  message in the bag); the bag is read back and must hold every sample. Run at the default
  batch (100 samples a message) and at 1000 samples a message.
realtime: plant (realtime) + controller + recorder + an rclpy listener in this process, for
  RT_SIM_S seconds; latency of each `pressures` batch = time of receipt (listener) or of
  publication (plant) minus the time the batch's last sample became due, both on
  CLOCK_MONOTONIC (the plant's pacing clock; this machine's wall clock is slewed against it by
  up to 0.5 %); lost samples = expected minus received.

flood: a realtime plant + controller sent two bursts of ten 10 MiB `commands` (fault 5): its
  realtime lag (from /diagnostics) and resident memory.

`python -m hiflpc_ros.tools.bench_graph [--fast-only|--realtime-only|--flood] [--rt-seconds S]`.
Asserts nothing: speed is measured, never a test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.channels import SAMPLE_DT_S

FAST_SIM_S = 60.0
RT_SIM_S = 60.0


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 101 + 1))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    return env


def _plant_summary(log: str) -> dict:
    import re
    m = re.search(r"run complete at t = ([\d.]+) s: ([\d.]+) s wall since the first commands "
                  r"\(([\d.]+)x real time\)", log)
    if not m:
        return {}
    out = {"sim_s": float(m.group(1)), "wall_s": float(m.group(2)), "x": float(m.group(3))}
    cpu = re.search(r"process CPU ([\d.]+) s \(([\d.]+) ms per simulated s\)", log)
    if cpu:
        out.update(cpu_s=float(cpu.group(1)), cpu_ms_per_sim_s=float(cpu.group(2)))
    return out


def bench_fast(sim_s: float = FAST_SIM_S, batch: int = 100, workdir: Path | None = None) -> dict:
    from ..io.bag import bag_samples, read_messages
    from .launcher import Graph
    env = _env()
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        d = Path(d)
        bag = d / "bench_bag"
        with Graph(d / "logs", env=env) as g:
            rec = g.start("recorder", {"output": str(bag)})
            ctl = g.start("controller", {"wait_for_subscribers": 2})
            plant = g.start("plant", {"mode": "fast", "end_s": float(sim_s),
                                      "batch_samples": int(batch), "wait_for_subscribers": 1})
            rc = plant.wait(600)
            rec.stop()      # SIGINT: it writes what it has received, closes the bag
            ctl.stop()
            log = plant.log()
            logs = g.logs()
        if rc != 0 or rec.poll() != 0:
            return {"error": "the fast run failed", "log": logs[-3000:]}
        s = _plant_summary(log)
        status = None
        last_ns = 0
        for topic, t_ns, msg in read_messages(bag, ["/plant_status"]):
            status = json.loads(msg.data)
        for topic, t_ns, _ in read_messages(bag, ["/clock"]):
            last_ns = max(last_ns, t_ns)
        cols = bag_samples(bag)
        n = cols["t_s"].size
        first_ns = (status or {}).get("first_commands_unix_ns")
        e2e = (last_ns - first_ns) * 1e-9 if first_ns else None
    expected = int(round(sim_s / SAMPLE_DT_S))
    out = {"sim_s": sim_s, "batch_samples": batch, "plant_wall_s": s.get("wall_s"),
           "x_plant": s.get("x"), "plant_cpu_ms_per_sim_s": s.get("cpu_ms_per_sim_s"),
           "e2e_wall_s": e2e,
           "x_end_to_end": sim_s / e2e if e2e else None,
           "bag_samples": n, "lost_samples": expected - n}
    print(f"graph fast: plant + controller + recorder, {sim_s:g} s simulated, "
          f"{batch} samples a batch: {out['x_plant']:.1f}x real time at the plant, "
          f"{out['x_end_to_end']:.1f}x end to end into the bag ({e2e:.2f} s wall); "
          f"bag holds {n} of {expected} samples; plant CPU "
          f"{out['plant_cpu_ms_per_sim_s'] or float('nan'):.0f} ms per simulated s", flush=True)
    return out


def bench_realtime(sim_s: float = RT_SIM_S, workdir: Path | None = None) -> dict:
    from .launcher import Graph, Listener
    env = _env()
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        d = Path(d)
        listener = Listener("bench_listener", topics=("pressures", "plant_status"))
        with Graph(d / "logs", env=env) as g:
            rec = g.start("recorder", {"output": str(d / "rt_bag")})
            ctl = g.start("controller", {"wait_for_subscribers": 2})
            plant = g.start("plant", {"mode": "realtime", "end_s": float(sim_s),
                                      "wait_for_subscribers": 2})   # recorder + listener
            ok = listener.spin_until(lambda: plant.poll() is not None, sim_s + 120)
            listener.spin_for(0.5)
            rec.stop()
            ctl.stop()
            logs = g.logs()
        status = listener.status or {}
        anchor = status.get("anchor_monotonic_ns")
        recv = np.array(listener.recv, dtype=np.float64)
        listener.close()
    if not ok or plant.poll() != 0 or anchor is None or recv.size == 0:
        return {"error": "the realtime run failed", "log": logs[-3000:]}
    lat_ms = (recv[:, 1] - (anchor + recv[:, 0] * 1e5)) * 1e-6
    expected = int(round(sim_s / SAMPLE_DT_S))
    got = listener.n_samples
    pub = status.get("publish_latency_ms") or {}
    out = {"sim_s": sim_s, "batches": int(recv.shape[0]),
           "receipt_latency_ms": {"p50": float(np.percentile(lat_ms, 50)),
                                  "p99": float(np.percentile(lat_ms, 99)),
                                  "max": float(lat_ms.max())},
           "publish_latency_ms": pub, "samples": got, "lost_samples": expected - got,
           "gaps": listener.gaps, "repeats": listener.repeats}
    r = out["receipt_latency_ms"]
    print(f"graph realtime: {sim_s:g} s, {out['batches']} batches: receipt latency p50 "
          f"{r['p50']:.2f} ms, p99 {r['p99']:.2f} ms, max {r['max']:.2f} ms (publication p50 "
          f"{pub.get('p50', float('nan')):.2f} ms, p99 {pub.get('p99', float('nan')):.2f} ms); "
          f"lost samples {out['lost_samples']} ({got} of {expected} received, "
          f"{listener.gaps} gaps)", flush=True)
    return out


def bench_monitor(sim_s: float = 60.0, workdir: Path | None = None) -> dict:
    """A realtime run with the gap monitor beside it: how late each cycle's `gap` message is
    after the cycle's end (the plant's realtime anchor + the cycle end's sample time), and the
    plant's own publication latency (compare with bench_realtime, without a monitor)."""
    import json as _json

    from ..io import codec
    from ..nodes.common import qos
    from .launcher import Graph, Listener
    env = _env()
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        d = Path(d)
        listener = Listener("bench_mon_listener", topics=("plant_status",))
        gaps: list[tuple[int, dict]] = []
        q = qos("data")
        q.depth = 1000
        listener.node.create_subscription(
            listener.B[codec.STRING], "gap",
            lambda m: gaps.append((time.monotonic_ns(), _json.loads(m.data))), q)
        with Graph(d / "logs", env=env) as g:
            mon = g.start("monitor", {})
            listener.spin_for(3.0)
            ctl = g.start("controller", {"wait_for_subscribers": 1})
            plant = g.start("plant", {"mode": "realtime", "end_s": float(sim_s),
                                      "wait_for_subscribers": 1})   # the monitor
            ok = listener.spin_until(lambda: plant.poll() is not None, sim_s + 120)
            listener.spin_for(1.0)
            mon.stop()
            ctl.stop()
            logs = g.logs()
        status = listener.status or {}
        anchor = status.get("anchor_monotonic_ns")
        listener.close()
    if not ok or plant.poll() != 0 or anchor is None:
        return {"error": "the realtime run with the monitor failed", "log": logs[-3000:]}
    cyc = [(t, m) for t, m in gaps if m.get("kind") == "gap"]
    lat = np.array([(t - (anchor + m["t_end_s"] * 1e9)) * 1e-9 for t, m in cyc])
    verdicts = [m for _, m in gaps if m.get("kind") == "verdict"]
    pub = status.get("publish_latency_ms") or {}
    out = {"sim_s": sim_s, "gap_messages": len(cyc), "verdicts": len(verdicts),
           "significant_cycles": sum(1 for _, m in cyc if m["significant"]),
           "gap_latency_s": ({"p50": float(np.percentile(lat, 50)),
                              "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
                             if lat.size else None),
           "verdict_wall_s": [v.get("wall_s") for v in verdicts],
           "plant_publish_latency_ms": pub}
    gl = out["gap_latency_s"] or {}
    print(f"graph realtime + monitor: {sim_s:g} s, {len(cyc)} gap messages "
          f"({out['significant_cycles']} with a significant cell), {len(verdicts)} verdicts; "
          f"gap after the cycle's end p50 {gl.get('p50', float('nan')):.3f} s, p99 "
          f"{gl.get('p99', float('nan')):.3f} s, max {gl.get('max', float('nan')):.3f} s; plant "
          f"publication latency p50 {pub.get('p50', float('nan')):.2f} ms, p99 "
          f"{pub.get('p99', float('nan')):.2f} ms", flush=True)
    return out


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def bench_flood(floods: int = 2, workdir: Path | None = None) -> dict:
    """A realtime plant + controller; this process sends `floods` bursts of ten 10 MiB
    well-formed `commands` (fault 5) and reads the plant's realtime lag from /diagnostics
    (the largest publication lag of each second) and its resident memory after each burst."""
    from ..io import codec
    from .launcher import Graph, Listener
    env = _env()
    rows = np.zeros((10 * 2**20 // 32, 4))
    rows[:, 1] = 4.0
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        lis = Listener("flood_bench", topics=("pressures", "plant_status", "/diagnostics"))
        huge = codec._matrix_msg(lis.B, "row", rows, codec.COMMAND_FIELDS_LABEL,
                                 offset_data=(0.0, 0.01, 0.01, 1.0, 1.0))
        pub = lis.publisher("commands")
        with Graph(Path(d) / "logs", env=env) as g:
            g.start("controller", {})
            plant = g.start("plant", {"end_s": 3.0 + 2.0 * floods, "wait_for_subscribers": 1})
            ok = lis.spin_until(lambda: lis.n_samples >= 20000, 60)
            lag_before = [float(s.value("realtime lag max ms (last 1 s)") or 0)
                          for s in lis.statuses("plant")]
            rss = [_rss_mib(plant.pid)]
            n0 = len(lis.diagnostics)
            for _ in range(floods):
                for _ in range(10):
                    pub.publish(huge)
                    lis.spin_for(0.02)
                lis.spin_for(1.5)
                rss.append(_rss_mib(plant.pid))
            ok = ok and lis.spin_until(lambda: plant.poll() is not None, 60)
            lis.spin_for(0.3)
            logs = g.logs()
        name = codec.status_name("plant", "/")[0]
        lag = [float(s.value("realtime lag max ms (last 1 s)") or 0)
               for _, s in lis.diagnostics[n0:] if s.name == name]
        status = lis.status or {}
        got = lis.n_samples
        lis.close()
    if not ok or not lag:
        return {"error": "the flood run failed", "log": logs[-3000:]}
    out = {"floods": floods, "messages": 10 * floods, "lag_max_ms_per_second": lag,
           "lag_max_ms": max(lag), "lag_before_ms": lag_before, "rss_mib": rss,
           "refused_too_large": (status.get("refused_by_kind") or {}).get("too_large"),
           "lost_samples": int(round((3.0 + 2.0 * floods) / SAMPLE_DT_S)) - got}
    print(f"graph flood: {10 * floods} commands of 10 MiB at a realtime plant: realtime lag "
          f"max {max(lag):.1f} ms (largest of each second: "
          f"{', '.join(f'{x:.1f}' for x in lag)}; before the flood "
          f"{', '.join(f'{x:.1f}' for x in lag_before)}); plant RSS "
          f"{' -> '.join(f'{x:.0f}' for x in rss)} MiB; {out['refused_too_large']} refused by "
          f"size; lost samples {out['lost_samples']}", flush=True)
    return out


def bench_closed_loop(sim_s: float = 40.0, setpoint_pa: float = 4.5e5, p_res0: float = 4.0e5,
                      settle_s: float = 5.0, draws=None, mode: str = "fast",
                      workdir: Path | None = None, namespace: str | None = None,
                      quiet: bool = False) -> dict:
    """Closed loop on the graph: plant + controller (closed_loop) + this process publishing
    `reservoir/draw` as /clock passes each change of the draw profile."""
    import re
    from ..lockstep import DRAW_PROFILE, setpoint_error
    from .launcher import Graph, Listener
    draws = list(DRAW_PROFILE if draws is None else draws)
    env = _env()
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        lis = Listener("closed_loop_listener", keep_samples=True, namespace=namespace,
                       topics=("pressures", "/clock", "cycle_report"))
        pub = lis.publisher("reservoir/draw")
        with Graph(Path(d) / "logs", env=env, namespace=namespace) as g:
            ctl = g.start("controller", {"mode": "closed_loop", "setpoint_pa": float(setpoint_pa)})
            plant = g.start("plant", {"mode": mode, "end_s": float(sim_s), "wait_for_subscribers": 1,
                                      "initial.p_res_pa": float(p_res0)})
            todo = list(draws)
            from ..io import codec

            def step():
                t = lis.clock_ns[-1] * 1e-9 if lis.clock_ns else 0.0
                while todo and todo[0][0] <= t + 1e-9:
                    pub.publish(codec.encode_float(lis.B, todo.pop(0)[1]))
                return plant.poll() is not None
            ok = lis.spin_until(step, sim_s * (1.2 if mode == "realtime" else 1.0) + 120)
            lis.spin_for(0.3)
            ctl.stop()
            log = plant.log()
            logs = g.logs()
        samples = lis.all_samples()
        n_cycles = len(lis.cycles)
        gaps = lis.gaps
        lis.close()
    if not ok or plant.poll() != 0 or samples.size == 0:
        return {"error": "the closed-loop run failed", "log": logs[-3000:]}
    applied = [(float(t), float(v)) for v, t in
               re.findall(r"reservoir draw ([\d.e+-]+) kg/s from t = ([\d.]+) s", log)]
    e = setpoint_error(samples[:, 0], samples[:, 3], setpoint_pa, settle_s, draws)
    e.update(cycles=n_cycles, gaps=gaps, draws_applied=applied, duration_s=sim_s, mode=mode)
    if not quiet:
        print(f"graph closed loop ({mode}): setpoint {setpoint_pa / 1e3:.0f} kPa, after "
              f"{settle_s:g} s: rms error {e['rms_pa'] / 1e3:.2f} kPa, mean "
              f"{e['mean_pa'] / 1e3:+.2f} kPa, max |error| {e['max_abs_pa'] / 1e3:.2f} kPa; "
              f"{n_cycles} cycles; draws applied at " +
              ", ".join(f"{t:.3f} s" for t, _ in applied), flush=True)
    return e


def run(fast: bool = True, realtime: bool = True, rt_seconds: float = RT_SIM_S,
        fast_seconds: float = FAST_SIM_S) -> dict:
    res = {}
    if fast:
        res["fast"] = bench_fast(fast_seconds, 100)
        res["fast_batch1000"] = bench_fast(fast_seconds, 1000)
    if realtime:
        res["realtime"] = bench_realtime(rt_seconds)
        res["monitor"] = bench_monitor(60.0)
        res["flood"] = bench_flood()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast-only", action="store_true")
    ap.add_argument("--realtime-only", action="store_true")
    ap.add_argument("--rt-seconds", type=float, default=RT_SIM_S)
    ap.add_argument("--fast-seconds", type=float, default=FAST_SIM_S)
    ap.add_argument("--closed-loop", action="store_true",
                    help="only the closed-loop setpoint error on the graph (40 s, fast)")
    ap.add_argument("--flood", action="store_true",
                    help="only the flood of 10 MiB commands at a realtime plant (fault 5)")
    ap.add_argument("--monitor", action="store_true",
                    help="only the 60 s realtime run with the gap monitor")
    a = ap.parse_args(argv)
    if a.monitor:
        print(json.dumps({"monitor": bench_monitor(60.0)}, indent=1))
        return 0
    if a.flood:
        print(json.dumps({"flood": bench_flood()}, indent=1))
        return 0
    if a.closed_loop:
        res = {"closed_loop": bench_closed_loop()}
        print(json.dumps(res, indent=1))
        return 0
    res = run(not a.realtime_only, not a.fast_only, a.rt_seconds, a.fast_seconds)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
