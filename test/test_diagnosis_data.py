"""Diagnosis input: the CSV reader's errors name file, line and column; good files load; a bag
of the graph loads with its buffer valve and draw."""
import numpy as np
import pytest

from hiflpc_ros.core.channels import C, CSV_COLUMNS, SAMPLE_DT_S
from hiflpc_ros.diagnosis import synth
from hiflpc_ros.diagnosis.data import DataError, load_csv, load_run

HEADER = ",".join(CSV_COLUMNS)


def _rows(n=5, t0=0.0):
    return [f"{t0 + i * SAMPLE_DT_S:.4f},101353.0,101353.0,542000.0,226100.0,0,0,{int(i > 1)},0"
            for i in range(n)]


def _write(tmp_path, lines, name="run.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_good_csv_loads(tmp_path):
    p = _write(tmp_path, [HEADER] + _rows(5))
    run = load_csv(p)
    assert run.n == 5 and run.measured.shape == (5, 4)
    assert np.array_equal(run.commands[:, C["fuel_inj"]], [0, 0, 1, 1, 1])
    assert not run.has_buf_valve and not run.has_draw


def test_missing_column_names_file_line_and_column(tmp_path):
    p = _write(tmp_path, [HEADER.replace(",p_res_pa", "")] + [r.rsplit(",", 1)[0] for r in _rows(3)])
    with pytest.raises(DataError) as e:
        load_csv(p)
    msg = str(e.value)
    assert str(p) in msg and "line 1" in msg and "'p_res_pa'" in msg


def test_bad_value_names_line_and_column(tmp_path):
    rows = _rows(4)
    rows[2] = rows[2].replace("542000.0", "abc")
    p = _write(tmp_path, [HEADER] + rows)
    with pytest.raises(DataError, match=r"line 4: column 'p_res_pa': 'abc' is not a number"):
        load_csv(p)


def test_command_must_be_binary(tmp_path):
    rows = _rows(4)
    rows[1] = rows[1][:-1] + "3"
    with pytest.raises(DataError, match=r"line 3: column 'exhaust': 3 is not 0 or 1"):
        load_csv(_write(tmp_path, [HEADER] + rows))


@pytest.mark.parametrize("lines, pattern", [
    ([], "empty file"),
    ([HEADER], "no samples after the header"),
    ([HEADER] + _rows(3) + ["0.0003,1,2"], r"line 5: expected 9 fields, found 3 \(truncated file\?\)"),
    ([HEADER] + _rows(2) + _rows(2, t0=0.01), r"line 4: t_s = 0.01 s follows 0.0001 s"),
    ([HEADER] + [_rows(1)[0].replace("542000.0", "nan")], r"line 2: column 'p_res_pa': nan is not finite"),
])
def test_corrupt_files(tmp_path, lines, pattern):
    with pytest.raises(DataError, match=pattern):
        load_csv(_write(tmp_path, lines))


def test_unreadable_and_binary(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        load_run(tmp_path / "nope.csv")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(DataError, match="not a text CSV"):
        load_csv(p)


def test_simulate_csv_round_trip(tmp_path):
    block = synth.simulate_run(2, seed=1)
    p = tmp_path / "r.csv"
    synth.write_csv(block, p)
    run = load_csv(p)
    assert run.n == block.n
    assert np.allclose(run.measured, block.measured, atol=1e-3)
    assert np.array_equal(run.commands[:, :4], block.commands[:, :4])


def test_bag_of_the_graph_loads(tmp_path):
    # rosbags is a pinned requirement and `simulate --bag` a documented option: neither may
    # be missing, so nothing here skips
    import subprocess
    import sys
    bag = tmp_path / "bag"
    r = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "simulate", "--cycles", "2",
                        "--bag", str(bag), "--quiet", "--out", str(tmp_path / "r.csv")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    run = load_run(bag)
    csv = load_csv(tmp_path / "r.csv")
    assert run.has_buf_valve and run.has_draw and run.n == csv.n
    assert np.allclose(run.measured, csv.measured, atol=1e-3)
    assert np.array_equal(run.commands[:, :4], csv.commands[:, :4])
