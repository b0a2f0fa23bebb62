"""The compiled hot path: right-hand side of the HIFLPC model and its integrator.

Compiled (numba, ahead of time where possible), SI units, no Python objects. `rhs` is the model
(ch. 5 Eq 13-38, ch. 6 Eq 20); `advance` integrates it over whole 1e-4 s samples with an
adaptive four-stage Rosenbrock-W method (ROS34PW2, Rang & Angermann 2005):

    (I - g h W) k_i = h f(y_n + sum_j a_ij k_j) + h W sum_j c_ij k_j,   i = 1..4
    y_{n+1} = y_n + sum_i b_i k_i,   error estimate sum_i (b_i - b^_i) k_i (second order)

ROS34PW2 is third order for *any* W (a W-method), L-stable and stiffly accurate, so W only has
to capture the stiff modes: the Jacobian's diagonal (the small chambers' pressures relaxing
through orifices - the sqrt(dP) flow law near equal pressures, the 20 mm^3 end volume with the
pump valve open - the combustion poles, the valve and damper rates) plus the couplings of the
masses (and mass or enthalpy accounts) to the three pressures through the orifice flows, so that
a mass follows its chamber's stiff pressure instead of being updated explicitly beside it. W is
lower block-triangular: one pass solves it. The error is measured per state against rtol x
(typical magnitude + size) in the max norm (`_err_norm`). Samples between steps come from cubic
Hermite interpolation; commands change only at sample instants, where a step always ends. End
stops (piston, pump check valve) are located inside a step to within a contact tolerance and
applied there with the seed's restitution coefficients (`_impact_fraction`, `project_stops`).

State, command and output indices come from `channels`; parameter indices are below.
"""
import math

import numpy as np

from .channels import C, O, S, N_OUTPUTS, N_STATES, FIRST_ACCUMULATOR, SAMPLE_DT_S

# --- compilation ---------------------------------------------------------------------------
# Every function below marked @compiled is plain Python until the kernel is compiled. The
# integrator `advance` comes from an ahead-of-time compiled extension module built once per
# kernel version and machine (numba.pycc, cached next to this file like numba's own cache), so
# a process that only simulates never imports numba; without a C compiler it falls back to
# numba's JIT (same machine code target, same bits). See `advance` at the end of this file.
_COMPILED: list = []  # (function, numba options), in definition order


def compiled(**options):
    """Mark a function as part of the compiled kernel (numba nopython mode)."""
    def mark(fn):
        _COMPILED.append((fn, options))
        return fn
    return mark


# --- kernel parameter vector (filled by model.pack_params) -----------------------------------
KPARAMS = (
    "p_atm", "t_amb", "cp", "gam", "r_air", "r_prop", "gam_prop", "lhv", "afr",
    "c1_air", "c2_air", "pcr_air", "psi_lam_air", "c1_prop", "c2_prop", "pcr_prop",
    "psi_lam_prop", "r_lam",
    "inert", "fric", "dia_damp", "resti", "resid_q",
    "kc3", "kc2", "kc1", "kc0",
    "v_comb_min", "v_comp_min", "v_sum", "v_res",
    "cd", "zeta_v", "a_air", "wn_air", "a_fuel", "wn_fuel", "a_exh", "wn_exh",
    "a_int", "wn_int", "int_band", "a_bfv", "wn_bfv", "flap_crack", "flap_full",
    "ck_m", "ck_k", "ck_b", "ck_r", "ck_a", "ck_av", "ck_x0", "ck_xmax", "ck_e", "ck_leak",
    "ck_cd", "comb_k", "comb_a", "comb_zeta", "c_hr", "wall_h",
    "res_h", "res_leak", "buf_v", "buf_supply",
    "rtol", "h_max",
)
K = {n: i for i, n in enumerate(KPARAMS)}
N_KPARAMS = len(KPARAMS)

# Inputs seen by the kernel: the command channels, then two internal ones that no controller
# sends: the ignition trigger (the spark's rising edge after the ignition delay) and a scale on
# the next ignitions' energy (1 = the model; synthetic data uses it for cycle-to-cycle spread).
U_IGNITE = len(C)
U_ESCALE = len(C) + 1
N_INPUTS = len(C) + 2
INTERNAL_INPUTS = {"ignite": U_IGNITE, "energy_scale": U_ESCALE}

# Named indices as module constants (numba freezes globals at compile time).
P_ATM, T_AMB, CP, GAM, R_AIR, R_PROP, GAM_PROP, LHV, AFR = (K[n] for n in KPARAMS[:9])
C1_AIR, C2_AIR, PCR_AIR, PSI_LAM_AIR = K["c1_air"], K["c2_air"], K["pcr_air"], K["psi_lam_air"]
C1_PROP, C2_PROP, PCR_PROP, PSI_LAM_PROP = (K["c1_prop"], K["c2_prop"], K["pcr_prop"],
                                            K["psi_lam_prop"])
R_LAM, INERT, FRIC, DIA_DAMP, RESTI, RESID_Q = (K[n] for n in
                                                ("r_lam", "inert", "fric", "dia_damp",
                                                 "resti", "resid_q"))
KC3, KC2, KC1, KC0 = K["kc3"], K["kc2"], K["kc1"], K["kc0"]
V_COMB_MIN, V_COMP_MIN, V_SUM, V_RES = (K["v_comb_min"], K["v_comp_min"], K["v_sum"],
                                        K["v_res"])
CD, ZETA_V = K["cd"], K["zeta_v"]
A_AIR, WN_AIR, A_FUEL, WN_FUEL, A_EXH, WN_EXH = (K[n] for n in
                                                 ("a_air", "wn_air", "a_fuel", "wn_fuel",
                                                  "a_exh", "wn_exh"))
A_INT, WN_INT, INT_BAND, A_BFV, WN_BFV = (K[n] for n in
                                          ("a_int", "wn_int", "int_band", "a_bfv", "wn_bfv"))
FLAP_CRACK, FLAP_FULL = K["flap_crack"], K["flap_full"]
CK_M, CK_K, CK_B, CK_R, CK_A, CK_AV, CK_X0, CK_XMAX, CK_E, CK_LEAK, CK_CD = (
    K[n] for n in ("ck_m", "ck_k", "ck_b", "ck_r", "ck_a", "ck_av", "ck_x0", "ck_xmax",
                   "ck_e", "ck_leak", "ck_cd"))
COMB_K, COMB_A, COMB_ZETA, C_HR, WALL_H = (K[n] for n in
                                           ("comb_k", "comb_a", "comb_zeta", "c_hr", "wall_h"))
RES_H, RES_LEAK, BUF_V, BUF_SUPPLY = K["res_h"], K["res_leak"], K["buf_v"], K["buf_supply"]
RTOL, H_MAX = K["rtol"], K["h_max"]

# state indices
PC, MC, MFC, MPC = S["p_comb_pa"], S["m_comb_kg"], S["m_fuel_comb_kg"], S["m_prod_comb_kg"]
PP, MP, PR, MR, MB = S["p_comp_pa"], S["m_comp_kg"], S["p_res_pa"], S["m_res_kg"], S["m_buf_kg"]
VC, Q, XK, VK = S["v_comb_m3"], S["q_m3_s"], S["x_check_m"], S["v_check_m_s"]
AA, DAA, AF, DAF = S["a_air"], S["da_air_1_s"], S["a_fuel"], S["da_fuel_1_s"]
AX, DAX, AI, DAI = S["a_exh"], S["da_exh_1_s"], S["a_int"], S["da_int_1_s"]
AB, DAB, E1, E2 = S["a_bfv"], S["da_bfv_1_s"], S["e_unburnt_j"], S["e_flame_j"]
ACC_QC, ACC_QR, ACC_QW, ACC_WD = (S["acc_q_comb_j"], S["acc_q_res_loss_j"],
                                  S["acc_q_wall_loss_j"], S["acc_w_diss_j"])
ACC_HX, ACC_HI, ACC_HR, ACC_HF = (S["acc_h_comb_out_j"], S["acc_h_comp_in_j"],
                                  S["acc_h_res_out_j"], S["acc_h_fuel_in_j"])
ACC_MF, ACC_MA, ACC_MP, ACC_MX = (S["acc_m_fuel_in_kg"], S["acc_m_air_in_kg"],
                                  S["acc_m_pumped_kg"], S["acc_m_exh_kg"])
ACC_MI, ACC_MR, ACC_MB = S["acc_m_intake_kg"], S["acc_m_res_out_kg"], S["acc_m_buf_fill_kg"]

# output indices
O_P_COMB_PA = O["p_comb_pa"]
O_P_COMP_PA = O["p_comp_pa"]
O_P_RES_PA = O["p_res_pa"]
O_P_BUF_PA = O["p_buf_pa"]
O_V_COMB_M3 = O["v_comb_m3"]
O_V_COMP_M3 = O["v_comp_m3"]
O_Q_M3_S = O["q_m3_s"]
O_X_CHECK_M = O["x_check_m"]
O_T_COMB_K = O["t_comb_k"]
O_T_COMP_K = O["t_comp_k"]
O_T_RES_K = O["t_res_k"]
O_QDOT_COMB_W = O["qdot_comb_w"]
O_A_AIR = O["a_air"]
O_A_FUEL = O["a_fuel"]
O_A_EXH = O["a_exh"]
O_A_INT = O["a_int"]
O_M_FUEL_IN_KG = O["m_fuel_in_kg"]
O_E_RELEASE_J = O["e_release_j"]

# command indices
U_SPARK, U_AIR, U_FUEL, U_EXH, U_BFV, U_DRAW = (C["spark"], C["air_inj"], C["fuel_inj"],
                                                C["exhaust"], C["buf_valve"], C["draw_kg_s"])

# error control: each controlled state's error is measured against rtol x (its typical
# magnitude + its size), so one tolerance governs every state and a tighter rtol converges all
# of them (an absolute floor independent of rtol would cap the accuracy). Accumulators are not
# error-controlled. The piston's volume is scaled by the smaller of the two chambers it bounds;
# the reservoir's and the buffer's pressure and masses by their typical change alone (a cycle
# moves the reservoir by 0.6 %, and that change is the figure of merit).
ERR_SCALE = np.zeros(N_STATES)
for _name, _sc in (("p_comb_pa", 1e5), ("m_comb_kg", 1e-5), ("m_fuel_comb_kg", 1e-6),
                   ("m_prod_comb_kg", 1e-5), ("p_comp_pa", 1e5), ("m_comp_kg", 1e-5),
                   ("p_res_pa", 1e4), ("m_res_kg", 1e-5), ("m_buf_kg", 1e-6),
                   ("v_comb_m3", 1e-6), ("q_m3_s", 1e-3), ("x_check_m", 1e-3),
                   ("v_check_m_s", 0.1), ("a_air", 1.0), ("da_air_1_s", 1e3),
                   ("a_fuel", 1.0), ("da_fuel_1_s", 1e3), ("a_exh", 1.0),
                   ("da_exh_1_s", 1e3), ("a_int", 1.0), ("da_int_1_s", 1e3),
                   ("a_bfv", 1.0), ("da_bfv_1_s", 1e3), ("e_unburnt_j", 10.0),
                   ("e_flame_j", 10.0)):
    ERR_SCALE[S[_name]] = _sc
N_CTRL = FIRST_ACCUMULATOR  # states 0..N_CTRL-1 are error-controlled


@compiled(inline="always")
def _clip01(x):
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@compiled()
def orifice(cda, p1, t1, p2, t2, gam, c1, c2, pcr, psi_lam, r_lam):
    """Isentropic orifice mass flow from side 1 to side 2 (Eq 30-31, Richer & Hurmuzlu).

    Returns (mdot, d mdot/d p1, d mdot/d p2); negative mdot flows from 2 to 1. Above the
    pressure ratio `r_lam` the flow is blended linearly to zero at equal pressures, which keeps
    the slope finite (the sqrt law has an infinite one there).
    """
    if cda <= 0.0:
        return 0.0, 0.0, 0.0
    if p1 >= p2:
        pu, tu, pd, sgn = p1, t1, p2, 1.0
    else:
        pu, tu, pd, sgn = p2, t2, p1, -1.0
    if pu <= 0.0 or tu <= 0.0:
        return 0.0, 0.0, 0.0
    r = pd / pu
    kk = cda / math.sqrt(tu)
    if r <= pcr:  # choked
        m = kk * c1 * pu
        dmu = kk * c1
        dmd = 0.0
    elif r < r_lam:  # subsonic
        a = r ** (1.0 / gam)
        b = r / a  # r ** ((gam - 1) / gam)
        s = math.sqrt(1.0 - b)
        psi = a * s
        dpsi = a * s / (gam * r) - a * b * (gam - 1.0) / (gam * r) / (2.0 * s)
        m = kk * c2 * pu * psi
        dmd = kk * c2 * dpsi
        dmu = kk * c2 * (psi - r * dpsi)
    else:  # laminar blend
        kl = kk * c2 * psi_lam / (1.0 - r_lam)
        m = kl * (pu - pd)
        dmu = kl
        dmd = -kl
    if sgn > 0.0:
        return m, dmu, dmd
    return -m, -dmd, -dmu


@compiled(inline="always")
def flap(dp, crack, full):
    """Injector check-flap effective-area factor (Eq 34-36): 0 below cracking, linear, 1."""
    if dp <= crack:
        return 0.0
    if dp >= full:
        return 1.0
    return (dp - crack) / (full - crack)


@compiled(inline="always")
def diaphragm_pressure(dv, p):
    """Pressure held by the two diaphragms at displacement dv [m^3] (Eq 33, P = K_tot dV)."""
    x = dv * 1e9  # mm^3, the units of the Eq 33 fit
    k = ((p[KC3] * x + p[KC2]) * x + p[KC1]) * x + p[KC0]  # kPa/mm^3, already x2 and scaled
    return 1e3 * k * x


@compiled()
def diaphragm_energy(dv, p):
    """Energy stored in the diaphragms at displacement dv [J]: integral of P dV."""
    x = dv * 1e9
    e = p[KC3] * x ** 5 / 5.0 + p[KC2] * x ** 4 / 4.0 + p[KC1] * x ** 3 / 3.0 + p[KC0] * x ** 2 / 2.0
    return e * 1e-6  # kPa mm^3 = 1e-6 J


@compiled()
def temperatures(y, p):
    """Gas temperatures of the three control volumes (Eq 19-21: T = P V / (m R))."""
    vc = y[VC]
    vp = p[V_SUM] - vc
    tc = y[PC] * vc / (max(y[MC], 1e-15) * p[R_AIR])
    tp = y[PP] * vp / (max(y[MP], 1e-15) * p[R_AIR])
    tr = y[PR] * p[V_RES] / (max(y[MR], 1e-15) * p[R_AIR])
    return tc, tp, tr


@compiled(inline="always")
def _valve(y, dy, ia, ida, u, wn, zeta):
    """Second-order valve opening (Eq 32): a/u = wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    dy[ia] = y[ida]
    dy[ida] = wn * wn * (u - y[ia]) - 2.0 * zeta * wn * y[ida]


@compiled()
def combustion_poles(tc, p):
    """The two real poles of Eq 28 with the Arrhenius-like rate of Eq 29, wc = K exp(-A/T)."""
    wc = p[COMB_K] * math.exp(-p[COMB_A] / max(tc, 1.0))
    z = p[COMB_ZETA]
    root = math.sqrt(max(z * z - 1.0, 0.0))
    return wc * (z - root), wc * (z + root)


@compiled()
def rhs(y, u, p, dy, dg, wl, jac):
    """dy = f(y, u) and, if jac, the W-matrix of the Rosenbrock steps: dg its diagonal (the
    stiff terms of df/dy), wl[i, 0..2] the coupling of state i to the three pressures (p_comb,
    p_comp, p_res) through the orifice flows, for every mass (and mass or enthalpy account)
    those flows feed. A pressure relaxing stiffly through an open valve then carries the masses
    along with it instead of leaving them to an explicit update (W is lower block-triangular)."""
    gm1 = p[GAM] - 1.0
    cp = p[CP]
    p_atm = p[P_ATM]
    t_amb = p[T_AMB]
    vc = y[VC]
    vp = p[V_SUM] - vc
    tc, tp, tr = temperatures(y, p)
    kb = p[R_PROP] * t_amb / p[BUF_V]  # isothermal buffer: P = m R T / V
    pc, pp, pr, pb = y[PC], y[PP], y[PR], y[MB] * kb
    q = y[Q]
    ga, gp, gc, gl = p[GAM], p[C1_AIR], p[C2_AIR], p[PCR_AIR]
    psa, rl = p[PSI_LAM_AIR], p[R_LAM]

    # --- orifice flows (Eq 30-31), valve areas (Eq 32), injector flaps (Eq 34-36) ----------
    cda = p[CD] * p[A_AIR] * _clip01(y[AA]) * flap(pr - pc, p[FLAP_CRACK], p[FLAP_FULL])
    m_air, dair_r, dair_c = orifice(cda, pr, tr, pc, tc, ga, gp, gc, gl, psa, rl)
    cda = p[CD] * p[A_FUEL] * _clip01(y[AF]) * flap(pb - pc, p[FLAP_CRACK], p[FLAP_FULL])
    m_fuel, dfu_b, dfu_c = orifice(cda, pb, t_amb, pc, tc, p[GAM_PROP], p[C1_PROP], p[C2_PROP],
                                   p[PCR_PROP], p[PSI_LAM_PROP], rl)
    cda = p[CD] * p[A_EXH] * _clip01(y[AX])
    m_exh, dexh_c, _ = orifice(cda, pc, tc, p_atm, t_amb, ga, gp, gc, gl, psa, rl)
    cda = p[CD] * p[A_INT] * _clip01(y[AI])
    m_int, _, dint_p = orifice(cda, p_atm, t_amb, pp, tp, ga, gp, gc, gl, psa, rl)
    x = y[XK]
    a_ck = min(2.0 * math.pi * p[CK_R] * max(x, 0.0), p[CK_AV])
    cda = p[CK_CD] * a_ck + p[CD] * p[CK_LEAK]
    m_pump, dpu_p, dpu_r = orifice(cda, pp, tp, pr, tr, ga, gp, gc, gl, psa, rl)
    cda = p[CD] * p[RES_LEAK]
    m_leak, dlk_r, _ = orifice(cda, pr, tr, p_atm, t_amb, ga, gp, gc, gl, psa, rl)
    cda = p[CD] * p[A_BFV] * _clip01(y[AB])
    m_fill, _, dfi_b = orifice(cda, p[BUF_SUPPLY], t_amb, pb, t_amb, p[GAM_PROP], p[C1_PROP],
                               p[C2_PROP], p[PCR_PROP], p[PSI_LAM_PROP], rl)
    # the robot's draw: a mass-flow sink, fading out as the reservoir nears atmospheric
    m_draw = max(u[U_DRAW], 0.0) * _clip01((pr - p_atm) / 5e3)

    # enthalpy flows, at the upstream temperature
    h_air = m_air * cp * (tr if m_air > 0.0 else tc)
    h_fuel = m_fuel * cp * t_amb if m_fuel > 0.0 else m_fuel * cp * tc
    h_exh = m_exh * cp * (tc if m_exh > 0.0 else t_amb)
    h_int = m_int * cp * (t_amb if m_int > 0.0 else tp)
    h_pump = m_pump * cp * (tp if m_pump > 0.0 else tr)
    h_out_res = (m_draw + m_leak) * cp * tr

    # --- heat: combustion (Eq 28-29 as two first-order stages), wall, reservoir (ch. 6 Eq 20)
    p1, p2 = combustion_poles(tc, p)
    q_comb = p2 * y[E2]
    q_wall = p[WALL_H] * (tc - t_amb)
    q_res = p[RES_H] * (tr - t_amb)

    # --- control volumes (Eq 13-16, 19-21) ---------------------------------------------------
    h_c = h_air + h_fuel - h_exh
    dy[PC] = (gm1 * (h_c + q_comb - q_wall) - p[GAM] * pc * q) / vc
    dy[MC] = m_air + m_fuel - m_exh
    mc = max(y[MC], 1e-15)
    out_c = max(m_exh, 0.0) + max(-m_fuel, 0.0) + max(-m_air, 0.0)
    dy[MFC] = max(m_fuel, 0.0) - y[MFC] / mc * out_c
    dy[MPC] = -y[MPC] / mc * out_c
    dy[PP] = (gm1 * (h_int - h_pump) + p[GAM] * pp * q) / vp
    dy[MP] = m_int - m_pump
    dy[PR] = gm1 * (h_pump - h_air - h_out_res - q_res) / p[V_RES]
    dy[MR] = m_pump - m_air - m_draw - m_leak
    dy[MB] = m_fill - m_fuel

    # --- liquid piston (Eq 17-18, 33) with its end stops ------------------------------------
    dv = vc - p[V_COMB_MIN]
    f = (pc - pp - diaphragm_pressure(dv, p) - p[FRIC] * abs(q) * q - p[DIA_DAMP] * q)
    # resting on a stop (put there by project_stops, so not moving into it) and pressed onto
    # it: held. A trial stage past a stop while still moving into it flies on, so that the
    # impact is located on a smooth path.
    if (dv <= 0.0 and f <= 0.0 and q >= 0.0) or (vp <= p[V_COMP_MIN] and f >= 0.0 and q <= 0.0):
        dy[VC] = 0.0  # held there by the net force (the restitution
        dy[Q] = 0.0   # rebound, 1e-4 of the impact speed, is not integrated)
    else:
        dy[VC] = q
        dy[Q] = f / p[INERT]

    # --- pump check valve (Eq 37-38) ----------------------------------------------------------
    fk = (pp - pr) * p[CK_A] - p[CK_K] * (x + p[CK_X0]) - p[CK_B] * y[VK]
    if (x <= 0.0 and fk <= 0.0 and y[VK] >= 0.0) or (x >= p[CK_XMAX] and fk >= 0.0
                                                      and y[VK] <= 0.0):
        dy[XK] = 0.0  # on its seat or its lift stop, held there
        dy[VK] = 0.0
    else:
        dy[XK] = y[VK]
        dy[VK] = fk / p[CK_M]

    # --- valves (Eq 32); the intake check valve is commanded by its own pressure difference ---
    z = p[ZETA_V]
    _valve(y, dy, AA, DAA, u[U_AIR], p[WN_AIR], z)
    _valve(y, dy, AF, DAF, u[U_FUEL], p[WN_FUEL], z)
    _valve(y, dy, AX, DAX, u[U_EXH], p[WN_EXH], z)
    _valve(y, dy, AI, DAI, _clip01((p_atm - pp) / p[INT_BAND]), p[WN_INT], z)
    _valve(y, dy, AB, DAB, u[U_BFV], p[WN_BFV], z)

    # --- combustion stages -------------------------------------------------------------------
    dy[E1] = -p1 * y[E1]
    dy[E2] = p1 * y[E1] - p2 * y[E2]

    # --- accumulators ------------------------------------------------------------------------
    dy[ACC_QC] = q_comb
    dy[ACC_QR] = q_res
    dy[ACC_QW] = q_wall
    dy[ACC_WD] = p[FRIC] * abs(q) * q * q + p[DIA_DAMP] * q * q
    dy[ACC_HX] = h_exh
    dy[ACC_HI] = h_int
    dy[ACC_HR] = h_out_res
    dy[ACC_HF] = h_fuel
    dy[ACC_MF] = m_fuel
    dy[ACC_MA] = m_air
    dy[ACC_MP] = m_pump
    dy[ACC_MX] = m_exh
    dy[ACC_MI] = m_int
    dy[ACC_MR] = m_draw + m_leak
    dy[ACC_MB] = m_fill

    if not jac:
        return
    # --- W-matrix diagonal: d(dP/dt)/dP through the orifices, combustion poles, dampers -------
    tu_air = tr if m_air > 0.0 else tc
    tu_fuel = t_amb if m_fuel > 0.0 else tc
    tu_exh = tc if m_exh > 0.0 else t_amb
    tu_int = t_amb if m_int > 0.0 else tp
    tu_pump = tp if m_pump > 0.0 else tr
    dg[PC] = (gm1 * cp * (tu_air * dair_c + tu_fuel * dfu_c - tu_exh * dexh_c)
              - p[GAM] * q) / vc
    dg[PP] = (gm1 * cp * (tu_int * dint_p - tu_pump * dpu_p) + p[GAM] * q) / vp
    dg[PR] = gm1 * cp * (tu_pump * dpu_r - tu_air * dair_r - tr * dlk_r) / p[V_RES]
    dg[Q] = -(2.0 * p[FRIC] * abs(q) + p[DIA_DAMP]) / p[INERT]
    dg[VK] = -p[CK_B] / p[CK_M]
    dg[DAA] = -2.0 * z * p[WN_AIR]
    dg[DAF] = -2.0 * z * p[WN_FUEL]
    dg[DAX] = -2.0 * z * p[WN_EXH]
    dg[DAI] = -2.0 * z * p[WN_INT]
    dg[DAB] = -2.0 * z * p[WN_BFV]
    dg[E1] = -p1
    dg[E2] = -p2
    # couplings to the pressures: d(dy_i)/dP of the flows (temperatures held)
    mc_i = 1.0 / mc
    oc_c = ((dexh_c if m_exh > 0.0 else 0.0) - (dfu_c if m_fuel < 0.0 else 0.0)
            - (dair_c if m_air < 0.0 else 0.0))
    oc_r = -(dair_r if m_air < 0.0 else 0.0)
    wl[MC, 0], wl[MC, 1], wl[MC, 2] = dair_c + dfu_c - dexh_c, 0.0, dair_r
    wl[MFC, 0] = (dfu_c if m_fuel > 0.0 else 0.0) - y[MFC] * mc_i * oc_c
    wl[MFC, 1], wl[MFC, 2] = 0.0, -y[MFC] * mc_i * oc_r
    wl[MPC, 0], wl[MPC, 1], wl[MPC, 2] = -y[MPC] * mc_i * oc_c, 0.0, -y[MPC] * mc_i * oc_r
    wl[MP, 0], wl[MP, 1], wl[MP, 2] = 0.0, dint_p - dpu_p, -dpu_r
    wl[MR, 0], wl[MR, 1], wl[MR, 2] = -dair_c, dpu_p, dpu_r - dair_r - dlk_r
    wl[MB, 0], wl[MB, 1], wl[MB, 2] = -dfu_c, 0.0, 0.0
    wl[ACC_MF, 0], wl[ACC_MF, 1], wl[ACC_MF, 2] = dfu_c, 0.0, 0.0
    wl[ACC_MA, 0], wl[ACC_MA, 1], wl[ACC_MA, 2] = dair_c, 0.0, dair_r
    wl[ACC_MP, 0], wl[ACC_MP, 1], wl[ACC_MP, 2] = 0.0, dpu_p, dpu_r
    wl[ACC_MX, 0], wl[ACC_MX, 1], wl[ACC_MX, 2] = dexh_c, 0.0, 0.0
    wl[ACC_MI, 0], wl[ACC_MI, 1], wl[ACC_MI, 2] = 0.0, dint_p, 0.0
    wl[ACC_MR, 0], wl[ACC_MR, 1], wl[ACC_MR, 2] = 0.0, 0.0, dlk_r
    wl[ACC_HX, 0], wl[ACC_HX, 1], wl[ACC_HX, 2] = cp * tu_exh * dexh_c, 0.0, 0.0
    wl[ACC_HI, 0], wl[ACC_HI, 1], wl[ACC_HI, 2] = 0.0, cp * tu_int * dint_p, 0.0
    wl[ACC_HR, 0], wl[ACC_HR, 1], wl[ACC_HR, 2] = 0.0, 0.0, cp * tr * dlk_r
    wl[ACC_HF, 0], wl[ACC_HF, 1], wl[ACC_HF, 2] = cp * tu_fuel * dfu_c, 0.0, 0.0


@compiled()
def outputs(y, p, out):
    """The per-sample output row (channels.OUTPUTS) from a state vector."""
    tc, tp, tr = temperatures(y, p)
    out[O_P_COMB_PA] = y[PC]
    out[O_P_COMP_PA] = y[PP]
    out[O_P_RES_PA] = y[PR]
    out[O_P_BUF_PA] = y[MB] * p[R_PROP] * p[T_AMB] / p[BUF_V]
    out[O_V_COMB_M3] = y[VC]
    out[O_V_COMP_M3] = p[V_SUM] - y[VC]
    out[O_Q_M3_S] = y[Q]
    out[O_X_CHECK_M] = y[XK]
    out[O_T_COMB_K] = tc
    out[O_T_COMP_K] = tp
    out[O_T_RES_K] = tr
    # (a flame stage below 1e-30 J, long burnt out, releases nothing worth an exp per sample)
    out[O_QDOT_COMB_W] = combustion_poles(tc, p)[1] * y[E2] if y[E2] > 1e-30 else 0.0
    out[O_A_AIR] = y[AA]
    out[O_A_FUEL] = y[AF]
    out[O_A_EXH] = y[AX]
    out[O_A_INT] = y[AI]
    out[O_M_FUEL_IN_KG] = y[ACC_MF]
    out[O_E_RELEASE_J] = y[ACC_QC]


@compiled(inline="always")
def _stop_tols(p):
    """Contact tolerances: how close to a stop a body counts as on it. Piston: a millionth of
    the end volume of the chamber that stop closes (so the isentropic snap onto it moves no gas
    measurably); check valve: a millionth of its lift."""
    return 1e-6 * p[V_COMB_MIN], 1e-6 * p[V_COMP_MIN], 1e-6 * p[CK_XMAX]


@compiled()
def _snap_volume(y, v_new, p):
    """Put the piston at v_new, compressing or expanding both chambers' gas isentropically by
    the (tolerance-sized) move, so pressure, mass and temperature stay consistent."""
    vc = y[VC]
    if v_new == vc:
        return
    g = p[GAM]
    y[PC] *= (vc / v_new) ** g
    y[PP] *= ((p[V_SUM] - vc) / (p[V_SUM] - v_new)) ** g
    y[VC] = v_new


@compiled()
def project_stops(y, p):
    """End stops (App. B restitution coefficients), applied where a step ends on a stop.

    A body within the contact tolerance of a stop, or past it, and moving into it, is put on
    the stop with its velocity reversed times the restitution; the kinetic energy lost is
    booked. Returns 1 if it changed a position or a velocity.
    """
    tol_lo, tol_hi, tol_x = _stop_tols(p)
    vmin, vmax = p[V_COMB_MIN], p[V_SUM] - p[V_COMP_MIN]
    hit = 0
    vc, q0 = y[VC], y[Q]
    at_lo = vc < vmin + tol_lo and (q0 < 0.0 or vc < vmin)
    at_hi = vc > vmax - tol_hi and (q0 > 0.0 or vc > vmax)
    if at_lo or at_hi:
        _snap_volume(y, vmin if at_lo else vmax, p)
        if (at_lo and q0 < 0.0) or (at_hi and q0 > 0.0):
            y[Q] = -p[RESTI] * q0
            y[ACC_WD] += 0.5 * p[INERT] * (q0 * q0 - y[Q] * y[Q])
        hit = 1
    x, v0 = y[XK], y[VK]
    at_lo = x < tol_x and (v0 < 0.0 or x < 0.0)
    at_hi = x > p[CK_XMAX] - tol_x and (v0 > 0.0 or x > p[CK_XMAX])
    if at_lo or at_hi:
        y[XK] = 0.0 if at_lo else p[CK_XMAX]
        if (at_lo and v0 < 0.0) or (at_hi and v0 > 0.0):
            y[VK] = -p[CK_E] * v0
        hit = 1
    for i in (AA, AF, AX, AI, AB, E1, E2, MFC, MPC):
        if y[i] < 0.0:
            y[i] = 0.0
    return hit


@compiled(inline="always")
def _crossing(a, b, va, vb, h, s):
    """First root in (0, 1] of the step's cubic Hermite position through (a, va), (b, vb)
    minus the stop s, given a on the near side and b past it: secant start, Newton steps."""
    th = (a - s) / (a - b)
    for _ in range(6):
        t2 = th * th
        om = 1.0 - th
        pos = ((1.0 + 2.0 * th) * om * om * a + th * om * om * h * va
               + t2 * (3.0 - 2.0 * th) * b + t2 * (th - 1.0) * h * vb) - s
        dpos = 6.0 * th * (th - 1.0) * (a - b) + h * (om * (1.0 - 3.0 * th) * va
                                                     + th * (3.0 * th - 2.0) * vb)
        if dpos == 0.0:
            break
        nt = th - pos / dpos
        if not (0.0 < nt <= 1.0):
            break
        done = abs(nt - th) < 1e-12
        th = nt
        if done:
            break
    return min(max(th, 0.0), 1.0)


@compiled()
def _impact_fraction(y0, y1, h, p):
    """Where in a step (0..1) the piston or the check valve first passes a stop by more than
    its contact tolerance; 1 if none does (a landing within the tolerance is taken as is).
    Positions move on a cubic through both ends' positions and velocities."""
    tol_lo, tol_hi, tol_x = _stop_tols(p)
    th = 1.0
    vmin, vmax = p[V_COMB_MIN], p[V_SUM] - p[V_COMP_MIN]
    a, b, va, vb = y0[VC], y1[VC], y0[Q], y1[Q]
    if a >= vmin and b < vmin - tol_lo:
        th = min(th, _crossing(a, b, va, vb, h, vmin))
    if a <= vmax and b > vmax + tol_hi:
        th = min(th, _crossing(a, b, va, vb, h, vmax))
    a, b, va, vb = y0[XK], y1[XK], y0[VK], y1[VK]
    if a >= 0.0 and b < -tol_x:
        th = min(th, _crossing(a, b, va, vb, h, 0.0))
    xm = p[CK_XMAX]
    if a <= xm and b > xm + tol_x:
        th = min(th, _crossing(a, b, va, vb, h, xm))
    return th


@compiled()
def apply_event(y, u, ch, val, p):
    """A command taking effect at a sample instant. Returns 1 if it ignited a charge."""
    if ch == U_IGNITE:
        # Eq 22: E_c = C_Hr H_r m_c; with separate injectors, the burnable mixture is the
        # propane (or the air, if lean of it) in stoichiometric proportion (README decision).
        m_air_free = y[MC] - y[MFC] - y[MPC]
        m_b = min(y[MFC], max(m_air_free, 0.0) / p[AFR])
        if m_b > 0.0:
            y[E1] += p[C_HR] * p[LHV] * m_b * u[U_ESCALE]
            y[MFC] -= m_b
            y[MPC] += m_b * (1.0 + p[AFR])
        return 1
    prev = u[ch]
    u[ch] = val
    # residual piston motion: the piston still moves when a cycle's injection starts
    if (ch == U_AIR or ch == U_FUEL) and prev == 0.0 and val != 0.0 and p[RESID_Q] > 0.0:
        other = u[U_FUEL] if ch == U_AIR else u[U_AIR]
        if other == 0.0:
            y[Q] += p[RESID_Q]
    return 0


@compiled()
def _err_norm(y0, y1, e, rtol, p):
    """The step's error in the max norm over the controlled states, each relative to
    rtol x (typical magnitude + size); 1 is the tolerance."""
    s = 0.0
    vmax = p[V_SUM]
    for i in range(N_CTRL):
        if i == VC:
            mag = min(min(y0[i], vmax - y0[i]), min(y1[i], vmax - y1[i]))
        elif i == PR or i == MR or i == MB:
            mag = 0.0
        else:
            mag = max(abs(y0[i]), abs(y1[i]))
        s = max(s, abs(e[i]) / (rtol * (ERR_SCALE[i] + mag)))
    return s


# ROS34PW2 (Rang & Angermann 2005): a 4-stage Rosenbrock-W method, third order for any W
# (here the diagonal of the Jacobian plus the masses' couplings to the pressures), L-stable,
# stiffly accurate, with an embedded second-order solution for the error estimate. Form of
# Hairer & Wanner (IV.7): (I - g h W) k_i = h f(y + sum_j a_ij k_j) + h W sum_j c_ij k_j.
RW_G = 4.3586652150845900e-01
RW_A = np.zeros((4, 4))
RW_A[1, 0] = 8.7173304301691801e-01
RW_A[2, :2] = (8.4457060015369423e-01, -1.1299064236484185e-01)
RW_A[3, 2] = 1.0
RW_C = np.zeros((4, 4))
RW_C[1, 0] = -8.7173304301691801e-01
RW_C[2, :2] = (-9.0338057013044082e-01, 5.4180672388095326e-02)
RW_C[3, :3] = (2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01)
RW_B = np.array((2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00,
                 4.3586652150845900e-01))
RW_E = RW_B - np.array((3.7810903145819369e-01, -9.6042292212423178e-02, 0.5,
                        2.1793326075422950e-01))  # third- minus second-order weights


RW_A21, RW_A31, RW_A32 = RW_A[1, 0], RW_A[2, 0], RW_A[2, 1]  # RW_A[3] = (0, 0, 1)
RW_C21, RW_C31, RW_C32 = RW_C[1, 0], RW_C[2, 0], RW_C[2, 1]
RW_C41, RW_C42, RW_C43 = RW_C[3, 0], RW_C[3, 1], RW_C[3, 2]
# the states with a coupling to the pressures in W (rhs sets wl only for these)
COUPLED = np.array(sorted({MC, MFC, MPC, MP, MR, MB, ACC_MF, ACC_MA, ACC_MP, ACC_MX, ACC_MI,
                           ACC_MR, ACC_HX, ACC_HI, ACC_HR, ACC_HF}), dtype=np.int64)


@compiled(inline="always")
def _stage(k, f, v, dg, wl, inv, hh, gh):
    """One Rosenbrock-W stage: k = (I - gh W)^-1 hh (f + W v), W = diag(dg) + the pressure
    couplings wl (lower triangular: the pressures first, then the states coupled to them);
    inv = 1 / (1 - gh dg)."""
    n = k.shape[0]
    vc, vp, vr = v[PC], v[PP], v[PR]
    for i in range(n):
        k[i] = hh * (f[i] + dg[i] * v[i]) * inv[i]
    kc, kp, kr = k[PC], k[PP], k[PR]
    for m in range(COUPLED.shape[0]):
        i = COUPLED[m]
        k[i] += (hh * (wl[i, 0] * vc + wl[i, 1] * vp + wl[i, 2] * vr)
                 + gh * (wl[i, 0] * kc + wl[i, 1] * kp + wl[i, 2] * kr)) * inv[i]


H_RESTART = 1e-6  # [s] first step after an impact

# states the output row is computed from (the dense output interpolates only these)
OUT_STATES = np.array(sorted({PC, PP, PR, MB, VC, Q, XK, MC, MP, MR, AA, AF, AX, AI, E2,
                              ACC_MF, ACC_QC}), dtype=np.int64)


@compiled()
def _advance(y, u, p, n, ev_k, ev_ch, ev_val, out, cmd_out, hstate, stats):
    """Integrate n samples from the current state.

    y: state at sample 0 of this call (updated in place to the state at sample n).
    u: command levels in force (updated in place). ev_k/ev_ch/ev_val: events at relative sample
    indices 0..n-1, sorted by index. out[j] / cmd_out[j]: output row and command levels of
    sample j (commands as applied at that sample). hstate[0]: the step size proposed by the
    controller, carried between calls. stats: [accepted steps, rejected steps, ignitions,
    right-hand-side evaluations, steps rejected for a stop passed inside them] accumulated.

    Steps are ROS34PW2 steps with the error of the embedded second-order solution held below
    the tolerance (max norm, _err_norm); a step always ends at a command sample and on an end
    stop it reaches (within the contact tolerance); samples in between come from the cubic
    Hermite interpolant of the step's ends (third order, as the method).
    """
    dt = SAMPLE_DT_S
    rtol = p[RTOL]
    hmax = p[H_MAX]
    nst = N_STATES
    f0 = np.empty(nst)
    dg = np.zeros(nst)
    wl = np.zeros((nst, 3))
    dtmp = np.zeros(nst)
    wtmp = np.zeros((nst, 3))
    k0 = np.empty(nst)
    k1 = np.empty(nst)
    k2 = np.empty(nst)
    k3 = np.empty(nst)
    inv = np.empty(nst)
    y1 = np.empty(nst)
    ytmp = np.empty(nst)
    f1 = np.empty(nst)
    err = np.empty(nst)
    wv = np.empty(nst)
    yi = y.copy()
    row = np.empty(out.shape[1])
    n_out = OUT_STATES.shape[0]
    h = hstate[0]
    e_ptr = 0
    n_ev = ev_k.shape[0]
    t = 0.0
    j = 0  # next sample to emit
    stop_k = 0  # sample index at which the current integration leg ends
    at_stop = True  # t == stop_k * dt: commands may change here
    while True:
        if at_stop:
            if stop_k >= n:
                break
            outputs(y, p, row)  # the state at this instant, before its events
            while e_ptr < n_ev and ev_k[e_ptr] == j:
                stats[2] += apply_event(y, u, ev_ch[e_ptr], ev_val[e_ptr], p)
                e_ptr += 1
            out[j, :] = row
            cmd_out[j, :] = u[:cmd_out.shape[1]]
            j += 1
            stop_k = ev_k[e_ptr] if e_ptr < n_ev else n
            rhs(y, u, p, f0, dg, wl, True)
            stats[3] += 1
            at_stop = False
        t_stop = stop_k * dt
        # --- one adaptive ROS34PW2 step toward t_stop -----------------------------------------
        last = False
        hh = min(h, hmax)
        if t + hh >= t_stop - 1e-12:
            hh = t_stop - t
            last = True
        gh = RW_G * hh
        for i in range(nst):
            inv[i] = 1.0 / (1.0 - gh * dg[i])
            wv[i] = 0.0
        _stage(k0, f0, wv, dg, wl, inv, hh, gh)
        for i in range(nst):
            ytmp[i] = y[i] + RW_A21 * k0[i]
            wv[i] = RW_C21 * k0[i]
        rhs(ytmp, u, p, f1, dtmp, wtmp, False)
        _stage(k1, f1, wv, dg, wl, inv, hh, gh)
        for i in range(nst):
            ytmp[i] = y[i] + RW_A31 * k0[i] + RW_A32 * k1[i]
            wv[i] = RW_C31 * k0[i] + RW_C32 * k1[i]
        rhs(ytmp, u, p, f1, dtmp, wtmp, False)
        _stage(k2, f1, wv, dg, wl, inv, hh, gh)
        for i in range(nst):
            ytmp[i] = y[i] + k2[i]
            wv[i] = RW_C41 * k0[i] + RW_C42 * k1[i] + RW_C43 * k2[i]
        rhs(ytmp, u, p, f1, dtmp, wtmp, False)
        _stage(k3, f1, wv, dg, wl, inv, hh, gh)
        for i in range(nst):
            y1[i] = y[i] + (RW_B[0] * k0[i] + RW_B[1] * k1[i] + RW_B[2] * k2[i]
                            + RW_B[3] * k3[i])
            err[i] = RW_E[0] * k0[i] + RW_E[1] * k1[i] + RW_E[2] * k2[i] + RW_E[3] * k3[i]
        stats[3] += 3
        en = _err_norm(y, y1, err, rtol, p)
        if not (en <= 1.0):
            stats[1] += 1
            h = hh * max(0.2, 0.9 * en ** (-1.0 / 3.0)) if math.isfinite(en) else hh * 0.2
            if h < 1e-13:
                raise FloatingPointError("step size underflow")
            continue
        # an end stop passed inside the step: shorten the step to land on it (within the
        # contact tolerance), where the impact is applied
        th_hit = _impact_fraction(y, y1, hh, p)
        if th_hit < 1.0 and hh * th_hit > 1e-13:
            stats[1] += 1
            stats[4] += 1
            h = hh * th_hit
            continue
        stats[0] += 1
        t_new = t_stop if last else t + hh
        rhs(y1, u, p, f1, dtmp, wtmp, True)  # the end before any impact: samples use it
        stats[3] += 1
        # emit the samples inside (t, t_new]; the one at t_stop waits for its events
        while j < n and (j * dt < t_new - 1e-12 or (j * dt <= t_new + 1e-12 and j != stop_k)):
            th = (j * dt - t) / hh
            if th > 1.0:
                th = 1.0
            h00 = (1.0 + 2.0 * th) * (1.0 - th) ** 2
            h10 = th * (1.0 - th) ** 2
            h01 = th * th * (3.0 - 2.0 * th)
            h11 = th * th * (th - 1.0)
            for m in range(n_out):
                i = OUT_STATES[m]
                yi[i] = h00 * y[i] + hh * h10 * f0[i] + h01 * y1[i] + hh * h11 * f1[i]
            yi[VC] = min(max(yi[VC], p[V_COMB_MIN]), p[V_SUM] - p[V_COMP_MIN])
            yi[XK] = min(max(yi[XK], 0.0), p[CK_XMAX])
            outputs(yi, p, row)
            out[j, :] = row
            cmd_out[j, :] = u[:cmd_out.shape[1]]
            j += 1
        for i in range(nst):  # accept
            y[i] = y1[i]
            f0[i] = f1[i]
            dg[i] = dtmp[i]
        for m in range(COUPLED.shape[0]):
            i = COUPLED[m]
            wl[i, 0], wl[i, 1], wl[i, 2] = wtmp[i, 0], wtmp[i, 1], wtmp[i, 2]
        hit = project_stops(y, p)
        if hit:  # an impact at the step's end: the next step starts after it
            rhs(y, u, p, f0, dg, wl, True)
            stats[3] += 1
        t = t_new
        if not last or hh >= h:  # a step cut short by t_stop leaves the proposal as it was
            h = hh * min(5.0, max(0.2, 0.9 * max(en, 1e-10) ** (-1.0 / 3.0)))
        if hit:
            # restart small: the jump in velocity starts stiff transients (a chamber venting
            # through an open valve) that an L-stable step would damp over unseen
            h = min(h, H_RESTART)
        at_stop = last
    hstate[0] = h


# --- loading the compiled kernel ---------------------------------------------------------------
_AOT_SIGNATURE = ("void(f8[::1], f8[::1], f8[::1], i8, i8[::1], i8[::1], f8[::1], f8[:, ::1], "
                  "f8[:, ::1], f8[::1], f8[::1])")
_jitted = False


def jit_compile() -> None:
    """Replace every @compiled function of this module by its numba-compiled version (JIT,
    with numba's on-disk cache). Needed only without the ahead-of-time module, or to build it."""
    global _jitted
    if _jitted:
        return
    from numba import njit
    g = globals()
    for fn, options in _COMPILED:
        g[fn.__name__] = njit(cache=True, **options)(fn)
    _jitted = True


def _cpu_fingerprint() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            lines = [ln for ln in fh.read().splitlines()
                     if ln.startswith(("model name", "flags"))][:2]
        return "\n".join(lines)
    except OSError:
        import platform
        return platform.machine() + platform.processor()


def aot_key() -> str:
    """What the compiled module depends on: this file and the channel indices it freezes, the
    numba and Python versions, the CPU (it is compiled for the host's instruction set)."""
    import hashlib
    import importlib.util
    import sys
    from pathlib import Path
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in (here / "kernel.py", here / "channels.py"):
        h.update(f.read_bytes())
    spec = importlib.util.find_spec("numba")
    if spec is not None and spec.origin:
        ver = Path(spec.origin).with_name("_version.py")
        h.update(ver.read_bytes() if ver.exists() else spec.origin.encode())
    h.update(sys.version.encode())
    h.update(_cpu_fingerprint().encode())
    return h.hexdigest()[:16]


def _aot_paths():
    """(module name, candidate directories) of the ahead-of-time module."""
    import os
    from pathlib import Path
    name = f"_hiflpc_kernel_{aot_key()}"
    dirs = []
    if os.environ.get("HIFLPC_KERNEL_CACHE"):
        dirs.append(Path(os.environ["HIFLPC_KERNEL_CACHE"]))
    dirs.append(Path(__file__).resolve().parent / "__pycache__")
    dirs.append(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "hiflpc_ros")
    return name, dirs


def _load_extension(name, path):
    import importlib.machinery
    import importlib.util
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def build_aot(directory) -> "Path":
    """Compile `advance` ahead of time into `directory` (atomically); returns the module path."""
    import os
    import shutil
    import tempfile
    import warnings
    from pathlib import Path
    jit_compile()
    name, _ = _aot_paths()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".aot-", dir=directory))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numba.pycc is pending deprecation (numba 0.57+)
            from numba.pycc import CC
            cc = CC(name)
            cc.output_dir = str(tmp)
            cc.target_cpu = "host"  # the JIT's target: the same machine code, the same bits
            cc.verbose = False
            cc.export("advance", _AOT_SIGNATURE)(_advance.py_func)
            cc.compile()
        built = next(tmp.glob(name + "*"))
        dest = directory / built.name
        os.replace(built, dest)
        for old in directory.glob("_hiflpc_kernel_*"):  # earlier kernel versions' modules
            if not old.name.startswith(name):
                try:
                    old.unlink()
                except OSError:
                    pass
        return dest
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_advance(build: bool = True):
    """The compiled integrator: the ahead-of-time module if there is one for this kernel
    version (built now if `build` and possible), else numba's JIT. HIFLPC_KERNEL_AOT=0 forces
    the JIT."""
    import os
    import sys
    if os.environ.get("HIFLPC_KERNEL_AOT", "1") != "0":
        name, dirs = _aot_paths()
        for d in dirs:
            for f in sorted(d.glob(name + ".*")) if d.is_dir() else []:
                if f.suffix in (".so", ".pyd"):
                    try:
                        return _load_extension(name, f).advance
                    except ImportError:
                        pass
        if build:
            for d in dirs:
                if (d / f"{name}.failed").exists():
                    break
                try:
                    return _load_extension(name, build_aot(d)).advance
                except (OSError, PermissionError):
                    continue  # not writable: try the next directory
                except Exception as exc:  # noqa: BLE001 - no compiler, pycc unavailable, ...
                    print(f"hiflpc_ros: ahead-of-time kernel build failed ({exc}); using the "
                          "JIT", file=sys.stderr)
                    try:
                        (d / f"{name}.failed").write_text(repr(exc))
                    except OSError:
                        pass
                    break
    jit_compile()
    return globals()["_advance"]


def advance(y, u, p, n, ev_k, ev_ch, ev_val, out, cmd_out, hstate, stats):
    """Integrate n samples (see `_advance`); replaced by the compiled kernel on its first call."""
    fn = load_advance()
    globals()["advance"] = fn
    return fn(y, u, p, n, ev_k, ev_ch, ev_val, out, cmd_out, hstate, stats)
