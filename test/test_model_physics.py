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
    kernel.rhs(sim.y if y is None else y, sim.u if u is None else u, sim.params, dy, dg)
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
    assert len(kernel.ATOL) == N_STATES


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
