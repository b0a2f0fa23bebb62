"""The lockstep logic behind the nodes (hiflpc_ros.lockstep), without ROS.

The reference is always core.runner.run_open_loop on the same config (the calibration is
being tuned: no numbers from it are hard-coded here).
"""
import math

import numpy as np
import pytest

from hiflpc_ros.core.config import ConfigError, load_config
from hiflpc_ros.core.controller import BufferRegulator, CycleTiming
from hiflpc_ros.core.model import SampleBlock
from hiflpc_ros.core.runner import run_open_loop
from hiflpc_ros.lockstep import (ClosedLoopSettings, ControllerLogic, PlantLogic, PlantOutputs,
                                 run_lockstep)
from hiflpc_ros.core.protocol import CommandBatch, MessageError, Request


def reference(cfg, cycles):
    blocks = []
    res = run_open_loop(cfg, cycles, on_block=lambda b, _e: blocks.append(b))
    return SampleBlock.concat(blocks), res.cycles


@pytest.fixture(scope="module")
def cfg_toggle():
    # buffer tank starts just above the regulator's on-threshold: the valve toggles early
    cfg = load_config()
    return cfg.with_values({"initial.p_buf_pa": cfg["controller.buf_on_pa"] + 2000.0})


@pytest.mark.parametrize("lookahead", [0, 1, 9, 40])
def test_lockstep_gives_the_core_run(cfg_toggle, lookahead):
    cycles = 6
    ref, ref_cycles = reference(cfg_toggle, cycles)
    assert np.abs(np.diff(ref.commands[:, 4])).sum() >= 1, "the regulator should act"
    res = run_lockstep(cfg_toggle, ref.n, lookahead=lookahead, keep_blocks=True)
    got = SampleBlock.concat(res.blocks)
    assert got.n == ref.n
    np.testing.assert_array_equal(got.true, ref.true)
    np.testing.assert_array_equal(got.measured, ref.measured)
    np.testing.assert_array_equal(got.commands, ref.commands)
    assert res.cycles == ref_cycles
    if lookahead:
        assert res.requests < ref.n // 100  # fewer round trips than periods


def test_open_loop_plans_the_rtw_schedule():
    """Period by period, the controller sends exactly the RTW diagram's pulses of every cycle
    (CycleTiming from cycle start c * T) that fall in the period, after the buffer regulator's
    decision on the reading it was given (an independent hysteresis rule)."""
    cfg = load_config()
    T = CycleTiming.from_config(cfg)
    ctl = ControllerLogic(cfg)
    reg = BufferRegulator(cfg["controller.buf_on_pa"], cfg["controller.buf_off_pa"])
    rng = np.random.default_rng(3)
    pulses = [e for c in range(80000 // T.period + 1) for e in T.events(c * T.period)]
    switched = 0
    for p in range(0, 800):
        k0, k1 = 100 * p, 100 * (p + 1)
        p_buf = None if p == 0 else float(rng.uniform(1.9e5, 2.4e5))
        want = []
        if p_buf is not None and (v := reg.decide(p_buf)) is not None:
            want.append((k0, "buf_valve", v))
            switched += 1
        want += [e for e in pulses if k0 <= e[0] < k1]
        assert ctl.plan(k0, k1, p_buf, None) == want
    assert switched > 10 and ctl.fired == 800 * 100 // T.period


def test_batching_does_not_change_samples():
    cfg = load_config()
    n = 3 * CycleTiming.from_config(cfg).period
    outs = {}
    for bs in (37, 100, 1000, 10**5):
        batches = []
        run_lockstep(cfg, n, batch_samples=bs, lookahead=3,
                     on_step=lambda s: batches.extend(s.batches))
        assert all(b.n == bs for b in batches[:-1])
        k = np.concatenate([np.arange(b.k0, b.k_end) for b in batches])
        np.testing.assert_array_equal(k, np.arange(n))
        outs[bs] = np.concatenate([b.measured for b in batches])
    for bs in outs:
        np.testing.assert_array_equal(outs[bs], outs[100])


def test_plant_holds_commands_and_refuses_gaps():
    cfg = load_config()
    plant = PlantLogic(cfg)
    assert plant.request() == (0, plant.sim.period)
    assert not plant.can_step()
    with pytest.raises(MessageError, match="do not continue"):
        plant.accept(CommandBatch(100, 200, ()))
    assert plant.accept(CommandBatch(0, 100, ((10, "spark", 1.0),)))
    assert not plant.accept(CommandBatch(0, 100, ()))   # a repeat is ignored
    with pytest.raises(MessageError):
        plant.accept(CommandBatch(100, 200, ((150, "spark", 0.5),)))   # nothing applied
    assert plant.horizon == 100
    step = plant.step()
    assert step.block.k0 == 0 and step.block.n == 100
    assert not plant.can_step()          # never past the commands it holds
    with pytest.raises(RuntimeError):
        plant.step()


def test_lookahead_guard_failure_replans():
    cfg = load_config()
    plant, ctl = PlantLogic(cfg), ControllerLogic(cfg)
    batch, status = ctl.respond(Request(0, 100, None), lookahead=3)
    assert status == "new" and batch.k_spec == 400 and len(batch.guards) == 3
    plant.accept(batch)
    plant.step()
    # a reading outside the guard at the next boundary ends the look-ahead there
    (k, sensor, lo, hi), = [g for g in batch.guards if g[0] == 100]
    plant.last_measured[["combustion", "compression", "reservoir", "buffer"].index(sensor)] = (
        lo - 1.0 if math.isfinite(lo) else hi + 1.0)
    assert not plant.can_step() and plant.lookahead_dropped == 1
    again, status = ctl.respond(Request(100, 200, tuple(plant.last_measured)), lookahead=3)
    assert status == "guard"
    assert any(e[1] == "buf_valve" for e in again.events)  # the regulator decided


def test_fire_on_demand():
    cfg = load_config()
    T = CycleTiming.from_config(cfg).period
    ctl = ControllerLogic(cfg, autostart=False)
    end = 8 * T
    ctl.fire(2)
    res = run_lockstep(cfg, end, ctl, lookahead=5)
    assert res.fired == 2
    assert len(res.cycles) == 2
    ctl = ControllerLogic(cfg)
    plant = PlantLogic(cfg, end_k=end)
    fired_at = None
    while not plant.finished:
        if not plant.can_step():
            k0, k1 = plant.request()
            if k0 >= 2 * T and fired_at is None:
                ctl.fire(0)       # stop: the cycle under way completes
                fired_at = ctl.fired
            m = plant.last_measured
            plant.accept(ctl.respond(Request(k0, k1, None if m is None else tuple(m)))[0])
        plant.step()
    assert ctl.fired == fired_at


def _closed_loop_run(cfg, sp, gain=None, lookahead=9, draws=((0.0, 0.0), (6.0, 2e-5))):
    closed = ClosedLoopSettings(sp) if gain is None else ClosedLoopSettings(sp, gain=gain)
    ctl = ControllerLogic(cfg, mode="closed_loop", closed=closed)
    p = []
    res = run_lockstep(cfg, 120000, ctl, lookahead=lookahead, draws=draws,
                       on_step=lambda s: p.append(s.block.measured[:, 2]))
    return res, np.concatenate(p)


def test_closed_loop_holds_the_setpoint():
    cfg = load_config(overrides={"initial.p_res_pa": 4.0e5})
    sp = 4.4e5
    res, p = _closed_loop_run(cfg, sp)
    late = p[40000:] - sp                # after the climb from 400 kPa
    assert res.fired > 0
    # measured: 1.26 kPa rms over 4-12 s (the ripple of firing a cycle whenever the reservoir
    # reads below the setpoint); bound 1.5 kPa, a 20 % margin for calibration changes
    assert np.sqrt(np.mean(late ** 2)) < 1.5e3
    # the injection scaling (durations x 1 + gain * error / setpoint, up to 1.32 here) makes
    # the climb's cycles larger: the setpoint is first reached at 3.07 s, at 3.82 s with
    # injection_gain 0 (0.80 of it); bound 0.9 of the gain-0 run's time
    _, p0 = _closed_loop_run(cfg, sp, gain=0.0)
    reach, reach0 = int(np.argmax(p >= sp)), int(np.argmax(p0 >= sp))
    assert p[reach] >= sp and p0[reach0] >= sp
    assert reach < 0.9 * reach0, (reach, reach0)
    # with look-ahead the decisions are the same as without
    res0, _ = _closed_loop_run(cfg, sp, lookahead=0)
    assert res0.decisions == res.decisions and res0.cycles == res.cycles


def test_closed_loop_skips_cycles_above_setpoint():
    cfg = load_config()
    ctl = ControllerLogic(cfg, mode="closed_loop",
                          closed=ClosedLoopSettings(setpoint_pa=cfg["initial.p_res_pa"] - 5e4))
    res = run_lockstep(cfg, 20000, ctl)
    assert res.fired <= 1      # only the first period, before any reading, fires


def test_controller_config_validated():
    cfg = load_config()
    ctl = ControllerLogic(cfg)
    with pytest.raises(ConfigError, match="exhaust"):
        ctl.set_config(cfg.with_values({"controller.exhaust_dur_s": 0.99}))
    with pytest.raises(ConfigError):
        ControllerLogic(cfg, mode="sideways")
    with pytest.raises(ConfigError):
        ClosedLoopSettings(setpoint_pa=1.0).check()
    ctl.set_config(cfg.with_values({"controller.freq_hz": 3.0}))
    assert ctl.timing.period == CycleTiming.from_config(
        cfg.with_values({"controller.freq_hz": 3.0})).period


def test_plant_runtime_parameters():
    cfg = load_config()
    plant = PlantLogic(cfg)
    with pytest.raises(ConfigError, match="start-up"):
        plant.apply_config(cfg.with_values({"gas.p_atm_pa": 1.0e5}), ["gas.p_atm_pa"])
    with pytest.raises(ConfigError, match="start-up"):
        plant.apply_config(cfg.with_values({"controller.period_s": 0.02}), ["controller.period_s"])
    new = cfg.with_values({"sensors.reservoir_noise_pa": 50.0, "valves.cd": 0.4})
    plant.apply_config(new, ["sensors.reservoir_noise_pa", "valves.cd"])
    assert plant.sim.sensors.noise[2] == 50.0 and plant.cfg["valves.cd"] == 0.4


def test_draw_applied_from_the_horizon():
    cfg = load_config()
    plant = PlantLogic(cfg)
    plant.accept(CommandBatch(0, 100, ()))
    assert plant.push_draw(2e-5) == 100
    for bad in (math.nan, -1.0, 2.0):
        with pytest.raises(MessageError):
            plant.push_draw(bad)


def test_plant_outputs_flows_and_cycles_chunk_independent():
    cfg = load_config()
    ref, ref_cycles = reference(cfg, 3)
    out = PlantOutputs(cfg, batch_samples=250)
    cycles = []
    for a in range(0, ref.n, 100):
        cycles += out.feed(ref.slice(a, a + 100), np.zeros(7), a + 100, a + 100 >= ref.n).cycles
    assert cycles == ref_cycles


# --- one controller in charge (lockstep.gate) and the take-over of a running plant -----------

class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _drive(cfg, end_k, answer, clock, lookahead=9):
    """PlantLogic + CommandGate as the plant node runs them; `answer(req)` gives the answers
    that arrive for each request, in arrival order (each admitted or refused by the gate)."""
    from hiflpc_ros.lockstep.gate import CommandGate, counting_tokens
    from hiflpc_ros.lockstep.runner import plant_request
    plant = PlantLogic(cfg, end_k=end_k)
    gate = CommandGate(timeout_s=1.0, clock=clock, tokens=counting_tokens(1000))
    blocks, refused, stalls = [], [], 0
    while not plant.finished:
        if plant.can_step():
            blocks.append(plant.step().block)
            continue
        req = plant_request(plant, gate)
        taken = False
        for batch in answer(req):
            try:
                b = gate.admit(batch)
            except MessageError as exc:
                gate.refuse(exc, batch.controller)
                refused.append(exc.kind)
                continue
            if b is not None and plant.accept(b):
                gate.taken(b)
                taken = True
        if not taken:
            stalls += 1
            clock.t += 0.5             # the plant waits (request_timeout_s) and asks again
            gate.check_silence()
            assert stalls < 50, "the plant stalled"
    return SampleBlock.concat(blocks), gate, refused


def test_gate_pairs_one_controller_and_refuses_others():
    from hiflpc_ros.lockstep.gate import CommandGate, counting_tokens
    clock = FakeClock()
    g = CommandGate(timeout_s=1.0, clock=clock, tokens=counting_tokens(50))
    t = g.issue(0, 100)
    a = CommandBatch(0, 100, (), token=t, controller=0xA)
    assert g.admit(a) is a
    assert g.taken(a) == "controller 00000000000a is in charge" and g.paired == 0xA
    t2 = g.issue(100, 200)
    assert t2 != t and g.issue(100, 200) == t2          # a repeated request keeps its token
    with pytest.raises(MessageError) as e:               # a second controller, right token
        g.admit(CommandBatch(100, 200, (), token=t2, controller=0xB))
    assert e.value.kind == "second_controller" and "00000000000a is in charge" in str(e.value)
    assert g.admit(a) is None                            # a copy of an answer taken: a repeat
    for bad in (CommandBatch(100, 200, (), token=t2 + 1, controller=0xA),   # wrong token
                CommandBatch(100, 10**6, (), token=t2, controller=0xA)):    # not the span asked
        with pytest.raises(MessageError) as e:
            g.admit(bad)
        assert e.value.kind == "stale"
    assert g.check_silence() is None
    clock.t += 1.01                                      # A leaves the request unanswered
    assert "has not answered for 1 s" in g.check_silence() and g.paired is None
    b = CommandBatch(100, 200, (), token=t2, controller=0xB)
    assert g.admit(b) is b and g.taken(b) and g.paired == 0xB


def test_gate_caps_the_lookahead():
    from hiflpc_ros.lockstep.gate import CommandGate
    g = CommandGate(max_lookahead_s=1.0)
    t = g.issue(0, 100)
    far = CommandBatch(0, 100, (), k_spec=10**6, spec_events=((5000, "spark", 1.0),
                                                             (20000, "spark", 1.0)),
                       guards=((100, "buffer", 0.0, math.inf), (50000, "buffer", 0.0, math.inf)),
                       token=t, controller=1)
    got = g.admit(far)
    assert got.k_spec == 100 + 10000 and got.spec_events == ((5000, "spark", 1.0),)
    assert got.guards == ((100, "buffer", 0.0, math.inf),) and g.capped == 1


def test_rogue_answers_and_a_second_controller_change_nothing():
    """Fault 4 without ROS: before each controller's answer a rogue node answers with the
    request's token, empty and claiming 100 s, and a second controller answers too; the
    plant's samples are those of the undisturbed run."""
    cfg = load_config()
    T = CycleTiming.from_config(cfg)
    end_k = 6 * T.period
    ref, _ = reference(cfg, 6)
    a, b = ControllerLogic(cfg, ident=0xA), ControllerLogic(cfg, ident=0xB)
    state = {"n": 0}

    def answer(req):
        state["n"] += 1
        rogue = CommandBatch(req.k_from, req.k_from + 10**6, (), token=req.token, controller=0xEE)
        ctl = [b, a] if state["n"] == 1 else [a, b]     # B wins the very first answer
        return [rogue] + [c.respond(req, 9)[0] for c in ctl]
    got, gate, refused = _drive(cfg, end_k, answer, FakeClock())
    np.testing.assert_array_equal(got.measured, ref.measured)
    assert gate.paired == 0xB and b.in_charge and not a.in_charge
    assert set(refused) == {"second_controller", "stale"}


def test_controller_restart_at_an_exhaust_opening_takes_over_safely():
    """Fault 3 without ROS: the controller is lost just after an exhaust opens (its
    look-ahead does not reach the exhaust's close), the plant waits, a new controller comes
    into charge: it closes the exhaust on schedule and resumes at the next cycle, so every
    cycle is the undisturbed run's."""
    cfg = load_config()
    T = CycleTiming.from_config(cfg)
    cycles = 6
    ref, ref_cycles = reference(cfg, cycles)
    k_kill = 2 * T.period + T.exh_on + 1
    old, new = ControllerLogic(cfg, ident=1), ControllerLogic(cfg, ident=2)

    def answer(req):
        if req.k_from < k_kill:
            return [old.respond(req, 9)[0]]
        return [new.respond(req, 9)[0]] if clock.t > 103.0 else []   # restarted after 2 s
    clock = FakeClock()
    got, gate, _ = _drive(cfg, cycles * T.period, answer, clock)
    assert gate.paired == 2 and gate.handovers == 1
    k_take, sent = new.takeovers[0]
    assert k_take > k_kill and (2 * T.period + T.exh_off, "exhaust", 0.0) in sent
    np.testing.assert_array_equal(got.commands, ref.commands)
    np.testing.assert_array_equal(got.measured, ref.measured)


@pytest.mark.parametrize("phase", ["injecting", "burnt", "exhaust_late"])
def test_takeover_vents_before_the_next_cycle(phase):
    """A take-over turns injectors and spark off at once and vents whatever the chamber
    holds before the next cycle's injection, which starts on the grid (no cycle is fired
    with the exhaust open)."""
    cfg = load_config()
    T = CycleTiming.from_config(cfg)
    k0 = 3 * T.period
    k = {"injecting": k0 + T.fuel_on + 50, "burnt": k0 + T.spark_on + 100,
         "exhaust_late": k0 + T.exh_off + 50}[phase]
    lv = {"injecting": (0, 0, 1, 0, 0, 0), "burnt": (0, 0, 0, 0, 0, 0),
          "exhaust_late": (0, 0, 0, 1, 1, 0)}[phase]
    p_comb = {"injecting": 1.3e5, "burnt": 2.5e6, "exhaust_late": 1.0e5}[phase]
    ctl = ControllerLogic(cfg, ident=5)
    p_buf = 0.5 * (cfg["controller.buf_on_pa"] + cfg["controller.buf_off_pa"])  # no decision
    req = Request(k, k + 100, (p_comb, 2e5, 5e5, p_buf), token=9, controller=0,
                  levels=tuple(float(x) for x in lv))
    batch, status = ctl.respond(req, 0)
    assert status == "takeover" and (batch.token, batch.controller) == (9, 5)
    sent = ctl.takeovers[0][1]
    if phase == "injecting":
        assert (k, "fuel_inj", 0.0) in sent
    ex = [e for e in sent if e[1] == "exhaust"]
    if phase == "exhaust_late":
        assert ex == [(k, "exhaust", 0.0)]
    else:       # vented from the schedule's opening (or now), closed before the next cycle
        assert ex[0][2] == 1.0 and ex[-1][2] == 0.0 and ex[-1][0] <= k0 + T.period
    assert ctl.regulator.open == bool(lv[4])
    events = list(batch.events)
    kk = k + 100
    while kk < k0 + T.period + T.spark_on + 1:       # plan on to the next cycle's spark
        events += ctl.respond(Request(kk, kk + 100, (1e5, 2e5, 5e5, p_buf), token=10,
                                      controller=5, levels=(0,) * 6), 0)[0].events
        kk += 100
    fires = [e[0] for e in events if e[1] in ("fuel_inj", "air_inj", "spark") and e[2] == 1.0]
    assert min(fires) == k0 + T.period + min(T.fuel_on, T.air_on)   # the next cycle, on grid
    assert max(e[0] for e in sent if e[1] == "exhaust") < min(fires)


def test_the_plant_keeps_no_record_of_past_cycles():
    """A plant node runs for hours: each cycle is reported once and dropped (the cycle
    tracker kept every cycle's figures, ~1 kB each: 13 MB of RSS growth per simulated hour in
    the soak), so what the plant holds does not grow with the cycles run. The run without
    ROS (core.runner) still gets every cycle."""
    import tracemalloc
    from hiflpc_ros.lockstep.runner import run_lockstep
    cfg = load_config()
    reports = []
    res = run_lockstep(cfg, 30 * 2500, on_step=lambda st: reports.extend(st.cycles))
    assert len(res.cycles) == len(reports) >= 29
    assert [c["index"] for c in reports] == list(range(len(reports)))
    plant = PlantLogic(cfg, batch_samples=100)
    ctl = ControllerLogic(cfg)
    from hiflpc_ros.lockstep.gate import CommandGate, counting_tokens
    from hiflpc_ros.lockstep.runner import plant_request
    gate = CommandGate(tokens=counting_tokens())

    def run_to(k_end):
        n = 0
        while plant.sim.next_sample < k_end:
            if not plant.can_step():
                batch, _ = ctl.respond(plant_request(plant, gate), 0)
                batch = gate.admit(batch)
                if batch is not None and plant.accept(batch):
                    gate.taken(batch)
                continue
            n += len(plant.step().cycles)
        return n
    import gc
    run_to(20 * 2500)
    tracemalloc.start()
    run_to(60 * 2500)                      # bounded caches filled under tracing (~15 kB)
    gc.collect()                           # (what reference cycles hold is not kept)
    a = tracemalloc.take_snapshot()
    n = run_to(140 * 2500)
    gc.collect()
    b = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in b.compare_to(a, "filename"))
    assert n >= 79
    assert grown < 50 * n, (grown, n)      # measured ~0; it was ~1,200 bytes a cycle
    assert run_open_loop(cfg, 3).cycles and len(run_open_loop(cfg, 3).cycles) == 3


def test_a_node_keeps_only_the_latest_closed_loop_decisions(monkeypatch):
    """The controller node closes the loop for hours: it keeps the number of its decisions
    and the latest DecisionLog.LAST (100; 5 here), not one tuple a cycle; its commands are the
    same."""
    from hiflpc_ros.core.controller import DecisionLog
    monkeypatch.setattr(DecisionLog, "LAST", 5)
    cfg = load_config(overrides={"initial.p_res_pa": 4.0e5})
    closed = ClosedLoopSettings(4.4e5)
    runs = {}
    for keep in (True, False):
        ctl = ControllerLogic(cfg, mode="closed_loop", closed=closed, keep_decisions=keep)
        runs[keep] = (run_lockstep(cfg, 60000, ctl, lookahead=9, keep_blocks=True,
                                   draws=((0.0, 2e-5),)), ctl)
    (full, ctl_full), (lean, ctl_lean) = runs[True], runs[False]
    n = len(ctl_full.decisions)
    assert n > DecisionLog.LAST                  # 30 s: more cycles than it keeps
    assert len(ctl_lean.decisions) == n and len(ctl_lean.decisions.items) == DecisionLog.LAST
    assert list(ctl_lean.decisions) == list(ctl_full.decisions)[-DecisionLog.LAST:]
    assert all(np.array_equal(a.commands, b.commands) for a, b in zip(full.blocks, lean.blocks))
