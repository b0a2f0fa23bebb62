"""The withheld-effect study, CI-sized: the tool finds effects it is not told about, says
`none` for null data, names nothing confidently for an effect outside its library, shows the
seed's two gaps (ch. 6.5) with the right attribution, names both of the seed's pair together,
and gives a run written through a DAQ's format (5 kHz, psi gauge, no command channels, picked
up mid-operation) the verdict of its 10 kHz Pa CSV, and of that CSV cut where it starts."""
import pytest

from hiflpc_ros.diagnosis import harness


@pytest.fixture(scope="module")
def records():
    recs = harness.study(harness.small_plan(), workers=2, progress=False)
    return {r["id"]: r for r in recs}


def _by(records, effect, form=False):
    return next(r for r in records.values() if r["effect"] == effect and bool(r["form"]) == form)


def test_in_library_effects_found_and_closed(records):
    for eid in ("reservoir_leak", "sensor_lag", "residual_piston_motion", "sensor_dead_volume"):
        r = _by(records, eid)
        assert r["correct"], (eid, r["verdict"], r["verdict_sensor"], r["top"])
        assert r["verdict_set"] == [harness.truth_label(r)], r["verdict_set"]
        assert r["shrink"] >= 0.7, (eid, r["shrink"])
        assert r["where_tolerant"], (eid, r["where"], r["where_true"])


def test_null_run_says_none(records):
    r = _by(records, "none")
    assert r["verdict"] == "none" and r["where"] == [None, None]


def test_out_of_library_never_confidently_wrong(records):
    r = _by(records, "intake_restriction")
    assert not (r["confident"] and r["verdict"] not in ("none", "unexplained")), r["top"]
    assert not any(r["members_confident"]), r["verdict_set"]
    assert r["where_tolerant"], (r["where"], r["where_true"])


def test_seed_case_residual_piston_motion(records):
    """ch. 6.5: the injection-phase combustion pressure departs from the model."""
    r = _by(records, "residual_piston_motion")
    z = {(s, p): z for s, p, z in r["significant_cells"]}
    assert z.get(("combustion", "injection"), 0.0) > 5.0, r["significant_cells"]
    assert r["verdict"] == "residual_piston_motion" and r["confident"]


def test_seed_case_sensor_recess(records):
    """ch. 6.5: a large late-stroke spike in the compression chamber pressure."""
    r = _by(records, "sensor_dead_volume")
    assert r["where"] == ["compression", "pumping"]
    assert r["verdict"] == "sensor_dead_volume" and r["verdict_sensor"] == "compression"
    assert r["confident"]


def test_the_seeds_pair_is_named_together(records):
    r = next(x for x in records.values() if x.get("pair_type") == "seed pair")
    assert sorted(r["verdict_set"]) == ["residual_piston_motion", "sensor_dead_volume:compression"]
    assert r["shrink"] >= 0.8, r["shrink"]            # 0.92 here; oracle 0.89
    assert not harness.confident_wrong_member(r)


def test_a_daq_format_gives_the_verdict_of_the_10_khz_csv(records):
    r = _by(records, "sensor_lag", form=True)
    base = records[r["base"]]
    assert harness.verdict_key(r) == harness.verdict_key(base) == ("sensor_lag:combustion",)
    tm = r["timing"]
    assert tm["timing"] == "inferred" and abs(tm["spark_rise_offset_ms"]) < 1.5
    assert r["shrink"] >= 0.7, r["shrink"]


def test_the_convergence_check_reports_what_moved(records):
    """tools.fit_convergence's comparison of a run at two fit efforts: nothing moves between a
    record and itself; a moved parameter is reported in units of its uncertainty, a changed
    set or confidence as such."""
    from hiflpc_ros.tools.fit_convergence import compare
    r = _by(records, "sensor_dead_volume")
    assert r["verdict_params"] and r["verdict_params"][0]["uncertainty"]
    same = compare(r, r)
    assert same["same_set"] and same["same_confidence"]
    assert same["shrink_move"] == same["share_move"] == same["param_move_sigma"] == 0.0
    moved = {**r, "verdict_params": [dict(p) for p in r["verdict_params"]],
             "members_confident": [not c for c in r["members_confident"]]}
    k, sig = next((k, s) for k, s in r["verdict_params"][0]["uncertainty"].items() if s)
    moved["verdict_params"][0]["params"] = {**r["verdict_params"][0]["params"],
                                            k: r["verdict_params"][0]["params"][k] + 0.5 * sig}
    d = compare(r, moved)
    assert d["same_set"] and not d["same_confidence"]
    assert d["param_move_sigma"] == pytest.approx(0.5)
    assert not compare(r, {**r, "verdict_set": ["other"]})["same_set"]


def test_the_daq_agreement_is_counted_by_kind(records):
    """The summary's DAQ agreement by kind of run counts each form against its own base: the
    small study's DAQ run agrees; the same run with its base's set changed does not, and only
    its kind's count moves."""
    recs = list(records.values())
    s = harness.summarise(recs)
    r = _by(records, "sensor_lag", form=True)
    assert s["daq_runs_by_kind"][r["kind"]] >= 1
    assert s["daq_same_verdict_by_kind"][r["kind"]] == 1.0
    changed = [dict(x, verdict_set=["other"]) if x["id"] == r["base"] else x for x in recs]
    t = harness.summarise(changed)
    n = t["daq_runs_by_kind"][r["kind"]]
    assert t["daq_same_verdict_by_kind"][r["kind"]] == pytest.approx((n - 1) / n)
    assert all(t["daq_same_verdict_by_kind"][k] == s["daq_same_verdict_by_kind"][k]
               for k in t["daq_runs_by_kind"] if k != r["kind"])
    assert r["kind"] == "library"
    assert f"by kind: one effect {n}/{n}" in "\n".join(harness.targets_table(s))
    assert f"by kind: one effect {n - 1}/{n}" in "\n".join(harness.targets_table(t))


def test_a_mid_operation_form_is_also_held_against_the_csv_of_its_own_cycles(records):
    """A form that starts mid-operation has a same-cycles control: the 10 kHz Pa CSV with its
    commands, cut where the form starts. It holds the form's cycles (fewer than the whole CSV),
    the summary holds the form against it (what the reader and the form's rate, units and
    channels do) and it against the whole CSV (the cycles left out), and it counts in no other
    figure."""
    r = _by(records, "sensor_lag", form=True)
    ctl = next(x for x in records.values() if x.get("control_for") == r["id"])
    base = records[r["base"]]
    assert ctl["base"] == r["base"] and ctl["kind"] == r["kind"] == base["kind"]
    assert ctl["cycles_used"] == r["cycles_used"]
    assert len(r["cycles_used"]) < len(base["cycles_used"])
    assert harness.verdict_key(ctl) == harness.verdict_key(r)
    recs = list(records.values())
    s = harness.summarise(recs)
    assert s["daq_controls"] == 1 and s["daq_runs"] == 1
    assert s["daq_same_verdict_same_cycles"] == s["daq_control_same_as_csv"] == 1.0
    # the control is held against the form, the CSV against both
    odd = [dict(x, verdict_set=["other"]) if x["id"] == ctl["id"] else x for x in recs]
    t = harness.summarise(odd)
    assert t["daq_same_verdict_same_cycles"] == t["daq_control_same_as_csv"] == 0.0
    assert t["daq_same_verdict"] == 1.0
    odd_base = [dict(x, verdict_set=["other"]) if x["id"] == r["base"] else x for x in recs]
    u = harness.summarise(odd_base)
    assert u["daq_same_verdict"] == u["daq_control_same_as_csv"] == 0.0
    assert u["daq_same_verdict_same_cycles"] == 1.0
    # no other figure counts it
    without = harness.summarise([x for x in recs if x["id"] != ctl["id"]])
    new = {"daq_same_verdict_same_cycles", "daq_controls", "daq_control_same_as_csv"}
    assert {k: v for k, v in s.items() if k not in new} == \
        {k: v for k, v in without.items() if k not in new}
    md = harness.markdown(recs, s, "test", 60.0)
    assert "1 of them same-cycles controls" in md and "control: 10 kHz Pa" in md
