"""A design study as tasks on the engine (hiflpc_ros.parallel): build, evaluate, collect.

`build_tasks` turns a base config and its sweeps into one plain dict per point (the full config
values, the study rules, the device mass), `evaluate_task` is what a worker runs for one of them,
and `run_study` returns the JSON contract of issue 9:
    {"points": [{KEY: value, ..., "fully_pumped", "inj_scale", "e_adb_j", "e_iso_j", "fuel_kg",
                 "eff_adb", "eff_iso", "pump_stroke_s", "return_stroke_s", "f_max_hz",
                 "mass_kg", "power_density_w_kg", ... diagnostics}],
     "prototype": {the same for the base config}, "wall_s": float, "workers": int, ...}
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict

from ..core.config import Config, load_config
from .point import StudyRules, evaluate
from .sweep import Sweep, derived, device_mass, grid

# the contract's fields, in order, after the swept keys; then the diagnostics
CONTRACT = ("fully_pumped", "inj_scale", "e_adb_j", "e_iso_j", "fuel_kg", "eff_adb", "eff_iso",
            "pump_stroke_s", "return_stroke_s", "f_max_hz", "mass_kg", "power_density_w_kg")
DIAGNOSTICS = ("power_density_iso_w_kg", "backflow_kg", "charge_kg", "min_frac", "left_frac",
               "friction_j", "p_comb_spark_pa", "inertance_kg_m4", "settled", "period", "cycles",
               "cycle_spread", "reservoir_held", "evaluations", "note")


def build_tasks(base: Config, sweeps: list[Sweep], rules: StudyRules) -> tuple[list[dict], dict]:
    """(the points' tasks, the prototype's task); every config is validated here, before any
    worker starts (ConfigError names the key and its range)."""
    def task(index, values, cfg):
        return {"index": index, "values": dict(values), "config": cfg.as_dict(),
                "rules": rules.as_dict(),
                "mass_kg": device_mass(base, cfg, rules.device_mass_kg)}
    points = [task(i, v, base.with_values(derived(base, v))) for i, v in enumerate(grid(sweeps))]
    # the prototype: the base config itself, its values of the swept keys for the record
    return points, task(-1, {s.key: base[s.key] for s in sweeps}, base)


def evaluate_task(task: dict) -> dict:
    """One point on a worker: its config rebuilt from plain values, evaluated (point.evaluate)."""
    cfg = load_config(overrides=task["config"])
    rules = StudyRules(**task["rules"])
    f = evaluate(cfg, rules)
    mass = task["mass_kg"]
    cycle_s = f["pump_stroke_s"] + f["return_stroke_s"]
    f_max = 1.0 / cycle_s if cycle_s > 0 else math.nan
    e_fuel = f["fuel_kg"] * cfg["gas.lhv_propane_j_kg"]
    fig = dict(task["values"])
    fig.update(
        fully_pumped=f["fully_pumped"], inj_scale=f["inj_scale"],
        e_adb_j=f["e_adb_j"], e_iso_j=f["e_iso_j"], fuel_kg=f["fuel_kg"],
        eff_adb=f["e_adb_j"] / e_fuel if e_fuel > 0 else math.nan,
        eff_iso=f["e_iso_j"] / e_fuel if e_fuel > 0 else math.nan,
        pump_stroke_s=f["pump_stroke_s"], return_stroke_s=f["return_stroke_s"], f_max_hz=f_max,
        mass_kg=mass, power_density_w_kg=f["e_adb_j"] * f_max / mass,
        power_density_iso_w_kg=f["e_iso_j"] * f_max / mass,
        backflow_kg=f["backflow_kg"], charge_kg=f["charge_kg"], min_frac=f["min_frac"],
        left_frac=f["left_frac"], friction_j=f["friction_j"],
        p_comb_spark_pa=f["p_comb_spark_pa"], inertance_kg_m4=cfg["piston.inertance_kg_m4"],
        settled=f["settled"], period=f["period"], cycles=f["cycles"],
        cycle_spread=f["cycle_spread"], reservoir_held=f["reservoir_held"],
        evaluations=f["evaluations"], note=_note(f))
    return fig


def _note(f: dict) -> str:
    notes = [f["note"]] if f["note"] else []
    if not f["returned"]:
        notes.append("the piston did not return to rest before the draw window")
    if not f["reservoir_held"]:
        notes.append("the reservoir could not be held: the point pumps less air than its "
                     "injection draws from the reservoir")
    elif not f["settled"]:
        notes.append(f"cycles did not repeat within {f['cycles']}; mean of the last ones "
                     f"(spread {100 * f['cycle_spread']:.1f} %)")
    return "; ".join(notes)


def run_study(base: Config, sweeps: list[Sweep], rules: StudyRules | None = None, *,
              workers: int | None = None, scheduler: str | None = None, progress=None,
              preset: str | None = None) -> dict:
    """The whole study on the engine; the JSON contract (module docstring)."""
    from ..parallel import run_tasks
    rules = rules or StudyRules()
    tasks, proto = build_tasks(base, sweeps, rules)
    stats: dict = {}
    t0 = time.perf_counter()
    results = run_tasks(evaluate_task, [proto] + tasks, workers=workers, scheduler=scheduler,
                        progress=progress, stats=stats)
    wall = time.perf_counter() - t0
    return {
        "points": results[1:], "prototype": results[0], "wall_s": wall,
        "prototype_values": dict(proto["values"]),
        "workers": stats.get("workers"), "scheduler": stats.get("scheduler"),
        "compute_wall_s": stats.get("compute_wall_s"),
        "preset": preset, "sweeps": [{"key": s.key, "values": list(s.values)} for s in sweeps],
        "rules": asdict(rules),
    }
