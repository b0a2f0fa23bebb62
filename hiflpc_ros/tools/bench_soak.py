"""Soak (`make bench`): one hour of simulated time in fast mode, plant + controller + recorder
(every hiflpc topic) as processes; 0 samples may be lost and memory must stay flat.

Memory: VmRSS of the plant, the controller and the recorder read from /proc/PID/status every
`sample_s` of wall time. The first fifth of the run is the warm-up (caches, DDS history
fill; at least 30 s); "flat" means every later sample is within 5 % of the warm-up's level: the
median of its last 10 samples (20 s; one sample alone may fall on a trough of the allocator's
churn, and the criterion would carry its noise).
The median of each quarter after the warm-up is printed too: the trend without the transients
(the recorder's memory goes up and down with the backlog it holds). Lost samples:
the bag is streamed back (io.bag.iter_sample_blocks refuses a gap or a repeat) and its samples
counted against the hour's 36,000,000. The bag (~11 GB) is removed afterwards. Wall time is
reported, and the largest bunch of messages the recorder took at once (from its /diagnostics,
recorded in the bag): the recorder falling behind fills the DDS histories (bounded by the QoS
depths), which shows as steps in the plant's and the recorder's RSS. Asserts nothing (a
figure, not a test).

`python -m hiflpc_ros.tools.bench_soak [SIM_S]`.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.channels import SAMPLE_DT_S

SOAK_SIM_S = 3600.0


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def run(sim_s: float = SOAK_SIM_S, sample_s: float = 2.0, workdir: Path | None = None) -> dict:
    from ..io.bag import BagError, iter_sample_blocks
    from .bench_graph import _env
    from .launcher import Graph
    env = _env()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(dir=workdir, prefix="soak.") as d:
        d = Path(d)
        bag = d / "soak_bag"
        series: dict[str, list[tuple[float, int]]] = {"plant": [], "controller": [],
                                                      "recorder": []}
        with Graph(d / "logs", env=env) as g:
            from ..io import codec
            topics = [t.name for t in codec.TOPICS] + [codec.DIAGNOSTICS.name]
            rec = g.start("recorder", {"output": str(bag), "topics": topics})
            ctl = g.start("controller", {"wait_for_subscribers": 2})
            plant = g.start("plant", {"mode": "fast", "end_s": float(sim_s),
                                      "wait_for_subscribers": 1})
            procs = {"plant": plant, "controller": ctl, "recorder": rec}
            while plant.poll() is None and time.monotonic() - t0 < 6 * sim_s:
                now = time.monotonic() - t0
                for name, p in procs.items():
                    v = rss_kb(p.pid)
                    if v is not None:
                        series[name].append((now, v))
                time.sleep(sample_s)
            rc = plant.wait(60)
            run_wall = time.monotonic() - t0
            rec_rc = rec.stop(timeout=120)
            ctl.stop()
            logs = g.logs()
            plant_log = plant.log()
        if rc != 0 or rec_rc != 0:
            print(f"soak: the run failed (plant rc {rc}, recorder rc {rec_rc})")
            return {"error": "the soak run failed", "log": logs[-3000:]}
        n, err = 0, None
        try:
            for _k, p, _names, _s in iter_sample_blocks(bag):
                n += p.shape[0]
        except BagError as exc:
            err = str(exc)
        # the recorder's own /diagnostics, recorded in the bag: how far it fell behind
        from ..io.bag import read_messages
        bunches = []
        try:
            for _t, t_ns, msg in read_messages(bag, ["/diagnostics"]):
                for st in codec.decode_diagnostics(msg)[1]:
                    q = st.value("queue depth") or ""
                    if q.split(" ")[0].isdigit():
                        bunches.append(int(q.split(" ")[0]))
        except BagError:
            pass
    expected = int(round(sim_s / SAMPLE_DT_S))
    # the plant's pacing by the recorder (lockstep.recorders): how often it let the recorder go
    let_go = plant_log.count("no longer waited for")
    mem = {}
    t_warm = max(0.2 * run_wall, 30.0)
    for name, s in series.items():
        warm = [v for t, v in s if t <= t_warm]
        later = [v for t, v in s if t > t_warm]
        if not warm or len(later) < 3:
            continue
        ref = float(np.median(warm[-10:]))
        step = max(1, len(s) // 12)
        mem[name] = {"series_mb": [(round(t), round(v / 1024)) for t, v in s[::step]],
                     "warm_kb": ref, "min_kb": min(later), "max_kb": max(later),
                     "last_kb": s[-1][1],
                     "second_half_change_pct": round(100 * (max(later[len(later) // 2:])
                                                            / later[len(later) // 2] - 1), 2),
                     "max_change_pct": round(
                         100 * max(abs(v - ref) for v in later) / ref, 2),
                     "samples": len(s),
                     # the trend without the transients: median of each quarter after warm-up
                     "quarter_medians_mb": [round(float(np.median(q)) / 1024, 1)
                                            for q in np.array_split(np.array(later), 4)
                                            if len(q)]}
    flat = all(m["max_change_pct"] <= 5.0 for m in mem.values()) and len(mem) == 3
    out = {"sim_s": sim_s, "run_wall_s": round(run_wall, 1),
           "total_wall_s": round(time.monotonic() - t0, 1), "x_real_time": sim_s / run_wall,
           "bag_samples": n, "expected_samples": expected, "lost_samples": expected - n,
           "bag_error": err, "rss": mem, "memory_flat_within_5pct": flat,
           "recorder_largest_bunch": max(bunches, default=None),
           "recorder_diagnostics": len(bunches), "recorder_let_go": let_go}
    print(f"soak: {sim_s:g} s simulated in fast mode with the recorder: {run_wall:.0f} s wall "
          f"({out['x_real_time']:.1f}x), {out['total_wall_s']:.0f} s with the read-back; bag "
          f"{n} of {expected} samples ({expected - n} lost{'; ' + err if err else ''}); RSS "
          + ", ".join(f"{k} {m['warm_kb'] / 1024:.0f} MB after warm-up, max change "
                      f"{m['max_change_pct']:.1f} % (second half {m['second_half_change_pct']:+.1f} %)"
                      for k, m in mem.items())
          + f": {'flat' if flat else 'NOT flat'} within 5 %", flush=True)
    print(f"  the recorder's /diagnostics ({len(bunches)} in the bag): largest bunch of messages "
          f"taken at once {out['recorder_largest_bunch']} (queue depth 20000); the plant let "
          f"the recorder go {let_go} times (silent for recorder_timeout_s)")
    for k, m in mem.items():
        print(f"  {k} RSS (wall s, MB): " + " ".join(f"{t}:{v}" for t, v in m["series_mb"])
              + f"; median of each quarter after warm-up: "
              + ", ".join(f"{v:g}" for v in m["quarter_medians_mb"]) + " MB")
    return out


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m hiflpc_ros.tools.bench_soak",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("sim_s", nargs="?", type=float, default=SOAK_SIM_S,
                    help=f"simulated seconds (default {SOAK_SIM_S:g})")
    args = ap.parse_args(argv)
    if not args.sim_s > 0:
        ap.error("sim_s must be positive")
    run(args.sim_s)


if __name__ == "__main__":
    main()
