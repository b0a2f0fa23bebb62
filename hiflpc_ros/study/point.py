"""One design-study point: the cycle run from a repeatable state, its figures, and the injection
that fully pumps the compression chamber's air charge (seed ch. 6.6).

Everything here is a plain function of a config dict (the task a worker receives); nothing reads
a clock, so a point's figures are the same on any worker.

The study cycle (`study_config`): the point's config with
- the injector pulses scaled by `inj_scale` (propane duration, air start and air duration alike,
  so their order and ratio stay as tested, the rule `controller.*` documents);
- a cycle period of `StudyRules.period_s`, long enough for the slowest point to come to rest
  (the figures do not depend on it: f_max comes from the stroke durations, not from the period),
  and the exhaust held open from its usual 31 ms after the spark until shortly before the next
  injection;
- the propane buffer made large (`buffer.v_m3` at its maximum), so the supply pressure stays at
  the prototype's 226.1 kPa from cycle to cycle instead of sagging as on the rig;
- the reservoir held at `p_res_pa` by an air draw (the robot's consumption) late in each cycle,
  after the pumped air has cooled: every cycle then starts from the same reservoir pressure.

Repeatable state: cycles are run from rest until two consecutive cycles' figures agree within
`settle_rtol` (at least `min_cycles`, at most `max_cycles`); the last cycle is the point's.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..core.channels import C, O, SAMPLE_DT_S
from ..core.config import Config
from ..core.controller import Controller
from ..core.model import SampleBlock, Simulator, sample_index
from ..core.performance import CycleTracker


@dataclass(frozen=True)
class StudyRules:
    """The study's fixed choices (docs/design_study.md); all SI."""
    p_res_pa: float = 558.63e3       # reservoir at cycle start: the seed's one-cycle example (Fig 6-11)
    period_s: float = 0.6            # simulated cycle period (long enough for every point to rest)
    draw_on_s: float = 0.40          # reservoir draw window, from cycle start (figures measured before it)
    draw_off_s: float = 0.50
    exhaust_close_s: float = 0.02    # exhaust closes this long before the next injection
    full_frac: float = 0.02          # fully pumped: least air left in the chamber <= 2 % of the charge
    rest_frac: float = 0.01          # piston back at rest: within 1 % of its stroke from its stop
    settle_rtol: float = 1e-3        # repeatable state: consecutive cycles agree to 0.1 %
    min_cycles: int = 4
    max_cycles: int = 30
    inj_min: float = 0.2             # injection scale search range
    inj_max: float = 4.0
    inj_step: float = 1.25           # bracketing step of the injection scale (factor)
    inj_xtol: float = 1e-3           # injection scale resolution (relative)
    rtol: float = 1e-9               # solver tolerance the study runs at (at most the config's)
    h_max_s: float = 3e-5            # largest solver step (at most the config's): the kernel's
                                     # figures move with h_max at 1e-3 (docs/design_study.md)
    device_mass_kg: float = 2.6      # prototype as tested, ch. 6.3
    big_buffer_m3: float = 1.0e-2    # propane buffer for a constant supply pressure

    def as_dict(self) -> dict:
        return asdict(self)


# --- the study cycle ---------------------------------------------------------------------------

INJ_KEYS = ("controller.fuel_dur_s", "controller.air_start_s", "controller.air_dur_s")


def study_config(cfg: Config, inj_scale: float, rules: StudyRules) -> Config:
    """The point's config as the study runs it (module docstring)."""
    ov = {k: cfg[k] * inj_scale for k in INJ_KEYS}
    c = cfg.section("controller")
    spark = ov["controller.air_start_s"] + ov["controller.air_dur_s"] + c["spark_delay_s"]
    exh_on = spark + c["exhaust_delay_s"]
    ov.update({
        "controller.freq_hz": 1.0 / rules.period_s,
        "controller.exhaust_dur_s": rules.period_s - rules.exhaust_close_s - exh_on,
        "buffer.v_m3": rules.big_buffer_m3,
        "initial.p_res_pa": rules.p_res_pa,
        "numerics.rtol": min(cfg["numerics.rtol"], rules.rtol),
        "numerics.h_max_s": min(cfg["numerics.h_max_s"], rules.h_max_s),
    })
    return cfg.with_values(ov)


def _draw_rate(state: dict, cfg: Config, rules: StudyRules) -> float:
    """Air draw [kg/s] over the draw window that brings the reservoir back to p_res_pa once its
    gas is at ambient temperature again (the heat loss relaxes it within the window's tail)."""
    r_air = cfg["gas.cp_air_j_kg_k"] - cfg["gas.cv_air_j_kg_k"]
    m_target = rules.p_res_pa * cfg["chambers.v_res_m3"] / (r_air * cfg["gas.t_amb_k"])
    excess = state["m_res_kg"] - m_target
    return min(max(excess / (rules.draw_off_s - rules.draw_on_s), 0.0), 1.0)


def run_cycles(cfg: Config, rules: StudyRules, n_max: int | None = None):
    """Yield each study cycle's SampleBlock (true outputs and commands), one after another."""
    sim = Simulator(cfg)
    ctl = Controller(cfg, cycles=None)
    period = ctl.timing.period
    k_on, k_off = sample_index(rules.draw_on_s), sample_index(rules.draw_off_s)
    draws: list = []   # the holding draw: (sample, "draw_kg_s", kg/s), time order
    c = 0
    while n_max is None or c < n_max:
        k0 = c * period
        blocks = []
        while sim.next_sample < k0 + period:
            k = sim.next_sample
            end = min(sim.period_end(), k0 + period)
            if k == k0 + k_on:
                draws += [(k, "draw_kg_s", _draw_rate(sim.state(), cfg, rules)),
                          (k0 + k_off, "draw_kg_s", 0.0)]
            now = [e for e in draws if e[0] < end]
            draws = [e for e in draws if e[0] >= end]
            for e in sorted(ctl.plan(k, end, None) + now, key=lambda e: e[0]):
                sim.push(*e)
            blocks.append(sim.advance(end - k))
        yield SampleBlock.concat(blocks)
        c += 1


# --- one cycle's figures -------------------------------------------------------------------------

FIGURES = ("e_adb_j", "e_iso_j", "fuel_kg", "min_frac", "left_frac", "backflow_kg",
           "pump_stroke_s", "return_stroke_s")


def cycle_figures(block: SampleBlock, cfg: Config, rules: StudyRules) -> dict:
    """The seed's figures of one study cycle (docs/design_study.md gives each definition)."""
    tr = block.true

    k_meas = sample_index(rules.draw_on_s)
    tracker = CycleTracker(cfg)  # the seed's reservoir potential (ch. 6 Eq 2-12)
    p0, p1 = tr[0, O["p_res_pa"]], tr[k_meas, O["p_res_pa"]]
    e_adb = tracker.e_adb(p1) - tracker.e_adb(p0)
    e_iso = tracker.e_iso(p1) - tracker.e_iso(p0)
    fuel = tr[k_meas, O["m_fuel_in_kg"]] - tr[0, O["m_fuel_in_kg"]]
    r_air = cfg["gas.cp_air_j_kg_k"] - cfg["gas.cv_air_j_kg_k"]
    m_comp = tr[:, O["p_comp_pa"]] * tr[:, O["v_comp_m3"]] / (r_air * tr[:, O["t_comp_k"]])
    vc = tr[:, O["v_comb_m3"]]
    xk = tr[:, O["x_check_m"]]
    spark = np.flatnonzero(block.commands[:, C["spark"]] > 0)
    k_sp = int(spark[0])
    v_rest = cfg["chambers.v_comb_min_m3"]
    # the pump stroke ends where the piston turns back: when it has come back 0.1 % of its
    # stroke from its furthest excursion (after any dwell on the end stop)
    k_max = k_sp + int(np.argmax(vc[k_sp:k_meas]))
    v_max = vc[k_max]
    stroke = v_max - v_rest
    level = v_max - 1e-3 * stroke
    k_turn = k_max
    while k_turn + 1 < k_meas and vc[k_turn + 1] >= level:
        k_turn += 1
    t_turn = _crossing(vc, k_turn, level)
    # the return stroke ends when the piston is back within rest_frac of its stroke from its stop
    level = v_rest + rules.rest_frac * stroke
    back = np.flatnonzero(vc[k_turn:k_meas] <= level)
    k_rest = k_turn + int(back[0]) if back.size else -1
    t_rest = _crossing(vc, k_rest - 1, level) if k_rest > 0 else math.nan
    charge = m_comp[k_sp]
    # piston viscous loss (the Darcy-Weisbach term of Eq 17) over the cycle, from the samples
    q = tr[:k_meas + 1, O["q_m3_s"]]
    friction = float(np.trapezoid(np.abs(q) ** 3, dx=SAMPLE_DT_S)) * _fric(cfg)
    k_end = k_rest if k_rest > 0 else k_meas
    opened = np.flatnonzero(xk[k_sp:k_end] > 0.0)
    if opened.size:  # the pump check valve's last closing in the stroke
        k_close = k_sp + int(opened[-1]) + 1
        k_min = k_sp + int(np.argmin(m_comp[k_sp:k_close + 1]))
        m_min = m_comp[k_min]
        backflow = m_comp[k_close] - m_min
        left = m_comp[k_close]
    else:
        m_min = left = float(np.min(m_comp[k_sp:k_end]))
        backflow = 0.0
    return {
        "e_adb_j": float(e_adb), "e_iso_j": float(e_iso), "fuel_kg": float(fuel),
        "charge_kg": float(charge), "min_frac": float(m_min / charge),
        "left_frac": float(left / charge), "backflow_kg": float(backflow),
        "pump_stroke_s": float(t_turn),
        "return_stroke_s": float(t_rest - t_turn),
        "returned": bool(k_rest > 0), "valve_opened": bool(opened.size),
        "p_res_start_pa": float(p0), "friction_j": friction,
        "p_comb_spark_pa": float(tr[k_sp, O["p_comb_pa"]]),
    }


def _fric(cfg: Config) -> float:
    """The kernel's friction coefficient of the point [Pa s^2 / m^6] (model.pack_params)."""
    from ..core import kernel
    from ..core.model import pack_params
    return float(pack_params(cfg)[kernel.FRIC])


def _crossing(v: np.ndarray, k: int, level: float) -> float:
    """Time [s from the cycle start] where v crosses `level` between samples k and k + 1
    (linear interpolation), so that durations are not quantised to the 0.1 ms sample."""
    if k + 1 >= v.shape[0] or v[k + 1] == v[k]:
        return k * SAMPLE_DT_S
    th = min(max((level - v[k]) / (v[k + 1] - v[k]), 0.0), 1.0)
    return (k + th) * SAMPLE_DT_S


def settled_cycle(cfg: Config, rules: StudyRules) -> dict:
    """Run study cycles from rest until their figures repeat; the repeating cycles' figures.

    Repeat means: each of the last two cycles agrees (`settle_rtol`) with the cycle two before
    it, so a period-1 orbit and a period-2 one (cycles alternating, which happens right at the
    fully-pumped edge) both count; the figures are the mean of the last two cycles. A point whose
    cycles do not repeat within `max_cycles`, or whose reservoir cannot be held (it pumps less air
    than its injection draws), reports the mean of its last cycles with settled false.
    """
    seq: list[dict] = []
    held = True
    for block in run_cycles(cfg, rules, rules.max_cycles):
        seq.append(cycle_figures(block, cfg, rules))
        n = len(seq)
        if abs(seq[-1]["p_res_start_pa"] / rules.p_res_pa - 1.0) > 5e-3:
            held = False
            break
        if n >= max(rules.min_cycles, 4) and _agree(seq[-1], seq[-3], rules.settle_rtol) \
                and _agree(seq[-2], seq[-4], rules.settle_rtol):
            out = _mean(seq[-2:])
            out.update(cycles=n, settled=True, reservoir_held=True,
                       period=1 if _agree(seq[-1], seq[-2], rules.settle_rtol) else 2,
                       cycle_spread=_spread(seq[-2:]))
            return out
    tail = seq[-min(len(seq), 6):] if held else seq[-min(len(seq), 2):]
    out = _mean(tail)
    out.update(cycles=len(seq), settled=False, reservoir_held=held, period=0,
               cycle_spread=_spread(tail))
    return out


def _mean(seq: list[dict]) -> dict:
    out = dict(seq[-1])
    for k, v in seq[-1].items():
        if isinstance(v, float):
            out[k] = float(np.mean([f[k] for f in seq]))
        elif isinstance(v, bool):
            out[k] = all(f[k] for f in seq)
    return out


def _spread(seq: list[dict]) -> float:
    """Largest relative deviation of a cycle's adiabatic gain from the mean of `seq`."""
    e = np.array([f["e_adb_j"] for f in seq])
    m = abs(float(e.mean()))
    return float(np.max(np.abs(e - e.mean())) / m) if m > 0 else 0.0


def _agree(a: dict, b: dict, rtol: float) -> bool:
    for k in FIGURES:
        x, y = a[k], b[k]
        if math.isnan(x) or math.isnan(y):
            if not (math.isnan(x) and math.isnan(y)):
                return False
            continue
        scale = {"min_frac": 1.0, "left_frac": 1.0, "backflow_kg": a["charge_kg"]}.get(k, abs(y))
        if abs(x - y) > rtol * max(scale, 1e-30):
            return False
    return True


# --- the injection that fully pumps -------------------------------------------------------------

def pumped(f: dict, rules: StudyRules) -> bool:
    """Fully pumped: the pump check valve opened and the least air mass left in the compression
    chamber during the stroke is at most `full_frac` of the charge it held at the spark."""
    return f["valve_opened"] and f["min_frac"] <= rules.full_frac


def evaluate(cfg: Config, rules: StudyRules) -> dict:
    """The point's figures at the smallest injection scale that fully pumps (module docstring).

    Bracketing from the prototype's injection (scale 1) by factors of `inj_step`, then bisection
    (in log scale) to a relative width `inj_xtol`; the figures are those of the bracket's pumped
    end, so a reported point is always fully pumped. If no scale up to `inj_max` pumps fully,
    the figures are those of the tried scale that left the least air (fully_pumped false).
    """
    tried: dict[float, dict] = {}

    def run(s: float) -> dict:
        if s not in tried:
            tried[s] = settled_cycle(study_config(cfg, s, rules), rules)
        return tried[s]

    s = 1.0
    lo = hi = None
    if pumped(run(s), rules):
        hi = s
        while lo is None and hi / rules.inj_step >= rules.inj_min:
            s = hi / rules.inj_step
            if pumped(run(s), rules):
                hi = s
            else:
                lo = s
    else:
        lo = s
        while hi is None:
            s = min(lo * rules.inj_step, rules.inj_max)
            if pumped(run(s), rules):
                hi = s
            elif s >= rules.inj_max:
                break
            else:
                lo = s
    note = ""
    if hi is None:
        best = min(tried, key=lambda x: (tried[x]["min_frac"], x))
        note = (f"not fully pumped up to injection scale {rules.inj_max:g}: at best "
                f"{100 * tried[best]['min_frac']:.1f} % of the charge stays in the chamber")
        return _result(tried[best], best, False, note, len(tried))
    if lo is None:
        note = f"fully pumped already at the smallest injection scale tried ({hi:g})"
    else:
        while hi / lo - 1.0 > rules.inj_xtol:
            mid = math.sqrt(lo * hi)
            if pumped(run(mid), rules):
                hi = mid
            else:
                lo = mid
    return _result(tried[hi], hi, True, note, len(tried))


def _result(f: dict, s: float, full: bool, note: str, n_eval: int) -> dict:
    out = dict(f)
    out.update(inj_scale=float(s), fully_pumped=bool(full), note=note, evaluations=n_eval)
    return out
