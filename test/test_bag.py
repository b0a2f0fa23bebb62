"""rosbag2 bags without a graph: `hiflpc simulate --bag`, `hiflpc export`, two readers."""
import os
import subprocess
import sys

import numpy as np
import pytest

from hiflpc_ros.io import codec
from hiflpc_ros.io.bag import BagError, BagWriter, bag_samples, bag_topics, export_csv, read_messages


def hiflpc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("simbag")
    res = hiflpc("simulate", "--cycles", "3", "--quiet", "--bag", str(d / "run"),
                 "--out", str(d / "run.csv"))
    assert res.returncode == 0, res.stderr
    return d


def test_layout_as_ros2_bag_record(sim_bag):
    bag = sim_bag / "run"
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    import yaml
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["run_0.mcap"]
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"]
              for t in meta["topics_with_message_count"]}
    for t in codec.TOPICS:
        if t.publisher in ("plant", "controller") and t.name != "plant_status":
            full = t.name if t.name.startswith("/") else "/" + t.name
            assert topics[full] == t.msgtype


def test_export_gives_the_simulate_csv(sim_bag, tmp_path):
    res = hiflpc("export", str(sim_bag / "run"), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "x.csv").read_bytes() == (sim_bag / "run.csv").read_bytes()


def test_read_with_rosbags_and_with_mcap(sim_bag):
    bag = sim_bag / "run"
    counts = {t: n for t, (_, n) in bag_topics(bag).items()}
    # independent reader: mcap + mcap_ros2's decoder, nothing of rosbags or hiflpc_ros
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    seen, samples = {}, []
    with open(bag / "run_0.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/pressures":
                assert [d.label for d in msg.layout.dim] == ["channel", "sample"]
                n = msg.layout.dim[1].size
                samples.append(np.asarray(msg.data).reshape(4, n).T)
            if channel.topic == "/reservoir/pressure":
                assert msg.header.frame_id == "reservoir"
    assert seen == counts
    s = np.concatenate(samples)
    np.testing.assert_allclose(np.diff(s[:, 0]), 1e-4, rtol=0, atol=1e-9)
    cols = bag_samples(bag)
    np.testing.assert_array_equal(cols["p_res_pa"], s[:, 3])


def test_simulate_bag_refuses_existing_dir(tmp_path):
    (tmp_path / "b").mkdir()
    res = hiflpc("simulate", "--cycles", "1", "--quiet", "--bag", str(tmp_path / "b"))
    assert res.returncode == 2 and "exists" in res.stderr


def test_simulate_bad_parameter_writes_no_bag(tmp_path):
    res = hiflpc("simulate", "--cycles", "1", "--quiet", "--bag", str(tmp_path / "b"),
                 "--set", "controller.freq_hz=99")
    assert res.returncode == 2
    assert not (tmp_path / "b").exists() and os.listdir(tmp_path) == []


def test_truncated_bag_named_in_the_error(sim_bag, tmp_path):
    bad = tmp_path / "cut"
    bad.mkdir()
    (bad / "metadata.yaml").write_bytes((sim_bag / "run" / "metadata.yaml").read_bytes())
    data = (sim_bag / "run" / "run_0.mcap").read_bytes()
    (bad / "run_0.mcap").write_bytes(data[: len(data) // 2])
    res = hiflpc("export", str(bad), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2
    assert "run_0.mcap" in res.stderr and "truncated" in res.stderr
    assert not (tmp_path / "x.csv").exists()
    (bad / "metadata.yaml").unlink()
    res = hiflpc("export", str(bad), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2 and "metadata.yaml" in res.stderr
    res = hiflpc("export", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 2 and "no such bag" in res.stderr


def test_gap_in_a_bag_is_an_error(sim_bag, tmp_path):
    """A bag missing some samples (a lossy recording) is refused, not exported with a hole."""
    B = codec.rosbags_backend()
    w = BagWriter(tmp_path / "gap")
    cp = w.add_topic("/pressures", codec.FLOAT64_MULTI_ARRAY)
    cs = w.add_topic("/state", codec.FLOAT64_MULTI_ARRAY)
    for i, (topic, t_ns, msg) in enumerate(read_messages(sim_bag / "run",
                                                         ["/pressures", "/state"])):
        if i // 2 == 5:
            continue  # drop one batch of both topics
        w.write(cp if topic == "/pressures" else cs, t_ns, msg)
    w.close()
    with pytest.raises(BagError, match="missing"):
        export_csv(tmp_path / "gap", tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()


def test_chunk_indexes_are_kept_on_disk_not_in_memory(tmp_path):
    """A long recording closes a chunk every flush (an hour in fast mode: ~11,000); their
    summary indexes wait in an unlinked file (bag._ChunkIndexes), so the writer's memory does
    not grow with them, and the summary still indexes every chunk."""
    import tracemalloc
    from mcap.reader import make_reader
    bag = tmp_path / "many_chunks"
    w = BagWriter(bag, flush_s=0.001)
    c = w.add_topic("/clock", "rosgraph_msgs/msg/Clock", "data")
    B = codec.rosbags_backend()
    raw = [bytes(codec.typestore().serialize_cdr(codec.encode_clock(B, 10 * i),
                                                  "rosgraph_msgs/msg/Clock"))
           for i in range(4000)]
    tracemalloc.start()
    for i in range(1000):                     # each message spans 0.001 s: a chunk each
        w.write_raw(c, i + 1, raw[i], (10 * i, 10))
    before = tracemalloc.get_traced_memory()[0]
    for i in range(1000, 4000):
        w.write_raw(c, i + 1, raw[i], (10 * i, 10))
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 150_000, f"{grown} bytes for 3000 chunks"   # in memory: ~700 kB
    assert [p.name for p in bag.iterdir()] == ["many_chunks_0.mcap"]   # nothing else on disk
    w.close()
    with open(bag / "many_chunks_0.mcap", "rb") as fh:
        s = make_reader(fh, validate_crcs=True).get_summary()
    assert len(s.chunk_indexes) == 4000
    assert s.statistics.message_count == 4000 and s.statistics.chunk_count == 4000
    assert [int(m.log_time) for m in
            (x[2] for x in make_reader(open(bag / "many_chunks_0.mcap", "rb")).iter_messages())
            ][::1000] == [1, 1001, 2001, 3001]
