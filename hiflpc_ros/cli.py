"""`hiflpc`: the command-line front end (simulate, demo, record, export, bag, diagnose, monitor,
play, study).

Each subcommand lives in `hiflpc_ros.commands.<name>` with `add_arguments(parser)` and
`run(args) -> int`; modules are imported only when their subcommand runs, so `hiflpc simulate`
never loads ROS. Exit status: 0 success, 1 failure during a run, 2 bad input (nothing written).
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "simulate": "run the plant and the RTW controller open loop, without ROS",
    "demo": "the quick-start demo: a 4 Hz run with its per-cycle report and a plot",
    "record": "record the ROS graph's topics to a rosbag2 bag",
    "export": "a recorded bag as the simulate CSV",
    "bag": "bag maintenance: `hiflpc bag recover DIR` rebuilds a killed recorder's bag",
    "diagnose": "locate and explain the gap between recorded data and the model",
    "monitor": "the live gap monitor: the model beside a running rig, cycle by cycle",
    "play": "play a rosbag2 bag onto the ROS graph with its recorded timing and /clock",
    "study": "the seed's model-based design study (A2, L2, stiffness sweeps) on Dask",
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` subcommand's module is imported for its arguments."""
    parser = argparse.ArgumentParser(prog="hiflpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=f"hiflpc_ros.commands.{name}")
        if name == selected:
            importlib.import_module(f"hiflpc_ros.commands.{name}").add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("hiflpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
