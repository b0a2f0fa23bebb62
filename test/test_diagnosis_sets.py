"""Several effects at once: the selection's rules on scripted fits (forward steps, the stop
rules, the backward pass, shares, swap-set runner-ups, the verdict's sentences), a real
plant x sensor run found as a set, and the units of work giving the same numbers wherever they
run (this process, a task rebuilt from plain data, the Dask engine)."""
import itertools

import numpy as np
import pytest

from hiflpc_ros.core.config import load_config
from hiflpc_ros.diagnosis import effects as fx
from hiflpc_ros.diagnosis import selection, sets, synth
from hiflpc_ros.diagnosis.engine import Runner, _payload, diagnose, prepare, run_unit_task
from hiflpc_ros.diagnosis.gap import GAP_SENSORS
from hiflpc_ros.diagnosis.phases import PHASES

CFG = load_config()
PLANT = ("reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak")
M = {e: (e, None) for e in PLANT}


def after(shrink, explained=None, cells=()):
    """A held-out gap map with gap_before 1: total = 1 - shrink; `cells` keep a significant
    misfit."""
    e = shrink if explained is None else explained
    z = {s: {p: 0.0 for p in PHASES} for s in GAP_SENSORS}
    mis = {s: dict(r) for s, r in z.items()}
    for s, p in cells:
        mis[s][p] = 0.1
    return {"total": 1 - shrink, "total_misfit": 1 - e,
            "signed_ms": {"misfit": (1 - e) ** 2, "gap": (1 - shrink) ** 2},
            "gap": z, "misfit": mis, "floor": {s: {p: 1e-3 for p in PHASES} for s in GAP_SENSORS}}


class Script:
    """Canned unit results: the held-out map of each set, the screening reduction of each
    candidate on top of each base."""

    def __init__(self, sets_, screens, members=M, values=None):
        self.sets, self.screens, self.calls = sets_, screens, []
        self.members = members
        self.values = values or (lambda e: {"area_m2": 1e-8} if e == "reservoir_leak"
                                 else {"x": 1.0})

    def fits(self, members):
        v = [self.values(e) for e, _ in members]
        return [{"values": list(v), "sigma": [{k: 0.1 for k in d} for d in v]} for _ in range(2)]

    def single(self, e):
        f = self.fits([self.members[e]])
        return {"op": "single", "members": [list(self.members[e])],
                "fits": [{"values": x["values"][0], "sigma": x["sigma"][0]} for x in f],
                "after": self.sets[frozenset([e])]}

    def run(self, units):
        out = []
        for u in units:
            self.calls.append(u["op"])
            if u["op"] == "screen":
                base = frozenset(m[0] for m in u["base"])
                e = u["member"][0]
                out.append({"op": "screen", "members": u["base"] + [u["member"]],
                            "values": {"x": 1.0}, "reduction": self.screens.get((base, e), 0.0)})
            else:
                key = frozenset(m[0] for m in u["members"])
                out.append({"op": "joint", "members": u["members"], "fits": self.fits(u["members"]),
                            "after": self.sets.get(key, after(0.3, cells=[("reservoir", "return")]))})
        return out


def _select(script, order):
    singles = [script.single(e) for e in order]
    return selection.select(singles, 1.0, [M[e] for e in PLANT], script.run)


def leak_and_friction() -> dict:
    """Held-out maps of a run whose gap a reservoir leak + friction factor close to the noise
    (0.95), each alone or with another candidate leaving the reservoir's return phase."""
    cells = [("reservoir", "return")]
    return {frozenset(["reservoir_leak"]): after(0.5, cells=cells),
            frozenset(["friction_factor"]): after(0.4, cells=cells),
            frozenset(["wall_heat_loss"]): after(0.1, cells=cells),
            frozenset(["check_valve_leak"]): after(0.05, cells=cells),
            frozenset(["reservoir_leak", "friction_factor"]): after(0.95),
            frozenset(["reservoir_leak", "wall_heat_loss"]): after(0.55, cells=cells),
            frozenset(["reservoir_leak", "check_valve_leak"]): after(0.52, cells=cells),
            frozenset(["wall_heat_loss", "friction_factor"]): after(0.45, cells=cells)}


def test_forward_selection_adds_the_second_effect_and_stops_on_noise():
    S = Script(leak_and_friction(),
               {(frozenset(["reservoir_leak"]), "friction_factor"): 0.9,
                (frozenset(["reservoir_leak"]), "wall_heat_loss"): 0.1,
                (frozenset(["reservoir_leak"]), "check_valve_leak"): 0.05})
    sel = _select(S, ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"])
    assert sel["set"].labels == ["reservoir_leak", "friction_factor"]
    assert sel["stop"].startswith("no cell of the remaining gap")
    assert sel["shares"] == pytest.approx([0.95 - 0.4, 0.95 - 0.5])
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "return", "z": 9.0}])
    assert [m["label"] for m in v["effects"]] == ["reservoir_leak", "friction_factor"]
    assert v["effect"] == "reservoir_leak" and v["shrink"] == pytest.approx(0.95)
    assert all(m["confident"] for m in v["effects"]) and v["confident"]
    # the first member's runner-up is the step's next candidate not in the set (wall heat loss)
    assert v["effects"][0]["runner_up"] == "wall_heat_loss"
    assert v["runner_up_set"]["effects"] in (["wall_heat_loss", "friction_factor"],
                                             ["reservoir_leak", "wall_heat_loss"])


def test_a_member_fitted_to_the_bound_of_its_range_is_not_confident(monkeypatch):
    """A set complete to the noise, but one member's parameter held at the far bound of its
    range (not its nominal end): that member is not confident, its reason names the bound, nor
    is the member fitted beside it; switched off (AT_BOUND) both are confident again. A leak
    fitted to 0, its nominal, is not held."""
    table = leak_and_friction()
    screens = {(frozenset(["reservoir_leak"]), "friction_factor"): 0.9}
    hi = fx.get_effect("friction_factor").param_specs(CFG)[0].hi
    cell = [{"sensor": "reservoir", "phase": "return", "z": 9.0}]

    def members(friction, leak=1e-8):
        vals = {"reservoir_leak": {"area_m2": leak}, "friction_factor": {"f": friction}}
        sel = _select(Script(table, screens, values=lambda e: vals.get(e, {"x": 1.0})),
                      ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"])
        return {m["label"]: m for m in selection.verdict(sel, 1.0, cell, CFG)["effects"]}

    ok = members(0.2)
    assert all(m["confident"] and m["at_bound"] == [] for m in ok.values())
    held = members(hi)["friction_factor"]
    assert not held["confident"] and held["at_bound"] == ["f"]
    assert f"fitted to the bound of its range ({hi:g}" in held["reason"]
    beside = members(hi)["reservoir_leak"]      # fitted jointly with the held member
    assert not beside["confident"] and beside["at_bound"] == []
    assert "fitted beside friction_factor, held by the bound" in beside["reason"]
    assert members(0.2, leak=0.0)["reservoir_leak"]["confident"]   # its nominal end
    monkeypatch.setattr(selection, "AT_BOUND", False)
    assert all(m["confident"] for m in members(hi).values())


def test_at_bound_reads_each_parameters_range_and_its_nominal_end():
    """The offset jump of seed 8191 run 62 (the spark step at -3 % of 2 MPa, its bound), a time
    constant at the top of its log range, and values inside or at the nominal end."""
    jump = ("sensor_offset_jump", "combustion")
    got = selection.at_bound(jump, {"spark_step_pa": -59999.999999993, "inj_step_pa": -13491.8,
                                    "tau_s": 0.038}, CFG)
    assert got == [("spark_step_pa", -60000.0, "Pa")]
    got = selection.at_bound(("sensor_offset_jump", "compression"),
                             {"spark_step_pa": 21079.6, "inj_step_pa": 31.1, "tau_s": 1.99999999999},
                             CFG)
    assert got == [("tau_s", 2.0, "s")]
    assert selection.at_bound(jump, {"spark_step_pa": -59000.0, "inj_step_pa": 0.0,
                                     "tau_s": 0.1}, CFG) == []
    assert selection.at_bound(("reservoir_leak", None), {"area_m2": 0.0}, CFG) == []
    assert selection.at_bound(("reservoir_leak", None), {"area_m2": 3e-7}, CFG) == \
        [("area_m2", 3e-7, "m^2")]


def test_a_candidate_that_adds_less_than_the_threshold_is_not_added():
    cells = [("reservoir", "return")]
    S = Script({frozenset(["reservoir_leak"]): after(0.9, cells=cells),
                frozenset(["friction_factor"]): after(0.3, cells=cells),
                frozenset(["wall_heat_loss"]): after(0.2, cells=cells),
                frozenset(["check_valve_leak"]): after(0.1, cells=cells),
                frozenset(["reservoir_leak", "friction_factor"]): after(0.91, cells=cells),
                frozenset(["reservoir_leak", "wall_heat_loss"]): after(0.905, cells=cells),
                frozenset(["reservoir_leak", "check_valve_leak"]): after(0.90, cells=cells)}, {})
    sel = _select(S, ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"])
    assert sel["set"].labels == ["reservoir_leak"]
    assert "adds 0.010" in sel["stop"]
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "return", "z": 9.0}])
    assert not v["confident"] and "leaves a significant gap" in v["effects"][0]["reason"]


def test_the_backward_pass_drops_a_member_the_later_ones_made_redundant(monkeypatch):
    c = [("compression", "pumping")]
    table = {frozenset(["reservoir_leak"]): after(0.6, cells=c),
             frozenset(["friction_factor"]): after(0.55, cells=c),
             frozenset(["wall_heat_loss"]): after(0.3, cells=c),
             frozenset(["check_valve_leak"]): after(0.1, cells=c),
             frozenset(["reservoir_leak", "friction_factor"]): after(0.8, cells=c),
             frozenset(["reservoir_leak", "wall_heat_loss"]): after(0.7, cells=c),
             frozenset(["reservoir_leak", "check_valve_leak"]): after(0.65, cells=c),
             frozenset(["reservoir_leak", "friction_factor", "wall_heat_loss"]): after(0.95),
             frozenset(["reservoir_leak", "friction_factor", "check_valve_leak"]): after(0.85, cells=c),
             frozenset(["friction_factor", "wall_heat_loss"]): after(0.94),
             frozenset(["friction_factor", "check_valve_leak"]): after(0.6, cells=c),
             frozenset(["reservoir_leak", "check_valve_leak", "wall_heat_loss"]): after(0.7, cells=c),
             frozenset(["wall_heat_loss", "check_valve_leak"]): after(0.35, cells=c),
             frozenset(["reservoir_leak", "wall_heat_loss", "check_valve_leak"]): after(0.7, cells=c)}
    scr = {(frozenset(["reservoir_leak"]), "friction_factor"): 0.5,
           (frozenset(["reservoir_leak", "friction_factor"]), "wall_heat_loss"): 0.6}
    order = ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"]
    sel = _select(Script(table, scr), order)
    assert sel["set"].labels == ["friction_factor", "wall_heat_loss"]     # reservoir_leak dropped
    assert sel["backward"][0]["dropped"] == "reservoir_leak"
    assert sel["backward"][0]["shares"]["reservoir_leak"] == pytest.approx(0.01)
    monkeypatch.setattr(selection, "DROP_MIN", -1.0)                       # switched off
    monkeypatch.setattr(selection, "NEEDED", False)                        # (both rules)
    sel = _select(Script(table, scr), order)
    assert len(sel["set"].labels) == 3
    monkeypatch.setattr(selection, "MAX_EFFECTS", 2)                       # and at most 2
    sel = _select(Script(table, scr), order)
    assert len(sel["set"].labels) == 2 and sel["stop"] == "at most 2 effects"


def test_a_member_that_fits_only_what_lies_within_the_noise_is_dropped(monkeypatch):
    """Seed-7307 run 6's shape: the true effect alone (friction_factor here) leaves no cell above
    its floor but explains too little to be complete; a restart from another single
    (reservoir_leak) finds a set that also fits the sub-floor cells, the leak's share 0.16
    (>> DROP_MIN). The true effect alone is complete as to the noise, so the leak is dropped;
    off, it stays and is named confident."""
    c = [("compression", "pumping")]
    table = {frozenset(["friction_factor"]): after(0.84, explained=0.9),
             frozenset(["reservoir_leak"]): after(0.3, cells=c),
             frozenset(["wall_heat_loss"]): after(0.2, cells=c),
             frozenset(["check_valve_leak"]): after(0.1, cells=c),
             frozenset(["reservoir_leak", "friction_factor"]): after(1.0)}
    scr = {(frozenset(["reservoir_leak"]), "friction_factor"): 0.8}
    order = ["friction_factor", "reservoir_leak", "wall_heat_loss", "check_valve_leak"]
    monkeypatch.setattr(selection, "EXPLAIN_CONFIDENT", 0.95)   # the single is incomplete
    monkeypatch.setattr(selection, "NEEDED", False)
    sel = _select(Script(table, scr), order)
    assert sorted(sel["set"].labels) == ["friction_factor", "reservoir_leak"]
    assert dict(zip(sel["set"].labels, sel["shares"]))["reservoir_leak"] == pytest.approx(0.16)
    v = selection.verdict(sel, 1.0, [{"sensor": "compression", "phase": "pumping", "z": 9.0}])
    assert all(m["confident"] for m in v["effects"])
    monkeypatch.setattr(selection, "NEEDED", True)
    sel = _select(Script(table, scr), order)
    assert sel["set"].labels == ["friction_factor"]
    assert sel["backward"][0]["dropped"] == "reservoir_leak"
    assert "within the noise" in sel["backward"][0]["why"]
    # named alone it is not confident (it explains 90 % < 95 % here), and the reason says why
    # although no cell is left
    v = selection.verdict(sel, 1.0, [{"sensor": "compression", "phase": "pumping", "z": 9.0}])
    assert not v["confident"]
    assert "no cell is above its noise floor, but together" in v["effects"][0]["reason"]


def test_a_member_is_held_against_several_alternatives_not_only_the_first(monkeypatch):
    """Seed-9241 runs 63/66's shape: step 1 ranks near-alike effects close together (wall heat
    loss, friction factor, reservoir leak here), and beside the second member the one that does
    as well is not step 1's next (friction does badly, the leak as well as the member). Swapped
    for one alternative only, the member looked certain (margin 1000); against the next
    SWAP_ALTS it is not (margin 1, the leak its runner-up)."""
    c = [("compression", "pumping")]
    table = {frozenset(["wall_heat_loss"]): after(0.66, cells=c),
             frozenset(["friction_factor"]): after(0.64, cells=c),
             frozenset(["reservoir_leak"]): after(0.63, cells=c),
             frozenset(["check_valve_leak"]): after(0.3, cells=c),
             frozenset(["wall_heat_loss", "check_valve_leak"]): after(1.0),
             frozenset(["check_valve_leak", "reservoir_leak"]): after(1.0)}
    scr = {(frozenset(["wall_heat_loss"]), "check_valve_leak"): 0.9}
    order = ["wall_heat_loss", "friction_factor", "reservoir_leak", "check_valve_leak"]
    verdict = lambda: selection.verdict(_select(Script(table, scr), order), 1.0,
                                        [{"sensor": "compression", "phase": "pumping", "z": 9.0}])
    v = verdict()
    assert [m["label"] for m in v["effects"]] == ["wall_heat_loss", "check_valve_leak"]
    whl, cvl = v["effects"]
    assert not whl["confident"] and whl["runner_up"] == "reservoir_leak"
    assert whl["margin"] == pytest.approx(1.0) and cvl["confident"]
    monkeypatch.setattr(selection, "SWAP_ALTS", 1)
    whl = verdict()["effects"][0]
    assert whl["confident"] and whl["runner_up"] == "friction_factor"


def test_a_small_share_counts_for_less_in_a_set_that_leaves_a_gap(monkeypatch):
    """Seed-3863 runs 61/91's shape (an out-of-library transducer nonlinearity): beside a first
    member that explains 77 %, a second adds 0.03 of the held-out gap (> ADD_MIN), fitting part
    of the gap the library cannot represent; the set still leaves a significant cell, so the
    share must reach DROP_MIN_INCOMPLETE and the member is dropped. The same share in a set
    that it makes complete keeps its place (DROP_MIN); off, the small member stays."""
    c = [("compression", "pumping")]
    order = ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"]

    def table(pair):
        t = {frozenset([e]): after(0.1, cells=c) for e in order[1:]}
        t[frozenset(["reservoir_leak"])] = after(0.76, explained=0.77, cells=c)
        t[frozenset(["reservoir_leak", "friction_factor"])] = pair
        return t
    scr = {(frozenset(["reservoir_leak"]), "friction_factor"): 0.5}
    gap_left = table(after(0.79, explained=0.80, cells=c))
    sel = _select(Script(gap_left, scr), order)
    assert sel["steps"][1]["added"] == "friction_factor"
    assert sel["set"].labels == ["reservoir_leak"]
    drop = sel["backward"][0]
    assert drop["dropped"] == "friction_factor"
    assert drop["shares"]["friction_factor"] == pytest.approx(0.03)
    assert "below 0.05 in a set that explains only 80 %" in drop["why"]
    # a set the member makes complete: the same 0.03 share keeps it (DROP_MIN)
    sel = _select(Script(table(after(0.79, explained=0.9)), scr), order)
    assert sel["set"].labels == ["reservoir_leak", "friction_factor"]
    monkeypatch.setattr(selection, "DROP_MIN_INCOMPLETE", 0.0)            # switched off
    sel = _select(Script(gap_left, scr), order)
    assert sel["set"].labels == ["reservoir_leak", "friction_factor"]


def test_a_second_effect_is_named_by_the_cells_it_closes_when_the_total_is_closed(monkeypatch):
    """Seed-4271 run 77's shape (a recess at z 82 beside a combustion offset jump at z 5): the
    first member brings the held-out total within the noise (clipped: shrink 1.00 for every set
    beside it) while a cell stays significant. The totals tie, so the step ranks the sets by
    what they leave of that cell and adds the one that closes it (CELL_ADD); the backward pass
    keeps it (its share of the total is 0) and the verdict says why (ranked by the totals
    alone, the tie would go to the first label, check_valve_leak, which closes nothing). Off
    (CELL_ADD out of reach), the selection stops at the first member."""
    c = [("combustion", "pumping")]
    t = {frozenset([e]): after(0.1, cells=c) for e in PLANT[1:]}
    t[frozenset(["reservoir_leak"])] = after(1.0, cells=c)
    t[frozenset(["reservoir_leak", "friction_factor"])] = after(1.0)
    for e in ("wall_heat_loss", "check_valve_leak"):
        t[frozenset(["reservoir_leak", e])] = after(1.0, cells=c)
    scr = {(frozenset(["reservoir_leak"]), e): 0.5 for e in PLANT[1:]}
    sel = _select(Script(t, scr), list(PLANT))
    step = sel["steps"][1]
    assert step["candidate"] == "friction_factor" and step["added"] == "friction_factor"
    assert step["adds_shrink"] == pytest.approx(0.0) and step["adds_cells"] == pytest.approx(1.0)
    assert sel["set"].labels == ["reservoir_leak", "friction_factor"]
    assert sel["backward"][-1]["cell_shares"]["friction_factor"] == pytest.approx(1.0)
    v = selection.verdict(sel, 1.0, [{"sensor": "combustion", "phase": "pumping", "z": 100.0}])
    fr = v["effects"][1]
    assert not fr["confident"] and "closes 100 % of the misfit of the cells" in fr["reason"]
    monkeypatch.setattr(selection, "CELL_ADD", 2.0)            # switched off
    sel = _select(Script(t, scr), list(PLANT))
    assert sel["set"].labels == ["reservoir_leak"]


def test_unexplained_beside_a_high_shrink_says_why():
    c = [("reservoir", "pumping")]
    S = Script({frozenset([e]): after(0.9 if e == "reservoir_leak" else 0.1, explained=0.3,
                                      cells=c) for e in PLANT}, {})
    sel = _select(S, list(PLANT))
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "pumping", "z": 2.7}])
    assert v["effect"] == "unexplained" and v["shrink"] == pytest.approx(0.9)
    assert "does not mean it closes the gap" in v["reason"] and "z = 2.7" in v["reason"]


def test_a_set_that_closes_nothing_names_nothing(monkeypatch):
    """Seed 8513 run 56's shape: an out-of-library exhaust restriction where no candidate
    closes any of the held-out gap (the best fits stay at their nominal values, shrink 0.000)
    but each 'explains' 56 %, the part of the gap the two folds disagree on, as the model
    without any effect does. Named, the first of the tie was the verdict (an ignition delay on
    the CSV, a compression recess through a DAQ form). A set must shrink the gap by
    NAME_SHRINK (= ADD_MIN) to be named."""
    c = [("combustion", "pumping")]
    worse = {frozenset(p): after(-0.1, explained=0.5, cells=c)
             for p in itertools.combinations(PLANT, 2)}    # every second member: worse
    S = Script({**worse, **{frozenset([e]): after(0.0 if i < 2 else -0.05 * i, explained=0.56,
                                                  cells=c) for i, e in enumerate(PLANT)}}, {})
    sel = _select(S, list(PLANT))
    assert sel["set"].labels == ["reservoir_leak"]
    cells = [{"sensor": "combustion", "phase": "pumping", "z": 3.9}]
    v = selection.verdict(sel, 1.0, cells)
    assert v["effect"] == "unexplained" and v["effects"] == [] and not v["confident"]
    assert v["best_set"] == ["reservoir_leak"] and v["shrink"] == pytest.approx(0.0)
    assert "shrinks the held-out gap by only 0.000 (< 0.02)" in v["reason"]
    monkeypatch.setattr(selection, "NAME_SHRINK", -1.0)      # switched off: named, as before
    v = selection.verdict(sel, 1.0, cells)
    assert v["effect"] == "reservoir_leak" and not v["confident"]
    # a set that shrinks the gap by the bar is named
    monkeypatch.setattr(selection, "NAME_SHRINK", selection.ADD_MIN)
    S = Script({**worse, **{frozenset([e]): after(0.02 if i == 0 else 0.0, explained=0.56,
                                                  cells=c) for i, e in enumerate(PLANT)}}, {})
    v = selection.verdict(_select(S, list(PLANT)), 1.0, cells)
    assert v["effect"] == "reservoir_leak"


def _three_script(last_shrink, last_cells, two_shrink=0.55):
    """Three effects taken one after another; the set of three closes `last_shrink` and leaves
    `last_cells`, the first two close `two_shrink`."""
    c = [("reservoir", "return")]
    t = {frozenset([e]): after(0.4 - 0.05 * i, cells=c) for i, e in enumerate(PLANT)}
    t[frozenset(PLANT[:2])] = after(two_shrink, cells=c)
    t[frozenset(PLANT[:3])] = after(last_shrink, cells=last_cells)
    scr = {(frozenset(PLANT[:1]), PLANT[1]): 0.5, (frozenset(PLANT[:2]), PLANT[2]): 0.5}
    return Script(t, scr)


def test_a_set_that_spends_every_effect_and_leaves_a_gap_is_unexplained(monkeypatch):
    monkeypatch.setattr(selection, "RESTARTS", 0)
    cells = [{"sensor": "reservoir", "phase": "return", "z": 9.0}]
    sel = _select(_three_script(0.7, [("reservoir", "return")]), list(PLANT))
    assert sel["set"].labels == list(PLANT[:3]) and sel["stop"] == "at most 3 effects"
    v = selection.verdict(sel, 1.0, cells)
    assert v["effect"] == "unexplained" and v["effects"] == [] and not v["confident"]
    assert v["best_set"] == list(PLANT[:3]) and v["shrink"] == pytest.approx(0.7)
    assert "uses all 3 effects" in v["reason"] and "reservoir/return" in v["reason"]
    # switched off, the same set is named (three unconfident members)
    monkeypatch.setattr(selection, "SPENT", False)
    v = selection.verdict(sel, 1.0, cells)
    assert [m["label"] for m in v["effects"]] == list(PLANT[:3]) and not v["confident"]
    # a set of three that closes the gap is named as before
    monkeypatch.setattr(selection, "SPENT", True)
    sel = _select(_three_script(0.95, []), list(PLANT))
    v = selection.verdict(sel, 1.0, cells)
    assert v["effect"] == PLANT[0] and len(v["effects"]) == 3


def test_a_third_member_that_closes_little_is_not_confident(monkeypatch):
    """Seed 7741 run 61's shape: an out-of-library transducer curvature named as a complete set
    of three whose third member (a wall heat loss) shares 0.026. In a set that spends every
    effect, a member needs DROP_MIN_INCOMPLETE to be confident, not DROP_MIN (in ten studies, 7
    of the 9 members of sets of three with a share in [0.02, 0.05) were wrong). Kept in the set,
    it is named without confidence, and so is the set."""
    cells = [{"sensor": "reservoir", "phase": "return", "z": 9.0}]
    sel = _select(_three_script(0.95, [], two_shrink=0.92), list(PLANT))
    assert sel["set"].labels == list(PLANT[:3])
    v = selection.verdict(sel, 1.0, cells)
    third = v["effects"][2]
    assert third["share"] == pytest.approx(0.03) and not third["confident"]
    assert "uses all 3 effects" in third["reason"] and "0.030 (< 0.05)" in third["reason"]
    assert not v["confident"] and all(m["confident"] for m in v["effects"][:2])
    monkeypatch.setattr(selection, "CAPPED_SHARE", False)       # switched off
    v = selection.verdict(sel, 1.0, cells)
    assert v["effects"][2]["confident"] and v["confident"]


@pytest.fixture(scope="module")
def pair_run():
    leak, gain = fx.get_effect("reservoir_leak"), fx.get_effect("sensor_gain")
    block = synth.simulate_run(8, [fx.ActiveEffect(leak, {"area_m2": 1e-7}),
                                   fx.ActiveEffect(gain, {"gain": 1.06, "offset_pa": 3000.0},
                                                   "compression")], CFG, seed=21)
    return synth.as_run(block)


def test_a_plant_and_a_sensor_effect_are_found_together(pair_run):
    res = diagnose(pair_run, CFG, ["reservoir_leak", "sensor_gain", "friction_factor"],
                   progress=False)
    v = res["verdict"]
    assert sorted(m["label"] for m in v["effects"]) == ["reservoir_leak", "sensor_gain:compression"]
    assert v["confident"] and v["shrink"] > 0.75 and not v["remaining_where"]   # 0.85 here
    # one effect alone closes much less (the set is needed)
    assert res["candidates"][0]["shrink"] < 0.7                                 # 0.61 here
    by = {m["label"]: m for m in v["effects"]}
    assert by["reservoir_leak"]["params"]["area_m2"] == pytest.approx(1e-7, rel=0.05)
    assert by["sensor_gain:compression"]["params"]["gain"] == pytest.approx(1.06, abs=0.005)
    assert by["sensor_gain:compression"]["uncertainty"]["offset_pa"] > 1.0     # not collapsed
    for m in v["effects"]:
        assert m["share"] > 0.15 and m["confident"]                  # 0.81 and 0.24 here
    assert {"effects", "shrink", "remaining_where", "runner_up_set"} <= set(v)


def test_the_verdict_is_converged_in_the_fits_budgets_and_tolerances(pair_run):
    """The fits stop on their tolerances within their evaluation budgets: with four times the
    budget and tolerances of 1e-12 (--fit-effort 4) the same set is named with the same
    confidence, and its shrink, shares and parameters move by far less than their
    uncertainty. (On eight runs of the seed-8513 study, the shrink moved by at most 1.1e-4,
    docs/diagnosis.md.) Fails if the default budgets stop a fit short of its optimum."""
    ids = ["reservoir_leak", "sensor_gain", "friction_factor"]
    a = diagnose(pair_run, CFG, ids, progress=False)
    b = diagnose(pair_run, CFG, ids, progress=False, fit_effort=4)
    assert b["engine"]["fit_effort"] == 4 and a["engine"]["fit_effort"] == 1
    va, vb = a["verdict"], b["verdict"]
    assert [m["label"] for m in va["effects"]] == [m["label"] for m in vb["effects"]]
    assert [m["confident"] for m in va["effects"]] == [m["confident"] for m in vb["effects"]]
    assert vb["shrink"] == pytest.approx(va["shrink"], abs=1e-3)
    for ma, mb in zip(va["effects"], vb["effects"]):
        assert mb["share"] == pytest.approx(ma["share"], abs=1e-3)
        for k, x in ma["params"].items():
            assert abs(mb["params"][k] - x) < 0.1 * ma["uncertainty"][k], (ma["label"], k)
    # the tighter fits did reach the units of work: not the same numbers to the last bit
    assert [m["params"] for m in va["effects"]] != [m["params"] for m in vb["effects"]]


def test_units_of_work_give_the_same_numbers_wherever_they_run(pair_run):
    ctx = prepare(pair_run, CFG)
    units = [{"op": "single", "member": ["reservoir_leak", None]},
             {"op": "joint", "members": [["reservoir_leak", None], ["sensor_gain", "compression"]],
              "start": [[{"area_m2": 9e-8}, {"gain": 1.05, "offset_pa": 0.0}]] * 2}]
    here = [sets.run_unit(ctx, u) for u in units]
    task = _payload(pair_run, ctx.cfg)
    rebuilt = [run_unit_task(dict(u, **task)) for u in units]   # what a worker runs
    strip = lambda r: {k: v for k, v in r.items() if k != "wall_s"}
    assert [strip(r) for r in here] == [strip(r) for r in rebuilt]
    with Runner(ctx, pair_run, ctx.cfg, workers=2) as runner:    # on the Dask engine
        far = runner.run(units)
    assert runner.stats["remote_units"] == 2
    assert [strip(r) for r in far] == [strip(r) for r in here]


def _mimic_script():
    """friction_factor alone mimics parts of both true effects (wall_heat_loss and
    check_valve_leak) better than either does alone; the sets built on it stay incomplete, and
    swapping one member for its runner-up does not reach the true pair."""
    cells = [("reservoir", "return")]
    return Script({frozenset(["friction_factor"]): after(0.55, cells=cells),
                   frozenset(["wall_heat_loss"]): after(0.35, cells=cells),
                   frozenset(["check_valve_leak"]): after(0.3, cells=cells),
                   frozenset(["reservoir_leak"]): after(0.1, cells=cells),
                   frozenset(["friction_factor", "reservoir_leak"]): after(0.72, cells=cells),
                   frozenset(["friction_factor", "wall_heat_loss"]): after(0.65, cells=cells),
                   frozenset(["friction_factor", "check_valve_leak"]): after(0.64, cells=cells),
                   frozenset(["wall_heat_loss", "check_valve_leak"]): after(0.99),
                   frozenset(["wall_heat_loss", "reservoir_leak"]): after(0.4, cells=cells),
                   frozenset(["check_valve_leak", "reservoir_leak"]): after(0.35, cells=cells)},
                  {})


def test_an_incomplete_set_is_searched_again_from_the_next_singles():
    S = _mimic_script()
    sel = _select(S, ["friction_factor", "wall_heat_loss", "check_valve_leak", "reservoir_leak"])
    assert sorted(sel["set"].labels) == ["check_valve_leak", "wall_heat_loss"]
    taken = [r for r in sel["restarts"] if r["taken"]]
    assert [r["start"] for r in taken] == ["wall_heat_loss"]
    assert sel["steps"][0]["added"] == "wall_heat_loss" and sel["steps"][0]["restart"]
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "return", "z": 9.0}])
    assert v["effect"] == "wall_heat_loss" and v["confident"]


def test_without_other_starts_the_greedy_set_stays(monkeypatch):
    """The same script with the restarts switched off keeps the mimic (the test above fails
    without the feature)."""
    monkeypatch.setattr(selection, "RESTARTS", 0)
    sel = _select(_mimic_script(), ["friction_factor", "wall_heat_loss", "check_valve_leak",
                                    "reservoir_leak"])
    assert "friction_factor" in sel["set"].labels and sel["restarts"] == []


@pytest.mark.parametrize("delay_s, resolution_s, kept", [(1e-4, 2e-4, False), (1e-4, 0.0, True),
                                                         (5e-4, 2e-4, True)])
def test_an_ignition_delay_within_the_inferred_timings_resolution_is_dropped(delay_s, resolution_s,
                                                                             kept):
    """Inferred timing: a fitted ignition delay within the phase's resolution is as likely a phase
    error of the inferred cycle starts (the DAQ misses of the seed-5501 study: a 0.1 ms delay
    added to the right pair); it leaves the set, the set is refitted without it. Recorded timing
    (resolution 0) or a delay beyond the resolution: it stays."""
    plant = ("reservoir_leak", "friction_factor", "ignition_delay")
    mem = {e: (e, None) for e in plant}

    c = [("compression", "pumping")]
    table = {frozenset(["reservoir_leak"]): after(0.6, cells=c),
             frozenset(["friction_factor"]): after(0.3, cells=c),
             frozenset(["ignition_delay"]): after(0.2, cells=c),
             frozenset(["reservoir_leak", "ignition_delay"]): after(0.9, cells=c),
             frozenset(["reservoir_leak", "friction_factor"]): after(0.8, cells=c),
             frozenset(["reservoir_leak", "friction_factor", "ignition_delay"]): after(0.97)}
    scr = {(frozenset(["reservoir_leak"]), "ignition_delay"): 0.5,
           (frozenset(["reservoir_leak"]), "friction_factor"): 0.4,
           (frozenset(["reservoir_leak", "ignition_delay"]), "friction_factor"): 0.3}
    script = Script(table, scr, members=mem,
                    values=lambda e: {"delay_s": delay_s} if e == "ignition_delay" else {"x": 1.0})
    singles = [script.single(e) for e in plant]
    sel = selection.select(singles, 1.0, [mem[e] for e in plant], script.run,
                           phase_resolution_s=resolution_s)
    assert ("ignition_delay" in sel["set"].labels) == kept
    dropped = [b for b in sel["backward"] if b.get("why")]
    if kept:
        assert sel["set"].labels == ["reservoir_leak", "ignition_delay", "friction_factor"]
        assert not dropped
    else:
        assert sel["set"].labels == ["reservoir_leak", "friction_factor"]
        assert dropped[0]["dropped"] == "ignition_delay" and "0.10 ms" in dropped[0]["why"]
    # alone it is never confident where it is unresolved
    S = selection.SetEval([mem["ignition_delay"]], [[{"delay_s": delay_s}]] * 2,
                          [[{"delay_s": 1e-5}]] * 2, after(0.99), 1.0)
    v = selection.verdict({"set": S, "shares": [0.99], "swaps": [None],
                           "phase_resolution_s": resolution_s}, 1.0, [{"z": 9.0}])
    assert v["effects"][0]["confident"] == kept
    assert ("inferred timing's resolution" in v["effects"][0]["reason"]) == (not kept)


@pytest.fixture(scope="module")
def seed_pair_run():
    """The seed's pair at the magnitudes of the seed-5501 study's run 83: a weak residual piston
    motion (alone z ~ 10) under a strong compression sensor recess (alone z ~ 44)."""
    rpm, rec = fx.get_effect("residual_piston_motion"), fx.get_effect("sensor_dead_volume")
    block = synth.simulate_run(8, [fx.ActiveEffect(rpm, {"flow_m3_s": 7.56e-5}),
                                   fx.ActiveEffect(rec, {"v_seal_m3": 6.46e-6,
                                                         "squeeze_per_ml": 0.11}, "compression")],
                               CFG, seed=5501)
    return synth.as_run(block)


def test_screening_lets_the_set_follow_so_an_overlapping_effect_is_seen(seed_pair_run, monkeypatch):
    """The recess fitted alone takes up part of the residual motion's compression trace: held
    fixed, it makes the true residual flow a worse fit than none (the screen's reduction 0, so
    the selection took a pump-valve discharge instead); free to follow to first order it
    leaves the flow's own signature (reduction ~0.9)."""
    ctx = prepare(seed_pair_run, CFG)
    g0 = ctx.gm.gap_map(ctx.nominal_cols)["total"]
    rec, rpm = ("sensor_dead_volume", "compression"), ("residual_piston_motion", None)
    S = selection.SetEval.from_unit(sets.run_unit(ctx, {"op": "single", "member": list(rec)}), g0)
    base = selection._fold_mean(S.values)[0]
    unit = {"op": "screen", "base": [list(rec)], "base_values": base, "member": list(rpm)}
    free = sets.run_unit(ctx, unit)
    assert free["reduction"] > 0.8                                           # 0.96 here
    assert free["values"]["flow_m3_s"] == pytest.approx(7.56e-5, rel=0.2)    # 7.8e-5
    monkeypatch.setattr(sets, "SCREEN_BASE_FREE", False)
    held = sets.run_unit(ctx, unit)
    assert held["reduction"] < 0.2                                           # 0.0 here
    # and the diagnosis names both (held fixed: the recess, a reservoir gain and a pump-valve
    # discharge)
    monkeypatch.undo()
    v = diagnose(seed_pair_run, CFG, ["residual_piston_motion", "sensor_dead_volume",
                                      "pump_valve_discharge", "sensor_gain"], progress=False)["verdict"]
    assert sorted(m["label"] for m in v["effects"]) == ["residual_piston_motion",
                                                         "sensor_dead_volume:compression"]


def test_two_members_that_one_other_candidate_replaces_as_well_give_way_to_it(monkeypatch):
    """Seed-6823 run 97's shape: the greedy path takes reservoir_leak, then friction_factor and
    wall_heat_loss, which together do what check_valve_leak alone does on top of the leak; the set
    of two that does as well (within DROP_MIN) replaces the three. Off: the three stay."""
    c = [("compression", "pumping")]
    table = {frozenset(["reservoir_leak"]): after(0.6, cells=c),
             frozenset(["friction_factor"]): after(0.3, cells=c),
             frozenset(["wall_heat_loss"]): after(0.2, cells=c),
             frozenset(["check_valve_leak"]): after(0.1, cells=c),
             frozenset(["reservoir_leak", "friction_factor"]): after(0.8, cells=c),
             frozenset(["reservoir_leak", "wall_heat_loss"]): after(0.7, cells=c),
             frozenset(["reservoir_leak", "check_valve_leak"]): after(0.985),
             frozenset(["friction_factor", "wall_heat_loss"]): after(0.4, cells=c),
             frozenset(["reservoir_leak", "friction_factor", "wall_heat_loss"]): after(0.99)}
    scr = {(frozenset(["reservoir_leak"]), "friction_factor"): 0.5,
           (frozenset(["reservoir_leak"]), "wall_heat_loss"): 0.4,
           (frozenset(["reservoir_leak"]), "check_valve_leak"): 0.3,
           (frozenset(["reservoir_leak", "friction_factor"]), "wall_heat_loss"): 0.3}
    order = ["reservoir_leak", "friction_factor", "wall_heat_loss", "check_valve_leak"]
    monkeypatch.setattr(selection, "SHORTLIST", 2)     # the greedy step 2 never refits the check valve
    sel = _select(Script(table, scr), order)
    assert sel["set"].labels == ["reservoir_leak", "check_valve_leak"]
    assert sel["merges"][0]["taken"] and sel["merges"][0]["set"] == [
        "reservoir_leak", "friction_factor", "wall_heat_loss"]
    monkeypatch.setattr(selection, "MERGE", False)
    sel = _select(Script(table, scr), order)
    assert sel["set"].labels == ["reservoir_leak", "friction_factor", "wall_heat_loss"]


def test_a_sensor_lag_is_screened_on_the_whole_residual_not_its_own_column():
    """The issue's example: a 1.5 ms ignition delay plus a 0.4 ms compression sensor lag. The
    delay moves the compression trace much as the lag does; with the base's directions taken on
    the compression column alone the lag's signature was projected out (screen reduction 0.04,
    the selection took a combustion dead volume instead). On every column the joint refit sees,
    the combustion trace pins the delay and the lag is the best second effect."""
    block = synth.simulate_run(8, [
        fx.ActiveEffect(fx.get_effect("ignition_delay"), {"delay_s": 1.5e-3}),
        fx.ActiveEffect(fx.get_effect("sensor_lag"), {"tau_s": 4e-4}, "compression")], CFG, seed=7)
    run = synth.as_run(block)
    ctx = prepare(run, CFG)
    g0 = ctx.gm.gap_map(ctx.nominal_cols)["total"]
    ign = ["ignition_delay", None]
    S = selection.SetEval.from_unit(sets.run_unit(ctx, {"op": "single", "member": ign}), g0)
    base = selection._fold_mean(S.values)[0]
    red = {m[0]: sets.run_unit(ctx, {"op": "screen", "base": [ign], "base_values": base,
                                     "member": m})
           for m in (["sensor_lag", "compression"], ["combustion_dead_volume", None])}
    assert red["sensor_lag"]["reduction"] > 0.6                               # 0.75 here
    assert red["sensor_lag"]["reduction"] > red["combustion_dead_volume"]["reduction"]  # 0.44
    assert red["sensor_lag"]["values"]["tau_s"] == pytest.approx(4e-4, rel=0.25)  # 0.45 ms
    v = diagnose(run, CFG, ["ignition_delay", "sensor_lag", "combustion_dead_volume",
                            "combustion_energy", "sensor_gain", "diaphragm_damping",
                            "friction_factor"], progress=False)["verdict"]
    assert sorted(m["label"] for m in v["effects"]) == ["ignition_delay", "sensor_lag:compression"]


def test_a_restart_of_two_that_leaves_no_cell_is_named_over_three_that_leave_one(monkeypatch):
    """Seed 5189 run 93's shape (a residual piston motion and a diaphragm stiffness at 5 kHz
    without command channels): forward selection from the best single spent all three effects
    (held-out shrink 0.87) and left three cells significant, so SPENT made the run unexplained,
    while the restart from the fourth single found the true two, which leave no cell (explained
    0.82), and were refused for their larger misfit. Now the two are named, not confidently
    (CLEAN_RESTART); off, the run is unexplained."""
    script = _three_script(0.87, [("reservoir", "combustion")])
    two = frozenset([PLANT[3], PLANT[1]])
    script.sets[two] = after(0.83)
    cells = [{"sensor": "reservoir", "phase": "combustion", "z": 9.0}]
    sel = _select(script, list(PLANT))
    assert sorted(sel["set"].labels) == sorted(two)
    assert sel["taken_over_capped"] == list(PLANT[:3])
    assert [r["clean"] for r in sel["restarts"] if r["taken"]] == [True]
    v = selection.verdict(sel, 1.0, cells)
    assert sorted(m["label"] for m in v["effects"]) == sorted(two)
    assert not v["confident"] and not any(m["confident"] for m in v["effects"])
    assert all("leaves no cell above its noise floor" in m["reason"] for m in v["effects"])
    monkeypatch.setattr(selection, "CLEAN_RESTART", False)     # switched off
    sel = _select(script, list(PLANT))
    assert sel["set"].labels == list(PLANT[:3]) and sel["taken_over_capped"] is None
    assert selection.verdict(sel, 1.0, cells)["effect"] == "unexplained"


def test_three_that_leave_a_gap_give_way_to_two_that_close_it(monkeypatch):
    """Seed 7741 run 67's shape: forward selection took three effects that close the held-out
    total (0.95) but leave a cell significant, while two others, found by the merge, close 0.90
    and leave no cell: the two are named (MERGE_COMPLETE), although their shrink is more than
    DROP_MIN below the three's. Off, the three stay and SPENT makes the run unexplained."""
    monkeypatch.setattr(selection, "RESTARTS", 0)
    script = _three_script(0.95, [("reservoir", "return")])
    script.sets[frozenset(PLANT[2:4])] = after(0.9)
    sel = _select(script, list(PLANT))
    assert sel["set"].labels == [PLANT[2], PLANT[3]]
    m = sel["merges"][-1]
    assert m["taken"] and m["two_complete"] and not m["set_complete"]
    assert m["shrink"] == pytest.approx(0.9) and m["set_shrink"] == pytest.approx(0.95)
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "return", "z": 9.0}])
    assert [x["label"] for x in v["effects"]] == [PLANT[2], PLANT[3]]
    monkeypatch.setattr(selection, "MERGE_COMPLETE", False)     # switched off
    sel = _select(script, list(PLANT))
    assert sel["set"].labels == list(PLANT[:3]) and not sel["merges"][-1]["taken"]
    v = selection.verdict(sel, 1.0, [{"sensor": "reservoir", "phase": "return", "z": 9.0}])
    assert v["effect"] == "unexplained"
