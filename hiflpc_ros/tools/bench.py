"""`make bench`: speed of the core and of the ROS graph, measured as whole processes.

Core: `hiflpc simulate --cycles 400 --summary S.json` (100 s simulated, every 10 kHz sample
produced) timed from process start to exit, after one warm-up run that fills numba's cache.
The ROS graph's figures (fast mode with the recorder, realtime batch latency) come from
`hiflpc_ros.tools.bench_graph` when the nodes are installed. Prints simulated seconds per wall
second; asserts nothing (speed is measured, never a test).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _hiflpc() -> list[str]:
    exe = Path(sys.executable).with_name("hiflpc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "hiflpc_ros.cli"]


def bench_core(cycles: int = 400, repeats: int = 3) -> dict:
    with tempfile.TemporaryDirectory() as d:
        summary = os.path.join(d, "S.json")
        cmd = _hiflpc() + ["simulate", "--cycles", str(cycles), "--summary", summary, "--quiet"]
        subprocess.run(_hiflpc() + ["simulate", "--cycles", "1", "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)  # warm numba's on-disk cache
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
        s = json.loads(Path(summary).read_text())
    best = min(walls)
    return {"sim_s": s["sim_s"], "process_wall_s": best, "all_wall_s": walls,
            "in_process_wall_s": s["wall_s"], "x_real_time": s["sim_s"] / best,
            "solver": s.get("solver", {})}


def main() -> int:
    core = bench_core()
    print(f"core: hiflpc simulate --cycles 400 --summary S.json: {core['sim_s']:.1f} s simulated "
          f"in {core['process_wall_s']:.2f} s wall (whole process, best of "
          f"{len(core['all_wall_s'])}: {', '.join(f'{w:.2f}' for w in core['all_wall_s'])}) "
          f"= {core['x_real_time']:.1f} x real time; integration alone "
          f"{core['in_process_wall_s']:.2f} s; solver {core['solver']}")
    results = {"core": core}
    try:
        from . import bench_graph
    except ImportError as exc:
        print(f"graph: not measured ({exc})")
    else:
        results["graph"] = bench_graph.run()
    try:
        from . import bench_diagnosis
    except ImportError as exc:
        print(f"diagnose: not measured ({exc})")
    else:
        results["diagnose"] = bench_diagnosis.run()
    from . import bench_study  # the design study presets (1 vs 2 workers) and kernel vs CVODE
    bench_study.main([])       # its own table and out/bench_study.json
    results["study"] = json.loads((Path("out") / "bench_study.json").read_text())
    out = Path("out")
    out.mkdir(exist_ok=True)
    (out / "bench.json").write_text(json.dumps(results, indent=1))
    print("results: out/bench.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
