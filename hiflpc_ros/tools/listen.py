"""`python -m hiflpc_ros.tools.listen`: hear a plant for a while and print what was heard, JSON.

A `launcher.Listener` as a process of its own, so that a plant can be heard from another
environment (the cross-distribution test runs it in the other ROS 2 distribution's venv):
samples, gaps, repeats, batches, cycle reports and /diagnostics statuses heard, and this
environment's ROS 2 distribution and rclpy version.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from importlib import metadata


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--namespace", default="")
    ap.add_argument("--samples", type=int, required=True, help="stop once this many are heard")
    ap.add_argument("--timeout", type=float, default=60.0, help="give up after this long (s)")
    a = ap.parse_args(argv)
    from ..io.distro import ros_distro
    from .launcher import Listener
    lis = Listener("distro_listener", namespace=a.namespace,
                   topics=("pressures", "cycle_report", "/diagnostics"))
    ok = lis.spin_until(lambda: lis.n_samples >= a.samples, a.timeout)
    lis.spin_for(0.3)
    out = {"distro": ros_distro(), "rclpy": metadata.version("ros-rclpy"), "complete": ok,
           "samples": lis.n_samples, "gaps": lis.gaps, "repeats": lis.repeats,
           "k_first": lis.k_first, "batches": lis.batches, "cycles": len(lis.cycles),
           "statuses": sorted({s.name for _, s in lis.diagnostics})}
    print(json.dumps(out), flush=True)
    # what was heard is out; leave without rclpy's shutdown, which was seen to hang now and
    # then in a Kilted listener hearing a Jazzy plant (the process never ended, nothing printed)
    sys.stderr.flush()
    os._exit(0 if ok else 1)


if __name__ == "__main__":
    sys.exit(main())
