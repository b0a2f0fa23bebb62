"""The withheld-effect study: does `diagnose` find an effect it is not told about?

    python -m hiflpc_ros.diagnosis.harness --runs 3            # the full study (docs/diagnosis_validation.md)
    python -m hiflpc_ros.diagnosis.harness --small             # the CI-sized one

Each run simulates 16 cycles with one candidate effect switched on at a random magnitude
within its bounds (`Effect.draw`; sensor effects on a sensor chosen in turn), realistic sensor
noise and cycle-to-cycle variation (synth.py), writes it as the rig's CSV, and hands the file to
`diagnose` without the effect's name. Null runs have no effect; out-of-library runs have an
effect the library does not contain (OUT_OF_LIBRARY). For every run it records the verdict,
`where`, the held-out shrink, and two references computed from the withheld truth:
- where_true: the largest cell of the same run's gap with ideal sensors (the effect and the
  cycle-to-cycle spread as in the data, no sensor noise); `where` is counted right when the
  diagnosed cell holds at least 80 % of that largest cell's gap (near-ties: a persistent offset
  is alike in all four phases of its sensor);
- shrink_oracle: the held-out shrink of the true effect at its true magnitude (what a perfect
  fit would achieve on the same noisy data).
Runs through a DAQ's format (DAQ_FORMS) are forms of runs that are also in the study as the
rig's 10 kHz Pa CSV; a form that starts mid-operation also has a same-cycles control (the CSV
cut where the form starts: same_cycles_controls), which parts what the reader does from what
the cycles the form lacks do.
Writes docs/diagnosis_validation.md and .json: the confusion matrix, the targets, the shrink
estimates.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.config import load_config
from . import effects as fx
from . import synth
from .data import load_csv
from .engine import diagnose, prepare
from .gap import argmax_cell


# `where` counts as right (tolerant) if the diagnosed cell holds at least this fraction of the
# largest cell of the noise-free gap (a persistent sensor offset spreads alike over all phases
# of its sensor: which of four equal cells is largest is then a coin toss)
WHERE_TOLERANCE = 0.8


# --- effects outside the library -------------------------------------------------------------

def _ool_exhaust(rng, cfg):
    return {"area_factor": float(rng.uniform(0.1, 0.3))}


def _ool_intake(rng, cfg):
    return {"area_factor": float(rng.uniform(0.04, 0.15))}


def _ool_nonlinear(rng, cfg):
    sensor = str(rng.choice(["combustion", "compression"]))
    k = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.3))
    return {"sensor": sensor, "k": k}


def _nonlinearity(sensor, k, p_atm):
    from ..core.channels import SENSOR_INDEX
    idx = SENSOR_INDEX[sensor]
    ref = fx.REFERENCE_PA[sensor]

    def fn(i, t_s, true, commands, x):
        if i != idx:
            return x
        return x + k * (x - p_atm) ** 2 / ref
    return fn


class OutOfLibrary:
    """An effect the library does not contain: `draw(rng, cfg)` its parameters, `build(params,
    cfg)` the run's config overrides and sensor transforms; `nearest(params)`: the in-library
    candidate that represents most of it (or None), whose misfit must be significant (the draw is
    redone until it is: draw_out_of_library)."""

    def __init__(self, draw, build, text, nearest=None):
        self.draw, self.build, self.text, self.nearest = draw, build, text, nearest


OUT_OF_LIBRARY = {
    "exhaust_restriction": OutOfLibrary(
        _ool_exhaust, lambda v, cfg: {"overrides": {"valves.exh_area_m2":
                                                    cfg["valves.exh_area_m2"] * v["area_factor"]}},
        "exhaust valve area 10-30 % of nominal"),
    "intake_restriction": OutOfLibrary(
        _ool_intake, lambda v, cfg: {"overrides": {"valves.int_area_m2":
                                                   cfg["valves.int_area_m2"] * v["area_factor"]}},
        "intake check valve area 4-15 % of nominal"),
    "sensor_nonlinearity": OutOfLibrary(
        _ool_nonlinear,
        lambda v, cfg: {"transforms": [_nonlinearity(v["sensor"], v["k"], cfg["gas.p_atm_pa"])]},
        "quadratic transducer nonlinearity, 15-30 % of the reference pressure at (p - p_atm) = "
        "reference, redrawn until what the sensor's calibration gain and offset leave of it is "
        "significant (docs/diagnosis.md)",
        nearest=lambda v: ("sensor_gain", v["sensor"])),
}


# --- the plan -----------------------------------------------------------------------------------

# The DAQ formats the study writes runs through (synth.write_daq_csv): each is a form of a run
# that is also in the study as the rig's 10 kHz Pa CSV, so the two verdicts can be compared.
DAQ_FORMS = (
    {"name": "5 kHz, kPa gauge, time in ms, commands 0/1", "rate_hz": 5000.0,
     "gauge": ["combustion", "compression"], "time_unit": "ms", "commands": True},
    {"name": "20 kHz, psi and bar, time in s, commands in volts", "rate_hz": 20000.0,
     "units": {"compression": "psi", "reservoir": "bar"}, "gauge": ["compression"],
     "time_unit": "s", "commands": True, "volts": True},
    {"name": "5 kHz, psi gauge, no command channels", "rate_hz": 5000.0,
     "units": {"combustion": "psi", "compression": "psi"}, "gauge": ["combustion", "compression"],
     "time_unit": "ms", "commands": False},
    {"name": "10 kHz, kPa, no command channels, mid-operation", "rate_hz": 10000.0,
     "time_unit": "ms", "commands": False, "start_s": 0.37},
    {"name": "20 kHz, kPa gauge, commands, mid-operation", "rate_hz": 20000.0,
     "gauge": ["combustion"], "time_unit": "ms", "commands": True, "start_s": 0.61},
    {"name": "5 kHz, kPa, no command channels, mid-operation", "rate_hz": 5000.0,
     "time_unit": "s", "commands": False, "start_s": 0.13},
    {"name": "5 kHz, kPa, commands 0/1, no buffer sensor", "rate_hz": 5000.0,
     "time_unit": "ms", "commands": True,
     "sensors": ("combustion", "compression", "reservoir")},
)

# A DAQ form that starts mid-operation holds fewer cycles than the CSV it is compared with (the
# cycles before its first cycle start; its first cycle is compared after the replay's pre-roll,
# while the CSV's first, from rest, is its warm-up). Its *same-cycles
# control* is the 10 kHz Pa CSV of the same run with its command channels, cut where the form
# starts: the form against its control is what the reader and the form's rate, units and
# channels do, the control against the CSV what the cycles the form does not hold do
# (same_cycles_controls).
def control_form(form: dict) -> dict:
    return {"name": f"control: 10 kHz Pa, commands, from {form['start_s']:g} s (the cycles of "
                    f"'{form['name']}')", "rate_hz": 10000.0, "time_unit": "s", "commands": True,
            "start_s": form["start_s"]}


def same_cycles_controls(runs: list[dict]) -> list[dict]:
    """`runs` with a same-cycles control (control_form) appended for each run through a DAQ
    form that starts mid-operation; a control's `control_for` is that run's id. Controls come
    last, so the other runs keep their ids; summarise keeps them out of every other figure."""
    out = list(runs)
    for r in runs:
        if r.get("form") and "start_s" in r["form"]:
            out.append({**r, "form": control_form(r["form"]), "control_for": r["id"],
                        "id": len(out)})
    return out


def split_controls(recs: list[dict]) -> tuple[list[dict], dict]:
    """The study's records without the same-cycles controls, and the controls by the id of the
    form they control."""
    return ([r for r in recs if r.get("control_for") is None],
            {r["control_for"]: r for r in recs if r.get("control_for") is not None})


# the kinds of planned run, in the plan's order, with the name a report gives each
KINDS = {"library": "one effect", "pair": "two effects", "null": "null",
         "out_of_library": "out of library"}
PAIR_TYPES = ("plant x plant", "plant x sensor", "sensor x sensor")
SEED_PAIR = (("residual_piston_motion", None), ("sensor_dead_volume", "compression"))


def _member(eff, sensor, params):
    return {"effect": eff.id, "sensor": sensor, "params": params}


def _draw_pair(rng, cfg, kind: str) -> list[dict]:
    plant = [e for e in fx.BUILTIN_IDS if fx.get_effect(e).kind == "plant"]
    sensor = [e for e in fx.BUILTIN_IDS if fx.get_effect(e).kind == "sensor"]
    pools = {"plant x plant": (plant, plant), "plant x sensor": (plant, sensor),
             "sensor x sensor": (sensor, sensor)}[kind]
    while True:
        a = fx.get_effect(str(rng.choice(pools[0])))
        b = fx.get_effect(str(rng.choice(pools[1])))
        sa = str(rng.choice(a.sensors)) if a.kind == "sensor" else None
        sb = str(rng.choice(b.sensors)) if b.kind == "sensor" else None
        if (a.id, sa) != (b.id, sb):
            return [{"effect": a.id, "sensor": sa}, {"effect": b.id, "sensor": sb}]


def plan(runs_per_effect: int, null_runs: int, ool_runs: int, seed: int = 0,
         effect_ids=None, pairs_per_type: int = 0, seed_pairs: int = 0,
         daq_forms: int = 0) -> list[dict]:
    """The list of runs: truth, parameters and seed of each (module docstring). DAQ forms are
    spread over the other runs: a single-effect run, a pair, a null and an out-of-library run
    in turn, each format of DAQ_FORMS in turn."""
    cfg = load_config()
    rng = np.random.default_rng(seed)
    out = []
    lib = fx.library()
    ids = list(effect_ids) if effect_ids is not None else list(fx.BUILTIN_IDS)
    for eid in ids:
        e = lib[eid]
        for i in range(runs_per_effect):
            sensor = e.sensors[(i + len(out)) % len(e.sensors)] if e.kind == "sensor" else None
            vals = e.draw(rng, cfg, sensor)
            out.append({"kind": "library", "effect": eid, "sensor": sensor, "params": vals,
                        "members": [_member(e, sensor, vals)]})
    for i in range(null_runs):
        out.append({"kind": "null", "effect": "none", "sensor": None, "params": {}, "members": []})
    for name in OUT_OF_LIBRARY:
        for i in range(ool_runs):
            out.append({"kind": "out_of_library", "effect": name, "sensor": None,
                        "params": {"draw_seed": int(rng.integers(1 << 30))}, "members": []})
    for kind in PAIR_TYPES:
        for i in range(pairs_per_type):
            mem = _draw_pair(rng, cfg, kind)
            out.append({"kind": "pair", "pair_type": kind, "sensor": None, "params": {},
                        "effect": "+".join(_lab(m) for m in mem), "members": mem,
                        "draw_seed": int(rng.integers(1 << 30))})
    for i in range(seed_pairs):
        mem = [{"effect": e, "sensor": s} for e, s in SEED_PAIR]
        out.append({"kind": "pair", "pair_type": "seed pair", "sensor": None, "params": {},
                    "effect": "+".join(_lab(m) for m in mem), "members": mem,
                    "draw_seed": int(rng.integers(1 << 30)),
                    "seed_case": "residual piston motion + sensor recess (ch. 6.5)"})
    for j, r in enumerate(out):
        r["seed"] = seed * 100003 + j + 1
        r["id"] = j
        r["form"] = None
    order = tuple(KINDS)
    bases = {k: [r for r in out if r["kind"] == k] for k in order}
    picks = {k: list(rng.permutation(len(bases[k]))) for k in order}
    n0 = len(out)
    for i in range(daq_forms):
        k = order[i % len(order)]
        if not bases[k]:
            continue
        base = bases[k][int(picks[k][(i // len(order)) % len(bases[k])])]
        form = dict(DAQ_FORMS[i % len(DAQ_FORMS)])
        r = {**base, "form": form, "base": base["id"], "id": n0 + i}
        out.append(r)
    return same_cycles_controls(out)


def _lab(m: dict) -> str:
    return m["effect"] + (f":{m['sensor']}" if m.get("sensor") else "")


def small_plan() -> list[dict]:
    """The CI-sized study: one plant effect, one sensor effect, a null run, an out-of-library
    run, the two seed cases (residual piston motion; the compression sensor's recess), the
    seed's pair together, and one run through a DAQ's format (5 kHz, psi, no command channels,
    mid-operation) beside its 10 kHz Pa CSV, and that CSV cut where the form starts (its
    same-cycles control)."""
    L = "library"
    # (seed 9002 until the pre-roll: its form, holding one cycle more, then put an unconfident
    # wall heat loss at share 0.06 beside the lag, a combustion-phase cell at z 2.8 after the lag
    # through the 5 kHz form without commands; seed 9022 does it at 0.2 with or without the
    # pre-roll, docs/diagnosis.md, Limits; on 9012 the CSV, the form and its control name the
    # lag alone, confident)
    lag = {"kind": L, "effect": "sensor_lag", "sensor": "combustion", "params": {"tau_s": 1e-3},
           "seed": 9012}
    runs = [
        {"kind": L, "effect": "reservoir_leak", "sensor": None, "params": {"area_m2": 8e-8}, "seed": 9001},
        lag,
        {"kind": "null", "effect": "none", "sensor": None, "params": {}, "seed": 9003},
        {"kind": "out_of_library", "effect": "intake_restriction", "sensor": None,
         "params": {"draw_seed": 5}, "seed": 9004},
        {"kind": L, "effect": "residual_piston_motion", "sensor": None, "params": {"flow_m3_s": 2e-4},
         "seed": 9005, "seed_case": "injection-phase combustion pressure"},
        {"kind": L, "effect": "sensor_dead_volume", "sensor": "compression",
         "params": {"v_seal_m3": 9e-6, "squeeze_per_ml": 0.08}, "seed": 9006,
         "seed_case": "late-stroke compression spike"},
        {"kind": "pair", "pair_type": "seed pair", "effect": "residual_piston_motion+"
         "sensor_dead_volume:compression", "sensor": None, "params": {},
         "members": [{"effect": "residual_piston_motion", "sensor": None,
                      "params": {"flow_m3_s": 1.5e-4}},
                     {"effect": "sensor_dead_volume", "sensor": "compression",
                      "params": {"v_seal_m3": 9e-6, "squeeze_per_ml": 0.1}}],
         "seed": 9007, "seed_case": "residual piston motion + sensor recess (ch. 6.5)"},
    ]
    for j, r in enumerate(runs):
        r.setdefault("members", [{"effect": r["effect"], "sensor": r["sensor"],
                                  "params": r["params"]}] if r["kind"] == L else [])
        r["id"], r["form"] = j, None
    runs.append({**lag, "id": len(runs), "base": 1,
                 "form": {"name": "5 kHz, psi gauge, no command channels, mid-operation",
                          "rate_hz": 5000.0, "units": {"combustion": "psi", "compression": "psi"},
                          "gauge": ["combustion", "compression"], "time_unit": "ms",
                          "commands": False, "start_s": 0.37}})
    return same_cycles_controls(runs)


# --- one run -----------------------------------------------------------------------------------

def active_effects(members, cfg) -> list:
    """The effects of planned members ({effect, sensor, params}), checked, ready to install."""
    out = []
    for m in members:
        eff = fx.get_effect(m["effect"])
        out.append(fx.ActiveEffect(eff, eff.check(m["params"], cfg, m["sensor"]), m["sensor"]))
    return out


def _build(spec: dict, cfg):
    """(effects, overrides, transforms, reported params) of a planned run (pairs and
    out-of-library runs: drawn)."""
    if spec["kind"] in ("library", "pair"):
        return active_effects(spec["members"], cfg), {}, [], spec["params"]
    if spec["kind"] == "null":
        return [], {}, [], {}
    ool = OUT_OF_LIBRARY[spec["effect"]]
    v = spec.get("ool") or ool.draw(np.random.default_rng(spec["params"]["draw_seed"]), cfg)
    d = ool.build(v, cfg)
    return [], d.get("overrides", {}), d.get("transforms", []), v


def _max_z(g: dict, floor: dict) -> float:
    """The largest cell of a gap map in units of the study's noise floor (cells above 0.2 % of
    the swing)."""
    zs = [g[s][p] / max(floor[s][p], 1e-12) for s in g for p in g[s] if g[s][p] > 2e-3]
    return max(zs) if zs else 0.0


def _null_floor(cycles: int, cfg, seed: int) -> dict:
    """The noise floor map of a null run like the study's (for 'alone significant')."""
    block = synth.simulate_run(cycles, [], cfg, seed=seed)
    ctx = prepare(synth.as_run(block), cfg)
    return ctx.gm.gap_map(ctx.nominal_cols)["floor"]


def _alone_significant(member: dict, cycles: int, cfg, seed: int, floor: dict) -> tuple[bool, float]:
    """Whether one effect alone, noise-free (the study's cycle-to-cycle spread), leaves a cell
    above 2.5 x the study's noise floor (and 0.2 % of the swing): (yes, largest z)."""
    block = synth.simulate_run(cycles, active_effects([member], cfg), cfg, seed=seed, noise={})
    ctx = prepare(synth.as_run(block), cfg)
    z = _max_z(ctx.gm.gap_map(ctx.nominal_cols)["gap"], floor)
    return z > 2.5, z


def _beyond_nearest(spec: dict, v: dict, cycles: int, cfg, floor: dict) -> float:
    """What the library leaves of an out-of-library draw `v` near its nearest candidate: the
    least, over that candidate alone and beside each other candidate of the library (refitted
    jointly, as `diagnose` refits a set), of the largest z (study's noise floor) of the held-out
    gap, noise-free. A quadratic compression transducer at k = 0.17 leaves z 2.9 beside its
    calibration gain alone and 1.7 with a pump valve discharge beside the gain (seed 4271 run 60;
    named confident as gain + combustion energy at the study's noise)."""
    from . import sets
    ool = OUT_OF_LIBRARY[spec["effect"]]
    d = ool.build(v, cfg)
    block = synth.simulate_run(cycles, [], cfg, seed=spec["seed"], noise={},
                               overrides=d.get("overrides", {}), transforms=d.get("transforms", []))
    ctx = prepare(synth.as_run(block), cfg)
    near = ool.nearest(v)
    alone = sets.unit_single(ctx, near)
    z = _max_z(alone["after"]["gap"], floor)
    start = [f.values for f in alone["fits"]]
    for c in fx.candidates():
        other = (c.effect.id, c.sensor)
        if other == tuple(near) or z <= 2.5:
            continue
        nom = c.effect.nominal(cfg, c.sensor)
        joint = sets.unit_joint(ctx, [near, other], [[s0, nom] for s0 in start])
        z = min(z, _max_z(joint["after"]["gap"], floor))
    return z


def draw_out_of_library(spec: dict, cycles: int, cfg) -> dict:
    """The out-of-library effect's parameters (OutOfLibrary.draw), redrawn (up to 6 times) until
    what its nearest in-library candidate leaves is significant at the study's noise (z > 2.5),
    as a pair is redrawn until each member alone is: a draw that a library effect represents to
    within the noise is not out of the library for these data. The params carry that z."""
    ool = OUT_OF_LIBRARY[spec["effect"]]
    rng = np.random.default_rng(spec["params"]["draw_seed"])
    if ool.nearest is None:
        return ool.draw(rng, cfg)
    floor = _null_floor(cycles, cfg, spec["seed"])
    best = None
    for i in range(6):
        v = ool.draw(rng, cfg)
        z = _beyond_nearest(spec, v, cycles, cfg, floor)
        if best is None or z > best[1]:
            best = ({**v, "beyond_nearest_z": z, "draws": i + 1}, z)
        if z > 2.5:
            break
    return best[0]


def _run_floor(cycles: int, effects, cfg, seed: int, overrides=None, transforms=None) -> dict:
    """The noise floor map of the run itself (its effects, the study's noise and seed): an effect
    can raise the cycle-to-cycle scatter of the cells it shows in above a null run's."""
    block = synth.simulate_run(cycles, effects, cfg, seed=seed, overrides=overrides or {},
                               transforms=transforms or [])
    ctx = prepare(synth.as_run(block), cfg)
    return ctx.gm.gap_map(ctx.nominal_cols)["floor"]


def _pair_z(members: list[dict], cycles: int, cfg, seed: int) -> tuple[list[float], float]:
    """(beside, together) of a pair, in units of the pair run's own noise floor (_run_floor),
    noise-free: for each member the largest z of the gap between the pair's data and the model
    with only the other member at its true values (what the member shows of itself beside the
    other), and the largest z of the pair's gap against the nominal model (what the two show
    together: two effects can cancel where each alone and each beside the other shows)."""
    effs = active_effects(members, cfg)
    floor = _run_floor(cycles, effs, cfg, seed)
    block = synth.simulate_run(cycles, effs, cfg, seed=seed, noise={})
    ctx = prepare(synth.as_run(block), cfg)
    out = []
    for i in range(len(members)):
        rest = [(fx.Candidate(fx.get_effect(m["effect"]), m["sensor"]),
                 fx.get_effect(m["effect"]).check(m["params"], cfg, m["sensor"]))
                for j, m in enumerate(members) if j != i]
        out.append(_max_z(ctx.gm.gap_map(ctx.set_cols(rest))["gap"], floor))
    return out, _max_z(ctx.gm.gap_map(ctx.nominal_cols)["gap"], floor)


def draw_pair_magnitudes(spec: dict, cycles: int, cfg) -> list[dict]:
    """Magnitudes for a pair (Effect.draw): each member redrawn (up to 6 times) until it alone is
    significant at the study's noise, and the pair redrawn (up to 4 times) until each member is
    also significant beside the other at its true values (a member the other hides cannot be
    named from any data: seed 4271 run 74, a compression recess at z 52 alone, z 2.7 beside a
    wall heat loss at its true value on a null run's floor, 1.0 +- 0.6 on the floors of twelve
    noise draws of the pair run itself), and until the two together show against the nominal
    model (a diaphragm damping and a lower friction factor cancelled to no significant cell,
    each at z 25 and 18 beside the other: seed 6607 run 63, `none`). The members with params,
    alone_z, beside_z, together_z and pair_draws (the attempt kept)."""
    rng = np.random.default_rng(spec["draw_seed"])
    floor = _null_floor(cycles, cfg, spec["seed"])
    pick = None
    for attempt in range(4):
        out = []
        for m in spec["members"]:
            eff = fx.get_effect(m["effect"])
            best = None
            for _ in range(6):
                vals = eff.draw(rng, cfg, m["sensor"])
                ok, z = _alone_significant({**m, "params": vals}, cycles, cfg, spec["seed"], floor)
                if best is None or z > best[1]:
                    best = (vals, z)
                if ok:
                    break
            out.append({**m, "params": best[0], "alone_z": best[1]})
        beside, together = _pair_z(out, cycles, cfg, spec["seed"])
        out = [{**m, "beside_z": z, "together_z": together, "pair_draws": attempt + 1}
               for m, z in zip(out, beside)]
        score = min(min(beside), together)
        if pick is None or score > pick[0]:
            pick = (score, out)
        if score > 2.5:
            break
    return pick[1]


def signature_where(spec: dict, cycles: int, cfg) -> tuple[str, str, dict]:
    """The largest cell of the run's gap without sensor noise: the same run (effects, magnitude,
    cycle-to-cycle spread) with ideal sensors, against the nominal replay."""
    effs, ov, tr, _ = _build(spec, cfg)
    block = synth.simulate_run(cycles, effs, cfg, seed=spec["seed"], noise={},
                               c2c=synth.DEFAULT_C2C, overrides=ov, transforms=tr)
    ctx = prepare(synth.as_run(block), cfg)
    gm = ctx.gm.gap_map(ctx.nominal_cols)
    s, p, _ = argmax_cell(gm["gap"])
    return s, p, gm["gap"]


def write_form(block, form: dict, d: str, cfg) -> tuple[str, str]:
    """The run `block` written through a DAQ form (DAQ_FORMS) into directory d: the paths of
    the DAQ's CSV and of its map."""
    import yaml
    kw = {k: form[k] for k in ("rate_hz", "units", "gauge", "time_unit", "commands", "start_s",
                               "volts", "sensors") if k in form}
    path, mpath = os.path.join(d, "daq.csv"), os.path.join(d, "map.yaml")
    m = synth.write_daq_csv(block, path, p_atm_pa=cfg["gas.p_atm_pa"], **kw)
    with open(mpath, "w", encoding="utf-8") as fh:
        yaml.safe_dump(m, fh)
    return path, mpath


def load_form(block, form: dict, d: str, cfg):
    """The run `block` written through a DAQ form (DAQ_FORMS) into directory d, read back."""
    from . import daq
    return daq.load_run(*write_form(block, form, d, cfg), cfg)


def run_one(spec: dict, cycles: int = 16, workdir: str | None = None, fit_effort: int = 1) -> dict:
    """One planned run: simulated, written (CSV or a DAQ form), diagnosed without the truth
    (`fit_effort`: engine.diagnose's), and scored against it (module docstring)."""
    cfg = load_config()
    t0 = time.perf_counter()
    spec = dict(spec)
    if spec["kind"] == "pair" and any("params" not in m for m in spec["members"]):
        spec["members"] = draw_pair_magnitudes(spec, cycles, cfg)
    if spec["kind"] == "out_of_library" and "ool" not in spec:
        spec["ool"] = draw_out_of_library(spec, cycles, cfg)
    effs, ov, tr, params = _build(spec, cfg)
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        block = synth.simulate_run(cycles, effs, cfg, seed=spec["seed"], overrides=ov,
                                   transforms=tr)
        if spec.get("form"):
            run = load_form(block, spec["form"], d, cfg)
        else:
            path = os.path.join(d, "run.csv")
            synth.write_csv(block, path)
            run = load_csv(path)
        t1 = time.perf_counter()
        res = diagnose(run, cfg, progress=False, keep=True, fit_effort=fit_effort)
    t2 = time.perf_counter()
    v = res["verdict"]
    rec = {k: spec.get(k) for k in ("id", "kind", "effect", "sensor", "seed", "pair_type",
                                    "seed_case", "base", "control_for")}
    rec["form"] = spec["form"]["name"] if spec.get("form") else None
    rec["params_true"] = params if spec["kind"] != "pair" else \
        [{"effect": _lab(m), "params": m["params"], "alone_z": m.get("alone_z"),
          "beside_z": m.get("beside_z"), "together_z": m.get("together_z")}
         for m in spec["members"]]
    rec["truth_set"] = sorted(_lab(m) for m in spec.get("members", []))
    rec["verdict"] = v["effect"]
    rec["verdict_sensor"] = v.get("sensor")
    rec["confident"] = bool(v.get("confident"))
    rec["verdict_set"] = [m["label"] for m in v.get("effects", [])]
    rec["members_confident"] = [bool(m["confident"]) for m in v.get("effects", [])]
    rec["shares"] = [m["share"] for m in v.get("effects", [])]
    rec["members_at_bound"] = [m.get("at_bound", []) for m in v.get("effects", [])]
    rec["verdict_params"] = [{"params": m["params"], "uncertainty": m["uncertainty"]}
                             for m in v.get("effects", [])]
    rec["shrink"] = v.get("shrink")
    rec["where"] = [res["where"]["sensor"], res["where"]["phase"]]
    rec["significant_cells"] = [(c["sensor"], c["phase"], c["z"]) for c in res["where"]["significant_cells"]]
    rec["gap_total"] = res["gap_total"]
    rec["diagnose_s"] = t2 - t1
    rec["generate_s"] = t1 - t0
    rec["timing"] = res["data"].get("timing")
    fold = res["cycles"]["folds"][0]
    rec["cycles_used"] = sorted(fold["fit"] + fold["held_out"])
    rec["top"] = [(c["label"], c["shrink"], c["explained"]) for c in res["candidates"][:3]]
    rec["candidates"] = [{k: c.get(k) for k in ("label", "effect", "sensor", "shrink", "explained",
                                                 "gap_after", "misfit", "misfit_significant")}
                         for c in res["candidates"]]
    rec["selection"] = {"stop": res["selection"]["stop"],
                        "steps": [{"added": st.get("added"), "candidate": st.get("candidate"),
                                   "adds_shrink": st.get("adds_shrink")}
                                  for st in res["selection"]["steps"]],
                        "backward": res["selection"]["backward"],
                        "taken_over_capped": res["selection"].get("taken_over_capped")}
    rec["gap_map"] = res["gap"]
    rec["floor_map"] = res["noise_floor"]
    form = bool(spec.get("form"))
    if spec["kind"] == "null" or form:
        rec["where_true"] = [None, None] if spec["kind"] == "null" else None
    else:
        s, p, sig = signature_where(spec, cycles, cfg)
        rec["where_true"] = [s, p]
        ws, wp = rec["where"]
        rec["signature"] = sig
        rec["where_tolerant"] = bool(ws is not None and sig[ws][wp] >= WHERE_TOLERANCE * sig[s][p])
    rec["shrink_oracle"] = None
    rec["params_fit"] = rec["sigma_fit"] = None
    if spec["kind"] in ("library", "pair") and not form:
        internal = res["_internal"]
        ctx = internal["ctx"]
        mem = [(fx.Candidate(fx.get_effect(m["effect"]), m["sensor"]),
                fx.get_effect(m["effect"]).check(m["params"], cfg, m["sensor"]))
               for m in spec["members"]]
        after = ctx.gm.gap_map(ctx.set_cols(mem))
        g0 = internal["before"]["total"]
        rec["shrink_oracle"] = 1.0 - after["total"] / g0 if g0 > 0 else 0.0
    if spec["kind"] == "library":
        row = next(r for r in res["candidates"] if r["effect"] == spec["effect"]
                   and r.get("sensor") == spec["sensor"])
        rec["params_fit"] = row["params"]
        rec["sigma_fit"] = row["uncertainty"]
        rec["shrink_true_candidate"] = row["shrink"]
    rec["correct"] = _correct(rec)
    if rec["where_true"] is not None:
        rec["where_ok"] = rec["where"] == rec["where_true"]
        rec.setdefault("where_tolerant", rec["where_ok"])
    return rec


def run_one_task(task: dict) -> dict:
    """The task engine's function (parallel.run_tasks): one planned run."""
    return run_one({k: v for k, v in task.items() if k not in ("cycles", "fit_effort")},
                   task.get("cycles", 16), fit_effort=task.get("fit_effort", 1))


def _correct(rec: dict) -> bool:
    if rec["kind"] == "library":
        return rec["verdict"] == rec["effect"] and rec["verdict_sensor"] == rec["sensor"]
    if rec["kind"] == "pair":
        return set(rec["truth_set"]) <= set(rec["verdict_set"])
    if rec["kind"] == "null":
        return rec["verdict"] == "none"
    return not (rec["confident"] and rec["verdict"] not in ("none", "unexplained"))


def confident_wrong_member(rec: dict) -> bool:
    truth = set(rec["truth_set"])
    return any(c and lab not in truth for lab, c in zip(rec["verdict_set"], rec["members_confident"]))


def verdict_key(rec: dict) -> tuple:
    """What `same verdict` compares: the set's labels, or none / unexplained."""
    return tuple(sorted(rec["verdict_set"])) if rec["verdict_set"] else (rec["verdict"],)


def verdict_conclusion(rec: dict) -> tuple:
    """What a lab concludes from a verdict: none / unexplained, or the confident members, with
    "?" for any named without confidence (a set named without any confidence is "?" alone)."""
    if not rec["verdict_set"]:
        return (rec["verdict"],)
    sure = sorted(lab for lab, c in zip(rec["verdict_set"], rec["members_confident"]) if c)
    return tuple(sure) + (("?",) if not all(rec["members_confident"]) else ())


def truth_label(rec: dict) -> str:
    return rec["effect"] + (f":{rec['sensor']}" if rec.get("sensor") else "")


def verdict_label(rec: dict) -> str:
    if rec["verdict_set"]:
        return " + ".join(lab + ("" if c else " (?)")
                          for lab, c in zip(rec["verdict_set"], rec["members_confident"]))
    return rec["verdict"]


# --- the study ---------------------------------------------------------------------------------

def study(specs: list[dict], cycles: int = 16, workers: int = 1, progress: bool = True,
          scheduler: str | None = None, fit_effort: int = 1) -> list[dict]:
    """Every planned run on the task engine (parallel.run_tasks: `workers` local processes, 0 or
    1 for this process alone, or an existing cluster); the records in plan order, the same
    whatever the number of workers."""
    from ..parallel import run_tasks
    t0 = time.perf_counter()
    done = []

    def note(i, n):
        if progress:
            print(f"[{i}/{n} {time.perf_counter() - t0:6.0f} s]", file=sys.stderr, flush=True)
    tasks = [dict(s, cycles=cycles, fit_effort=fit_effort) for s in specs]
    if scheduler is None and workers <= 1:
        out = []
        for i, t in enumerate(tasks):
            out.append(run_one_task(t))
            note(i + 1, len(tasks))
        done = out
    else:
        done = run_tasks(run_one_task, tasks, workers=None if scheduler else workers,
                         scheduler=scheduler, progress=note if progress else False)
    return done


def summarise(recs: list[dict]) -> dict:
    recs, ctl = split_controls(recs)
    plain = [r for r in recs if not r["form"]]
    lib = [r for r in plain if r["kind"] == "library"]
    pairs = [r for r in plain if r["kind"] == "pair" and r.get("pair_type") != "seed pair"]
    seedp = [r for r in plain if r.get("pair_type") == "seed pair"]
    # pairs whose members each show beside the other, and the two together (draw_pair_magnitudes)
    apart = [r for r in pairs if all((m.get("beside_z") or 0) > 2.5 and
                                     (m.get("together_z") or 0) > 2.5 for m in r["params_true"])]
    null = [r for r in recs if r["kind"] == "null"]
    ool = [r for r in recs if r["kind"] == "out_of_library"]
    forms = [r for r in recs if r["form"]]
    by_id = {r["id"]: r for r in recs}
    shr = [r["shrink"] for r in lib if r["correct"]]
    err = [abs(r["shrink"] - r["shrink_oracle"]) for r in lib if r["correct"] and r["shrink_oracle"] is not None]
    within = []
    for r in lib:
        if not r["correct"] or not r["params_fit"]:
            continue
        for k, vt in r["params_true"].items():
            sg = (r["sigma_fit"] or {}).get(k)
            if sg:
                within.append(abs(r["params_fit"][k] - vt) <= 2 * sg)
    frac = lambda xs: (sum(xs) / len(xs)) if xs else None
    same = [verdict_key(r) == verdict_key(by_id[r["base"]]) for r in forms if r["base"] in by_id]
    # the same cycles: each form against its same-cycles control if it has one, else against
    # its CSV; and each control against the CSV (what the cycles left out do alone)
    same_cycles = [verdict_key(r) == verdict_key(ctl.get(r["id"], by_id[r["base"]]))
                   for r in forms if r["base"] in by_id]
    cut_same = [verdict_key(c) == verdict_key(by_id[c["base"]]) for c in ctl.values()
                if c["base"] in by_id]
    wt = [r for r in recs if r.get("where_true") is not None]
    out = {
        "runs": len(recs),
        "library_correct": frac([r["correct"] for r in lib]),
        "library_confident_correct": frac([r["correct"] and r["confident"] for r in lib]),
        "library_set_exact": frac([r["verdict_set"] == [truth_label(r)] for r in lib]),
        "library_confident_wrong_member": frac([confident_wrong_member(r) for r in lib]),
        "null_none": frac([r["correct"] for r in null]),
        "null_none_plain": frac([r["correct"] for r in null if not r["form"]]),
        "null_none_daq": frac([r["correct"] for r in null if r["form"]]),
        "ool_no_confident_wrong": frac([r["correct"] for r in ool]),
        "ool_no_confident_member": frac([not any(r["members_confident"]) for r in ool]),
        "ool_unexplained": frac([r["verdict"] == "unexplained" for r in ool]),
        "where_ok": frac([r["where_ok"] for r in wt]),
        "where_ok_tolerant": frac([r["where_tolerant"] for r in wt]),
        "shrink_min": min(shr) if shr else None,
        "shrink_median": float(np.median(shr)) if shr else None,
        "shrink_ge_0.7": frac([s >= 0.7 for s in shr]),
        "shrink_abs_error_vs_oracle_median": float(np.median(err)) if err else None,
        "shrink_abs_error_vs_oracle_max": max(err) if err else None,
        "params_within_2sigma": frac(within),
        "pairs": len(pairs),
        "pair_both_in_set": frac([r["correct"] for r in pairs]),
        "pair_no_confident_wrong_member": frac([not confident_wrong_member(r) for r in pairs]),
        "pair_shrink_ge_0.7": frac([(r["shrink"] or 0) >= 0.7 for r in pairs]),
        "pair_both_confident": frac([r["correct"] and all(
            c for lab, c in zip(r["verdict_set"], r["members_confident"]) if lab in r["truth_set"])
            for r in pairs]),
        "pairs_apart": len(apart),
        "pair_apart_both_in_set": frac([r["correct"] for r in apart]),
        "seed_pair_both_named": frac([r["correct"] for r in seedp]),
        "seed_pairs": len(seedp),
        "daq_runs": len(forms),
        "daq_same_verdict": frac(same),
        "daq_same_confidence": frac([verdict_key(r) == verdict_key(by_id[r["base"]]) and
                                     r["members_confident"] == by_id[r["base"]]["members_confident"]
                                     for r in forms if r["base"] in by_id]),
        "daq_same_conclusion": frac([verdict_conclusion(r) == verdict_conclusion(by_id[r["base"]])
                                     for r in forms if r["base"] in by_id]),
        # by kind: an out-of-library run's set is the library's best guess at an effect it does
        # not hold, so its members can differ between forms where an in-library run's do not
        "daq_same_verdict_by_kind": {
            k: frac([verdict_key(r) == verdict_key(by_id[r["base"]]) for r in forms
                     if r["kind"] == k and r["base"] in by_id])
            for k in KINDS},
        "daq_runs_by_kind": {k: sum(1 for r in forms if r["kind"] == k) for k in KINDS},
        "daq_same_verdict_same_cycles": frac(same_cycles),
        "daq_controls": len(cut_same),
        "daq_control_same_as_csv": frac(cut_same),
        "diagnose_s_median": float(np.median([r["diagnose_s"] for r in recs])) if recs else None,
        "diagnose_s_max": max(r["diagnose_s"] for r in recs) if recs else None,
    }
    return out


def confusion(recs: list[dict]) -> tuple[list[str], list[str], dict]:
    """Single-effect, null and out-of-library runs (every form): truth x verdict."""
    rows = []
    use = [r for r in recs if r["kind"] != "pair"]
    for r in use:
        t = truth_label(r) if r["kind"] != "library" else r["effect"]
        if t not in rows:
            rows.append(t)
    cols = ["correct", "correct + extra member", "other effect (confident)", "other effect (?)",
            "none", "unexplained"]
    m = {t: {c: 0 for c in cols} for t in rows}
    for r in use:
        t = truth_label(r) if r["kind"] != "library" else r["effect"]
        if r["kind"] == "library" and r["correct"]:
            c = "correct" if len(r["verdict_set"]) == 1 else "correct + extra member"
        elif r["verdict"] in ("none", "unexplained"):
            c = r["verdict"]
            if r["kind"] == "null" and c == "none":
                c = "correct"
        else:
            c = "other effect (confident)" if r["confident"] else "other effect (?)"
        m[t][c] += 1
    return rows, cols, m


def pair_confusion(recs: list[dict]) -> tuple[list[str], list[str], dict]:
    """Two-effect runs by type: how many of the two are in the set, confident wrong members."""
    cols = ["both (confident)", "both (not all confident)", "one", "neither", "confident wrong member"]
    rows = []
    m = {}
    for r in recs:
        if r["kind"] != "pair":
            continue
        t = r["pair_type"] + (" (DAQ form)" if r["form"] else "")
        if t not in m:
            rows.append(t)
            m[t] = {c: 0 for c in cols}
        found = [lab in r["verdict_set"] for lab in r["truth_set"]]
        conf = all(c for lab, c in zip(r["verdict_set"], r["members_confident"]) if lab in r["truth_set"])
        k = ("both (confident)" if conf else "both (not all confident)") if all(found) else \
            "one" if any(found) else "neither"
        m[t][k] += 1
        if confident_wrong_member(r):
            m[t]["confident wrong member"] += 1
    return rows, cols, m


def _pct(x):
    return "-" if x is None else f"{100 * x:.0f} %"


def _by_kind(s: dict) -> str:
    """The DAQ forms' agreement by kind of run, e.g. `one effect 7/7, pair 8/10, ...`."""
    out = []
    for k, name in KINDS.items():
        n = (s.get("daq_runs_by_kind") or {}).get(k, 0)
        f = (s.get("daq_same_verdict_by_kind") or {}).get(k)
        if n:
            out.append(f"{name} {round(f * n)}/{n}")
    return ", ".join(out) or "-"


def targets_table(s: dict) -> list[str]:
    pct = _pct
    return [
        "| target | result |", "| --- | --- |",
        f"| single effect: right effect (and sensor) first in >= 90 % of in-library runs | "
        f"{pct(s['library_correct'])} (confident and right: {pct(s['library_confident_correct'])}; "
        f"the set is exactly the truth: {pct(s['library_set_exact'])}) |",
        f"| single effect: in-library effects close >= 70 % of the held-out gap | "
        f"{pct(s['shrink_ge_0.7'])} of correctly named runs (min {s['shrink_min'] or 0:.2f}, "
        f"median {s['shrink_median'] or 0:.2f}) |",
        f"| `where` right in every run | {pct(s['where_ok_tolerant'])} (strictly the largest "
        f"noise-free cell: {pct(s['where_ok'])}) |",
        f"| two effects: both in the set in >= 80 % | {pct(s['pair_both_in_set'])} of "
        f"{s['pairs']} runs (both confident: {pct(s['pair_both_confident'])}; of the "
        f"{s['pairs_apart']} whose members each show beside the other and together: "
        f"{pct(s['pair_apart_both_in_set'])}) |",
        f"| two effects: no confident wrong member in >= 95 % | "
        f"{pct(s['pair_no_confident_wrong_member'])} |",
        f"| two effects: held-out shrink of the set >= 0.7 in >= 90 % | {pct(s['pair_shrink_ge_0.7'])} |",
        f"| the seed's pair (residual piston motion + recess): both named in every run | "
        f"{pct(s['seed_pair_both_named'])} of {s['seed_pairs']} runs |",
        f"| DAQ formats: the same verdict as the 10 kHz Pa CSV of the same run in >= 95 % | "
        f"{pct(s['daq_same_verdict'])} of {s['daq_runs']} runs with the same set named (same "
        f"confidence too: {pct(s['daq_same_confidence'])}); the same conclusions (none / "
        f"unexplained / the confident members, `?` for any unconfident one): "
        f"{pct(s['daq_same_conclusion'])}; by kind: {_by_kind(s)}. On the same cycles (each of "
        f"the {s.get('daq_controls', 0)} forms that start mid-operation against the 10 kHz Pa "
        f"CSV cut where it starts, every other form against the whole CSV): "
        f"{pct(s.get('daq_same_verdict_same_cycles'))}; the cut CSV against the whole CSV (what "
        f"the cycles a late start loses do alone): {pct(s.get('daq_control_same_as_csv'))} |",
        f"| null runs: `none` in every form | {pct(s['null_none'])} (10 kHz CSV "
        f"{pct(s['null_none_plain'])}, DAQ forms {pct(s['null_none_daq'])}) |",
        f"| out-of-library runs: never a confident wrong set, in every form | "
        f"{pct(s['ool_no_confident_wrong'])} (no confident member at all: "
        f"{pct(s['ool_no_confident_member'])}; `unexplained`: {pct(s['ool_unexplained'])}) |",
    ]


def markdown(recs: list[dict], summary: dict, command: str, wall_s: float) -> str:
    every = recs
    recs, controls = split_controls(every)
    rows, cols, m = confusion(recs)
    prow, pcols, pm = pair_confusion(recs)
    n_ctl = (f", {len(controls)} of them same-cycles controls of the DAQ forms that start "
             f"mid-operation" if controls else "")
    L = ["# Diagnosis validation: the withheld-effect study", "",
         f"Produced by `{command}` ({len(every)} runs of 16 cycles{n_ctl}, {wall_s / 60:.1f} min on this "
         f"2-core machine). Each run: one or two effects switched on at a random magnitude within "
         f"their bounds (pairs: redrawn until each alone, and each beside the other, is significant; "
         f"out-of-library effects: until what the library represents of them leaves a significant "
         f"cell), sensor noise ~0.5 % of "
         f"each sensor's swing, 2 % cycle-to-cycle variation of the combustion energy, written as "
         f"the rig's CSV (or through a DAQ's format) and diagnosed without the effects' names "
         f"(`hiflpc_ros/diagnosis/harness.py`).", "", "## Targets", ""]
    L += targets_table(summary)
    L += ["", "## Confusion matrix: one effect, null and out-of-library runs", "",
          "Rows: the withheld truth (in-library effects pooled over sensors; every form). "
          "`correct`: the right effect (and sensor) first in the set (for null runs: `none`); "
          "`+ extra member`: right, with a further member. `(?)`: named without confidence.", "",
          "| truth | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for t in rows:
        L.append(f"| {t} | " + " | ".join(str(m[t][c]) if m[t][c] else "." for c in cols) + " |")
    if prow:
        L += ["", "## Two-effect runs", "",
              "| pair type | " + " | ".join(pcols) + " |", "| --- |" + " --- |" * len(pcols)]
        for t in prow:
            L.append(f"| {t} | " + " | ".join(str(pm[t][c]) if pm[t][c] else "." for c in pcols) + " |")
    forms = [r for r in recs if r["form"]]
    by_id = {r["id"]: r for r in recs}
    if forms:
        L += ["", "## DAQ formats against the 10 kHz Pa CSV of the same run", "",
              "`same cycles`: the verdict of the 10 kHz Pa CSV cut where a form that starts "
              "mid-operation starts (its same-cycles control), `-` for a form that holds every "
              "cycle of the CSV.", "",
              "| truth | format | verdict (DAQ) | verdict (10 kHz CSV) | same set | same conclusions | "
              "same cycles (10 kHz CSV) | same set as it | timing |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in forms:
            b = by_id.get(r["base"])
            c = controls.get(r["id"])
            cdesc = (f"{verdict_label(c)} | {'yes' if verdict_key(r) == verdict_key(c) else 'no'}"
                     if c else "- | -")
            tm = r.get("timing") or {}
            tdesc = tm.get("timing", "")
            if tdesc == "inferred":
                tdesc = (f"inferred: spark rise {tm['spark_rise_offset_ms']:+.2f} ms from the "
                         f"inferred spark (spread {tm['spark_rise_spread_ms']:.2f} ms)")
            L.append(f"| {truth_label(r)} | {r['form']} | {verdict_label(r)} | "
                     f"{verdict_label(b) if b else '-'} | "
                     f"{'yes' if b and verdict_key(r) == verdict_key(b) else 'no'} | "
                     f"{'yes' if b and verdict_conclusion(r) == verdict_conclusion(b) else 'no'} | "
                     f"{cdesc} | {tdesc} |")
    seed = [r for r in recs if r["effect"] in ("residual_piston_motion", "sensor_dead_volume")
            or r.get("pair_type") == "seed pair"]
    seed = [r for r in seed if not r["form"]]
    if seed:
        L += ["", "## Against the seed (ch. 6.5)", "",
              "The seed's model missed the injection-phase combustion pressure (it suspected residual "
              "piston motion) and showed no late-stroke compression spike (it suspected the sensor's "
              "recess). Runs made with those two effects, alone and together:", "",
              "| truth | magnitude | combustion/injection gap (z = gap / floor) | where | verdict |",
              "| --- | --- | --- | --- | --- |"]
        for r in seed:
            z = {(a, b): c for a, b, c in r.get("significant_cells", [])}
            zi = z.get(("combustion", "injection"))
            L.append(f"| {truth_label(r)} | {_magnitude(r)} | "
                     f"{(str(round(r['gap_map']['combustion']['injection'], 3)) + f' (z = {zi:.0f})') if zi else 'not significant'} | "
                     f"{'/'.join(map(str, r['where']))} | {verdict_label(r)} |")
    s = summary
    L += ["", "## How well the shrink is estimated", "",
          "shrink = 1 - gap_after / gap_before on the held-out cycles (the set's); the oracle is "
          "the shrink of the true effect(s) at the true magnitude on the same data.", "",
          f"- single effects: median |shrink - oracle| {s['shrink_abs_error_vs_oracle_median'] or 0:.3f}, "
          f"max {s['shrink_abs_error_vs_oracle_max'] or 0:.3f}",
          f"- fitted parameters (single-candidate fits) within 2 sigma of the truth: "
          f"{_pct(s['params_within_2sigma'])}",
          f"- diagnose time per 16-cycle run (one core, the whole selection): median "
          f"{s['diagnose_s_median']:.1f} s, max {s['diagnose_s_max']:.1f} s", "",
          "## Every run", "",
          "| # | truth | magnitude | form | verdict | shrink | oracle | where | where (truth) |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in every:
        so = "-" if r["shrink_oracle"] is None else f"{r['shrink_oracle']:.2f}"
        w = "/".join(str(x) for x in r["where"]) if r["where"][0] else "-"
        wt = r.get("where_true")
        wts = "-" if not wt or not wt[0] else "/".join(wt) + ("" if r.get("where_tolerant", True) else " (x)")
        L.append(f"| {r['id']} | {truth_label(r)} | {_magnitude(r)} | {r['form'] or ''} | "
                 f"{verdict_label(r)} | {r['shrink'] or 0:.2f} | {so} | {w} | {wts} |")
    return "\n".join(L) + "\n"


def _magnitude(r: dict) -> str:
    p = r["params_true"]
    if isinstance(p, list):
        return "; ".join(f"{m['effect']}: " + ", ".join(f"{k}={v:.3g}" for k, v in m["params"].items())
                         for m in p)
    return ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hiflpc_ros.diagnosis.harness",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="runs per in-library effect")
    ap.add_argument("--null", type=int, default=None, help="null runs (default: 2 x --runs)")
    ap.add_argument("--ool", type=int, default=None, help="runs per out-of-library effect (default --runs)")
    ap.add_argument("--pairs", type=int, default=4, help="two-effect runs per pair type")
    ap.add_argument("--seed-pairs", type=int, default=3, help="runs of the seed's pair")
    ap.add_argument("--daq", type=int, default=12, help="runs through a DAQ's format")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="an existing Dask cluster (tcp://HOST:PORT)")
    ap.add_argument("--cycles", type=int, default=16)
    ap.add_argument("--small", action="store_true", help="the CI-sized study (small_plan)")
    ap.add_argument("--out", default="docs/diagnosis_validation", help="output stem (.md, .json)")
    args = ap.parse_args(argv)
    if args.small:
        specs = small_plan()
    else:
        specs = plan(args.runs, 2 * args.runs if args.null is None else args.null,
                     args.runs if args.ool is None else args.ool, args.seed,
                     pairs_per_type=args.pairs, seed_pairs=args.seed_pairs, daq_forms=args.daq)
    t0 = time.perf_counter()
    recs = study(specs, args.cycles, args.workers, scheduler=args.scheduler)
    wall = time.perf_counter() - t0
    summary = summarise(recs)
    cmd = "python -m hiflpc_ros.diagnosis.harness " + " ".join(argv if argv is not None else sys.argv[1:])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(markdown(recs, summary, cmd.strip(), wall))
    out.with_suffix(".json").write_text(json.dumps({"summary": summary, "runs": recs}, indent=1,
                                                   default=json_default))
    print(json.dumps(summary, indent=1))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


def json_default(o):
    """numpy scalars and arrays as plain JSON (json.dump(..., default=json_default))."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    sys.exit(main())
