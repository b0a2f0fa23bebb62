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


def test_found_by_fuzzing_a_huge_time_is_refused_not_a_crash():
    """A finite time too large for a sample index (1.8e304 s) raised OverflowError from every
    decoder (a `commands` message like it would have stopped the plant): now MessageError."""
    import numpy as np
    from hiflpc_ros.core.protocol import MessageError
    from hiflpc_ros.io import codec
    B = codec.rosbags_backend()
    msg = codec._matrix_msg(B, "row", np.zeros((0, 4)), codec.COMMAND_FIELDS_LABEL,
                            offset_data=(1.8e304, 1.8e304, 1.8e304, 1.0, 1.0))
    with pytest.raises(MessageError, match="out of range"):
        codec.decode_commands(msg)
    with pytest.raises(MessageError):
        codec.t_to_k(1.797e308)
