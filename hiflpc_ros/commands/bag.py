"""`hiflpc bag recover DIR`: rebuild a bag whose recorder was killed (hiflpc_ros.io.bag).

A killed recorder leaves `DIR/DIR_0.mcap` without its summary and no metadata.yaml, which
rosbags, `hiflpc export` and the mcap readers refuse. `recover` reads the file record by record
up to its unwritten tail, keeps every complete chunk whose CRC holds (a damaged one is skipped
and named), and writes a complete bag in its place: a new `DIR_0.mcap` (summary, chunk CRCs)
and metadata.yaml. The file as found is kept as `DIR_0.mcap.orig` (`--discard-original` removes
it). Exit status 0 recovered, 2 nothing to recover or no bag, 1 the new bag cannot be written.
"""
from __future__ import annotations

import sys


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="bag_command", metavar="ACTION")
    r = sub.add_parser("recover", help="rebuild a killed recorder's bag from its complete chunks",
                       description="rebuild a killed recorder's bag from its complete chunks")
    r.add_argument("dir", metavar="DIR", help="the bag directory")
    r.add_argument("--discard-original", action="store_true",
                   help="remove the file as found instead of keeping it as .orig")


def run(args) -> int:
    from ..io.bag import BagError, BagWriteError
    from ..io.recover import recover_bag
    if getattr(args, "bag_command", None) != "recover":
        print("hiflpc bag: say what to do: hiflpc bag recover DIR", file=sys.stderr)
        return 2
    try:
        rec = recover_bag(args.dir, keep_original=not args.discard_original)
    except BagWriteError as exc:
        print(f"hiflpc bag recover: {exc}", file=sys.stderr)
        return 1
    except BagError as exc:
        print(f"hiflpc bag recover: {exc}", file=sys.stderr)
        return 2
    print(f"{rec.path}: recovered {rec.messages} messages from {rec.chunks} complete chunks "
          f"({rec.lost_bytes} bytes of unfinished tail left out)")
    for name, off, why in rec.damaged:
        print(f"  skipped the damaged chunk at offset {off} of {name}: {why}")
    for topic, n in sorted(rec.topics.items()):
        print(f"  {topic}: {n}")
    if rec.original is not None:
        print(f"the file as found is kept as {rec.original}")
    return 0
