"""`hiflpc monitor`: the live gap monitor node (hiflpc_ros.nodes.monitor) in this process.
Arguments after `--` go to the node (e.g. `-- --ros-args -p window_cycles:=8`)."""
from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--namespace", default="", metavar="NS", help="the rig's namespace")
    p.add_argument("--config", default="", metavar="YAML", help="the model's config_file")
    p.add_argument("--window-cycles", type=int, default=8)
    p.add_argument("--verdict-every-cycles", type=int, default=8)
    p.add_argument("--pressure-input", choices=("batches", "per_sensor"), default="batches",
                   help="pressures batches, or one FluidPressure per sample on <sensor>/pressure")
    p.add_argument("--command-input", choices=("state", "commands", "none"), default="state",
                   help="levels from state, our commands + sample_hold, or none (timing inferred)")


def run(args) -> int:
    from ..nodes import monitor
    a = ["hiflpc-monitor", "--ros-args", "-r", "__node:=monitor",
         "-p", f"window_cycles:={args.window_cycles}",
         "-p", f"verdict_every_cycles:={args.verdict_every_cycles}",
         "-p", f"pressure_input:={args.pressure_input}",
         "-p", f"command_input:={args.command_input}"]
    if args.config:
        a += ["-p", f"config_file:={args.config}"]
    if args.namespace:
        a += ["-r", f"__ns:=/{args.namespace.strip('/')}"]
    return monitor.main(a)
