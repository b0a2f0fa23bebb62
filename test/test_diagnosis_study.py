"""The withheld-effect study, CI-sized: the tool finds effects it is not told about, says
`none` for null data, names nothing confidently for an effect outside its library, and shows
the seed's two gaps (ch. 6.5) with the right attribution."""
import pytest

from hiflpc_ros.diagnosis import harness


@pytest.fixture(scope="module")
def records():
    return {r["effect"]: r for r in harness.study(harness.small_plan(), workers=2, progress=False)}


def test_in_library_effects_found_and_closed(records):
    for eid in ("reservoir_leak", "sensor_lag", "residual_piston_motion", "sensor_dead_volume"):
        r = records[eid]
        assert r["correct"], (eid, r["verdict"], r["verdict_sensor"], r["top"])
        assert r["shrink"] >= 0.7, (eid, r["shrink"])
        assert r["where_tolerant"], (eid, r["where"], r["where_true"])


def test_null_run_says_none(records):
    r = records["none"]
    assert r["verdict"] == "none" and r["where"] == [None, None]


def test_out_of_library_never_confidently_wrong(records):
    r = records["intake_restriction"]
    assert not (r["confident"] and r["verdict"] not in ("none", "unexplained")), r["top"]
    assert r["where_tolerant"], (r["where"], r["where_true"])


def test_seed_case_residual_piston_motion(records):
    """ch. 6.5: the injection-phase combustion pressure departs from the model."""
    r = records["residual_piston_motion"]
    z = {(s, p): z for s, p, z in r["significant_cells"]}
    assert z.get(("combustion", "injection"), 0.0) > 5.0, r["significant_cells"]
    assert r["verdict"] == "residual_piston_motion" and r["confident"]


def test_seed_case_sensor_recess(records):
    """ch. 6.5: a large late-stroke spike in the compression chamber pressure."""
    r = records["sensor_dead_volume"]
    assert r["where"] == ["compression", "pumping"]
    assert r["verdict"] == "sensor_dead_volume" and r["verdict_sensor"] == "compression"
    assert r["confident"]
