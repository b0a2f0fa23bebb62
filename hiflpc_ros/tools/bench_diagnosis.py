"""Speed of the gap diagnosis: `hiflpc diagnose` on a 16-cycle run against the whole library
with the whole selection (forward steps, joint refits, backward pass, runner-up sets), timed as
a whole process (start-up, CSV reading, the local Dask cluster, JSON written), after a warm-up
that fills numba's on-disk cache. Four runs: the issue's example (a 1.5 ms ignition delay plus a
0.4 ms compression sensor lag: two forward steps), an out-of-library run (an intake check
valve at 6 % of its area: the selection goes to its three effects) and the studies' slowest
runs: seed 5843 run 89 (a reservoir sensor lag beside a combustion calibration gain, written
through the DAQ form at 5 kHz without command channels and starting mid-operation: every model
trace is taken at the DAQ's sample times and band-limited, and the phase is inferred) and seed
7741 run 107 (an exhaust restriction through the 5 kHz psi gauge form without command channels).
`make bench` calls `run()`; the target is 2 minutes each on this 2-core machine.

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


CASES = {
    "two effects (ignition delay 1.5 ms + compression sensor lag 0.4 ms)": (
        [("ignition_delay", None, {"delay_s": 1.5e-3}),
         ("sensor_lag", "compression", {"tau_s": 4e-4})], {}, None, 7),
    "out of library (intake check valve at 6 % of its area)": (
        [], {"valves.int_area_m2": 0.06 * 2.801e-5}, None, 7),
    # the study's run, its magnitudes and noise seed (docs/diagnosis_validation_5843.json)
    "DAQ form (seed 5843 run 89: reservoir lag 4.4 ms + combustion gain 1.106, 5 kHz, no "
    "commands, mid-operation)": (
        [("sensor_lag", "reservoir", {"tau_s": 0.004363904141356937}),
         ("sensor_gain", "combustion", {"gain": 1.1056672890035846,
                                        "offset_pa": 7582.079512550785})], {},
        "5 kHz, kPa, no command channels, mid-operation", 584317608),
    # the slowest run of the seed-7741 study (323 s there, beside another run on a worker each)
    "DAQ form, out of library (seed 7741 run 107: exhaust valve at 28 % of its area, 5 kHz psi "
    "gauge, no commands)": (
        [], {"valves.exh_area_m2": 0.28380968103359233 * 7.854e-5},
        "5 kHz, psi gauge, no command channels", 774123278),
}


def run(cycles: int = 16, target_s: float = 120.0) -> dict:
    from ..core.config import load_config
    from ..diagnosis import effects as fx
    from ..diagnosis import synth
    from ..diagnosis.harness import DAQ_FORMS, write_form
    cfg = load_config()
    out_all = {}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out.json"
        # warm-up: a short run fills numba's cache for the diagnosis' compiled helpers
        short = Path(d) / "short.csv"
        synth.make_run(short, cycles=4, cfg=cfg, seed=1)
        subprocess.run(_hiflpc() + ["diagnose", str(short), "--json", str(out), "--quiet",
                                    "--effects", "sensor_offset_jump,sensor_lag,sensor_dead_volume"],
                       check=True, stdout=subprocess.DEVNULL)
        for name, (effects, overrides, form, seed) in CASES.items():
            csv = Path(d) / "run.csv"
            act = [fx.ActiveEffect(fx.get_effect(e), v, s) for e, s, v in effects]
            extra = []
            if form is None:
                synth.make_run(csv, cycles=cycles, effects=act, cfg=cfg, seed=seed, overrides=overrides)
            else:
                block = synth.simulate_run(cycles, act, cfg, seed=seed, overrides=overrides)
                csv, mpath = write_form(block, next(f for f in DAQ_FORMS if f["name"] == form),
                                        d, cfg)
                extra = ["--map", mpath]
            t0 = time.perf_counter()
            subprocess.run(_hiflpc() + ["diagnose", str(csv), "--json", str(out), "--quiet"] + extra,
                           check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            res = json.loads(out.read_text())
            v = res["verdict"]
            steps = len(res["selection"]["steps"])
            label = " + ".join(m["label"] for m in v.get("effects", [])) or v["effect"]
            print(f"diagnose, {name}: {wall:.1f} s wall (whole process, {len(res['candidates'])} "
                  f"candidates, {steps} forward step(s); target {target_s:.0f} s), in-process "
                  f"{res['runtime_s']:.1f} s; verdict {label}")
            out_all[name] = {"cycles": cycles, "candidates": len(res["candidates"]),
                             "forward_steps": steps, "process_wall_s": wall,
                             "in_process_s": res["runtime_s"], "target_s": target_s,
                             "verdict": label, "units": res["engine"].get("units"),
                             "remote_units": res["engine"].get("remote_units")}
    return out_all


if __name__ == "__main__":
    run()
