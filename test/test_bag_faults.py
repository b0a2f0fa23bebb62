"""Bags that meet faults, without a graph: damaged chunks (CRC), a killed writer and
`hiflpc bag recover`, chunks flushed by time, a full disk (file size limit in a child, and
an injected ENOSPC), two runs in one bag, output permissions (umask)."""
import errno
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hiflpc_ros.io import bag as bagmod
from hiflpc_ros.io import codec
from hiflpc_ros.io.bag import (BagError, BagWriteError, BagWriter, bag_samples, export_csv,
                               read_raw)
from hiflpc_ros.io.recover import recover_bag, scan_mcap
from hiflpc_ros.io.runs import RunBags


def hiflpc(*args, cwd=None, fsize=None, timeout=300):
    def limit():
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, preexec_fn=limit)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("faultbag")
    res = hiflpc("simulate", "--cycles", "8", "--quiet", "--bag", str(d / "run"),
                 "--out", str(d / "run.csv"))
    assert res.returncode == 0, res.stderr
    return d


def mcap_of(bag):
    return bag / f"{bag.name}_0.mcap"


def chunk_offsets(path):
    """(offset, length) of every chunk record, walking the file's records."""
    data = path.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos, ln))
        if op == 0x0F:
            break
        pos += 9 + ln
    return out


def csv_rows(path):
    return path.read_text().splitlines()


# --- chunk CRCs -----------------------------------------------------------------------------

def test_chunks_carry_crcs_that_the_readers_check(sim):
    path = mcap_of(sim / "run")
    chunks = chunk_offsets(path)
    assert len(chunks) > 3
    data = path.read_bytes()
    for off, _ in chunks:
        crc = struct.unpack_from("<I", data, off + 9 + 24)[0]
        assert crc != 0                                       # rosbags alone writes 0
    from mcap.reader import make_reader
    with open(path, "rb") as fh:                             # validates every CRC
        n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    assert n == sum(c for _, c in bagmod.bag_topics(sim / "run").values())


def test_a_changed_byte_in_a_chunk_is_refused(sim, tmp_path):
    bad = tmp_path / "run"
    shutil.copytree(sim / "run", bad)
    path = mcap_of(bad)
    off, ln = chunk_offsets(path)[2]
    data = bytearray(path.read_bytes())
    data[off + 9 + ln - 1000] ^= 0x01        # inside a message's float data: a changed sample
    path.write_bytes(bytes(data))
    res = hiflpc("export", str(bad), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2
    assert "CRC" in res.stderr and "run_0.mcap" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "x.csv").exists()
    with pytest.raises(BagError, match="CRC"):
        bag_samples(bad)
    # without the CRC the same file is read with the changed sample: the check matters
    crc_at = off + 9 + 24
    data[crc_at:crc_at + 4] = b"\0\0\0\0"
    path.write_bytes(bytes(data))
    cols = bag_samples(bad)
    ref = bag_samples(sim / "run")
    assert any(not np.array_equal(cols[k], ref[k]) for k in ref)


# --- a killed writer ------------------------------------------------------------------------

KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from hiflpc_ros.io.bag import BagWriter, read_raw
    src, dst, stop = sys.argv[1], sys.argv[2], int(sys.argv[3])
    w = BagWriter(dst)
    conns = {}
    for i, (topic, mt, t, raw) in enumerate(read_raw(src)):
        if topic not in conns:
            conns[topic] = w.add_topic(topic, mt, "data")
        w.write_raw(conns[topic], t, raw)
        if i == stop:
            os.kill(os.getpid(), signal.SIGKILL)
""")


def killed_bag(sim, tmp_path, stop):
    dst = tmp_path / "killed"
    res = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(sim / "run"), str(dst),
                          str(stop)], capture_output=True, text=True, timeout=120)
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert not (dst / "metadata.yaml").exists()
    return dst


def test_killed_writer_recovered_from_every_complete_chunk(sim, tmp_path):
    total = sum(c for _, c in bagmod.bag_topics(sim / "run").values())
    dst = killed_bag(sim, tmp_path, total * 2 // 3)
    scan = scan_mcap(mcap_of(dst))
    assert scan.chunks >= 3 and not scan.closed and not scan.damaged
    # export and diagnose refuse it, naming the command that rebuilds it
    res = hiflpc("export", str(dst), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2 and f"hiflpc bag recover {dst}" in res.stderr, res.stderr
    res = hiflpc("diagnose", str(dst), "--json", str(tmp_path / "d.json"), "--quiet")
    assert res.returncode == 2 and "hiflpc bag recover" in res.stderr, res.stderr
    res = hiflpc("bag", "recover", str(dst))
    assert res.returncode == 0, res.stderr
    assert f"{scan.messages} messages" in res.stdout
    assert sorted(p.name for p in dst.iterdir()) == ["killed_0.mcap", "killed_0.mcap.orig",
                                                     "metadata.yaml"]
    # every reader takes it: rosbags (hiflpc export), the mcap default reader
    from mcap.reader import make_reader
    with open(mcap_of(dst), "rb") as fh:
        r = make_reader(fh, validate_crcs=True)
        assert r.get_summary() is not None
        n = sum(1 for _ in r.iter_messages())
    assert n == scan.messages
    res = hiflpc("export", str(dst), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 0, res.stderr
    got, ref = csv_rows(tmp_path / "x.csv"), csv_rows(sim / "run.csv")
    assert got == ref[:len(got)] and len(got) > len(ref) // 3   # the complete chunks' samples
    res = hiflpc("bag", "recover", str(dst))
    assert res.returncode == 2 and "nothing to recover" in res.stderr


def test_recover_a_file_cut_inside_a_chunk(sim, tmp_path):
    bad = tmp_path / "cut"
    bad.mkdir()
    src = mcap_of(sim / "run").read_bytes()
    off, ln = chunk_offsets(mcap_of(sim / "run"))[3]
    (bad / "cut_0.mcap").write_bytes(src[:off + ln // 2])     # the 4th chunk half written
    rec = recover_bag(bad, keep_original=False)
    assert rec.chunks == 3 and rec.lost_bytes > 0
    cols = bag_samples(bad)
    ref = bag_samples(sim / "run")
    n = cols["t_s"].size
    assert n > 0
    for k in ref:
        np.testing.assert_array_equal(cols[k], ref[k][:n])
    with pytest.raises(BagError, match="no such bag directory"):
        recover_bag(tmp_path / "nothing")


def test_recover_skips_a_damaged_chunk(sim, tmp_path):
    bad = tmp_path / "dmg"
    bad.mkdir()
    data = bytearray(mcap_of(sim / "run").read_bytes())
    off, ln = chunk_offsets(mcap_of(sim / "run"))[1]
    data[off + 9 + ln - 500] ^= 0xFF
    (bad / "dmg_0.mcap").write_bytes(bytes(data[:len(data) - 100]))   # no footer either
    rec = recover_bag(bad)
    assert len(rec.damaged) == 1 and "CRC" in rec.damaged[0][2]
    with pytest.raises(BagError, match="missing"):            # the hole is not papered over
        bag_samples(bad)


# --- flushing by time -----------------------------------------------------------------------

def test_chunks_are_written_by_time_and_by_sample_span(sim, tmp_path):
    msgs = [m for m in read_raw(sim / "run", ["/pressures"])][:60]
    w = BagWriter(tmp_path / "t", flush_s=0.05)
    c = w.add_topic("/pressures", codec.FLOAT64_MULTI_ARRAY, "data")
    topic, mt, t, raw = msgs[0]
    w.write_raw(c, t, raw, codec.peek_samples("matrix", raw))
    assert scan_mcap(w.mcap_path).chunks == 0 and w.pending_messages == 1
    import time
    time.sleep(0.06)
    assert w.tick()                                   # 50 ms old: written
    assert scan_mcap(w.mcap_path).chunks == 1 and w.pending_messages == 0
    # 0.05 s of samples (500) are in 5 messages of 100: the 5th closes the chunk
    for _, _, t, raw in msgs[1:6]:
        w.write_raw(c, t, raw, codec.peek_samples("matrix", raw))
    assert scan_mcap(w.mcap_path).chunks == 2 and w.pending_messages == 0
    w.close()
    # without flush_s only the 1 MiB rule: 60 messages of 3.2 kB stay pending
    w = BagWriter(tmp_path / "u")
    c = w.add_topic("/pressures", codec.FLOAT64_MULTI_ARRAY, "data")
    for _, _, t, raw in msgs:
        w.write_raw(c, t, raw, codec.peek_samples("matrix", raw))
    time.sleep(0.06)
    assert not w.tick() and scan_mcap(w.mcap_path).chunks == 0
    w.close()


# --- a full disk ----------------------------------------------------------------------------

def test_injected_enospc_closes_the_bag_on_its_complete_chunks(sim, tmp_path, monkeypatch):
    capacity = 2_500_000      # a device this big: a write past it fails, a truncation frees
    real = bagmod._File.write

    def write(self, b):
        n = len(memoryview(b).cast("B"))
        if self.tell() + n > capacity:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, b)
    monkeypatch.setattr(bagmod._File, "write", write)
    w = BagWriter(tmp_path / "full")
    conns = {}
    with pytest.raises(BagWriteError) as ei:
        for topic, mt, t, raw in read_raw(sim / "run"):
            if topic not in conns:
                conns[topic] = w.add_topic(topic, mt, "data")
            w.write_raw(conns[topic], t, raw)
    text = str(ei.value)
    assert "no space left" in text and str(w.mcap_path) in text and "needs about" in text
    assert "is closed with" in text
    monkeypatch.setattr(bagmod._File, "write", real)
    with pytest.raises(BagWriteError):                 # stays failed
        w.write_raw(conns["/pressures"], 0, b"")
    cols = bag_samples(tmp_path / "full")               # readable, contiguous from t = 0
    ref = bag_samples(sim / "run")
    n = cols["t_s"].size
    assert 0 < n < ref["t_s"].size
    np.testing.assert_array_equal(cols["p_res_pa"], ref["p_res_pa"][:n])
    scan = scan_mcap(w.mcap_path)
    assert scan.closed and not scan.damaged            # nothing half-written


FULL_WRITER = textwrap.dedent("""
    import resource, sys
    from hiflpc_ros.io.bag import BagWriter, BagWriteError, read_raw
    limit = int(sys.argv[3])
    src, dst = sys.argv[1], sys.argv[2]
    w = BagWriter(dst, flush_s=0.5)
    conns = {}
    msgs = list(read_raw(src))
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    try:
        for topic, mt, t, raw in msgs:
            if topic not in conns:
                conns[topic] = w.add_topic(topic, mt, "data")
            w.write_raw(conns[topic], t, raw)
    except BagWriteError as exc:
        print(exc)
        sys.exit(1)
""")


@pytest.mark.parametrize("limit", [1_500_000, 2_300_000, 3_100_000])
def test_file_size_limit_leaves_a_closed_readable_bag(sim, tmp_path, limit):
    dst = tmp_path / "lim"
    res = subprocess.run([sys.executable, "-c", FULL_WRITER, str(sim / "run"), str(dst),
                          str(limit)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "file size limit" in res.stdout and "Traceback" not in res.stderr
    assert mcap_of(dst).stat().st_size <= limit
    cols = bag_samples(dst)
    ref = bag_samples(sim / "run")
    n = cols["t_s"].size
    assert n > 0
    np.testing.assert_array_equal(cols["p_comb_pa"], ref["p_comb_pa"][:n])
    from mcap.reader import make_reader
    with open(mcap_of(dst), "rb") as fh:
        assert make_reader(fh, validate_crcs=True).get_summary() is not None


def test_simulate_and_export_on_a_full_disk_leave_nothing(sim, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    for args in (["--bag", str(out / "b")], ["--out", str(out / "x.csv")],
                 ["--bag", str(out / "b"), "--out", str(out / "x.csv")]):
        res = hiflpc("simulate", "--cycles", "8", "--quiet", *args, fsize=1_000_000)
        assert res.returncode == 1, res.stdout + res.stderr
        assert "Traceback" not in res.stderr and "file size limit" in res.stderr
        assert str(out) in res.stderr and "needs about" in res.stderr, res.stderr
        assert os.listdir(out) == [], os.listdir(out)   # no bag, no CSV, no hidden directory
    res = hiflpc("export", str(sim / "run"), "--out", str(out / "x.csv"), fsize=1_000_000)
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr and "file size limit" in res.stderr
    assert str(out / "x.csv") in res.stderr and "needs about" in res.stderr
    assert os.listdir(out) == []


# --- two runs in one bag, and the recorder's bag per run -------------------------------------

def test_sample_times_that_go_back_are_refused(sim, tmp_path):
    w = BagWriter(tmp_path / "two")
    conns = {}
    msgs = list(read_raw(sim / "run"))
    t_end = msgs[-1][2]
    for rep in range(2):
        for topic, mt, t, raw in msgs:
            if topic not in conns:
                conns[topic] = w.add_topic(topic, mt, "data")
            w.write_raw(conns[topic], t + rep * (t_end + 10**9), raw)
    w.close()
    res = hiflpc("export", str(tmp_path / "two"), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2 and "more than one run" in res.stderr, res.stderr
    assert not (tmp_path / "x.csv").exists()
    res = hiflpc("diagnose", str(tmp_path / "two"), "--json", str(tmp_path / "d.json"),
                 "--quiet")
    assert res.returncode == 2 and "more than one run" in res.stderr


def test_run_bags_start_a_bag_per_run(sim, tmp_path):
    """The recorder's writer: a run restart (sample times go back) closes the bag and opens
    <bag>_run2; the first run's last state messages, arriving after the second run's first
    pressures, still go to the first bag."""
    msgs = list(read_raw(sim / "run"))
    cut = next(i for i, m in enumerate(msgs) if m[0] == "/pressures" and
               codec.peek_samples("matrix", m[3])[0] >= 2000)
    first, second = msgs[:cut], msgs[:cut + 40]
    new_runs = []
    rb = RunBags(tmp_path / "rec", on_new_run=lambda *a: new_runs.append(a))
    for topic, mt, _, _ in msgs:
        if topic not in rb.topics:
            rb.add_topic(topic, mt, "data")
    # run 1, except its last state message, which comes late
    late = max(i for i, m in enumerate(first) if m[0] == "/state")
    t = 0
    for i, (topic, _, _, raw) in enumerate(first):
        if i != late:
            rb.write(topic, t := t + 1, raw)
    for i, (topic, _, _, raw) in enumerate(second):
        rb.write(topic, t := t + 1, raw)
        if i == 3:
            rb.write(first[late][0], t := t + 1, first[late][3])
    rb.close()
    assert len(new_runs) == 1 and new_runs[0][1] == tmp_path / "rec_run2"
    assert "went back" in new_runs[0][2]
    assert rb.samples == sum(codec.peek_samples("matrix", m[3])[1]
                             for m in first + second if m[0] == "/pressures")
    a, b = bag_samples(tmp_path / "rec"), bag_samples(tmp_path / "rec_run2")
    ref = bag_samples(sim / "run")
    for cols in (a, b):
        n = cols["t_s"].size
        assert cols["t_s"][0] == 0.0 and n >= 2000
        for k in ref:
            np.testing.assert_array_equal(cols[k], ref[k][:n])
    assert a["t_s"].size == sum(codec.peek_samples("matrix", m[3])[1]
                                for m in first if m[0] == "/pressures")


# --- permissions ----------------------------------------------------------------------------

def test_outputs_follow_the_umask(sim, tmp_path):
    old = os.umask(0o022)
    try:
        export_csv(sim / "run", tmp_path / "x.csv")
        res = hiflpc("simulate", "--cycles", "1", "--quiet", "--out", str(tmp_path / "s.csv"),
                     "--summary", str(tmp_path / "s.json"), "--bag", str(tmp_path / "b"))
        assert res.returncode == 0, res.stderr
    finally:
        os.umask(old)
    for f in ("x.csv", "s.csv", "s.json", "b/b_0.mcap", "b/metadata.yaml"):
        assert (tmp_path / f).stat().st_mode & 0o777 == 0o644, f
    assert (tmp_path / "b").stat().st_mode & 0o777 == 0o755
