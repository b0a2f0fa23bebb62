"""`hiflpc record`: record the ROS graph's hiflpc topics to a rosbag2 bag (MCAP storage).

Runs the recorder node (hiflpc_ros.nodes.recorder) in this process: every topic of
hiflpc_ros.io.codec.TOPICS in the given namespace, and /clock, or the topics named with
--topic. Ctrl-C (or SIGTERM) stops it and leaves a readable bag.
"""
from __future__ import annotations

import os
import sys


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="bag directory to create (must not exist)")
    p.add_argument("--topic", action="append", default=[], metavar="NAME",
                   help="a topic to record (repeatable; default: all hiflpc topics and /clock)")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="the namespace the plant and controller run in")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="stop after S seconds of wall time (default: until Ctrl-C)")
    p.add_argument("--idle-timeout", type=float, default=0.0, metavar="S",
                   help="stop once nothing has arrived for S seconds")
    p.add_argument("--use-sim-time", action="store_true",
                   help="stamp messages with /clock instead of wall time")


def ros_args(args) -> list[str]:
    """The recorder node's command line for these arguments."""
    a = ["hiflpc-record", "--ros-args", "-r", "__node:=recorder",
         "-p", f"output:={args.output}",
         "-p", f"duration_s:={float(args.duration)}",
         "-p", f"idle_timeout_s:={float(args.idle_timeout)}"]
    if args.topic:
        a += ["-p", "topics:=[" + ",".join(f"'{t}'" for t in args.topic) + "]"]
    if args.namespace:
        a += ["-r", f"__ns:=/{args.namespace.strip('/')}"]
    if args.use_sim_time:
        a += ["-p", "use_sim_time:=true"]
    return a


def run(args) -> int:
    if os.path.exists(args.output):
        print(f"hiflpc record: {args.output}: exists already (a bag is never overwritten)",
              file=sys.stderr)
        return 2
    if args.duration < 0 or args.idle_timeout < 0:
        print("hiflpc record: --duration and --idle-timeout must be >= 0", file=sys.stderr)
        return 2
    from ..nodes import recorder
    return recorder.main(ros_args(args))
