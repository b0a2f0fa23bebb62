"""`python -m hiflpc_ros.tools.closed_loop`: the closed loop's setpoint error under a changing
draw, ROS-free (lockstep.closed_loop_experiment)."""
from __future__ import annotations

import argparse
import json

from ..lockstep import closed_loop_experiment


def print_error(label: str, e: dict) -> None:
    print(f"{label}: setpoint {e['setpoint_pa'] / 1e3:.0f} kPa, after {e['settle_s']:g} s: "
          f"rms error {e['rms_pa'] / 1e3:.2f} kPa, mean {e['mean_pa'] / 1e3:+.2f} kPa, "
          f"max |error| {e['max_abs_pa'] / 1e3:.2f} kPa; {e.get('cycles_fired', '?')} cycles")
    for s in e["segments"]:
        print(f"  draw {s['draw_kg_s']:.1e} kg/s ({s['from_s']:g}-{s['to_s']:.0f} s): rms "
              f"{s['rms_pa'] / 1e3:.2f} kPa, mean {s['mean_pa'] / 1e3:+.2f} kPa")


def main() -> None:
    ap = argparse.ArgumentParser(description="closed-loop setpoint error under a changing draw")
    ap.add_argument("--setpoint", type=float, default=4.5e5)
    ap.add_argument("--p-res0", type=float, default=4.0e5)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    r = closed_loop_experiment(setpoint_pa=a.setpoint, p_res0=a.p_res0, duration_s=a.duration)
    print(json.dumps(r, indent=1)) if a.json else print_error("closed loop (ROS-free)", r)


if __name__ == "__main__":
    main()
