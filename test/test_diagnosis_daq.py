"""Any DAQ's format: a map's units, gauge readings, renamed columns and time in ms give the
same run as the Pa CSV; other rates are resampled without aliasing; missing command channels
are inferred from the pressures (an ignition delay is reported, not absorbed); a run picked up
mid-operation starts at its first cycle; bags through a map (renamed batch topics, one
FluidPressure per sample); unreadable input names file, line or topic, exits 2, writes nothing."""
import subprocess
import sys

import numpy as np
import pytest
import yaml

from hiflpc_ros.core.channels import C, SENSOR_INDEX, SENSOR_NAMES
from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import daq, engine, harness, synth
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis.data import AT_REST, MID_OPERATION, DataError, RunData

CFG = load_config()


@pytest.fixture(scope="module")
def clean():
    """6 noise-free cycles with a 2 ms ignition delay (the timing inference must not absorb it)."""
    e = fx.get_effect("ignition_delay")
    return synth.simulate_run(6, [fx.ActiveEffect(e, {"delay_s": 2e-3})], CFG, seed=3, noise={})


def _through(block, tmp_path, **kw):
    m = synth.write_daq_csv(block, tmp_path / "daq.csv", p_atm_pa=CFG["gas.p_atm_pa"], **kw)
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(m))
    return daq.load_run(tmp_path / "daq.csv", tmp_path / "map.yaml", CFG), m


def test_units_gauge_renamed_columns_and_ms_give_the_pa_run(clean, tmp_path):
    run, m = _through(clean, tmp_path, rate_hz=10000.0, time_unit="ms", volts=True,
                      units={"combustion": "kPa", "compression": "psi", "reservoir": "bar",
                             "buffer": "MPa"}, gauge=["combustion", "compression"])
    assert m["sensors"]["compression"]["column"] == "P2 [psig]"
    assert run.n == clean.n and "band" not in run.meta
    err = np.abs(run.measured - clean.measured).max(axis=0)
    assert np.all(err <= [1e-3, 4e-3, 0.05, 0.5]), err     # the printed digits of kPa, psi, bar, MPa
    np.testing.assert_array_equal(run.commands[:, :4], clean.commands[:, :4])


def test_the_band_limits_row_spline_is_scipys_not_a_knot_spline():
    """A model trace taken at a 5, 2.5 or 1 kHz DAQ's sample times and put back on the grid:
    the factorised spline (daq._RowSpline, kept per trace length) gives scipy's CubicSpline
    through the same samples, head and tail rows extrapolated alike, 1-D and 2-D."""
    from scipy.interpolate import CubicSpline
    rng = np.random.default_rng(5)
    for n, first, k in ((30001, 0, 2), (30000, 1, 2), (20000, 3, 4), (1003, 7, 10), (29, 0, 5)):
        x = np.cumsum(rng.standard_normal((n, 3)), axis=0) * 1e3 + 2e5
        rows = np.arange(first, n, k)
        ref = CubicSpline(rows.astype(float), x[rows], axis=0)(np.arange(n, dtype=float))
        sp = daq._RowSpline(n, first, k)
        np.testing.assert_allclose(sp(x[rows]), ref, rtol=0, atol=1e-9 * np.ptp(ref))
        np.testing.assert_allclose(sp(x[rows, 1]), ref[:, 1], rtol=0, atol=1e-9 * np.ptp(ref))
    # through BandLimit at 5 kHz: the same as sampling, scipy's spline back, then the FIR
    spec = dict(daq.band_spec(5000.0), daq_t0_s=0.0)
    band = daq.BandLimit(spec, t_first_s=0.0003)     # the DAQ's samples on odd rows
    x = np.cumsum(rng.standard_normal((4001, 3)), axis=0) * 1e3
    rows = np.arange(1, 4001, 2)
    ref = band.filter(CubicSpline(rows.astype(float), x[rows], axis=0)(np.arange(4001.0)))
    np.testing.assert_allclose(band(x), ref, rtol=0, atol=1e-9 * np.ptp(ref))


def test_other_rates_are_resampled_without_aliasing(clean, tmp_path):
    for rate in (5000.0, 20000.0):
        run, _ = _through(clean, tmp_path, rate_hz=rate)
        band = daq.BandLimit(run.meta["band"])
        ref = band(clean.measured[:run.n, :3])
        err = np.sqrt(np.mean((run.measured[200:-200, :3] - ref[200:-200]) ** 2, axis=0))
        assert np.all(err < [400.0, 60.0, 2.0]), (rate, err)        # Pa; measured 130 / 2 / 0.03
        d = np.abs(run.commands[:, :4] - clean.commands[:run.n, :4]).sum(axis=0)
        if rate < 10000.0:
            # between two 5 kHz samples an edge could be either of two grid samples: the
            # configured schedule places every one of them exactly (daq.snap_to_schedule)
            assert np.all(d == 0), (rate, d)
            assert run.meta["timing"]["edges"].startswith("on the 10 kHz grid")
        else:
            assert np.all(d <= 2 * 6), (rate, d)     # every edge within one 10 kHz sample
    # a 7 kHz tone in a 20 kHz record must not fold into the 10 kHz grid's band (naive
    # decimation would alias it to 3 kHz at full amplitude)
    t = np.arange(40001) / 20000.0
    x = 5e5 + 1e4 * np.sin(2 * np.pi * 7000.0 * t)
    rec = daq.Recording("<tone>", t, 20000.0, {s: x.copy() for s in ("combustion", "compression",
                                                                     "reservoir")}, {})
    _, pres, _, _ = daq.to_grid(rec)
    y = pres["combustion"][500:-500] - 5e5
    assert np.abs(y).max() < 100.0, np.abs(y).max()


def test_cycle_starts_from_both_injectors_are_one_a_cycle(clean):
    """Both injectors recorded (they open at different times of the cycle): one start per cycle,
    at the configured offset of the one that opens first; spark and exhaust filled in from
    them land where the plant put them."""
    from hiflpc_ros.core.channels import C
    have = {c: clean.commands[:, C[c]] for c in ("fuel_inj", "air_inj")}
    starts = daq.cycle_starts_from(have, clean.n, CFG)
    inj = clean.commands[:, C["fuel_inj"]] > 0
    true = list(np.flatnonzero(inj[1:] & ~inj[:-1]) + 1)
    if inj[0]:
        true = [0] + true
    assert starts == true
    cmds = daq.commands_from(starts, clean.n, CFG, have)
    np.testing.assert_array_equal(cmds[:, :4], clean.commands[:, :4])


def test_missing_commands_are_inferred_and_an_ignition_delay_reported(clean, tmp_path):
    noisy = synth.simulate_run(6, [fx.ActiveEffect(fx.get_effect("ignition_delay"),
                                                   {"delay_s": 2e-3})], CFG, seed=3)
    run, _ = _through(noisy, tmp_path, rate_hz=5000.0, commands=False)
    tm = run.meta["timing"]
    assert tm["timing"] == "inferred" and tm["phase_from"] != "combustion: spark rise"
    d = np.abs(run.commands[:, :4] - noisy.commands[:run.n, :4]).sum(axis=0)
    assert np.all(d == 0), d                # the true schedule, to the sample
    assert tm["spark_rise_offset_ms"] == pytest.approx(2.0, abs=0.15)
    assert tm["spark_rise_spread_ms"] < 0.2
    # the phase's resolution, which the diagnosis holds an ignition delay against
    assert tm["phase_resolution_ms"] == pytest.approx(0.2)
    assert engine.phase_resolution_s(run) == pytest.approx(2e-4)
    assert engine.phase_resolution_s(_through(noisy, tmp_path, rate_hz=5000.0)[0]) == 0.0


def test_a_run_picked_up_mid_operation_starts_at_its_first_cycle(clean, tmp_path):
    run, _ = _through(clean, tmp_path, rate_hz=10000.0, start_s=0.37)
    assert run.meta["trimmed"]["seconds"] == pytest.approx(0.13, abs=1e-4)
    assert run.t_s[0] == pytest.approx(0.5, abs=1e-6)
    assert run.commands[0, C["fuel_inj"]] == 1.0
    np.testing.assert_allclose(run.measured, clean.measured[5000:5000 + run.n], atol=0.02)
    run2, _ = _through(clean, tmp_path, rate_hz=10000.0, start_s=0.37, commands=False)
    assert run2.t_s[0] == pytest.approx(0.5, abs=2e-4)


@pytest.fixture(scope="module")
def nominal8():
    """8 noise-free nominal cycles from rest, no cycle-to-cycle spread."""
    return synth.as_run(synth.simulate_run(8, (), CFG, seed=1, noise={}, c2c=0.0))


def _cut(run, k):
    return RunData(run.source, run.t_s[k:], run.measured[k:], run.commands[k:],
                   run.has_buf_valve, run.has_draw)


def _rms(run, block, n, sensor):
    i = SENSOR_INDEX[sensor]
    return float(np.sqrt(np.mean((run.measured[:n, i] - block.measured[:n, i]) ** 2)))


def test_a_run_picked_up_between_the_two_injections_starts_at_the_next_cycle(nominal8):
    """The propane injector closes 12.2 ms into the cycle and the air one opens at 17.6 ms: a
    run picked up between the two sees the air injector open first, inside the cycle under
    way. The next opening of the propane injector, the one the configured cycle opens first,
    starts its first cycle."""
    from hiflpc_ros.core.controller import CycleTiming
    tm = CycleTiming.from_config(CFG)
    assert tm.lead_injector == "fuel_inj" and tm.fuel_off < 150 < tm.air_on
    per = tm.period
    cut = daq.start_at_first_cycle(_cut(nominal8, 2 * per + 150), CFG)
    assert cut.meta["trimmed"]["samples"] == per - 150
    assert cut.meta["trimmed"]["why"] == MID_OPERATION       # the air injection and the spark
    assert cut.commands[0, C["fuel_inj"]] == 1.0
    for keys, lead in (({"controller.fuel_dur_s": 0.0}, "air_inj"),
                       ({"controller.fuel_start_s": 0.02, "controller.air_start_s": 0.0},
                        "air_inj")):
        assert CycleTiming.from_config(CFG.with_values(keys)).lead_injector == lead


def test_a_run_picked_up_mid_operation_is_replayed_after_a_model_cycle(nominal8):
    """A running rig's chambers hold the last cycle's products and its reservoir warm air. The
    model replayed from rest at a cycle start misses that cycle by 21 kPa RMS in the combustion
    chamber (2 noise widths; measured on this run cut at its third cycle); after one model
    cycle of the first cycle's commands, the tanks then set back to their recorded pressures,
    by 2 kPa, and the next cycle by 0.1 kPa against 2.6 kPa. replay_for takes that start, and
    the diagnosis then compares the first recorded cycle too (no recorded warm-up)."""
    from hiflpc_ros.diagnosis.replay import Replay, replay_for
    per = 2500
    cut = daq.start_at_first_cycle(_cut(nominal8, 2 * per - 300), CFG)
    assert cut.meta["trimmed"]["samples"] == 300 and cut.n == 6 * per
    rest, pre = Replay(cut, CFG).simulate(), Replay(cut, CFG, preroll=True).simulate()
    assert pre.k0 == 0 and pre.n == cut.n
    for s, most in (("combustion", 4e3), ("compression", 3e3)):
        assert _rms(cut, pre, per, s) < most < 0.3 * _rms(cut, rest, per, s), s
    nxt = slice(per, 2 * per)
    i = SENSOR_INDEX["combustion"]
    assert np.sqrt(np.mean((cut.measured[nxt, i] - pre.measured[nxt, i]) ** 2)) < 500.0
    rp, _ = replay_for(cut, CFG)           # the commands ran before the cut: pre-rolled
    assert rp.preroll and rp.start_misfit is None and "pre-roll" in rp.describe()["start"]
    ctx = engine.prepare(cut, CFG)
    assert ctx.replay.preroll and ctx.gm.folds[0][0][0] == 0       # the first cycle is compared
    # the same samples, nothing commanded before the cut (as inferred commands have it): the
    # first cycle decides, and the pre-roll's misses by less than a tenth of the rest start's
    cmds = nominal8.commands[2 * per - 300:].copy()
    cmds[:300] = 0.0
    blind = daq.start_at_first_cycle(RunData(cut.source, nominal8.t_s[2 * per - 300:],
                                             nominal8.measured[2 * per - 300:], cmds,
                                             cut.has_buf_valve, cut.has_draw), CFG)
    assert blind.meta["trimmed"]["why"] != cut.meta["trimmed"]["why"]
    rp, _ = replay_for(blind, CFG)
    assert rp.preroll and rp.start_misfit["pre_roll"] < 0.1 * rp.start_misfit["from_rest"]


def test_a_run_from_rest_with_quiet_samples_first_keeps_its_warm_up(nominal8):
    """Quiet samples before the first injector opening look the same in the commands as a run
    picked up mid-operation (with inferred commands they are the same): the first cycle
    decides, and a rig that was at rest is replayed from rest, its first cycle the warm-up."""
    from hiflpc_ros.diagnosis.replay import replay_for
    q = 400
    cut = daq.start_at_first_cycle(_quiet_first(nominal8, q), CFG)
    assert cut.meta["trimmed"]["samples"] == q
    rp, _ = replay_for(cut, CFG)
    assert not rp.preroll and rp.start_misfit["from_rest"] < 0.01 * rp.start_misfit["pre_roll"]
    ctx = engine.prepare(cut, CFG)
    assert ctx.gm.folds[0][0][0] == 1                                  # cycle 0: the warm-up
    # an untrimmed run is not asked: it starts from rest, as before
    assert replay_for(nominal8, CFG)[0].start_misfit is None


def _quiet_first(run, q):
    """`run` after q samples of its first reading, nothing commanded."""
    return RunData(run.source, np.arange(q + run.n) * 1e-4,
                   np.vstack([np.repeat(run.measured[:1], q, axis=0), run.measured]),
                   np.vstack([np.zeros((q, run.commands.shape[1])), run.commands]),
                   run.has_buf_valve, run.has_draw)


def test_a_run_quiet_for_longer_than_a_cycle_first_is_replayed_from_rest():
    """A pump valve discharge coefficient of 0.081: from rest, its first cycle differs from its
    second by more than a running cycle's state does, and the choice by the first cycle's
    misfit pre-rolls it after 40 ms of quiet samples (1 of 70 runs from rest of a harness
    plan). Quiet for 1.5 cycles, longer than a rig firing at the configured rate is ever
    quiet, the rig was at rest: it is replayed from rest without asking."""
    from hiflpc_ros.diagnosis.replay import replay_for
    eff = fx.get_effect("pump_valve_discharge")
    effs = [fx.ActiveEffect(eff, eff.check({"cd": 0.081}, CFG, None), None)]
    run = synth.as_run(synth.simulate_run(5, effs, CFG, seed=1, noise={}, c2c=0.0))
    short = daq.start_at_first_cycle(_quiet_first(run, 400), CFG)
    rp, _ = replay_for(short, CFG)
    assert rp.preroll and rp.start_misfit["pre_roll"] < 0.5 * rp.start_misfit["from_rest"]
    per = int(round(CFG["controller.freq_hz"] ** -1 / 1e-4))
    assert daq.start_at_first_cycle(_quiet_first(run, int(1.2 * per)), CFG).meta["trimmed"][
        "why"] == short.meta["trimmed"]["why"]
    idle = daq.start_at_first_cycle(_quiet_first(run, int(1.5 * per)), CFG)
    assert idle.meta["trimmed"]["why"] == AT_REST
    rp, _ = replay_for(idle, CFG)
    assert not rp.preroll and rp.start_misfit is None
    assert engine.prepare(idle, CFG).gm.folds[0][0][0] == 1            # cycle 0: the warm-up


def test_set_tanks_keeps_the_reservoir_temperature_and_refuses_nonsense():
    from hiflpc_ros.core.channels import S
    from hiflpc_ros.core.model import Simulator, buffer_mass
    sim = Simulator(CFG)
    sim.advance(2500)
    y = sim.y
    t_before = y[S["p_res_pa"]] / y[S["m_res_kg"]]
    sim.set_tanks(5.0e5, 2.2e5)
    assert y[S["p_res_pa"]] == 5.0e5 and y[S["p_res_pa"]] / y[S["m_res_kg"]] == pytest.approx(t_before)
    assert y[S["m_buf_kg"]] == pytest.approx(buffer_mass(CFG, 2.2e5))
    assert buffer_mass(CFG, CFG["initial.p_buf_pa"]) == pytest.approx(
        Simulator(CFG).y[S["m_buf_kg"]])
    for bad in ((0.0, 2e5), (5e5, float("nan")), (-1.0, 2e5)):
        with pytest.raises(ValueError, match="tank pressures"):
            sim.set_tanks(*bad)


def test_a_run_that_starts_its_cycle_at_sample_0_is_kept_whatever_its_first_reading(clean):
    """Sample 0 starts a cycle when the injectors on there close as the schedule has them close,
    however noisy the first combustion reading (it was a 20 kPa test on that one sample: crossed
    by noise in ~2 % of null runs, which were then cut at the air injector's opening, 76 samples
    off the controller's period grid, and the replayed buffer valve alarmed); a run that starts
    inside an injection starts at the first cycle after its first spark, not at the next
    injector of the cycle it started in."""
    run = synth.as_run(clean)
    hot = run.measured.copy()
    hot[0, SENSOR_INDEX["combustion"]] = CFG["gas.p_atm_pa"] + 3e4       # a noisy first reading
    noisy = RunData(run.source, run.t_s, hot, run.commands, run.has_buf_valve, run.has_draw)
    assert daq.start_at_first_cycle(noisy, CFG).n == run.n
    inside = RunData(run.source, run.t_s[60:], run.measured[60:], run.commands[60:],
                     run.has_buf_valve, run.has_draw)                     # 6 ms into the propane
    cut = daq.start_at_first_cycle(inside, CFG)
    assert cut.t_s[0] == pytest.approx(0.25, abs=1e-9)                    # the next cycle
    assert cut.meta["trimmed"]["why"] == "the run starts mid-operation"


@pytest.mark.parametrize("edit, pattern", [
    ({"sensors": {"combustion": {"column": "P1", "unit": "torr"}}}, r"map\.yaml: sensors\.combustion\.unit: 'torr'"),
    ({"time": {"column": "T", "unit": "min"}}, r"map\.yaml: time\.unit"),
    ({"sensors": {"combustion": {"column": "P1"}}}, r"map\.yaml: sensors: missing compression, reservoir"),
    ({"sensors": {"combustion": {"column": "P1", "gain": 2}}}, r"map\.yaml: sensors\.combustion\.gain: unknown key"),
    ({"commands": {"spark": {"column": "DO0", "threshold": "high"}}}, r"commands\.spark\.threshold: 'high' is not a number"),
    ({"time": {"sample_rate_hz": 500000}}, r"time\.sample_rate_hz: 500000 Hz is outside"),
])
def test_map_errors_name_the_file_and_key(tmp_path, edit, pattern):
    base = {"sensors": {s: {"column": f"P{i}"} for i, s in enumerate(("combustion", "compression", "reservoir"))}}
    base.update(edit)
    p = tmp_path / "map.yaml"
    p.write_text(yaml.safe_dump(base))
    with pytest.raises(daq.MapError, match=pattern):
        daq.load_map(p)


def test_csv_errors_name_the_line_and_column(clean, tmp_path):
    m = synth.write_daq_csv(clean, tmp_path / "d.csv", rate_hz=5000.0)
    lines = (tmp_path / "d.csv").read_text().splitlines()
    mp = tmp_path / "m.yaml"
    mp.write_text(yaml.safe_dump(m))
    bad = lines[:10] + [lines[10].replace(lines[10].split(",")[2], "x1", 1)] + lines[11:20]
    (tmp_path / "b.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataError, match=r"b\.csv: line 11: column 'P2 \[kPa\]': 'x1' is not a number"):
        daq.load_run(tmp_path / "b.csv", mp, CFG)
    gap = lines[:50] + lines[52:200]
    (tmp_path / "g.csv").write_text("\n".join(gap) + "\n")
    with pytest.raises(DataError, match=r"g\.csv: line 51: Time \[ms\] = .* evenly spaced \(0\.2 ms apart"):
        daq.load_run(tmp_path / "g.csv", mp, CFG)
    m2 = dict(m, sensors=dict(m["sensors"], reservoir={"column": "P9 [kPa]", "unit": "kPa"}))
    mp.write_text(yaml.safe_dump(m2))
    with pytest.raises(DataError, match=r"d\.csv: line 1: no column 'P9 \[kPa\]' \(the map's sensor reservoir\)"):
        daq.load_run(tmp_path / "d.csv", mp, CFG)


def test_bags_through_a_map(clean, tmp_path):
    pytest.importorskip("rosbags")
    from hiflpc_ros.io import codec
    from hiflpc_ros.io.bag import BagWriter
    B = codec.rosbags_backend()
    n = 5000
    t, meas, true, cmds = clean.t_s[:n], clean.measured[:n], clean.true[:n], clean.commands[:n]
    def state(bag, topic):
        c = bag.add_topic(topic, codec.FLOAT64_MULTI_ARRAY)
        for a in range(0, n, 100):
            sl = slice(a, a + 100)
            rows = codec.state_rows(t[sl], true[sl], cmds[sl], meas[sl],
                                    np.zeros(len(codec.FLOW_CHANNELS)))
            bag.write(c, a * 100000, codec.encode_state(B, rows))
    with BagWriter(tmp_path / "rig") as bag:      # a rig's driver: one message per sample
        conns = {s: bag.add_topic(f"/rig/{s}_p", codec.FLUID_PRESSURE) for s in SENSOR_NAMES}
        for k in range(n):
            for i, s in enumerate(SENSOR_NAMES):
                msg = codec.encode_fluid_pressure(B, "combustion", k, meas[k, i] - 101353.0, 0.0)
                bag.write(conns[s], k * 100000, msg)
        state(bag, "/rig/commands_state")
    m = {"sensors": {s: {"topic": f"/rig/{s}_p", "gauge": True} for s in SENSOR_NAMES},
         "ambient_pa": 101353.0, "topics": {"state": "/rig/commands_state"}}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(m))
    run = daq.load_run(tmp_path / "rig", tmp_path / "m.yaml", CFG)
    assert run.meta["format"].startswith("rosbag2 (FluidPressure")
    np.testing.assert_allclose(run.measured, meas, atol=1e-6)
    np.testing.assert_array_equal(run.commands[:, :4], cmds[:, :4])
    with BagWriter(tmp_path / "renamed") as bag:  # our batches under other names
        cp = bag.add_topic("/hiflpc2/p_batch", codec.FLOAT64_MULTI_ARRAY)
        for a in range(0, n, 100):
            sl = slice(a, a + 100)
            bag.write(cp, a * 100000, codec.encode_pressures(B, t[sl], meas[sl]))
        state(bag, "/hiflpc2/s_batch")
    m = {"topics": {"pressures": "/hiflpc2/p_batch", "state": "/hiflpc2/s_batch"}}
    (tmp_path / "m2.yaml").write_text(yaml.safe_dump(m))
    run = daq.load_run(tmp_path / "renamed", tmp_path / "m2.yaml", CFG)
    np.testing.assert_array_equal(run.measured, meas)
    np.testing.assert_array_equal(run.commands[:, :4], cmds[:, :4])
    m = {"topics": {"pressures": "/nope", "state": "/hiflpc2/s_batch"}}
    (tmp_path / "m3.yaml").write_text(yaml.safe_dump(m))
    with pytest.raises(DataError, match=r"renamed: no topic /nope \(pressure batches"):
        daq.load_run(tmp_path / "renamed", tmp_path / "m3.yaml", CFG)


def test_cli_refuses_bad_input_with_exit_2_and_writes_nothing(clean, tmp_path):
    synth.write_daq_csv(clean, tmp_path / "d.csv", rate_hz=5000.0)
    (tmp_path / "m.yaml").write_text("sensors: [1, 2\n")
    out = tmp_path / "o.json"
    r = subprocess.run([sys.executable, "-m", "hiflpc_ros.cli", "diagnose", str(tmp_path / "d.csv"),
                        "--map", str(tmp_path / "m.yaml"), "--json", str(out), "--emit-config",
                        str(tmp_path / "o.yaml"), "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2, r.stderr
    assert "m.yaml: not valid YAML" in r.stderr
    assert not out.exists() and not (tmp_path / "o.yaml").exists()


def test_within_a_sample_the_sparks_rise_settles_the_inferred_phase(tmp_path, monkeypatch):
    """A null run at 5 kHz picked up mid-operation without command channels (null_rate --form 5
    --seed 25, run 30): the features the commands fix put the starts one sample early, the
    spark's rise then 0.10 ms late (spread 0.02 ms), and the combustion cell alarmed (z 5.3); the
    spark's rise puts them on the controller's to the sample. 10 of 200 such null runs alarmed
    before, 2 after."""
    from hiflpc_ros.diagnosis import phases
    block = synth.simulate_run(16, [], CFG, seed=2500030)
    form = dict(harness.DAQ_FORMS[5])
    assert not form["commands"] and form["rate_hz"] == 5000.0 and form["start_s"] > 0

    def err():
        run = harness.load_form(block, form, str(tmp_path), CFG)
        true = np.array(phases.cycle_starts(block.commands)) - round(run.t_s[0] / 1e-4)
        got = np.array(phases.cycle_starts(run.commands))
        return {int(g - true[np.argmin(np.abs(true - g))]) for g in got}, run.meta["timing"]
    e, tm = err()
    assert e == {0} and "by the spark's rise" in tm["phase_from"]
    assert abs(tm["spark_rise_offset_ms"]) < 0.02
    monkeypatch.setattr(daq, "SPARK_SETTLES", False)
    assert err()[0] == {-1}


@pytest.mark.parametrize("delay_ms", [3.0, 5.0])
def test_a_long_ignition_delay_does_not_move_the_inferred_timing(tmp_path, monkeypatch, delay_ms):
    """An ignition delay of 2.5 ms or more (the effect's bounds reach 5 ms) through a DAQ without
    command channels: the exhaust blow-down, reshaped by the late combustion, fitted best on a
    phase 6.9 ms late (seed 6151 run 100: `unexplained`). The combustion's injection rise and
    the reservoir's air injection dip agree on the true one, and overrule it."""
    from hiflpc_ros.diagnosis import phases
    e = fx.get_effect("ignition_delay")
    block = synth.simulate_run(6, [fx.ActiveEffect(e, {"delay_s": delay_ms * 1e-3})], CFG, seed=5)

    def err():
        run, _ = _through(block, tmp_path, rate_hz=5000.0, commands=False)
        true = np.array(phases.cycle_starts(block.commands)) - round(run.t_s[0] / 1e-4)
        got = np.array(phases.cycle_starts(run.commands))
        return {int(g - true[np.argmin(np.abs(true - g))]) for g in got}, run.meta["timing"]
    e_on, tm = err()
    assert max(abs(x) for x in e_on) <= 1, e_on      # within the phase's resolution
    assert tm["spark_rise_offset_ms"] == pytest.approx(delay_ms, abs=0.3)
    monkeypatch.setattr(daq, "GROSS_SAMPLES", float("inf"))
    monkeypatch.setattr(daq, "PHASE_ROUNDS", 2)
    assert min(abs(x) for x in err()[0]) > 30          # the rule off: the starts a delay late


def test_without_a_buffer_sensor_the_models_buffer_starts_from_the_replays_reservoir(clean, monkeypatch):
    """The model's own buffer (no buffer sensor) runs from the reservoir pressure the replay
    starts from: a configured (calibrated) reservoir sensor's reading undone, as Replay does,
    not the raw reading (the two were written twice and had drifted apart)."""
    from hiflpc_ros.core import model
    from hiflpc_ros.diagnosis.replay import Replay
    cfg = CFG.with_values({"sensors.reservoir_gain": 1.05, "sensors.reservoir_offset_pa": 2000.0})
    run = synth.as_run(clean)
    seen = []
    real = model.Simulator

    class Spy(real):
        def __init__(self, *a, **kw):
            seen.append(kw.get("p_res0"))
            super().__init__(*a, **kw)
    monkeypatch.setattr(model, "Simulator", Spy)
    daq._model_buffer(run, cfg)
    level = float(np.mean(run.measured[:5, SENSOR_INDEX["reservoir"]]))
    assert seen[0] == pytest.approx(Replay(run, cfg).p_res0)
    # by hand: the reading undone through the configured gain and offset (within the noise-free
    # reservoir's drift over its first quiet samples)
    assert seen[0] == pytest.approx((level - 2000.0) / 1.05, rel=2e-3)
    assert abs(seen[0] - level) > 0.04 * level


def test_the_studys_form_without_a_buffer_sensor_logs_none_and_reads_back(clean, tmp_path):
    """The harness's DAQ form without a buffer sensor: no P4 column in the file nor in the map,
    and the run reads back with the model's own buffer standing in."""
    form = next(f for f in harness.DAQ_FORMS if "no buffer sensor" in f["name"])
    path, mpath = harness.write_form(clean, form, str(tmp_path), CFG)
    header = open(path, encoding="utf-8").readline().strip().split(",")
    assert [h for h in header if h.startswith("P")] == ["P1 [kPa]", "P2 [kPa]", "P3 [kPa]"]
    assert "buffer" not in yaml.safe_load(open(mpath, encoding="utf-8"))["sensors"]
    run = daq.load_run(path, mpath, CFG)
    assert "no buffer sensor" in run.meta["buffer"]
    assert run.meta["data_rate_hz"] == pytest.approx(5000.0)


def test_a_map_without_a_buffer_sensor_reads_and_the_models_buffer_follows_the_rig(clean, tmp_path):
    """A DAQ that logs no buffer pressure (the map's buffer is optional): the run is read, and
    the model's own buffer stands in, close to the buffer the rig had (here the run's own,
    withheld from the file)."""
    m = synth.write_daq_csv(clean, tmp_path / "daq.csv", p_atm_pa=CFG["gas.p_atm_pa"],
                            rate_hz=10000.0, commands=True)
    del m["sensors"]["buffer"]
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(m))
    run = daq.load_run(tmp_path / "daq.csv", tmp_path / "map.yaml", CFG)
    assert "no buffer sensor" in run.meta["buffer"]
    b = SENSOR_INDEX["buffer"]
    got, true = run.measured[:, b], clean.measured[:run.n, b]
    assert np.sqrt(np.mean((got - true) ** 2)) < 0.01 * np.ptp(true) + 1.0
