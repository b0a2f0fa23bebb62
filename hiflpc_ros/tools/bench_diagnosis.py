"""Speed of the gap diagnosis: `hiflpc diagnose` on a 16-cycle run against the whole library,
timed as a whole process (start-up, CSV reading, every candidate fitted, JSON written), after a
warm-up that fills numba's on-disk cache. `make bench` calls `run()`; the target is 2 minutes on
this 2-core machine.

    python -m hiflpc_ros.tools.bench_diagnosis
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _hiflpc() -> list[str]:
    exe = Path(sys.executable).with_name("hiflpc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "hiflpc_ros.cli"]


def run(cycles: int = 16, target_s: float = 120.0) -> dict:
    from ..core.config import load_config
    from ..diagnosis import effects as fx
    from ..diagnosis import synth
    cfg = load_config()
    with tempfile.TemporaryDirectory() as d:
        csv = Path(d) / "run.csv"
        e = fx.get_effect("residual_piston_motion")
        synth.make_run(csv, cycles=cycles, effects=[fx.ActiveEffect(e, {"flow_m3_s": 3e-4})],
                       cfg=cfg, seed=7)
        out = Path(d) / "out.json"
        # warm-up: a short run fills numba's cache for the diagnosis' compiled helpers
        short = Path(d) / "short.csv"
        synth.make_run(short, cycles=4, cfg=cfg, seed=1)
        subprocess.run(_hiflpc() + ["diagnose", str(short), "--json", str(out), "--quiet",
                                    "--effects", "sensor_offset_jump,sensor_lag,sensor_dead_volume"],
                       check=True, stdout=subprocess.DEVNULL)
        t0 = time.perf_counter()
        subprocess.run(_hiflpc() + ["diagnose", str(csv), "--json", str(out), "--quiet"],
                       check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        res = json.loads(out.read_text())
    n = len(res["candidates"])
    line = (f"diagnose: hiflpc diagnose on a {cycles}-cycle run against the whole library "
            f"({n} candidates): {wall:.1f} s wall (whole process; target {target_s:.0f} s), "
            f"in-process {res['runtime_s']:.1f} s; verdict {res['verdict']['effect']}")
    print(line)
    return {"cycles": cycles, "candidates": n, "process_wall_s": wall,
            "in_process_s": res["runtime_s"], "target_s": target_s,
            "verdict": res["verdict"]["effect"]}


if __name__ == "__main__":
    run()
