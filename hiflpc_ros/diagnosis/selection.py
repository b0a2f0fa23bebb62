"""The verdict as a set of effects: forward selection, a backward pass, and each member's share.

Every figure is on held-out cycles (the two folds of engine.prepare); the gap maps come from
gap.GapModel.gap_map. For a set S with nominal gap g0 (the RMS of the 12 cells):

    shrink(S)     = 1 - gap_after(S) / g0         the headline: how far the held-out gap shrinks
    explained(S)  = 1 - misfit(S) / g0            the fold-consistent part (gap.py): what the set
                                                  cannot represent, estimation error removed

Forward selection (the first step is the single-candidate ranking of today's contract):
1. every candidate alone, ranked by its misfit; the best is the first member;
2. while the set has fewer than MAX_EFFECTS members and some cell of its misfit is significant
   (> RESIDUAL_Z floors and > 0.2 % of the swing): every other candidate is fitted on top of
   the set held at its fold-mean values on every used cycle (screening: ranked by how much of
   the set's in-sample cost it removes), the SHORTLIST best are refitted
   jointly with the set's members (every parameter, each fold's fit cycles, fit.refine), and the
   best of those by misfit is added if it raises the held-out shrink by at least ADD_MIN;
   otherwise the selection stops ("adds less than the threshold").
Other starts: the best single candidate need not belong to the best set (an effect can mimic
parts of two true ones better than either does alone). When the set found is not complete
(explains < EXPLAIN_CONFIDENT or leaves a significant cell), forward selection is run again from
each of the next RESTARTS singles (those explaining >= RESTART_MIN_EXPLAINED alone and not in
the set); a set with clearly less misfit (by SWAP_GAIN, and explaining ADD_MIN more) replaces
it; this stops at a complete set. A set of MAX_EFFECTS that leaves a significant cell (SPENT:
unexplained) gives way to a restart's smaller set that leaves none (CLEAN_RESTART), though with
more misfit; its members are never confident (seed 5189 run 93: a friction factor, an offset
jump and a recess, shrink 0.87, three cells left, over the true residual motion and diaphragm
stiffness, shrink 0.83 and no cell; docs/diagnosis.md).
Backward pass: each member's *share* is the held-out shrink it adds when added last, i.e.
shrink(S) - shrink(S without it, refitted); while the smallest share is below DROP_MIN and the set
has two or more members, that member is dropped (the set refitted without it). A member is also
dropped, whatever its share, when the set refitted without it leaves no significant misfit cell
(`needless`): the rule that makes a run with no effect `none` says the data do not ask for it.
In a set that is not complete (it explains < EXPLAIN_CONFIDENT or leaves a significant cell)
the least share is DROP_MIN_INCOMPLETE, not DROP_MIN: held-out cycles guard a share against
fitted noise, but not against a candidate that fits part of a repeatable gap the library cannot
represent (that part is the same on every cycle, so fitting it also shrinks the held-out gap).
Out-of-library runs gave such members shares of 0.023-0.044 beside an unconfident first member
(seed 3863 runs 61 and 91, a compression transducer's quadratic term: an offset jump or a wall
heat loss at 0.023 and 0.028 named in one of a run's forms and not in the other; seed 7307 runs
61, 62, 87, 91: 0.031-0.044), while the true second members of two-effect runs that share less
than 0.05 were in complete sets (0.022-0.048).
The shares count sub-floor cells too; the 16 cycles' own draw of combustion energy (2 % a cycle)
leaves such cells, and a combustion dead volume fitted them beside a true combustion sensor lag
with share 0.16, confident (seed-7307 run 6).
Saturated totals: every threshold above is a fraction of g0, and once a set brings the held-out
total within ADD_MIN of closed (`saturated`: the signed cell sums clip at zero, shrink 1.00 for
every candidate beside it) while single cells are still significant, the totals no longer tell
candidates apart (a compression recess at z 82 beside a combustion offset jump at z 5, seed 4271
run 77; the seed's pair, 6151 runs 83/97: a combustion energy ranked above the true residual
piston motion on sub-noise totals). Then, all three rules together: a step's saturated refits
are ranked by the RMS (in floors) of their misfit over the cells the set leaves significant
(`cells_rms`), and the best is added if it closes CELL_ADD of it (`cells_gain`) though it adds
less than ADD_MIN to the total; in the backward pass a member of a saturated set is kept, whatever
its share, if it closes CELL_ADD of the cells the set without it leaves significant; a swap set
replaces a saturated set only with clearly less misfit over the cells either leaves significant,
and two members are merged into one only if the three do not close CELL_ADD of what the two leave.
Such a member's share of the total is about 0, so it is never confident (its reason says what it
closes).
Runner-ups: for each member, the next SWAP_ALTS other candidates of the step it was chosen at;
the *swap set* (the member replaced by one of them, refitted; the one of least misfit) gives the
member's margin, misfit(swap) / misfit(S) (1 when both explain everything). One alternative was
not enough: step 1's ranking of near-alike effects (diaphragm stiffness, diaphragm damping,
friction factor within 0.05 of each other alone) is not their ranking beside a second member, and
a damping was named confident for a true friction because only the stiffness was tried in its
place (seed-9241 runs 63 and 66). A
swap set with clearly less misfit (margin < 1 - SWAP_GAIN) replaces the set, and the backward
pass and the swaps are repeated (at most SWAP_ROUNDS times): a greedy step can take an effect
that mimics parts of two true ones. The runner-up set is the swap set of least margin.
Inferred timing (no command channels: daq.infer_cycle_starts): the cycle phase is known to
within `phase_resolution_s` only, and an effect parameter the phase moves alike (Param.phase:
the ignition delay) fitted within it is a phase error as likely as the effect. Such a member is
*unresolved*: the backward pass drops it from a set of two or more (the set refitted without
it), and alone it is never confident.
Fewer effects: a set of three is held against every set of two that keeps one of its members and
replaces the other two by one candidate (screened on the kept member, the SHORTLIST refitted
jointly): the best of those replaces it if its held-out shrink is within DROP_MIN of the
three's, as the backward pass drops a member (two effects can together mimic one the greedy
path passed by), or if it is complete where the three are not (MERGE_COMPLETE: seed 7741 run
67, a combustion energy and a residual piston motion; forward selection took a wall heat loss
for the energy, then a check valve leak, and the three closed the total, shrink 1.00, but left
three cells significant, so SPENT made the run `unexplained`, while the true two, found by the
merge, explained 100 % at shrink 0.90 and were refused by the shrink rule alone), and the
backward pass and runner-ups are redone on it (`merges` in the record).
Verdict: `none` when no cell of the nominal gap is significant; the set when it explains at least
EXPLAIN_NAME of the gap and shrinks it by at least NAME_SHRINK (= ADD_MIN, the bar every later
member meets), else `unexplained`. `explained` alone does not name a set: where the two folds'
held-out cycles disagree, the model without any effect "explains" part of the gap too (seed 8513
run 56, an out-of-library exhaust restriction: no candidate closed any of the held-out gap, the
best two fits stayed at their nominal values, shrink 0.000 and explained 0.56 both, and the
first of the tie, an ignition delay, was named; the same run through a DAQ form, run 87, named
a compression recess at its nominal value the same way). In the eleven studies reported to seed 8513, these two are the only named
sets with a shrink below 0.1. A set that has spent the whole budget of effects
(MAX_EFFECTS members) and is still not complete is `unexplained` too (SPENT), its labels kept as
`best_set`: the selection stopped at the cap, not because the gap closed or the next effect added
too little, and none of its members can be confident (each is held to a complete set). In the
eight studies reported before (seeds 3863-9241, 834 runs), the sets of three named without a
confident member were out-of-library runs' (17) and wrong pairs' (6) but one: an effect outside
the library spread over three candidates; named, such a set sat on either side of EXPLAIN_NAME
by the form of the same run (seed 5843 runs 57/87 and 59/99, 4271 runs 57/87: `unexplained` on
the CSV, three unconfident members through a DAQ form). The one in-library set of three held
both true effects and a third (9241 run 83, shrink 0.91). A member is *confident* when the set is complete
(explains >= EXPLAIN_CONFIDENT, no significant misfit cell left), its margin is >= MARGIN and
its share >= DROP_MIN; with one member this is the single-effect rule of before. In a set of
MAX_EFFECTS the share must reach DROP_MIN_INCOMPLETE (CAPPED_SHARE): the selection stopped at
the cap, and a member that closes less than that is how a remainder the library does not hold
is absorbed. In the ten studies reported to seed 7741, 9 members of sets of three had a share
in [DROP_MIN, 0.05): 7 were wrong, one of them confident (7741 run 61, an out-of-library
combustion transducer curvature named confident as gain + offset jump + a wall heat loss at
0.026), and the 2 right ones (5501 runs 69 and 97, 0.048) were unconfident for other reasons.
In sets of two such members were right 16 times of 32, and the bar there stays DROP_MIN.
A member with a parameter fitted to the far bound of its range (not its nominal end) is not
confident, nor is any member fitted jointly beside it (AT_BOUND, at_bound): the data ask for more
of it than the effect holds, as an effect outside the library does through its nearest ones
(seed 8191 run 62).
"""
from __future__ import annotations

import math

from . import sets
from .gap import GAP_SENSORS
from .phases import PHASES

# --- thresholds (docs/diagnosis.md; set on harness seeds 1 and 2) -----------------------------
MAX_EFFECTS = 3
SHORTLIST = 4          # candidates refitted jointly per forward step
ADD_MIN = 0.02         # a candidate is added if it raises the held-out shrink by >= 2 % of g0
DROP_MIN = 0.02        # a member whose share is below 2 % of g0 is dropped
EXPLAIN_NAME = 0.5
EXPLAIN_CONFIDENT = 0.85
MARGIN = 2.0
SWAP_GAIN = 0.1        # a swap set with 10 % less misfit than the set replaces it
SWAP_ROUNDS = 2        # at most twice
RESTARTS = 3           # an incomplete set: forward selection again from the next singles
RESTART_MIN_EXPLAINED = 0.25   # ... that explain at least this much alone
RESIDUAL_Z = 2.5
SIGNIFICANT_MIN = 2e-3
MERGE = True           # a set of three: two members replaced by one that does as well
MERGE_COMPLETE = True  # ... or by one with which the two are complete where the three are not
SWAP_ALTS = 3          # each member of a set of two or more: swapped for the next 3 candidates
NEEDED = True          # a member the set without it does not need (no cell left) is dropped
SPENT = True           # a set of MAX_EFFECTS that is not complete: unexplained, not named
DROP_MIN_INCOMPLETE = 0.05   # ... and in a set that is not complete, one whose share is < 5 %
CELL_ADD = 0.5         # a held-out total within ADD_MIN of closed: a candidate is added (kept)
                       # if it closes half of the cells the set leaves (leaves without it)
CAPPED_SHARE = True    # a member of a set of MAX_EFFECTS: confident only with a share of at
                       # least DROP_MIN_INCOMPLETE
NAME_SHRINK = ADD_MIN  # a set is named only if it shrinks the held-out gap by at least this
                       # much (the bar every member after the first meets: ADD_MIN)
CLEAN_RESTART = True   # a restart's smaller set that leaves no significant cell replaces a set
                       # of MAX_EFFECTS that leaves one; its members are never confident
AT_BOUND = True        # a set with a member whose parameter is fitted to the bound of its range
                       # away from its nominal value: no member is confident (at_bound)
BOUND_TOL = 1e-6       # ... within this fraction of the range (of its log for a log parameter)


def metrics(after: dict, g0: float) -> dict:
    gap, mis = after["total"], after["total_misfit"]
    return {"gap_after": gap, "misfit": mis,
            "shrink": (1.0 - gap / g0) if g0 > 0 else 0.0,
            "explained": (1.0 - mis / g0) if g0 > 0 else 0.0}


def remaining(after: dict) -> list[dict]:
    """Cells whose misfit is still significant, largest first."""
    out = []
    for s in GAP_SENSORS:
        for p in PHASES:
            m, f = after["misfit"][s][p], after["floor"][s][p]
            if m > SIGNIFICANT_MIN and m > RESIDUAL_Z * f:
                out.append({"sensor": s, "phase": p, "nrmse": m, "floor": f,
                            "z": m / max(f, 1e-12)})
    return sorted(out, key=lambda c: -c["nrmse"])


def saturated(T) -> bool:
    """The set's held-out total is within ADD_MIN of closed: the totals (signed cell sums,
    clipped at zero) no longer tell candidates apart, though single cells may still be
    significant."""
    return T.m["shrink"] >= 1.0 - ADD_MIN


def cells_rms(T, cells: list[dict]) -> float:
    """The RMS over `cells` (remaining()'s records) of set T's misfit in units of each cell's
    noise floor (cells of different floors weigh by their significance, not their size)."""
    if not cells:
        return 0.0
    a, f = T.after["misfit"], T.after["floor"]
    return math.sqrt(sum((a[c["sensor"]][c["phase"]] / max(f[c["sensor"]][c["phase"]], 1e-12)) ** 2
                         for c in cells) / len(cells))


def cells_gain(base, T) -> float:
    """The fraction of the misfit (in floors) of the cells `base` leaves significant that T
    closes."""
    cells = remaining(base.after)
    r0 = cells_rms(base, cells)
    return 1.0 - cells_rms(T, cells) / r0 if r0 > 0 else 0.0


def _by_cells(joint: list, S) -> list:
    """A step's refitted sets, best first: when the best saturates the total, the saturated
    ones ranked by what they leave of the cells S leaves significant (then by misfit)."""
    if not joint or not saturated(joint[0]):
        return joint
    cells = remaining(S.after)
    tied = sorted((T for T in joint if saturated(T)),
                  key=lambda T: (cells_rms(T, cells), T.rank_key()))
    return tied + [T for T in joint if not saturated(T)]


def _replaces(S, w) -> bool:
    """A swap set w replaces S: clearly less misfit (margin < 1 - SWAP_GAIN); when both totals
    are saturated, clearly less misfit (in floors) over the cells either leaves significant."""
    if saturated(S) and saturated(w):
        seen, cells = set(), []
        for c in remaining(S.after) + remaining(w.after):
            if (c["sensor"], c["phase"]) not in seen:
                seen.add((c["sensor"], c["phase"]))
                cells.append(c)
        return bool(cells) and cells_rms(w, cells) < (1.0 - SWAP_GAIN) * cells_rms(S, cells)
    return margin_of(S, w) < 1.0 - SWAP_GAIN


def _rank_key(ev: dict):
    a = ev["after"]["signed_ms"]
    return (a["misfit"], a["gap"], "+".join(sets.label(m) for m in ev["members"]))


class SetEval:
    """A fitted set: members, each fold's values (and sigmas), its held-out gap map."""

    def __init__(self, members, values, sigma, after, g0, origin=""):
        self.members = [tuple(m) for m in members]
        self.values = values          # [fold][member] dicts
        self.sigma = sigma
        self.after = after
        self.origin = origin
        self.m = metrics(after, g0)

    @classmethod
    def from_unit(cls, res: dict, g0: float) -> "SetEval":
        fits = res["fits"]
        if res["op"] == "single":
            vals = [[f["values"]] for f in fits]
            sig = [[f["sigma"]] for f in fits]
        elif res["op"] == "conditional":
            # the base's values are those it was held at (filled in by the caller)
            vals = [list(f.get("base_values", [])) + [f["values"]] for f in fits]
            sig = [[{k: None for k in v} for v in f.get("base_values", [])] + [f["sigma"]]
                   for f in fits]
        else:
            vals = [f["values"] for f in fits]
            sig = [f["sigma"] for f in fits]
        return cls(res["members"], vals, sig, res["after"], g0, res["op"])

    @property
    def labels(self) -> list[str]:
        return [sets.label(m) for m in self.members]

    def without(self, i: int) -> tuple[list, list]:
        """(members, [fold][member] values) with member i left out."""
        mem = [m for j, m in enumerate(self.members) if j != i]
        vals = [[v for j, v in enumerate(fv) if j != i] for fv in self.values]
        return mem, vals

    def index_of(self, member) -> int:
        return self.members.index(tuple(member))

    def rank_key(self):
        return _rank_key({"after": self.after, "members": self.members})

    def describe(self) -> dict:
        return {"effects": self.labels, **self.m, "remaining_where": remaining(self.after)}


def _fold_mean(values):
    """Both folds held at the fold-mean values of each member (the screening's base)."""
    n = len(values)
    mean = [{k: sum(values[f][j][k] for f in range(n)) / n for k in values[0][j]}
            for j in range(len(values[0]))]
    return [mean] * n


def _conflicts(member, chosen) -> bool:
    """The same effect on the same sensor, or a plant effect sharing a config key."""
    if tuple(member) in [tuple(m) for m in chosen]:
        return True
    c = sets.candidate(member)
    if c.effect.kind != "plant" or not hasattr(c.effect, "keys"):
        return False
    keys = {k for ks in c.effect.keys.values() for k in ks}
    for m in chosen:
        e = sets.candidate(m).effect
        if e.kind == "plant" and hasattr(e, "keys") and keys & {k for ks in e.keys.values() for k in ks}:
            return True
    return False


def _complete(S: SetEval) -> bool:
    """The set explains the gap: >= EXPLAIN_CONFIDENT and no significant misfit cell left."""
    return S.m["explained"] >= EXPLAIN_CONFIDENT and not remaining(S.after)


def _forward(S: SetEval, g0, members_all, run, show, alternatives, best_pair_sets,
             trace) -> tuple[SetEval, str]:
    """Forward selection from the one-member set S (module docstring, step 2); fills `trace`,
    `alternatives` and `best_pair_sets`; returns (set, why it stopped)."""
    stop = "at most %d effects" % MAX_EFFECTS
    while len(S.members) < MAX_EFFECTS:
        if not remaining(S.after):
            stop = "no cell of the remaining gap is above its noise floor"
            break
        screen = [m for m in members_all if not _conflicts(m, S.members)]
        cond, joint = _screen_and_refit(S.members, S.values, screen, run, g0, show,
                                        f"step {len(S.members) + 1}")
        joint = _by_cells(joint, S)
        best = joint[0]
        gain = best.m["shrink"] - S.m["shrink"]
        cell_gain = cells_gain(S, best) if saturated(best) else None
        rec = {"step": len(S.members) + 1, "candidate": best.labels[-1], "set": best.describe(),
               "adds_shrink": gain,
               "adds_explained": best.m["explained"] - S.m["explained"],
               "shortlist": [dict(j.describe(), effects=j.labels) for j in joint],
               "screened": [{"effect": sets.label(c["members"][-1]),
                             "in_sample_reduction": c["reduction"]}
                            for c in cond[:8]]}
        if cell_gain is not None:
            rec["adds_cells"] = cell_gain
        if gain < ADD_MIN and (cell_gain is None or cell_gain < CELL_ADD):
            rec["added"] = None
            trace.append(rec)
            stop = (f"the next effect ({best.labels[-1]}) adds {gain:.3f} of the held-out gap "
                    f"(< {ADD_MIN})")
            if cell_gain is not None:
                stop += (f" and closes {cell_gain:.2f} of the cells the set leaves significant "
                         f"(< {CELL_ADD})")
            break
        rec["added"] = best.labels[-1]
        trace.append(rec)
        alternatives[best.labels[-1]] = joint[1:] + [_screened_as_set(c, S, g0)
                                                     for c in cond[SHORTLIST:SHORTLIST + 3]]
        if len(best.members) == 2:
            best_pair_sets[tuple(sorted(best.labels))] = best
        S = best
    return S, stop


def unresolved(S: SetEval, i: int, phase_resolution_s: float) -> str | None:
    """Why member i of S cannot be told from an error in the inferred cycle phase (a Param.phase
    value within `phase_resolution_s`), or None."""
    if phase_resolution_s <= 0:
        return None
    c = sets.candidate(S.members[i])
    params, _ = _member_params(S, i)
    for p in c.effect.params:
        if p.phase and p.name in params and abs(params[p.name]) <= phase_resolution_s + 1e-12:
            return (f"its {p.name} of {params[p.name] * 1e3:.2f} ms lies within the inferred "
                    f"timing's resolution ({phase_resolution_s * 1e3:.2f} ms): a phase error "
                    f"of the inferred cycle starts as likely")
    return None


def select(singles: list[dict], g0: float, members_all: list, run, show=None,
           phase_resolution_s: float = 0.0) -> dict:
    """Forward selection, backward pass and runner-ups (module docstring).

    `singles`: the single-candidate units' results, best first (the contract's candidate
    ranking); `members_all`: every (effect, sensor) candidate; `run(units)`: executes units of
    work (sets.run_unit) in order, here or on the task engine; `phase_resolution_s`: the
    inferred timing's resolution (0: the timing was recorded). Returns the selection record."""
    show = show or (lambda *a: None)
    ranked = [SetEval.from_unit(r, g0) for r in singles]
    trace = []
    if not ranked:
        return {"set": None, "steps": [], "backward": [], "swaps": [],
                "phase_resolution_s": phase_resolution_s}
    S = ranked[0]
    alternatives = {S.labels[0]: [r for r in ranked[1:]]}       # step-1 runner-ups, in order
    trace.append({"step": 1, "added": S.labels[0], "set": S.describe(),
                  "shortlist": [dict(r.describe(), effects=r.labels) for r in ranked[:SHORTLIST]]})
    best_pair_sets = {}
    S, stop = _forward(S, g0, members_all, run, show, alternatives, best_pair_sets, trace)
    # --- other starts: the best single alone need not be a member of the best set -----------
    restarts, taken_over_capped = [], None
    if not _complete(S):
        for start in ranked[1:1 + RESTARTS]:
            if start.labels[0] in S.labels or start.m["explained"] < RESTART_MIN_EXPLAINED:
                continue
            show(f"the set found explains {_pct(S.m['explained'])}: forward selection again "
                 f"from {start.labels[0]}")
            alt_trace = [{"step": 1, "added": start.labels[0], "set": start.describe(),
                          "restart": True}]
            alt_alts = {start.labels[0]: [r for r in ranked if r is not start]}
            T, why = _forward(start, g0, members_all, run, show, alt_alts, best_pair_sets,
                              alt_trace)
            # clearly less misfit, by as much as an added effect must bring (once a set that
            # leaves no cell is taken for a capped one, only by another that leaves none)
            better = (T.m["misfit"] < (1.0 - SWAP_GAIN) * S.m["misfit"]
                      and T.m["explained"] - S.m["explained"] >= ADD_MIN
                      and not (taken_over_capped and remaining(T.after)))
            clean = not better and _clean_for_capped(S, T)
            restarts.append({"start": start.labels[0], "set": T.describe(),
                             "taken": better or clean, "clean": clean, "steps": alt_trace})
            if clean:
                taken_over_capped = list(S.labels)
            if better or clean:
                S, stop = T, why
                alternatives.update(alt_alts)
                trace = alt_trace
            if _complete(S):
                break
    # --- backward pass, runner-ups, and swaps that do better ------------------------------
    backward, exchanges = [], []
    singles_by = {r.labels[0]: r for r in ranked}
    for _round in range(1 + SWAP_ROUNDS):
        S, shares = _backward(S, singles_by, best_pair_sets, run, g0, show, backward,
                              phase_resolution_s)
        swaps = _swaps(S, alternatives, ranked, run, g0, show)
        # a greedy step can pick an effect that mimics part of two true ones: a swap set whose
        # misfit is clearly smaller (by SWAP_GAIN) replaces the set, and the pass is repeated
        better = [(w.rank_key(), i, w) for i, w in enumerate(swaps) if w is not None
                  and _replaces(S, w)]
        if not better or _round == SWAP_ROUNDS:
            break
        _, i, w = min(better)
        old, new = S.labels[i], w.labels[-1]
        exchanges.append({"replaced": old, "by": new, "set": w.labels,
                          "misfit_ratio": margin_of(S, w)})
        alternatives[new] = [S] + list(alternatives.get(old, ranked))
        if len(w.members) == 2:
            best_pair_sets[tuple(sorted(w.labels))] = w
        S = w
    # --- fewer effects that do as well: two members replaced by one -------------------------
    merges = []
    if len(S.members) >= 3 and MERGE:
        T, alts = _merge_two(S, members_all, run, g0, show, merges)
        if T is not None:
            alternatives[T.labels[-1]] = alts
            S, shares = _backward(S=T, singles_by=singles_by, pairs=best_pair_sets, run=run,
                                  g0=g0, show=show, log=backward,
                                  phase_resolution_s=phase_resolution_s)
            swaps = _swaps(S, alternatives, ranked, run, g0, show)
    last = backward[-1] if backward and backward[-1]["set"] == S.labels else {}
    return {"set": S, "shares": shares, "cell_shares": last.get("cell_shares", {}),
            "steps": trace, "backward": backward, "swaps": swaps,
            "exchanges": exchanges, "stop": stop, "ranked": ranked, "restarts": restarts,
            "merges": merges, "phase_resolution_s": phase_resolution_s,
            "taken_over_capped": taken_over_capped}


def _clean_for_capped(S: SetEval, T: SetEval) -> bool:
    """A restart's set T replaces S although it leaves more misfit (CLEAN_RESTART): S has
    spent every effect and still leaves a significant cell (SPENT would make it unexplained),
    while T, with fewer members, leaves no cell above its noise floor and would be named."""
    return (CLEAN_RESTART and len(S.members) >= MAX_EFFECTS and bool(remaining(S.after))
            and len(T.members) < len(S.members) and not remaining(T.after)
            and T.m["explained"] >= EXPLAIN_NAME and T.m["shrink"] >= NAME_SHRINK)


def _screen_and_refit(members, values, screen, run, g0, show, what) -> tuple[list, list]:
    """Every candidate of `screen` screened on the set `members` (at the fold-mean of its
    [fold][member] `values`), and the SHORTLIST best refitted jointly with the set: (the screen
    results, best first; the refitted sets, best first)."""
    units = [{"op": "screen", "base": [list(x) for x in members],
              "base_values": _fold_mean(values)[0], "member": list(m)} for m in screen]
    show(f"{what}: screening {len(units)} candidates")
    cond = sorted(run(units), key=lambda r: (-r["reduction"], sets.label(r["members"][-1])))
    short = cond[:SHORTLIST]
    units = [{"op": "joint", "members": [list(x) for x in members] + [list(c["members"][-1])],
              "start": [values[f] + [c["values"]] for f in range(len(values))]} for c in short]
    show(f"{what}: joint refits of {', '.join(sets.label(c['members'][-1]) for c in short)}")
    return cond, sorted((SetEval.from_unit(r, g0) for r in run(units)), key=SetEval.rank_key)


def _merge_two(S: SetEval, members_all, run, g0, show, log) -> tuple[SetEval | None, list]:
    """The best set with two of S's members replaced by one other candidate (each member kept
    in turn, every other candidate screened on it, the SHORTLIST best refitted jointly with it),
    if it does as well held out: its shrink within DROP_MIN of S's (as a member is dropped).
    Two effects can together mimic one that the greedy path passed by (a wall heat loss and a
    combustion energy for a combustion dead volume, both confident: seed-6823 run 97); the
    smaller set is the one to name. Returns (set or None, the other refitted sets: the new member's runner-ups)."""
    best, others = None, []
    for k, keep in enumerate(S.members):
        screen = [m for m in members_all if tuple(m) not in S.members
                  and not _conflicts(m, [keep])]
        _, joint = _screen_and_refit([keep], [[fv[k]] for fv in S.values], screen, run, g0,
                                     show, f"fewer effects on {sets.label(keep)}")
        others += joint
        if joint and (best is None or joint[0].rank_key() < best.rank_key()):
            best = joint[0]
    if best is None:
        return None, []
    ok = best.m["shrink"] >= S.m["shrink"] - DROP_MIN      # the backward pass's own rule
    if ok and saturated(S) and cells_gain(best, S) >= CELL_ADD:
        ok = False     # ... and its cell rule: the three close what the two leave significant
    whole = MERGE_COMPLETE and not _complete(S) and _complete(best)
    log.append({"set": S.labels, "best_two": best.labels, "shrink": best.m["shrink"],
                "explained": best.m["explained"], "set_shrink": S.m["shrink"],
                "set_explained": S.m["explained"], "two_complete": _complete(best),
                "set_complete": _complete(S), "taken": ok or whole})
    ok = ok or whole   # two that explain the gap to its noise, where three leave a gap
    if not ok:
        return None, []
    return best, sorted((T for T in others if T is not best), key=SetEval.rank_key)


def needless(without: SetEval) -> str | None:
    """Why a member is not needed, given the set refitted `without` it: that set leaves no cell
    of the gap above its noise floor (the rule by which a run with no effect is `none`), so the
    member fits only what lies within the noise; or None."""
    if not NEEDED or remaining(without.after):
        return None
    return ("without it no cell of the remaining gap is above its noise floor: what it adds "
            "lies within the noise")


def share_min(S: SetEval) -> float:
    """The least share a member of S keeps its place with: DROP_MIN in a complete set, the
    larger DROP_MIN_INCOMPLETE in one that leaves part of the gap unexplained (module
    docstring: held-out cycles guard against fitting noise, not against fitting a repeatable
    gap the library cannot represent)."""
    return DROP_MIN if _complete(S) else max(DROP_MIN, DROP_MIN_INCOMPLETE)


def _backward(S, singles_by, pairs, run, g0, show, log, phase_resolution_s: float = 0.0):
    """Drop unresolved members and members the set does not need (needless), then members whose
    share is below share_min(S) (the smallest first); (set, shares)."""
    while True:
        if len(S.members) < 2:
            return S, [S.m["shrink"]]     # drop-one of a single member: the nominal model
        drops = _drop_one(S, singles_by, pairs, run, g0, show)
        shares = [S.m["shrink"] - d.m["shrink"] for d in drops]
        why = [unresolved(S, k, phase_resolution_s) or needless(drops[k])
               for k in range(len(S.members))]
        # a saturated total: a member is held by the cells it closes (cells_gain)
        held = [cells_gain(drops[k], S) if saturated(S) else 0.0 for k in range(len(S.members))]
        if any(why):
            i = min((k for k in range(len(shares)) if why[k]), key=lambda k: shares[k])
        else:
            free = [k for k in range(len(shares)) if held[k] < CELL_ADD] or list(range(len(shares)))
            i = min(free, key=lambda k: shares[k])
        least = share_min(S)
        drop = bool(why[i]) or (shares[i] < least and held[i] < CELL_ADD)
        entry = {"set": S.labels, "shares": dict(zip(S.labels, shares)),
                 "dropped": S.labels[i] if drop else None}
        if saturated(S):
            entry["cell_shares"] = dict(zip(S.labels, held))
        if why[i]:
            entry["why"] = why[i]
        elif drop and shares[i] >= DROP_MIN:
            entry["why"] = (f"its share {shares[i]:.3f} is below {least} in a set that "
                            f"explains only {_pct(S.m['explained'])}"
                            + (" and leaves a significant gap" if remaining(S.after) else ""))
        log.append(entry)
        if not drop:
            return S, shares
        S = drops[i]


def _screened_as_set(c: dict, S: SetEval, g0: float) -> SetEval:
    """A screened candidate as an alternative for the swap test: S's values plus its own."""
    vals = [fv + [c["values"]] for fv in S.values]
    sig = [fs + [{k: None for k in c["values"]}] for fs in S.sigma]
    return SetEval(c["members"], vals, sig, S.after, g0, "screen")


def _drop_one(S: SetEval, singles_by, pairs, run, g0, show) -> list[SetEval]:
    """S refitted without each member in turn (S has two members or more)."""
    out: list = [None] * len(S.members)
    units, where = [], []
    for i in range(len(S.members)):
        mem, vals = S.without(i)
        labs = [sets.label(m) for m in mem]
        if len(mem) == 1 and labs[0] in singles_by:
            out[i] = singles_by[labs[0]]      # the single fit of step 1 (grid: its optimum)
        elif tuple(sorted(labs)) in pairs:
            out[i] = pairs[tuple(sorted(labs))]
        else:
            units.append({"op": "joint", "members": [list(m) for m in mem], "start": vals})
            where.append(i)
    if units:
        show(f"backward pass: {len(units)} refits")
        for i, r in zip(where, run(units)):
            out[i] = SetEval.from_unit(r, g0)
    return out


def _swaps(S: SetEval, alternatives, ranked, run, g0, show) -> list[dict]:
    """For each member, the best set (least misfit) with it replaced by one of its step's next
    SWAP_ALTS alternatives, refitted (a set of one: the alternative's own fit)."""
    out, units, where = [None] * len(S.members), [], []
    taken = set(S.labels)
    for i, lab in enumerate(S.labels):
        alts = alternatives.get(lab)
        if alts is None:   # a member that came in at another step's place (after a drop)
            alts = ranked
        limit = 1 if len(S.members) == 1 else SWAP_ALTS
        picked, names = [], set(taken)
        for a in alts:
            if a.labels[-1] not in names:
                names.add(a.labels[-1])
                picked.append(a)
                if len(picked) == limit:
                    break
        if not picked:
            continue
        if len(S.members) == 1:         # the singles are ranked: the first is the best
            out[i] = picked[0]
            continue
        mem, vals = S.without(i)
        for alt in picked:
            new = alt.members[-1]
            j = alt.index_of(new)
            start = [vals[f] + [alt.values[f][j]] for f in range(len(vals))]
            units.append({"op": "joint", "members": [list(m) for m in mem] + [list(new)],
                          "start": start})
            where.append(i)
    if units:
        show(f"runner-ups: {len(units)} refits")
        for i, r in zip(where, run(units)):
            w = SetEval.from_unit(r, g0)
            if out[i] is None or w.rank_key() < out[i].rank_key():
                out[i] = w
    return out


def margin_of(S: SetEval, swap: SetEval | None) -> float:
    """misfit(swap set) / misfit(S), as 1 - explained; two sets that both explain everything
    do equally well (1)."""
    if swap is None:
        return math.inf
    a, b = 1.0 - swap.m["explained"], 1.0 - S.m["explained"]
    if a <= 1e-9 and b <= 1e-9:
        return 1.0
    return a / max(b, 1e-9)


# --- the verdict ---------------------------------------------------------------------------

def at_bound(member, params: dict, cfg) -> list[tuple[str, float, str]]:
    """The parameters of `member` (fitted values `params`, fold mean) that sit at a bound of
    their range other than their nominal value: (name, bound, unit), in spec order. The fit is
    then held by the box, not by the data: the data ask for more of the effect than its range
    holds, which is how an effect outside the library shows through the nearest one (seed 8191
    run 62: a combustion transducer nonlinearity, named confident as gain + offset jump with the
    spark step at -60 kPa, its bound). The mean of the folds is at a bound only if every fold is."""
    c = sets.candidate(member)
    nominal = c.effect.nominal(cfg, c.sensor)
    out = []
    for p in c.effect.param_specs(cfg, c.sensor):
        v, v0 = params.get(p.name), nominal.get(p.name)
        if v is None or p.hi <= p.lo:
            continue
        pos, pos0 = _box_pos(p, v), None if v0 is None else _box_pos(p, v0)
        for end, b in ((0.0, p.lo), (1.0, p.hi)):
            if abs(pos - end) <= BOUND_TOL and (pos0 is None or abs(pos0 - end) > BOUND_TOL):
                out.append((p.name, b, p.unit))
    return out


def _box_pos(p, x: float) -> float:
    """Where x lies in p's range, 0 at lo and 1 at hi (along the log for a log parameter)."""
    if p.log and p.lo > 0:
        return math.log(max(x, p.lo) / p.lo) / math.log(p.hi / p.lo)
    return (x - p.lo) / (p.hi - p.lo)


def _member_params(S: SetEval, i: int) -> tuple[dict, dict]:
    vals = [fv[i] for fv in S.values]
    sigs = [fs[i] for fs in S.sigma]
    mean = {k: float(sum(v[k] for v in vals) / len(vals)) for k in vals[0]}
    sig = {}
    for k in vals[0]:
        ss = [x.get(k) for x in sigs]
        sig[k] = None if any(x is None for x in ss) else float(math.sqrt(sum(x * x for x in ss)) / len(ss))
    return mean, sig


def _pct(x: float) -> str:
    return f"{100 * max(x, 0.0):.0f} %"


def _gap_left(cells: list[dict]) -> str:
    return "leaves a significant gap in " + ", ".join(f"{x['sensor']}/{x['phase']}" for x in cells)


def verdict(sel: dict, g0: float, nominal_cells: list[dict], cfg=None) -> dict:
    """The verdict of a selection record (module docstring); `nominal_cells`: the nominal
    gap's significant cells (none: the verdict is `none`); `cfg`: the config the candidates were
    fitted with, for their ranges (at_bound; None: not checked, as in the scripted tests)."""
    base = {"gap_before": g0, "headline": "shrink: held-out shrink of the accepted set, "
                                          "1 - gap_after / gap_before"}
    if not nominal_cells:
        return {"effect": "none", "shrink": 0.0, "confident": True, "effects": [],
                "remaining_where": [], "gap_after": g0, **base,
                "reason": "every cell of the held-out gap is within its noise floor"}
    S = sel.get("set")
    if S is None:
        return {"effect": "unexplained", "shrink": 0.0, "confident": False, "effects": [],
                "remaining_where": nominal_cells, "gap_after": g0, **base,
                "reason": "no candidates were evaluated"}
    e, sh = S.m["explained"], S.m["shrink"]
    left = remaining(S.after)

    def unexplained(reason: str) -> dict:
        return {"effect": "unexplained", "shrink": sh, "explained": e, "confident": False,
                "effects": [], "best_set": S.labels, "best_candidate": S.labels[0],
                "remaining_where": left or nominal_cells, "gap_after": S.m["gap_after"], **base,
                "reason": reason}

    if e < EXPLAIN_NAME:
        why = (f"the best set found ({' + '.join(S.labels)}) explains only {_pct(e)} of the "
               f"held-out gap")
        if sh >= 0.7:
            why += (f"; its held-out shrink of {sh:.2f} does not mean it closes the gap: the gap "
                    f"is so close to the noise (largest cell z = "
                    f"{max(c['z'] for c in nominal_cells):.1f}) that the noise-corrected gap "
                    f"after the fit is clipped at zero while the part of it both folds agree "
                    f"on (the misfit) is still {_pct(1 - e)} of the gap")
        return unexplained(why)
    if sh < NAME_SHRINK:
        return unexplained(
            f"the best set found ({' + '.join(S.labels)}) shrinks the held-out gap by only "
            f"{sh:.3f} (< {NAME_SHRINK}): it leaves the gap as the model without it does, so it "
            f"names nothing. The {_pct(e)} it explains is the part of the gap on which the two "
            f"folds' held-out cycles disagree (estimation, not a repeatable gap the set "
            f"represents)")
    complete = e >= EXPLAIN_CONFIDENT and not left
    if SPENT and not complete and len(S.members) >= MAX_EFFECTS:
        gap = _gap_left(left) if left else f"explains {_pct(e)} (< {_pct(EXPLAIN_CONFIDENT)})"
        return dict(unexplained(
            f"the best set found uses all {MAX_EFFECTS} effects the selection allows "
            f"({' + '.join(S.labels)}, held-out shrink {sh:.2f}) and still {gap}: the library "
            f"does not hold what the data show, or not within {MAX_EFFECTS} effects"),
            stop=sel.get("stop"))
    # members fitted to a far bound of their range (at_bound): the set's joint fit is held by the
    # box, so no member of it is confident
    fitted = [_member_params(S, i) for i in range(len(S.members))]
    pinned_all = [at_bound(m, fitted[i][0], cfg) if AT_BOUND and cfg is not None else []
                  for i, m in enumerate(S.members)]
    members = []
    for i, m in enumerate(S.members):
        c = sets.candidate(m)
        params, sig = fitted[i]
        swap = sel["swaps"][i] if i < len(sel["swaps"]) else None
        mg = margin_of(S, swap)
        share = sel["shares"][i]
        reasons = []
        if not complete:
            if e < EXPLAIN_CONFIDENT:
                why = f"explains {_pct(e)} (< {_pct(EXPLAIN_CONFIDENT)})"
                if not left:
                    why += (": no cell is above its noise floor, but together the cells below "
                            "their floors hold the rest")
            else:
                why = _gap_left(left)
            reasons.append("the set " + why)
        if mg < MARGIN:
            alt = swap.labels[-1] if swap is not None else "?"
            reasons.append(f"swapped for {alt} the set leaves only {mg:.2f}x its misfit")
        if (CAPPED_SHARE and len(S.members) >= MAX_EFFECTS
                and DROP_MIN <= share < DROP_MIN_INCOMPLETE):
            reasons.append(f"in a set that uses all {MAX_EFFECTS} effects its share is "
                           f"{share:.3f} (< {DROP_MIN_INCOMPLETE})")
        if share < DROP_MIN:
            why = f"its share is {share:.3f} (< {DROP_MIN})"
            cs = sel.get("cell_shares", {}).get(c.label, 0.0)
            if cs >= CELL_ADD:
                why += (f": the total without it is within {ADD_MIN} of closed, but it closes "
                        f"{_pct(cs)} of the misfit of the cells left significant without it")
            reasons.append(why)
        phase = unresolved(S, i, sel.get("phase_resolution_s", 0.0))
        if phase:
            reasons.append(phase)
        pinned = pinned_all[i]
        for name, b, unit in pinned:
            reasons.append(f"its {name} is fitted to the bound of its range ({b:g} {unit}".rstrip()
                           + "): the data ask for more of it than the effect holds")
        held = [S.labels[j] for j, pj in enumerate(pinned_all) if pj and j != i]
        if held:
            reasons.append(f"it is fitted beside {', '.join(held)}, held by the bound of its range")
        if sel.get("taken_over_capped"):
            reasons.append(f"the set was taken, as it leaves no cell above its noise floor, "
                           f"over {' + '.join(sel['taken_over_capped'])}, which leaves less misfit but "
                           f"a significant cell with all {MAX_EFFECTS} effects")
        row = {"effect": c.effect.id}
        if c.sensor:
            row["sensor"] = c.sensor
        row.update({"label": c.label, "kind": c.effect.kind, "params": params,
                    "uncertainty": sig, "share": share, "confident": not reasons,
                    "at_bound": [name for name, _, _ in pinned],
                    "runner_up": swap.labels[-1] if swap is not None else None,
                    "margin": min(mg, 1e3), "reason": "; ".join(reasons)})
        members.append(row)
    first = members[0]
    conf = all(m["confident"] for m in members)
    out = {"effect": first["effect"]}
    if first.get("sensor"):
        out["sensor"] = first["sensor"]
    names = " + ".join(m["label"] for m in members)
    if conf:
        reason = (f"{names} closes {sh:.2f} of the held-out gap (explains {_pct(e)}), "
                  f"and what is left is noise")
    else:
        bits = [f"{m['label']}: {m['reason']}" for m in members if m["reason"]]
        reason = (f"{names} closes {sh:.2f} of the held-out gap (explains {_pct(e)}); "
                  "not confident: " + "; ".join(bits))
    swaps = [(margin_of(S, w), w) for w in sel["swaps"] if w is not None]
    runner_set = None
    if swaps:
        mg, w = min(swaps, key=lambda t: t[0])
        runner_set = {"effects": w.labels, **w.m, "margin": min(mg, 1e3)}
    out.update({"shrink": sh, "explained": e, "confident": conf,
                "runner_up": first["runner_up"], "margin": first["margin"],
                "params": first["params"], "uncertainty": first["uncertainty"],
                "effects": members, "gap_after": S.m["gap_after"], **base,
                "remaining_where": left, "runner_up_set": runner_set,
                "stop": sel.get("stop"), "reason": reason})
    return out
