"""Property-based tests (Hypothesis, CI-sized: 200 derandomized examples per target) of the
message decoders, the CSV reader, the config loader and the bag reader: nothing but the
documented error (hiflpc_ros.tools.bench_fuzz holds the targets; `make bench` runs 10,000+)."""
import pytest

from hiflpc_ros.tools import bench_fuzz

N = 200


@pytest.mark.parametrize("name", sorted(bench_fuzz.TARGETS))
def test_fuzz(name, tmp_path):
    c = bench_fuzz.TARGETS[name](N, derandomize=True) if name == "decoders" else \
        bench_fuzz.TARGETS[name](N, derandomize=True, workdir=tmp_path)
    assert c.cases >= N
    assert 0 < c.refused          # the inputs do reach the refusals, not only valid data
