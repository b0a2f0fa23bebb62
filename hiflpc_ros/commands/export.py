"""`hiflpc export BAG --out FILE.csv`: the simulate CSV (channels.CSV_COLUMNS) from a bag.

Works on any bag holding the plant's `pressures` and `state` topics: one recorded from the
graph (`hiflpc record`, the recorder node) or written by `hiflpc simulate --bag`. The samples
are joined by their simulated time; a gap, sample times that go back (two runs of the plant),
a damaged chunk (CRC), or a bag that was never closed (`hiflpc bag recover` rebuilds it) is an
error (exit 2, nothing written). The CSV is written as the bag is read (constant memory); a
write that fails (disk full) exits 1 naming the path and the space needed, nothing left.
No ROS installation is needed (rosbags).
"""
from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("bag", metavar="BAG", help="rosbag2 bag directory")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="CSV to write")
    p.add_argument("--namespace", default=None, metavar="NS",
                   help="which plant, if the bag holds several namespaces")


def run(args) -> int:
    from ..core.channels import SAMPLE_DT_S
    from ..io.bag import BagError, export_csv
    from ..io.files import OutputError, check_output_path
    try:
        check_output_path(args.out, "--out")
    except OutputError as exc:
        print(f"hiflpc export: {exc}", file=sys.stderr)
        return 2
    try:
        n = export_csv(args.bag, args.out, args.namespace)
    except BagError as exc:
        print(f"hiflpc export: {exc}", file=sys.stderr)
        return 2
    except OutputError as exc:
        print(f"hiflpc export: {exc}", file=sys.stderr)
        return 1
    print(f"{n} samples ({n * SAMPLE_DT_S:.4f} s) from {args.bag} -> {args.out}")
    return 0
