"""The HIFLPC plant: parameters packed for the kernel, initial state, and the Simulator.

The Simulator holds the model state and a schedule of commands in simulated time. It never
reads a clock: a caller asks for samples (`advance`) and pushes commands stamped with the sample
at which they take effect (`push`). Integration always proceeds in whole controller periods
(the sync grid), so the samples do not depend on how a caller chunks its requests: a ROS plant
publishing 100-sample batches and `hiflpc simulate` writing a CSV produce identical numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from . import kernel

from .channels import (C, N_COMMANDS, N_OUTPUTS, N_STATES, O, S, SAMPLE_DT_S, SENSORS,
                       STATE_NAMES, sample_index)
from .config import Config, ConfigError, load_config
from .protocol import CommandError, check_command
from .sensors import SensorBank


def gas_constants(gam: float, r_gas: float, r_lam: float):
    """C1, C2, P_cr of the orifice law (Eq 30-31) and its laminar-blend value psi(r_lam)."""
    c1 = math.sqrt(gam / r_gas * (2.0 / (gam + 1.0)) ** ((gam + 1.0) / (gam - 1.0)))
    c2 = math.sqrt(2.0 * gam / (r_gas * (gam - 1.0)))
    pcr = (2.0 / (gam + 1.0)) ** (gam / (gam - 1.0))
    psi = r_lam ** (1.0 / gam) * math.sqrt(1.0 - r_lam ** ((gam - 1.0) / gam))
    return c1, c2, pcr, psi


def pack_params(cfg: Config) -> np.ndarray:
    """The kernel's parameter vector (kernel.KPARAMS) from a validated Config."""
    g = cfg.section
    gas, pis, dia, ch, va, ck, co, res, buf, num = (
        g("gas"), g("piston"), g("diaphragm"), g("chambers"), g("valves"), g("check_valve"),
        g("combustion"), g("reservoir"), g("buffer"), g("numerics"))
    r_air = gas["cp_air_j_kg_k"] - gas["cv_air_j_kg_k"]
    gam = gas["cp_air_j_kg_k"] / gas["cv_air_j_kg_k"]
    r_lam = num["laminar_ratio"]
    c1a, c2a, pcra, psia = gas_constants(gam, r_air, r_lam)
    c1p, c2p, pcrp, psip = gas_constants(gas["gamma_propane"], gas["r_propane_j_kg_k"], r_lam)
    d2 = math.sqrt(4.0 * pis["a2_m2"] / math.pi)
    # Darcy-Weisbach: R Q = 8 f rho L2 |Q| Q / (pi^2 d2^5)   (ch. 5, Eq 17 loss term)
    fric = 8.0 * pis["friction_factor"] * pis["rho_kg_m3"] * pis["l2_m"] / (math.pi ** 2 * d2 ** 5)
    ks = 2.0 * dia["stiffness_scale"]  # Eq 33 fits K_tot / 2
    if ch["v_comb_init_m3"] < ch["v_comb_min_m3"]:
        raise ConfigError("'chambers.v_comb_init_m3' must be >= 'chambers.v_comb_min_m3'",
                          "chambers.v_comb_init_m3")
    v_sum = ch["v_comb_init_m3"] + ch["v_comp_init_m3"]
    if v_sum - ch["v_comp_min_m3"] <= ch["v_comb_min_m3"]:
        raise ConfigError("chamber volumes leave the piston no stroke", "chambers.v_comp_init_m3")
    vals = dict(
        p_atm_pa=gas["p_atm_pa"], t_amb_k=gas["t_amb_k"], cp_air_j_kg_k=gas["cp_air_j_kg_k"],
        gamma_air=gam, r_air_j_kg_k=r_air, r_propane_j_kg_k=gas["r_propane_j_kg_k"],
        gamma_propane=gas["gamma_propane"], lhv_propane_j_kg=gas["lhv_propane_j_kg"],
        afr_stoich=gas["afr_stoich"],
        c1_air_s_sqrtk_m=c1a, c2_air_s_sqrtk_m=c2a, pcr_air=pcra, psi_lam_air=psia,
        c1_propane_s_sqrtk_m=c1p, c2_propane_s_sqrtk_m=c2p, pcr_propane=pcrp,
        psi_lam_propane=psip, laminar_ratio=r_lam,
        inertance_kg_m4=pis["inertance_kg_m4"], friction_pa_s2_m6=fric,
        diaphragm_damping_pa_s_m3=pis["diaphragm_damping_pa_s_m3"],
        restitution=pis["restitution"], residual_flow_m3_s=pis["residual_flow_m3_s"],
        ktot_c3_kpa_mm12=ks * dia["c3_kpa_mm12"], ktot_c2_kpa_mm9=ks * dia["c2_kpa_mm9"],
        ktot_c1_kpa_mm6=ks * dia["c1_kpa_mm6"], ktot_c0_kpa_mm3=ks * dia["c0_kpa_mm3"],
        v_comb_min_m3=ch["v_comb_min_m3"], v_comp_min_m3=ch["v_comp_min_m3"], v_sum_m3=v_sum,
        v_res_m3=ch["v_res_m3"],
        cd=va["cd"], valve_zeta=va["zeta"],
        air_area_m2=va["air_area_m2"], air_wn_rad_s=va["air_wn_rad_s"],
        fuel_area_m2=va["fuel_area_m2"], fuel_wn_rad_s=va["fuel_wn_rad_s"],
        exh_area_m2=va["exh_area_m2"], exh_wn_rad_s=va["exh_wn_rad_s"],
        int_area_m2=va["int_area_m2"], int_wn_rad_s=va["int_wn_rad_s"],
        int_open_band_pa=va["int_open_band_pa"],
        bfv_area_m2=va["bfv_area_m2"], bfv_wn_rad_s=va["bfv_wn_rad_s"],
        flap_crack_pa=va["flap_crack_pa"],
        flap_full_pa=max(va["flap_full_pa"], va["flap_crack_pa"] + 1.0),  # a non-empty ramp
        ck_mass_kg=ck["mass_kg"], ck_k_n_per_m=ck["k_n_per_m"],
        ck_damping_n_s_m=2.0 * ck["zeta"] * math.sqrt(ck["k_n_per_m"] * ck["mass_kg"]),
        ck_face_radius_m=ck["face_radius_m"], ck_piston_area_m2=ck["piston_area_m2"],
        ck_flow_area_max_m2=ck["flow_area_max_m2"], ck_preload_m=ck["preload_m"],
        ck_x_max_m=ck["x_max_m"], ck_restitution=ck["restitution"],
        ck_leak_area_m2=ck["leak_area_m2"], ck_cd=ck["cd"],
        comb_k_1_s=co["k_1_s"], comb_a_k=co["a_k"], comb_zeta=co["zeta"], c_hr=co["c_hr"],
        wall_h_w_per_k=co["wall_h_w_per_k"],
        res_heat_loss_w_per_k=res["heat_loss_w_per_k"], res_leak_area_m2=res["leak_area_m2"],
        buf_v_m3=buf["v_m3"], buf_supply_p_pa=buf["supply_p_pa"],
        rtol=num["rtol"], h_max_s=num["h_max_s"],
    )
    if vals.keys() != kernel.K.keys():
        raise AssertionError(f"pack_params and kernel.KPARAMS differ: {set(vals) ^ set(kernel.K)}")
    p = np.empty(kernel.N_KPARAMS)
    for name, i in kernel.K.items():
        p[i] = vals[name]
    return p


def buffer_mass(cfg: Config, p_buf_pa: float) -> float:
    """Propane in the buffer tank at pressure p_buf_pa (isothermal at ambient: P = m R T / V)."""
    return p_buf_pa * cfg["buffer.v_m3"] / (cfg["gas.r_propane_j_kg_k"] * cfg["gas.t_amb_k"])


def initial_state(cfg: Config, p: np.ndarray, p_res0: float | None = None) -> np.ndarray:
    """At rest before the first cycle: chambers at atmosphere, piston on its stop, valves shut."""
    y = np.zeros(N_STATES)
    t = cfg["gas.t_amb_k"]
    p_atm = cfg["gas.p_atm_pa"]
    r_air = p[kernel.R_AIR_J_KG_K]
    vc = cfg["chambers.v_comb_init_m3"]
    vp = p[kernel.V_SUM_M3] - vc
    pres = cfg["initial.p_res_pa"] if p_res0 is None else float(p_res0)
    y[S["p_comb_pa"]] = p_atm
    y[S["m_comb_kg"]] = p_atm * vc / (r_air * t)
    y[S["p_comp_pa"]] = p_atm
    y[S["m_comp_kg"]] = p_atm * vp / (r_air * t)
    y[S["p_res_pa"]] = pres
    y[S["m_res_kg"]] = pres * cfg["chambers.v_res_m3"] / (r_air * t)
    y[S["m_buf_kg"]] = buffer_mass(cfg, cfg["initial.p_buf_pa"])
    y[S["v_comb_m3"]] = vc
    return y


@dataclass
class SampleBlock:
    """Consecutive 10 kHz samples: `k0` is the global index of the first (t = k * 1e-4 s)."""
    k0: int
    true: np.ndarray       # (n, N_OUTPUTS), channels.OUTPUTS, the model's own values
    measured: np.ndarray   # (n, 4), channels.SENSORS, what the transducers report
    commands: np.ndarray   # (n, N_COMMANDS), command levels as applied at each sample

    @property
    def n(self) -> int:
        return self.true.shape[0]

    @property
    def t_s(self) -> np.ndarray:
        return (self.k0 + np.arange(self.n)) * SAMPLE_DT_S

    @staticmethod
    def concat(blocks: list["SampleBlock"]) -> "SampleBlock":
        return SampleBlock(blocks[0].k0, np.concatenate([b.true for b in blocks]),
                           np.concatenate([b.measured for b in blocks]),
                           np.concatenate([b.commands for b in blocks]))

    def slice(self, a: int, b: int) -> "SampleBlock":
        return SampleBlock(self.k0 + a, self.true[a:b], self.measured[a:b], self.commands[a:b])


# Keys whose value the Simulator fixes when it is built (the state's meaning, the sample grid,
# the ignition delay it schedules with each spark): a change needs a new Simulator.
RESTART_PREFIXES = ("gas.", "chambers.", "initial.")
RESTART_KEYS = frozenset({"buffer.v_m3", "combustion.ignition_delay_s", "controller.period_s"})


def needs_restart(key: str) -> bool:
    """Whether a change of config key `key` can only take effect in a new Simulator."""
    return key in RESTART_KEYS or key.startswith(RESTART_PREFIXES)


class Simulator:
    """The plant in simulated time. Commands in, samples out; no clock anywhere."""

    def __init__(self, cfg: Config | None = None, seed: int = 0, p_res0: float | None = None):
        self.cfg = cfg if cfg is not None else load_config()
        self.params = pack_params(self.cfg)
        self.y = initial_state(self.cfg, self.params, p_res0)
        self.u = np.zeros(kernel.N_INPUTS)
        self.u[kernel.U_ESCALE] = 1.0
        self.period = max(1, sample_index(self.cfg["controller.period_s"]))
        self.k = 0                      # global index of the next sample to integrate
        self._hstate = np.array([1e-6])  # the step-size proposal (kernel.advance)
        self.stats = np.zeros(5)        # kernel.advance: steps, rejections, ignitions, ...
        self._events: list[tuple[int, int, float]] = []  # (k, channel, value), time order
        self._last_k = 0                # latest command sample accepted
        self._spark_level = 0.0
        self._ign_delay = sample_index(self.cfg["combustion.ignition_delay_s"])
        self.sensors = SensorBank(self.cfg, seed)
        self._buffer: list[SampleBlock] = []
        self._buffered = 0

    # --- run-time parameters ---------------------------------------------------------------
    def retune(self, overrides: Mapping[str, float]) -> Config:
        """Apply parameter changes from the next integrated sample on and return the new Config.

        ConfigError (nothing changed) for a value outside its range or a key that
        `needs_restart`; sensor keys retune the SensorBank, every other key the kernel's
        parameters."""
        new = self.cfg.with_values(dict(overrides))
        changed = [k for k in overrides if new[k] != self.cfg[k]]
        for k in changed:
            if needs_restart(k):
                raise ConfigError(f"'{k}' can only be set at start-up (restart the plant)", k)
        if not changed:
            return self.cfg
        if any(not k.startswith("sensors.") for k in changed):
            self.params = pack_params(new)  # may raise ConfigError: nothing is changed then
        self.sensors.retune(new)
        self.cfg = new
        return new

    # --- commands --------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        """The first sample not yet integrated: commands must be stamped at or after it."""
        return self.k

    def push(self, k: int, channel: str, value: float) -> None:
        """Schedule command `channel` = `value` from sample `k` on (k * 1e-4 s)."""
        v = check_command(channel, value)
        k = int(k)
        if k < self.k:
            raise CommandError(f"command '{channel}' at t = {k * SAMPLE_DT_S:.4f} s is in the past "
                               f"(the plant has simulated to {self.k * SAMPLE_DT_S:.4f} s)")
        if k < self._last_k:
            raise CommandError(f"command '{channel}' at t = {k * SAMPLE_DT_S:.4f} s is out of order "
                               f"(a command at {self._last_k * SAMPLE_DT_S:.4f} s is already scheduled)")
        self._last_k = k
        ch = C[channel]
        self._schedule((k, ch, v))
        if channel == "spark":
            if v > 0.0 and self._spark_level == 0.0:
                self._schedule((k + self._ign_delay, kernel.U_IGNITE, 1.0))
            self._spark_level = v

    def _schedule(self, event: tuple[int, int, float]) -> None:
        """Add an event, keeping the schedule in time order (stable: push order per sample).
        An ignition delayed past the spark's end sits ahead of later pushes."""
        ev = self._events
        ev.append(event)
        if len(ev) > 1 and ev[-2][0] > event[0]:
            ev.sort(key=lambda e: e[0])

    def push_internal(self, k: int, name: str, value: float) -> None:
        """Schedule an internal input ('energy_scale': multiplies the combustion energy of
        ignitions from sample k on). Not a command: no controller sends it; synthetic-data
        harnesses use it for cycle-to-cycle variation."""
        if name != "energy_scale":
            raise CommandError(f"unknown internal input '{name}'")
        if not (math.isfinite(value) and 0.0 <= value <= 10.0):
            raise CommandError(f"energy_scale {value} must lie in [0, 10]")
        if int(k) < self.k:
            raise CommandError(f"internal input at sample {k} is in the past")
        self._schedule((int(k), kernel.U_ESCALE, float(value)))

    # --- integration -----------------------------------------------------------------------
    _NO_EVENTS = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0))

    def _run_period(self, into: tuple | None = None) -> SampleBlock:
        """The rest of the current controller period; `into`: (true, measured, commands) rows
        to write it into (views of a longer span's arrays) instead of new arrays."""
        n = self.period - (self.k % self.period)
        end = self.k + n
        ev = self._events
        if ev and ev[0][0] < end:  # the schedule is in time order (_schedule)
            i = 1
            while i < len(ev) and ev[i][0] < end:
                i += 1
            now, self._events = ev[:i], ev[i:]
            k0 = self.k
            ev_k = np.array([e[0] - k0 for e in now], dtype=np.int64)
            ev_ch = np.array([e[1] for e in now], dtype=np.int64)
            ev_val = np.array([e[2] for e in now], dtype=np.float64)
        else:  # nothing falls in this period
            ev_k, ev_ch, ev_val = self._NO_EVENTS
        if into is None:
            true, cmds = np.empty((n, N_OUTPUTS)), np.empty((n, N_COMMANDS))
        else:
            true, cmds = into[0][:n], into[2][:n]
        kernel.advance(self.y, self.u, self.params, n, ev_k, ev_ch, ev_val, true, cmds,
                       self._hstate, self.stats)
        meas = self.sensors.measure(true, cmds)
        if into is not None:
            into[1][:n] = meas
            meas = into[1][:n]
        block = SampleBlock(self.k, true, meas, cmds)
        self.k = end
        return block

    def advance(self, n: int) -> SampleBlock:
        """The next n samples (integrating whole controller periods as needed)."""
        if n <= 0:
            raise ValueError("advance needs a positive number of samples")
        if not self._buffer and n == self.period - (self.k % self.period):
            return self._run_period()  # exactly the next period: no buffering
        if not self._buffer and n > self.period:
            # a long span (a replay's whole run): the periods written into one set of arrays
            # rather than concatenated (the same samples; 1.8 ms less a 16-cycle run)
            first = self.period - (self.k % self.period)
            total = first + -(-(n - first) // self.period) * self.period
            k0 = self.k
            arrays = (np.empty((total, N_OUTPUTS)), np.empty((total, len(SENSORS))),
                      np.empty((total, N_COMMANDS)))
            a = 0
            while a < total:
                a += self._run_period(tuple(x[a:] for x in arrays)).n
            self._buffer = [SampleBlock(k0, *arrays)]
            self._buffered = total
        while self._buffered < n:
            b = self._run_period()
            self._buffer.append(b)
            self._buffered += b.n
        whole = SampleBlock.concat(self._buffer) if len(self._buffer) > 1 else self._buffer[0]
        out = whole.slice(0, n)
        rest = whole.slice(n, whole.n)
        self._buffer = [rest] if rest.n else []
        self._buffered = rest.n
        return out

    @property
    def next_sample(self) -> int:
        """Global index of the next sample `advance` will return."""
        return self.k - self._buffered

    def period_end(self) -> int:
        """The end of the controller period holding the next sample `advance` returns."""
        k = self.next_sample
        return k + self.period - (k % self.period)

    def state(self) -> dict[str, float]:
        """The full state at the end of the integrated span, by name (channels.STATES)."""
        return dict(zip(STATE_NAMES, self.y.tolist()))

    def set_tanks(self, p_res_pa: float, p_buf_pa: float) -> None:
        """Put the reservoir and the propane buffer at these pressures, everything else as it
        is: the reservoir's air mass scaled with its pressure (its gas temperature kept), the
        buffer's propane mass at the new pressure (an isothermal tank, as in initial_state).
        For a replay that runs one model cycle before a run picked up mid-operation (the
        diagnosis' pre-roll) and then starts the run at its recorded tank pressures. The
        accumulators are not touched, so the mass books do not close across the call."""
        p_res, p_buf = float(p_res_pa), float(p_buf_pa)
        if not (math.isfinite(p_res) and p_res > 0 and math.isfinite(p_buf) and p_buf > 0):
            raise ValueError(f"tank pressures must be positive and finite: {p_res}, {p_buf}")
        y = self.y
        y[S["m_res_kg"]] *= p_res / y[S["p_res_pa"]]
        y[S["p_res_pa"]] = p_res
        y[S["m_buf_kg"]] = buffer_mass(self.cfg, p_buf)

    def energy(self) -> float:
        """Stored energy [J]: gas in the three volumes, piston KE, diaphragms.

        The pump check valve is a separate mechanical subsystem (its motion displaces no gas in
        the seed's model), so its own energy is not part of this balance.
        """
        p, y = self.params, self.y
        gm1 = p[kernel.GAMMA_AIR] - 1.0
        vc = y[S["v_comb_m3"]]
        u_gas = (y[S["p_comb_pa"]] * vc + y[S["p_comp_pa"]] * (p[kernel.V_SUM_M3] - vc)
                 + y[S["p_res_pa"]] * p[kernel.V_RES_M3]) / gm1
        ke = 0.5 * p[kernel.INERTANCE_KG_M4] * y[S["q_m3_s"]] ** 2
        pe = kernel.diaphragm_energy(vc - p[kernel.V_COMB_MIN_M3], p)
        return u_gas + ke + pe


__all__ = ["Simulator", "SampleBlock", "CommandError", "pack_params", "initial_state",
           "needs_restart", "check_command", "sample_index", "O", "S"]
