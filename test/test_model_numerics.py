"""The integrator as numerics: converged figures, exact dense output, one kernel whichever way it
was compiled. (Physics of the right-hand side: test_model_physics.py.)"""
import numpy as np
import pytest

from hiflpc_ros.core import kernel
from hiflpc_ros.core.channels import CYCLE_FIELDS, O, SAMPLE_DT_S
from hiflpc_ros.core.config import load_config
from hiflpc_ros.core.model import Simulator
from hiflpc_ros.core.runner import run_open_loop

TIGHT = {"numerics.rtol": 1e-7, "numerics.h_max_s": 1e-5}


def headline(result) -> dict:
    """Every headline figure of a run's summary: the mean of each cycle figure, the reservoir
    after the run and its gain over the run."""
    fig = {k: v for k, v in result.mean.items() if k != "index"}
    fig["p_res_end_pa"] = result.cycles[-1]["p_res_end_pa"]
    fig["reservoir_gain_pa"] = result.cycles[-1]["p_res_end_pa"] - result.cycles[0]["p_res_start_pa"]
    return fig


def test_the_14_cycle_summary_is_converged():
    """`hiflpc simulate --cycles 14 --p-res0 542e3` at the default step control against the same
    run at rtol 1e-7 and steps of at most 10 us: every headline figure within 0.5 %."""
    base = load_config(overrides={"initial.p_res_pa": 542e3})
    fig = headline(run_open_loop(base, 14))
    ref = headline(run_open_loop(base.with_values(TIGHT), 14))
    assert set(fig) >= set(CYCLE_FIELDS) - {"index"}
    worst = {k: abs(fig[k] / ref[k] - 1.0) for k in ref}
    assert max(worst.values()) < 0.005, worst


def test_interpolated_samples_equal_a_run_stepping_on_every_sample():
    """The dense output (cubic Hermite between step ends) against the same cycle forced to end
    a step on every sample (a no-op internal input at each one), both at rtol 1e-6 so that
    the two step sequences agree far better than the interpolation could be wrong."""
    cfg = load_config(overrides={"numerics.rtol": 1e-6})
    runs = []
    for forced in (False, True):
        sim = Simulator(cfg)
        if forced:
            for k in range(1, 2500):
                sim.push_internal(k, "energy_scale", 1.0)
        blocks = []
        run_open_loop(cfg, 1, sim=sim, on_block=lambda b, e: blocks.append(b.true))
        runs.append((np.concatenate(blocks), sim.stats[0]))
    (free, n_free), (stepped, n_stepped) = runs
    assert n_stepped > n_free + 1000  # the free run interpolates wherever a step spans samples
    for name, tol in (("p_comb_pa", 20.0), ("p_comp_pa", 20.0), ("p_res_pa", 1.0),
                      ("v_comb_m3", 1e-10), ("x_check_m", 1e-6), ("t_comb_k", 0.05)):
        assert np.abs(free[:, O[name]] - stepped[:, O[name]]).max() < tol, name


def test_a_long_span_is_the_same_samples_as_period_by_period():
    """Simulator.advance over many periods (written into one set of arrays, as a replay asks
    for a whole run) gives the samples of asking period by period and in odd-sized pieces, to
    the last bit, with noisy sensors."""
    from hiflpc_ros.core.controller import CycleTiming
    cfg = load_config(overrides={"sensors.combustion_noise_pa": 2e3,
                                 "sensors.reservoir_noise_pa": 500.0})
    timing = CycleTiming.from_config(cfg)
    n = 3 * timing.period

    def run(piece):
        sim = Simulator(cfg)
        for c in range(3):
            for k, ch, v in timing.events(c * timing.period):
                sim.push(k, ch, v)
        parts, got = [], 0
        while got < n:
            b = sim.advance(min(piece or n, n - got))
            parts.append(b)
            got += b.n
        return [np.concatenate([getattr(b, f) for b in parts]) for f in ("true", "measured",
                                                                         "commands")]
    whole, by_period, odd = run(None), run(100), run(37)   # 100 samples: one period
    for a, b, c in zip(whole, by_period, odd):
        assert a.shape[0] == n and np.array_equal(a, b) and np.array_equal(a, c)
    assert np.std(whole[1][:, 0] - whole[0][:, O["p_comb_pa"]]) > 0   # the sensors are noisy


def test_stops_are_located_and_never_passed():
    """The piston returns onto its stop and the pump valve onto its seat inside steps: each
    impact is located (a step ends there), nothing passes a stop, and the contact projection
    leaves the gas consistent (no jump in the chambers' temperatures at the impacts)."""
    cfg = load_config()
    blocks = []
    sim = Simulator(cfg)
    run_open_loop(cfg, 2, sim=sim, on_block=lambda b, e: blocks.append(b.true))
    tr = np.concatenate(blocks)
    assert sim.stats[4] > 0  # impacts located by shortening steps
    assert tr[:, O["v_comb_m3"]].min() >= cfg["chambers.v_comb_min_m3"]
    assert tr[:, O["x_check_m"]].min() >= 0.0
    # the returns onto the stop: the compression chamber's temperature runs on smoothly there
    # (a stop passed unseen and projected back used to drop it by ~5 K in one sample)
    vc = tr[:, O["v_comb_m3"]]
    on = vc <= cfg["chambers.v_comb_min_m3"] * (1 + 1e-9)
    hits = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    assert hits.size >= 2
    t_comp = tr[:, O["t_comp_k"]]
    for i in hits:
        jumps = np.abs(np.diff(t_comp[i - 3:i + 4]))
        assert jumps.max() < 0.5, (i, jumps)


def test_the_ahead_of_time_kernel_is_the_jit_kernel():
    """The compiled module `hiflpc simulate` loads and numba's JIT of the same source give the
    same bits (same machine-code target); without a C compiler the JIT is all there is."""
    aot = kernel.load_advance(build=True)
    kernel.jit_compile()
    jit = kernel._advance
    if aot is jit:
        pytest.skip("no ahead-of-time kernel on this machine (the JIT is used)")
    cfg = load_config()
    out = []
    for fn in (aot, jit):
        saved = kernel.advance
        kernel.advance = fn
        try:
            blocks = []
            run_open_loop(cfg, 2, on_block=lambda b, e: blocks.append(b.true))
        finally:
            kernel.advance = saved
        out.append(np.concatenate(blocks))
    assert np.array_equal(out[0], out[1])


def test_sample_clock_is_the_sample_index():
    assert SAMPLE_DT_S == 1e-4


def test_rosenbrock_w_coefficients_have_their_orders():
    """The kernel's ROS34PW2 tables on y' = f(y) (a nonlinear 3-state problem) with a random W
    (not the Jacobian): global order 3 for the solution whatever W, local order 3 (error
    ~h^3) for the embedded estimate. A wrong coefficient drops an order."""
    from scipy.integrate import solve_ivp
    g, a, c = kernel.RW_G, kernel.RW_A, kernel.RW_C
    b, bh = kernel.RW_B, kernel.RW_B - kernel.RW_E
    w = np.random.default_rng(1).normal(size=(3, 3))

    def f(y):
        return np.array([-y[1] * y[2] + 0.3 * np.sin(y[0]), y[0] * y[2] - 0.5 * y[1],
                         -0.5 * y[0] * y[1] + 0.1 * y[2] ** 2])

    def step(y, h):
        m = np.eye(3) - g * h * w
        k = np.zeros((4, 3))
        for i in range(4):
            k[i] = np.linalg.solve(m, h * f(y + a[i, :i] @ k[:i]) + h * w @ (c[i, :i] @ k[:i]))
        return y + b @ k, y + bh @ k

    y0 = np.array([1.0, 0.5, -0.3])
    exact = solve_ivp(lambda t, y: f(y), (0, 1), y0, method="DOP853", rtol=1e-13, atol=1e-13)
    errs = []
    for n in (20, 40, 80):
        y = y0.copy()
        for _ in range(n):
            y = step(y, 1.0 / n)[0]
        errs.append(np.linalg.norm(y - exact.y[:, -1]))
    assert np.log2(errs[0] / errs[1]) == pytest.approx(3.0, abs=0.15)
    assert np.log2(errs[1] / errs[2]) == pytest.approx(3.0, abs=0.15)
    local = []
    for h in (0.05, 0.025):
        ref = solve_ivp(lambda t, y: f(y), (0, h), y0, method="DOP853", rtol=1e-13, atol=1e-13)
        local.append(np.linalg.norm(step(y0, h)[1] - ref.y[:, -1]))
    assert np.log2(local[0] / local[1]) == pytest.approx(3.0, abs=0.15)


def test_the_kernel_and_cvode_agree_on_the_same_model():
    """The hand-written integrator against SUNDIALS CVODE (tools/cvode_ref.py) on the same
    right-hand side, commands and end stops, one prototype cycle: CVODE reaches rtol 1e-10 (it
    stopped at the minimum step at the first pump stroke while the check valve rested on its seat
    with a corrector's residual speed), and the two meet at every sample to 1e-6 of the
    reservoir's and 1e-5 of the chambers' peak pressures (measured 1.0e-7, 8.9e-7 and 2.3e-6; a
    reference that held the piston on its stop past its release was 1.2e-4 and 9.4e-3 apart)."""
    from hiflpc_ros.tools.cvode_ref import run_cvode, run_kernel
    base = load_config()
    ref, _, st = run_cvode(base, 1, 1e-10)
    assert st["stop_events"] > 0
    out, _, _ = run_kernel(base.with_values({"numerics.rtol": 1e-6, "numerics.h_max_s": 1e-4}), 1)
    for name, tol in (("p_res_pa", 1e-6), ("p_comb_pa", 1e-5), ("p_comp_pa", 1e-5)):
        err = np.max(np.abs(out[:, O[name]] - ref[:, O[name]])) / np.max(np.abs(ref[:, O[name]]))
        assert err < tol, (name, err)
