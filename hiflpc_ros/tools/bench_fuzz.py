"""Property-based fuzzing (Hypothesis) of everything that reads outside input: the message
decoders (hiflpc_ros.io.codec, messages as the graph delivers them and raw CDR bytes), the CSV
reader (diagnosis.data.load_csv), the config loader (core.config.load_config with `--set`
overrides and YAML files) and the bag reader (io.bag: bag_samples, scan_mcap, recover_bag).

Each target's property: any input either gives a result or raises the reader's documented
error (MessageError, DataError, ConfigError, BagError); anything else is a bug. test/test_fuzz.py
runs each target with a CI-sized budget (200 examples, derandomized); `make bench` runs
`run()`: at least 10,000 cases in all (`python -m hiflpc_ros.tools.bench_fuzz [N per target]`).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.channels import CSV_COLUMNS
from ..core.config import ConfigError, load_config, parse_set_args
from ..core.protocol import MessageError
from ..diagnosis.data import DataError, load_csv
from ..io import codec
from ..io.bag import BagError, BagWriter, bag_samples, read_raw
from ..io.recover import recover_bag, scan_mcap

try:
    from hypothesis import HealthCheck, given, settings, strategies as st
except ImportError:  # pragma: no cover - hypothesis is pinned in requirements.txt
    st = None


def _settings(n: int, derandomize: bool = True):
    return settings(max_examples=n, deadline=None, derandomize=derandomize, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=True)


# --- strategies -----------------------------------------------------------------------------

def strategies():
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    near_grid = st.integers(-10, 10 ** 7).map(lambda k: k * 1e-4) | floats
    labels = st.sampled_from(["channel", "sample", "row", codec.COMMAND_FIELDS_LABEL,
                              codec.STATE_LABEL, codec.SAMPLE_HOLD_LABEL, "channel:t_s,x", ""]) \
        | st.text(max_size=30)
    dim = st.tuples(labels, st.integers(0, 2 ** 32 - 1) | st.integers(0, 12),
                    st.integers(0, 2 ** 32 - 1))
    data = st.lists(near_grid | st.sampled_from([0.0, 1.0, -1.0, -4.0, 5.0]), max_size=80)
    return {"floats": floats, "dims": st.lists(dim, max_size=4), "data": data,
            "offset": st.integers(0, 2 ** 32 - 1) | st.integers(0, 8)}


def _array_msg(B, dims, offset, data):
    layout = B["std_msgs/msg/MultiArrayLayout"](
        dim=[B["std_msgs/msg/MultiArrayDimension"](label=l, size=s, stride=r)
             for l, s, r in dims], data_offset=offset)
    return B[codec.FLOAT64_MULTI_ARRAY](layout=layout, data=np.asarray(data, dtype=np.float64))


def _valid_commands(draw, B):
    """A well-formed commands message, then mutated in one field (a near miss)."""
    k0 = draw(st.integers(0, 10 ** 6))
    n = draw(st.integers(1, 50))
    evs = sorted(draw(st.lists(st.tuples(st.integers(k0, k0 + n - 1),
                                         st.sampled_from(codec.COMMAND_NAMES[:5]),
                                         st.sampled_from([0.0, 1.0])), max_size=10)))
    msg = codec.encode_commands(B, k0, k0 + n, evs, token=1, controller=1)
    return msg, (k0, n, evs)


# --- targets --------------------------------------------------------------------------------

class Counter:
    def __init__(self):
        self.cases = 0
        self.refused = 0


def target_decoders(n: int, derandomize: bool = True, counter: Counter | None = None):
    """Every decoder on arbitrary Float64MultiArray layouts and data (plus String, Float64,
    DiagnosticArray messages), and peek_samples on arbitrary and mutated CDR bytes: a result
    or MessageError. Well-formed commands decode to what was encoded."""
    S = strategies()
    B = codec.rosbags_backend()
    ts = codec.typestore()
    c = counter or Counter()
    decoders = (codec.decode_pressures, codec.decode_state, codec.decode_commands,
                codec.decode_sample_hold, codec.decode_recorded)

    @_settings(n, derandomize)
    @given(dims=S["dims"], offset=S["offset"], data=S["data"], text=st.text(max_size=60),
           value=S["floats"], raw=st.binary(max_size=200), flips=st.lists(
               st.tuples(st.integers(0, 10 ** 6), st.integers(1, 255)), max_size=4),
           layout=st.sampled_from(sorted(set(codec.SAMPLE_TIME_LAYOUT.values())) + ["x"]),
           level=st.integers(-3, 300) | st.sampled_from(["OK", "WARN", "bad"]),
           cmd=st.data())
    def prop(dims, offset, data, text, value, raw, flips, layout, level, cmd):
        c.cases += 1
        msg = _array_msg(B, dims, offset, data)
        for dec in decoders:
            try:
                dec(msg)
            except MessageError:
                c.refused += 1
        for dec, m in ((codec.decode_cycle, B[codec.STRING](data=text)),
                       (codec.decode_draw, B[codec.FLOAT64](data=value))):
            try:
                dec(m)
            except MessageError:
                c.refused += 1
        try:
            d = codec.encode_diagnostics(B, 0, [codec.diagnostic_status(
                text, level, text, {text: value})])
            codec.decode_diagnostics(d)
        except (MessageError, ValueError):
            c.refused += 1
        # raw bytes: random, and a serialised message with bytes changed
        good = bytearray(ts.serialize_cdr(msg, codec.FLOAT64_MULTI_ARRAY))
        for pos, x in flips:
            if good:
                good[pos % len(good)] ^= x
        for b in (raw, bytes(good), bytes(good[:len(good) // 2])):
            try:
                k, m = codec.peek_samples(layout, b)
                assert k >= 0 and m >= 1
            except MessageError:
                c.refused += 1
        # a well-formed commands message round-trips
        cm, (k0, nn, evs) = _valid_commands(cmd.draw, B)
        got = codec.decode_commands(cm)
        assert (got.k_from, got.k_until) == (k0, k0 + nn)
        assert sorted(got.events) == sorted((k, ch, v) for k, ch, v in evs)
    prop()
    return c


def _csv_text(rows: int = 30) -> str:
    lines = [",".join(CSV_COLUMNS)]
    for i in range(rows):
        lines.append(f"{i * 1e-4:.4f},1e5,2e5,5.4e5,2.26e5,0,{i % 2},0,1")
    return "\n".join(lines) + "\n"


def target_csv(n: int, derandomize: bool = True, counter: Counter | None = None,
               workdir: Path | None = None):
    """load_csv on valid CSV text with random edits (characters changed, inserted, removed,
    lines cut, odd bytes): a RunData or DataError."""
    c = counter or Counter()
    base = _csv_text()
    tmp = Path(workdir or tempfile.mkdtemp(prefix="fuzz_csv."))
    path = tmp / "run.csv"

    @_settings(n, derandomize)
    @given(edits=st.lists(st.tuples(st.integers(0, len(base) + 20), st.integers(0, 5),
                                    st.text(alphabet=st.sampled_from(list("0123456789.,-e\n "
                                                                          "naifNAIF+x\r\t")),
                                            max_size=6)), max_size=6),
           junk=st.binary(max_size=8), cut=st.integers(0, len(base)),
           mode=st.sampled_from(["edit", "cut", "junk"]))
    def prop(edits, junk, cut, mode):
        c.cases += 1
        text = base
        if mode == "cut":
            text = text[:cut]
        for pos, dl, ins in edits:
            text = text[:pos] + ins + text[pos + dl:]
        data = text.encode()
        if mode == "junk":
            data = data[:cut] + junk + data[cut:]
        path.write_bytes(data)
        try:
            run = load_csv(path)
            assert run.n > 0 and np.all(np.isfinite(run.measured))
        except DataError:
            c.refused += 1
    try:
        prop()
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return c


def target_config(n: int, derandomize: bool = True, counter: Counter | None = None,
                  workdir: Path | None = None):
    """load_config with `--set`-style overrides and YAML files of random structure and
    values: a Config (every value within its range) or ConfigError."""
    c = counter or Counter()
    cfg0 = load_config()
    keys = sorted(cfg0.specs)
    tmp = Path(workdir or tempfile.mkdtemp(prefix="fuzz_cfg."))
    path = tmp / "c.yaml"
    scalar = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10 ** 20, 10 ** 20)
              | st.text(max_size=12) | st.booleans() | st.none())
    key = st.sampled_from(keys) | st.text(max_size=20)

    @_settings(n, derandomize)
    @given(sets=st.lists(st.tuples(key, scalar.map(str) | st.text(max_size=10)), max_size=4),
           raw_sets=st.lists(st.text(max_size=20), max_size=2),
           yaml_doc=st.dictionaries(st.sampled_from(sorted({k.split(".")[0] for k in keys}))
                                    | st.text(max_size=8),
                                    st.dictionaries(st.sampled_from(sorted({k.split(".")[1]
                                                                            for k in keys}))
                                                    | st.text(max_size=8),
                                                    scalar | st.dictionaries(
                                                        st.sampled_from(["value", "min"]),
                                                        scalar, max_size=2), max_size=4)
                                    | scalar, max_size=3),
           yaml_text=st.text(max_size=40), use_text=st.booleans(), use_file=st.booleans())
    def prop(sets, raw_sets, yaml_doc, yaml_text, use_text, use_file):
        import yaml
        c.cases += 1
        items = [f"{k}={v}" for k, v in sets] + raw_sets
        try:
            if use_file:
                path.write_text(yaml_text if use_text else yaml.safe_dump(yaml_doc))
            cfg = load_config(path if use_file else None, parse_set_args(items))
            for k, spec in cfg.specs.items():
                v = cfg[k]
                assert isinstance(v, float) and spec.min <= v <= spec.max, (k, v)
        except ConfigError:
            c.refused += 1
    try:
        prop()
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return c


def small_bag(dst: Path, src: Path | None = None, batches: int = 12) -> Path:
    """A bag of `batches` pressures + state batches (and their other topics), from a
    `simulate --bag` run (made here if `src` is None), written in several chunks."""
    if src is None:
        import subprocess
        src = dst.parent / "fuzz_src"
        if not src.exists():
            subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles",
                            "1", "--quiet", "--bag", str(src)], check=True,
                           stdout=subprocess.DEVNULL)
    w = BagWriter(dst)
    conns = {}
    seen = 0
    for topic, mt, t, raw in read_raw(src):
        if topic not in conns:
            conns[topic] = w.add_topic(topic, mt, "data")
        w.write_raw(conns[topic], t, raw)
        if topic == "/state":
            seen += 1
            if seen % 4 == 0:
                w.flush()              # several small chunks
            if seen >= batches:
                break
    w.close()
    return dst


def target_bag(n: int, derandomize: bool = True, counter: Counter | None = None,
               workdir: Path | None = None):
    """The bag reader on a small valid bag with bytes changed, cut off or inserted (in its
    MCAP file or its metadata.yaml): bag_samples gives contiguous samples or raises BagError;
    scan_mcap and recover_bag raise nothing but BagError either."""
    c = counter or Counter()
    tmp = Path(workdir or tempfile.mkdtemp(prefix="fuzz_bag."))
    good = small_bag(tmp / "good")
    mcap = (good / "good_0.mcap").read_bytes()
    meta = (good / "metadata.yaml").read_bytes()
    case = tmp / "case"

    @_settings(n, derandomize)
    @given(flips=st.lists(st.tuples(st.integers(0, len(mcap) - 1), st.integers(1, 255)),
                          max_size=3),
           cut=st.none() | st.integers(0, len(mcap)),
           meta_edit=st.none() | st.tuples(st.integers(0, len(meta)), st.binary(max_size=6)),
           what=st.sampled_from(["read", "scan", "recover"]))
    def prop(flips, cut, meta_edit, what):
        c.cases += 1
        data = bytearray(mcap)
        for pos, x in flips:
            data[pos] ^= x
        if cut is not None:
            data = data[:cut]
        m = meta
        if meta_edit is not None:
            pos, ins = meta_edit
            m = meta[:pos] + ins + meta[pos + len(ins):]
        if case.exists():
            shutil.rmtree(case)
        case.mkdir()
        (case / "case_0.mcap").write_bytes(bytes(data))
        if what != "recover":
            (case / "metadata.yaml").write_bytes(m.replace(b"good_0.mcap", b"case_0.mcap"))
        try:
            if what == "read":
                cols = bag_samples(case)
                k = np.rint(cols["t_s"] / 1e-4)
                assert k.size and np.all(np.diff(k) == 1)
            elif what == "scan":
                scan_mcap(case / "case_0.mcap")
            else:
                recover_bag(case)
                bag_samples(case)
        except BagError:
            c.refused += 1
    try:
        prop()
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return c


TARGETS = {"decoders": target_decoders, "csv": target_csv, "config": target_config,
           "bag": target_bag}


def run(per_target: int = 2500) -> dict:
    """`make bench`: every target with `per_target` random (not derandomized) cases."""
    out = {}
    total = 0
    for name, fn in TARGETS.items():
        t0 = time.perf_counter()
        c = fn(per_target, derandomize=False)
        out[name] = {"cases": c.cases, "refused": c.refused,
                     "wall_s": round(time.perf_counter() - t0, 1)}
        total += c.cases
        print(f"fuzz {name}: {c.cases} cases, {c.refused} refusals with the documented error, "
              f"no other failure ({out[name]['wall_s']} s)", flush=True)
    out["total_cases"] = total
    print(f"fuzz: {total} cases in all, no failure other than the documented errors")
    return out


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m hiflpc_ros.tools.bench_fuzz",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("per_target", nargs="?", type=int, default=2500,
                    help="random cases per fuzz target (default 2500)")
    args = ap.parse_args(argv)
    if args.per_target < 1:
        ap.error("per_target must be at least 1")
    run(args.per_target)


if __name__ == "__main__":
    main()
