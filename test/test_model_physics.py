"""Physics of the model core, tested as physics: conservation, equilibrium, component laws."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hiflpc_ros.core import kernel
from hiflpc_ros.core.channels import N_STATES, O, S, STATE_NAMES
from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.controller import Controller
from hiflpc_ros.core.model import Simulator, gas_constants, pack_params
from hiflpc_ros.core.runner import run_open_loop


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _rhs(sim, y=None, u=None):
    dy, dg = np.zeros(N_STATES), np.zeros(N_STATES)
    kernel.rhs(sim.y if y is None else y, sim.u if u is None else u, sim.params, dy, dg,
               np.zeros((N_STATES, 3)), True)
    return dy


def _masses(sim):
    y = sim.y
    return y[S["m_comb_kg"]] + y[S["m_comp_kg"]] + y[S["m_res_kg"]] + y[S["m_buf_kg"]]


def test_at_rest_nothing_moves(cfg):
    """No commands: every chamber at equilibrium stays exactly where it is."""
    sim = Simulator(cfg)
    y0 = sim.y.copy()
    b = sim.advance(5000)
    n = kernel.N_CTRL  # the states; accumulators may only gather rounding (T = PV/mR)
    assert np.array_equal(sim.y[:n], y0[:n])
    assert np.abs(sim.y[n:]).max() < 1e-9
    assert np.ptp(b.true[:, O["p_res_pa"]]) < 1e-6
    assert np.abs(b.true[:, O["p_comb_pa"]] - cfg["gas.p_atm_pa"]).max() < 1e-6


def test_orifice_law_continuity_and_slope():
    """Eq 30-31: continuous through the choked/subsonic/laminar boundaries, sign-symmetric."""
    gam, r = 1012.0 / 723.7, 1012.0 - 723.7
    c1, c2, pcr, psi = gas_constants(gam, r, 0.995)
    args = (gam, c1, c2, pcr, psi, 0.995)
    pu = 5e5
    for ratio in (pcr, 0.995):
        lo = kernel.orifice(1e-6, pu, 300.0, pu * ratio * (1 - 1e-9), 300.0, *args)[0]
        hi = kernel.orifice(1e-6, pu, 300.0, pu * ratio * (1 + 1e-9), 300.0, *args)[0]
        assert lo == pytest.approx(hi, rel=1e-6)
    m, dm1, dm2 = kernel.orifice(1e-6, pu, 300.0, 3e5, 300.0, *args)
    mr, dr1, dr2 = kernel.orifice(1e-6, 3e5, 300.0, pu, 300.0, *args)
    assert mr == -m and dr1 == -dm2 and dr2 == -dm1
    assert dm1 > 0 > dm2
    # analytic derivative against a finite difference
    h = 1.0
    fd = (kernel.orifice(1e-6, pu, 300.0, 3e5 + h, 300.0, *args)[0]
          - kernel.orifice(1e-6, pu, 300.0, 3e5 - h, 300.0, *args)[0]) / (2 * h)
    assert dm2 == pytest.approx(fd, rel=1e-4)
    # choked flow equals Cd a C1 Pu / sqrt(Tu)
    assert kernel.orifice(1e-6, pu, 300.0, 1e5, 300.0, *args)[0] == pytest.approx(
        1e-6 * c1 * pu / math.sqrt(300.0))


def test_charged_volume_equalises_through_orifice():
    """Two closed tanks joined by an orifice end at one pressure with their mass conserved."""
    gam, r = 1012.0 / 723.7, 1012.0 - 723.7
    c1, c2, pcr, psi = gas_constants(gam, r, 0.995)
    v1, v2, t = 1e-4, 3e-4, 300.0

    def f(_t, m):
        p1, p2 = m[0] * r * t / v1, m[1] * r * t / v2
        md = kernel.orifice(2e-7, p1, t, p2, t, gam, c1, c2, pcr, psi, 0.995)[0]
        return [-md, md]

    m0 = [6e5 * v1 / (r * t), 1e5 * v2 / (r * t)]
    sol = solve_ivp(f, (0, 30.0), m0, method="LSODA", rtol=1e-9, atol=1e-14)
    p1, p2 = sol.y[0, -1] * r * t / v1, sol.y[1, -1] * r * t / v2
    assert p1 == pytest.approx(p2, rel=1e-4)
    assert p1 == pytest.approx((6e5 * v1 + 1e5 * v2) / (v1 + v2), rel=1e-4)
    assert sol.y[:, -1].sum() == pytest.approx(sum(m0), rel=1e-12)


def test_exhaust_equalises_charged_chamber_with_atmosphere(cfg):
    """The model itself: a chamber at 400 kPa vents through the open exhaust to P_atm."""
    sim = Simulator(cfg)
    vc = sim.y[S["v_comb_m3"]]
    sim.y[S["p_comb_pa"]] = 4e5
    sim.y[S["m_comb_kg"]] = 4e5 * vc / (sim.params[kernel.R_AIR] * 297.0)
    sim.y[S["v_comb_m3"]] = vc
    sim.push(0, "exhaust", 1.0)
    b = sim.advance(3000)
    p = b.true[:, O["p_comb_pa"]]
    assert p[-1] == pytest.approx(cfg["gas.p_atm_pa"], abs=50.0)
    assert p.min() > 0.8 * cfg["gas.p_atm_pa"]  # no wild undershoot


def test_pump_check_valve_cracks_at_its_preload(cfg):
    """Eq 37: the valve leaves its seat only when (P_comp - P_res) A_ck exceeds k x0."""
    sim = Simulator(cfg)
    crack = cfg["check_valve.k_n_per_m"] * cfg["check_valve.preload_m"] / cfg["check_valve.piston_area_m2"]
    assert crack == pytest.approx(39.1e3, rel=0.01)  # the seed's ~39 kPa
    y = sim.y.copy()
    for dp, moves in ((crack - 500.0, False), (crack + 500.0, True)):
        y[S["p_comp_pa"]] = y[S["p_res_pa"]] + dp
        acc = _rhs(sim, y)[S["v_check_m_s"]]
        assert (acc > 0) == moves


def test_check_valve_opens_at_crack_pressure_in_a_cycle(cfg):
    """In a fired cycle, the first lift of the valve comes at the cracking pressure difference."""
    blocks = []
    run_open_loop(cfg, 1, on_block=lambda b, e: blocks.append(b))
    tr = np.concatenate([b.true for b in blocks])
    i = int(np.argmax(tr[:, O["x_check_m"]] > 0))
    assert i > 0
    dp = tr[:, O["p_comp_pa"]] - tr[:, O["p_res_pa"]]
    crack = cfg["check_valve.k_n_per_m"] * cfg["check_valve.preload_m"] / cfg["check_valve.piston_area_m2"]
    # it lifted between samples i-1 and i, so the pressure difference crossed the crack there
    assert dp[i - 1] < crack <= dp[i]
    assert (dp[:i] > 0.5 * crack).sum() < 10  # and not long before


def test_mass_is_conserved_over_cycles(cfg):
    """Closed books: what the volumes and the buffer hold changes only by what crossed the
    boundary (intake, exhaust, draw, buffer fill), to rounding."""
    sim = Simulator(cfg)
    m0 = _masses(sim)
    run_open_loop(cfg, 3, sim=sim, controller=Controller(cfg, cycles=3), draws=[(0.1, 2e-4)])
    y = sim.y
    boundary = (y[S["acc_m_intake_kg"]] - y[S["acc_m_exh_kg"]] - y[S["acc_m_res_out_kg"]]
                + y[S["acc_m_buf_fill_kg"]])
    assert _masses(sim) - m0 == pytest.approx(boundary, abs=1e-12 * m0 + 1e-15)
    assert y[S["acc_m_res_out_kg"]] > 0  # the draw really drew


def test_mass_is_conserved_in_closed_volumes(cfg):
    """Spark and combustion with every actuated valve shut: no mass is created or lost."""
    sim = Simulator(cfg)
    y = sim.y
    vc = y[S["v_comb_m3"]]
    y[S["m_fuel_comb_kg"]] = 1.5e-6
    y[S["m_comb_kg"]] += 1.5e-6 + 2.4e-5
    y[S["p_comb_pa"]] = y[S["m_comb_kg"]] * sim.params[kernel.R_AIR] * 297.0 / vc
    sim.push(0, "spark", 1.0)
    sim.push(10, "spark", 0.0)
    m_comb, m_air = y[S["m_comb_kg"]], y[S["m_comp_kg"]] + y[S["m_res_kg"]]
    sim.advance(400)
    y = sim.y
    assert sim.stats[2] == 1  # it ignited
    assert y[S["m_comb_kg"]] == m_comb  # closed: injectors and exhaust shut
    # the pump chamber and the reservoir trade air through the check valve, and take in
    # only what the intake admits
    assert y[S["m_comp_kg"]] + y[S["m_res_kg"]] - y[S["acc_m_intake_kg"]] == pytest.approx(
        m_air, rel=1e-14)
    assert y[S["acc_m_pumped_kg"]] > 1e-6
    assert sim.y[S["acc_q_comb_j"]] == pytest.approx(
        cfg["combustion.c_hr"] * cfg["gas.lhv_propane_j_kg"] * 1.5e-6, rel=0.05)


def test_energy_balance_over_a_cycle_closes(cfg):
    """Stored energy (gas, piston, diaphragms) changes by exactly the heat released minus
    losses plus the enthalpy that crossed the boundary, to the integrator's tolerance."""
    sim = Simulator(cfg)
    e0 = sim.energy()
    run_open_loop(cfg, 1, sim=sim)
    y = sim.y
    book = (y[S["acc_q_comb_j"]] - y[S["acc_q_wall_loss_j"]] - y[S["acc_q_res_loss_j"]]
            - y[S["acc_w_diss_j"]] + y[S["acc_h_fuel_in_j"]] - y[S["acc_h_comb_out_j"]]
            + y[S["acc_h_comp_in_j"]] - y[S["acc_h_res_out_j"]])
    released = y[S["acc_q_comb_j"]]
    assert released > 30.0
    assert sim.energy() - e0 == pytest.approx(book, abs=0.01 * released)


def test_heat_release_totals_the_charge_energy(cfg):
    """Eq 22-28: the two-stage release gives out exactly E_c, whatever the temperature path."""
    sim = Simulator(cfg)
    res = run_open_loop(cfg, 1, sim=sim)
    y = sim.y
    assert y[S["e_unburnt_j"]] + y[S["e_flame_j"]] < 1e-6
    # released heat equals C_Hr * LHV * burnt propane; propane left unburnt stays in the books
    burnt = y[S["acc_m_fuel_in_kg"]] - y[S["m_fuel_comb_kg"]]
    assert y[S["acc_q_comb_j"]] == pytest.approx(
        cfg["combustion.c_hr"] * cfg["gas.lhv_propane_j_kg"] * burnt, rel=0.02)
    assert res.stats["ignitions"] == 1


def test_buffer_drop_accounts_for_the_propane(cfg):
    """ch. 6 Eq 13 on the (isothermal) buffer equals the propane that entered the chamber."""
    sim = Simulator(cfg)
    res = run_open_loop(cfg, 3, sim=sim)
    total = sum(c["fuel_kg"] for c in res.cycles if c["fuel_method"] == "eq13")
    assert all(c["fuel_method"] == "eq13" for c in res.cycles)
    assert total == pytest.approx(sim.y[S["acc_m_fuel_in_kg"]], rel=1e-6)


def test_diaphragm_curve_is_eq33_times_scale(cfg):
    p = pack_params(cfg)
    dv_mm3 = 3e4
    k = (4.3e-18 * dv_mm3 ** 3 - 3.2e-12 * dv_mm3 ** 2 + 2.4e-7 * dv_mm3 + 0.0074)
    expected = 2 * cfg["diaphragm.stiffness_scale"] * k * dv_mm3 * 1e3
    assert kernel.diaphragm_pressure(dv_mm3 * 1e-9, p) == pytest.approx(expected, rel=1e-12)
    # its stored energy is the integral of P dV
    xs = np.linspace(0, dv_mm3 * 1e-9, 2001)
    ps = np.array([kernel.diaphragm_pressure(x, p) for x in xs])
    assert kernel.diaphragm_energy(xs[-1], p) == pytest.approx(np.trapezoid(ps, xs), rel=1e-5)


def test_piston_never_passes_its_stops(cfg):
    blocks = []
    run_open_loop(cfg, 4, on_block=lambda b, e: blocks.append(b))
    tr = np.concatenate([b.true for b in blocks])
    assert tr[:, O["v_comb_m3"]].min() >= cfg["chambers.v_comb_min_m3"] * (1 - 1e-9)
    assert tr[:, O["v_comp_m3"]].min() >= cfg["chambers.v_comp_min_m3"] * (1 - 1e-9)
    assert tr[:, O["x_check_m"]].min() >= 0.0
    assert tr[:, O["x_check_m"]].max() <= cfg["check_valve.x_max_m"] * (1 + 1e-9)
    assert np.isfinite(tr).all()


def test_state_names_cover_the_state_vector():
    assert len(STATE_NAMES) == N_STATES == len(set(STATE_NAMES))
    assert len(kernel.ERR_SCALE) == N_STATES


# --- component laws against independent numbers (hand calculations, analytic solutions) ----
# Isentropic orifice, textbook form (not the code's C1/C2 form): choked
#   mdot = Cd a pu sqrt(g / (R Tu)) (2 / (g + 1))^((g + 1) / (2 (g - 1))),
# subsonic, r = pd / pu,
#   mdot = Cd a pu sqrt(2 g / (R Tu (g - 1)) (r^(2/g) - r^((g + 1)/g))).
# Air g = 1012 / 723.7 = 1.398369, R = 288.3 J/(kg K); propane g = 1.13, R = 188.56 J/(kg K).
HAND_ORIFICE = (
    # (gas, Cd a [m^2], pu [Pa], Tu [K], pd [Pa], mdot [kg/s] by hand)
    ("air", 0.5 * 1.82e-6, 560e3, 297.0, 101353.0, 1.191995e-3),    # choked, r = 0.181
    ("air", 0.5 * 7.854e-5, 150e3, 900.0, 101353.0, 7.525163e-3),   # subsonic, r = 0.676
    ("propane", 0.5 * 1.82e-6, 226.1e3, 297.0, 101353.0, 5.517239e-4),  # choked, r = 0.448
    ("propane", 0.5 * 1.82e-6, 226.1e3, 297.0, 180e3, 4.767202e-4),     # subsonic, r = 0.796
)


@pytest.mark.parametrize("gas, cda, pu, tu, pd, mdot", HAND_ORIFICE)
def test_orifice_law_against_hand_computed_flows(cfg, gas, cda, pu, tu, pd, mdot):
    """Eq 30-31 with the model's own constants (pack_params) against the textbook numbers."""
    p = pack_params(cfg)
    if gas == "air":
        consts = (p[kernel.GAM], p[kernel.C1_AIR], p[kernel.C2_AIR], p[kernel.PCR_AIR],
                  p[kernel.PSI_LAM_AIR], p[kernel.R_LAM])
    else:
        consts = (p[kernel.GAM_PROP], p[kernel.C1_PROP], p[kernel.C2_PROP], p[kernel.PCR_PROP],
                  p[kernel.PSI_LAM_PROP], p[kernel.R_LAM])
    assert kernel.orifice(cda, pu, tu, pd, 300.0, *consts)[0] == pytest.approx(mdot, rel=1e-5)
    # and backwards: the same flow, negative
    assert kernel.orifice(cda, pd, 300.0, pu, tu, *consts)[0] == pytest.approx(-mdot, rel=1e-5)


def _state(sim, **kw):
    """A copy of the state with pressures and temperatures set (masses from P V = m R T)."""
    y = sim.y.copy()
    p = sim.params
    r_air = p[kernel.R_AIR]
    vc = kw.get("vc", y[S["v_comb_m3"]])
    y[S["v_comb_m3"]] = vc
    vp = p[kernel.V_SUM] - vc
    for pk, mk, v, tk in (("p_comb_pa", "m_comb_kg", vc, "tc"), ("p_comp_pa", "m_comp_kg", vp, "tp"),
                          ("p_res_pa", "m_res_kg", p[kernel.V_RES], "tr")):
        if pk in kw:
            y[S[pk]] = kw[pk]
        y[S[mk]] = y[S[pk]] * v / (r_air * kw.get(tk, 297.0))
    if "p_buf_pa" in kw:
        y[S["m_buf_kg"]] = kw["p_buf_pa"] * p[kernel.BUF_V] / (p[kernel.R_PROP] * p[kernel.T_AMB])
    for k in ("a_air", "a_fuel", "a_exh", "x_check_m", "v_check_m_s", "q_m3_s"):
        if k in kw:
            y[S[k]] = kw[k]
    return y


def test_injector_and_exhaust_flows_in_the_model_equal_hand_numbers(cfg):
    """Through the right-hand side: the air injector wide open from a 560 kPa reservoir into
    the chamber at atmosphere (choked, flaps fully open above 393 kPa), the exhaust venting a
    900 K chamber at 150 kPa (subsonic), the propane injector from the 226.1 kPa buffer (flap
    factor (226.1 - 101.353 - 27.58) / (393 - 27.58) = 0.265905, Eq 34-36)."""
    sim = Simulator(cfg)
    y = _state(sim, p_res_pa=560e3, a_air=1.0)
    dy = _rhs(sim, y)
    assert dy[S["m_comb_kg"]] == pytest.approx(1.191995e-3, rel=1e-5)
    assert dy[S["m_res_kg"]] == pytest.approx(-1.191995e-3, rel=1e-5)
    y = _state(sim, p_comb_pa=150e3, tc=900.0, a_exh=1.0)
    assert _rhs(sim, y)[S["m_comb_kg"]] == pytest.approx(-7.525163e-3, rel=1e-5)
    y = _state(sim, p_buf_pa=226.1e3, a_fuel=1.0)
    dy = _rhs(sim, y)
    assert dy[S["m_fuel_comb_kg"]] == pytest.approx(0.265905 * 5.517239e-4, rel=1e-5)
    assert dy[S["m_buf_kg"]] == pytest.approx(-0.265905 * 5.517239e-4, rel=1e-5)


def test_check_valve_flow_area_and_force_balance_at_a_lift(cfg):
    """Eq 37-38 at 1 mm lift, 700 kPa / 400 K in the compression chamber, 600 kPa reservoir:
    area 2 pi r x = 2 pi 5.56 mm 1 mm = 3.49345e-5 m^2 (below Av); subsonic flow per unit Cd
    0.0354212 kg/s (textbook form); force (700 - 600) kPa x 97.0 mm^2 - 583.3 N/m (1 + 6.5) mm
    - 2 x 0.05 sqrt(583.3 x 0.0184) x 0.5 m/s = 5.16144 N, i.e. 280.513 m/s^2 on 18.4 g.
    At 5 mm the area is capped at Av = 1.1084e-4 m^2 (2 pi r x would be 1.747e-4)."""
    sim = Simulator(cfg)
    cd = cfg["check_valve.cd"]
    y = _state(sim, p_comp_pa=700e3, tp=400.0, p_res_pa=600e3, x_check_m=1e-3, v_check_m_s=0.5)
    dy = _rhs(sim, y)
    assert -dy[S["m_comp_kg"]] == pytest.approx(cd * 0.0354212, rel=1e-5)
    assert dy[S["m_res_kg"]] == pytest.approx(cd * 0.0354212, rel=1e-5)
    assert dy[S["v_check_m_s"]] == pytest.approx(280.513, rel=1e-5)
    assert dy[S["x_check_m"]] == 0.5
    y5 = _state(sim, p_comp_pa=700e3, tp=400.0, p_res_pa=600e3, x_check_m=5e-3)
    assert _rhs(sim, y5)[S["m_comp_kg"]] == pytest.approx(
        -cd * 0.0354212 * 1.1084e-4 / 3.49345e-5, rel=1e-5)


# Eq 33 read literally, by hand: K_tot/2 = 4.3e-18 dV^3 - 3.2e-12 dV^2 + 2.4e-7 dV + 0.0074
# [kPa/mm^3], P = K_tot dV; the model multiplies by diaphragm.stiffness_scale.
HAND_EQ33 = ((1e4, 189.686e3), (3e4, 710.166e3), (5e4, 1193.75e3))  # (dV mm^3, P Pa)


@pytest.mark.parametrize("dv_mm3, p_literal", HAND_EQ33)
def test_diaphragm_pressure_against_eq33_by_hand(cfg, dv_mm3, p_literal):
    """The diaphragm law and its place in the piston's force balance (Eq 17, 33): with equal
    chamber pressures and the piston at rest, I dQ/dt = -P_dia."""
    sim = Simulator(cfg)
    scale = cfg["diaphragm.stiffness_scale"]
    dv = dv_mm3 * 1e-9
    assert kernel.diaphragm_pressure(dv, sim.params) == pytest.approx(scale * p_literal, rel=1e-9)
    y = _state(sim, vc=cfg["chambers.v_comb_min_m3"] + dv)
    assert _rhs(sim, y)[S["q_m3_s"]] == pytest.approx(
        -scale * p_literal / cfg["piston.inertance_kg_m4"], rel=1e-9)


def test_reservoir_cools_along_its_analytic_curve(cfg):
    """ch. 6 Eq 20 in a closed reservoir (every valve shut): m cv dT/dt = -H (T - T_amb), so
    T = T_amb + (T0 - T_amb) exp(-t H / (m cv)) and P = m R T / V (V, m constant)."""
    sim = Simulator(cfg)
    p = sim.params
    t0, p0 = 350.0, 600e3
    sim.y[S["p_res_pa"]] = p0
    sim.y[S["m_res_kg"]] = m = p0 * p[kernel.V_RES] / (p[kernel.R_AIR] * t0)
    b = sim.advance(500)  # 50 ms, about five time constants
    h, t_amb, cv = cfg["reservoir.heat_loss_w_per_k"], cfg["gas.t_amb_k"], cfg["gas.cv_air_j_kg_k"]
    tau = m * cv / h
    assert tau == pytest.approx(11.1e-3, rel=0.01)  # by hand: 3.0738 g x 723.7 / 200 W/K
    t = b.t_s
    p_exact = m * p[kernel.R_AIR] * (t_amb + (t0 - t_amb) * np.exp(-t / tau)) / p[kernel.V_RES]
    drop = p0 - p_exact[-1]
    assert np.abs(b.true[:, O["p_res_pa"]] - p_exact).max() < 1e-3 * drop
    # the heat it lost by the end (t = 50 ms): m cv (T0 - T(t))
    t_end = 500 * 1e-4
    assert sim.y[S["acc_q_res_loss_j"]] == pytest.approx(
        m * cv * (t0 - t_amb) * (1 - math.exp(-t_end / tau)), rel=1e-3)


# --- a sensor of finite bandwidth: a first-order low pass ----------------------------------
#
# `sensors.<id>_bandwidth_hz` = fc makes the transducer a first-order low pass 1 / (1 + s / wc),
# wc = 2 pi fc, discretised exactly at 10 kHz for an input held over each sample interval (the
# interval ending at the sample): after a step first read at sample k0 the reading at sample
# k0 + m is the continuous step response at t = (m + 1) * 1e-4 s, 1 - exp(-wc t).

DT = 1e-4


def _step_response(fc, m):
    return 1.0 - np.exp(-2 * np.pi * fc * (np.asarray(m) + 1) * DT)


def test_sensor_bandwidth_step_response_is_first_order(cfg):
    from hiflpc_ros.core.channels import N_COMMANDS, N_OUTPUTS, SENSORS
    from hiflpc_ros.core.sensors import SensorBank
    fc = 500.0
    bank = SensorBank(cfg.with_values({"sensors.compression_bandwidth_hz": fc}))
    n, k0, lo, hi = 400, 50, 1.0e5, 3.0e5
    true = np.full((n, N_OUTPUTS), 2.0e5)
    true[:, O["p_comp_pa"]] = np.where(np.arange(n) >= k0, hi, lo)
    cmds = np.zeros((n, N_COMMANDS))
    # two calls: the filter carries its state from one block to the next
    got = np.concatenate([bank.measure(true[:123], cmds[:123]),
                          bank.measure(true[123:], cmds[123:])])
    comp = [s[0] for s in SENSORS].index("compression")
    y = got[:, comp]
    assert np.all(y[:k0] == lo)                        # settled on its first reading
    m = np.arange(n - k0)
    np.testing.assert_allclose((y[k0:] - lo) / (hi - lo), _step_response(fc, m),
                               rtol=0, atol=1e-12)
    # one time constant (0.318 ms) after the step: 1 - 1/e of the way, between samples 3, 4
    assert (y[k0 + 2] - lo) / (hi - lo) < 1 - math.exp(-1) < (y[k0 + 3] - lo) / (hi - lo)
    for i, s in enumerate(SENSORS):                  # the other sensors read as ideal
        if i != comp:
            assert np.array_equal(got[:, i], true[:, O[s[1]]])


def test_sensor_bandwidth_attenuates_as_a_low_pass(cfg):
    """Sines through the filter: amplitude |H| = 1 / sqrt(1 + (f / fc)^2) of the continuous
    first-order low pass (-3 dB at fc). The exact discretisation is within 0.05 % of it at
    fc / 4 and 0.4 % at fc (10 kHz sampling); bound 1 %."""
    from hiflpc_ros.core.channels import N_COMMANDS, N_OUTPUTS
    from hiflpc_ros.core.sensors import SensorBank
    fc = 500.0
    n = 20000
    t = np.arange(n) * DT
    for f in (fc / 4, fc):
        bank = SensorBank(cfg.with_values({"sensors.reservoir_bandwidth_hz": fc}))
        true = np.full((n, N_OUTPUTS), 1.0e5)
        true[:, O["p_res_pa"]] = 5.0e5 + 1.0e4 * np.sin(2 * np.pi * f * t)
        y = bank.measure(true, np.zeros((n, N_COMMANDS)))[:, 2] - 5.0e5
        late = slice(n // 2, n)                        # long after the start transient
        amp = np.sqrt(2 * np.mean(y[late] ** 2))
        assert amp / 1.0e4 == pytest.approx(1 / math.sqrt(1 + (f / fc) ** 2), rel=0.01), f


def test_sensor_bandwidth_in_a_model_run(cfg):
    """In a run: the combustion sensor with a 300 Hz bandwidth reads the superposition of the
    step responses of every sample-to-sample change of the true chamber pressure; the run
    itself, the other sensors and the true outputs are as with an ideal sensor."""
    from hiflpc_ros.core.channels import SENSORS
    fc = 300.0

    def run(bw):
        blocks = []
        run_open_loop(cfg.with_values({"sensors.combustion_bandwidth_hz": bw}), 1,
                      on_block=lambda b, _e: blocks.append(b))
        return blocks
    from hiflpc_ros.core.model import SampleBlock
    ideal, filt = SampleBlock.concat(run(0.0)), SampleBlock.concat(run(fc))
    assert np.array_equal(filt.true, ideal.true)
    assert np.array_equal(filt.measured[:, 1:], ideal.measured[:, 1:])
    x = ideal.true[:, O[SENSORS[0][1]]]
    want = x[0] + np.convolve(np.diff(x), _step_response(fc, np.arange(x.size)))[:x.size - 1]
    y = filt.measured[:, 0]
    assert y[0] == x[0]
    np.testing.assert_allclose(y[1:], want, rtol=1e-9, atol=1e-3)
    # the ~2.3 MPa combustion peak (a few ms wide) comes out lower (measured 0.96 of it) and
    # later
    assert y.max() < 0.98 * x.max() and np.argmax(y) > np.argmax(x)
