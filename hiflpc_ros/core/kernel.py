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
from collections import namedtuple

import numpy as np

from .channels import C, O, S, N_OUTPUTS, N_STATES, FIRST_ACCUMULATOR, SAMPLE_DT_S

# --- compilation ---------------------------------------------------------------------------
# Every function below marked @compiled is plain Python until the kernel is compiled. The
# integrator `advance` comes from an ahead-of-time compiled extension module built once per
# kernel version and machine (numba.pycc, cached next to this file like numba's own cache), so
# a process that only simulates never imports numba; without a C compiler it falls back to
# numba's JIT (same machine code target, same bits). See `advance` at the end of this file.
# The model and the integrator are small functions inlined (inline="always") into two that
# numba compiles without reference counting (_nrt=False): `rhs` and `_integrate`. They allocate
# nothing, and with reference counting every array handed to an inlined function would be
# incref'd and decref'd (atomic operations, ~90 per `rhs` call) - most of the kernel's time.
_COMPILED: list = []  # (function, numba options), in definition order


def compiled(**options):
    """Mark a function as part of the compiled kernel (numba nopython mode)."""
    def mark(fn):
        _COMPILED.append((fn, options))
        return fn
    return mark


# --- kernel parameter vector (filled by model.pack_params) -----------------------------------
# Each name is the config key it comes from (config/hiflpc.yaml), units in the name as there,
# SI throughout; dimensionless ones keep plain names. A short section prefix where the bare key
# would be ambiguous: ck_ pump check valve, comb_ combustion, res_ reservoir, buf_ buffer,
# valve_ the valves' common damping. "derived": computed by pack_params, not a config key.
KPARAMS = (
    # gas (App. B; the combustion products carry air's properties, App. B)
    "p_atm_pa", "t_amb_k", "cp_air_j_kg_k",
    "gamma_air", "r_air_j_kg_k",                     # derived: cp / cv, cp - cv
    "r_propane_j_kg_k", "gamma_propane", "lhv_propane_j_kg", "afr_stoich",
    # orifice law (Eq 30-31), derived: C1, C2 [s sqrt(K) / m], the critical pressure ratio and
    # psi at the laminar blend's start, per gas; the blend's pressure ratio
    "c1_air_s_sqrtk_m", "c2_air_s_sqrtk_m", "pcr_air", "psi_lam_air",
    "c1_propane_s_sqrtk_m", "c2_propane_s_sqrtk_m", "pcr_propane", "psi_lam_propane",
    "laminar_ratio",
    # liquid piston (Eq 17-18, App. B stops)
    "inertance_kg_m4",
    "friction_pa_s2_m6",                             # derived: Darcy-Weisbach, Eq 17
    "diaphragm_damping_pa_s_m3", "restitution", "residual_flow_m3_s",
    # diaphragms (Eq 33), derived: K_tot = 2 x stiffness_scale x the fit of K_tot / 2
    "ktot_c3_kpa_mm12", "ktot_c2_kpa_mm9", "ktot_c1_kpa_mm6", "ktot_c0_kpa_mm3",
    # chambers (v_sum_m3 derived: both chambers' initial volumes, the piston's travel bound)
    "v_comb_min_m3", "v_comp_min_m3", "v_sum_m3", "v_res_m3",
    # valves (Eq 32), injector check flaps (Eq 34-36)
    "cd", "valve_zeta", "air_area_m2", "air_wn_rad_s", "fuel_area_m2", "fuel_wn_rad_s",
    "exh_area_m2", "exh_wn_rad_s", "int_area_m2", "int_wn_rad_s", "int_open_band_pa",
    "bfv_area_m2", "bfv_wn_rad_s", "flap_crack_pa", "flap_full_pa",
    # pump check valve (Eq 37-38); ck_damping_n_s_m derived: 2 zeta sqrt(k m)
    "ck_mass_kg", "ck_k_n_per_m", "ck_damping_n_s_m", "ck_face_radius_m", "ck_piston_area_m2",
    "ck_flow_area_max_m2", "ck_preload_m", "ck_x_max_m", "ck_restitution", "ck_leak_area_m2",
    "ck_cd",
    # combustion (Eq 22-29) and the chamber wall's heat loss
    "comb_k_1_s", "comb_a_k", "comb_zeta", "c_hr", "wall_h_w_per_k",
    # reservoir (ch. 6 Eq 20), propane buffer (ch. 6 Eq 13)
    "res_heat_loss_w_per_k", "res_leak_area_m2", "buf_v_m3", "buf_supply_p_pa",
    # step control
    "rtol", "h_max_s",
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


def _index(names):
    return (K[n] for n in names.split())


# The parameters' indices as module constants, each the upper-case name (numba freezes globals
# at compile time; checked against KPARAMS below).
P_ATM_PA, T_AMB_K, CP_AIR_J_KG_K, GAMMA_AIR, R_AIR_J_KG_K = _index(
    "p_atm_pa t_amb_k cp_air_j_kg_k gamma_air r_air_j_kg_k")
R_PROPANE_J_KG_K, GAMMA_PROPANE, LHV_PROPANE_J_KG, AFR_STOICH = _index(
    "r_propane_j_kg_k gamma_propane lhv_propane_j_kg afr_stoich")
C1_AIR_S_SQRTK_M, C2_AIR_S_SQRTK_M, PCR_AIR, PSI_LAM_AIR = _index(
    "c1_air_s_sqrtk_m c2_air_s_sqrtk_m pcr_air psi_lam_air")
C1_PROPANE_S_SQRTK_M, C2_PROPANE_S_SQRTK_M, PCR_PROPANE, PSI_LAM_PROPANE = _index(
    "c1_propane_s_sqrtk_m c2_propane_s_sqrtk_m pcr_propane psi_lam_propane")
LAMINAR_RATIO, = _index("laminar_ratio")
INERTANCE_KG_M4, FRICTION_PA_S2_M6, DIAPHRAGM_DAMPING_PA_S_M3 = _index(
    "inertance_kg_m4 friction_pa_s2_m6 diaphragm_damping_pa_s_m3")
RESTITUTION, RESIDUAL_FLOW_M3_S = _index("restitution residual_flow_m3_s")
KTOT_C3_KPA_MM12, KTOT_C2_KPA_MM9, KTOT_C1_KPA_MM6, KTOT_C0_KPA_MM3 = _index(
    "ktot_c3_kpa_mm12 ktot_c2_kpa_mm9 ktot_c1_kpa_mm6 ktot_c0_kpa_mm3")
V_COMB_MIN_M3, V_COMP_MIN_M3, V_SUM_M3, V_RES_M3 = _index(
    "v_comb_min_m3 v_comp_min_m3 v_sum_m3 v_res_m3")
CD, VALVE_ZETA = _index("cd valve_zeta")
AIR_AREA_M2, AIR_WN_RAD_S, FUEL_AREA_M2, FUEL_WN_RAD_S = _index(
    "air_area_m2 air_wn_rad_s fuel_area_m2 fuel_wn_rad_s")
EXH_AREA_M2, EXH_WN_RAD_S, INT_AREA_M2, INT_WN_RAD_S, INT_OPEN_BAND_PA = _index(
    "exh_area_m2 exh_wn_rad_s int_area_m2 int_wn_rad_s int_open_band_pa")
BFV_AREA_M2, BFV_WN_RAD_S, FLAP_CRACK_PA, FLAP_FULL_PA = _index(
    "bfv_area_m2 bfv_wn_rad_s flap_crack_pa flap_full_pa")
CK_MASS_KG, CK_K_N_PER_M, CK_DAMPING_N_S_M, CK_FACE_RADIUS_M, CK_PISTON_AREA_M2 = _index(
    "ck_mass_kg ck_k_n_per_m ck_damping_n_s_m ck_face_radius_m ck_piston_area_m2")
CK_FLOW_AREA_MAX_M2, CK_PRELOAD_M, CK_X_MAX_M, CK_RESTITUTION, CK_LEAK_AREA_M2, CK_CD = _index(
    "ck_flow_area_max_m2 ck_preload_m ck_x_max_m ck_restitution ck_leak_area_m2 ck_cd")
COMB_K_1_S, COMB_A_K, COMB_ZETA, C_HR, WALL_H_W_PER_K = _index(
    "comb_k_1_s comb_a_k comb_zeta c_hr wall_h_w_per_k")
RES_HEAT_LOSS_W_PER_K, RES_LEAK_AREA_M2, BUF_V_M3, BUF_SUPPLY_P_PA = _index(
    "res_heat_loss_w_per_k res_leak_area_m2 buf_v_m3 buf_supply_p_pa")
RTOL, H_MAX_S = _index("rtol h_max_s")
assert all(globals().get(n.upper()) == i for n, i in K.items()), "a KPARAMS index is missing"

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
    k = (((p[KTOT_C3_KPA_MM12] * x + p[KTOT_C2_KPA_MM9]) * x + p[KTOT_C1_KPA_MM6]) * x
         + p[KTOT_C0_KPA_MM3])  # K_tot [kPa/mm^3]
    return 1e3 * k * x


@compiled()
def diaphragm_energy(dv, p):
    """Energy stored in the diaphragms at displacement dv [J]: integral of P dV."""
    x = dv * 1e9
    e = (p[KTOT_C3_KPA_MM12] * x ** 5 / 5.0 + p[KTOT_C2_KPA_MM9] * x ** 4 / 4.0
         + p[KTOT_C1_KPA_MM6] * x ** 3 / 3.0 + p[KTOT_C0_KPA_MM3] * x ** 2 / 2.0)
    return e * 1e-6  # kPa mm^3 = 1e-6 J


@compiled()
def temperatures(y, p):
    """Gas temperatures of the three control volumes (Eq 19-21: T = P V / (m R))."""
    vc = y[VC]
    vp = p[V_SUM_M3] - vc
    tc = y[PC] * vc / (max(y[MC], 1e-15) * p[R_AIR_J_KG_K])
    tp = y[PP] * vp / (max(y[MP], 1e-15) * p[R_AIR_J_KG_K])
    tr = y[PR] * p[V_RES_M3] / (max(y[MR], 1e-15) * p[R_AIR_J_KG_K])
    return tc, tp, tr


@compiled()
def combustion_poles(tc, p):
    """The two real poles of Eq 28 with the Arrhenius-like rate of Eq 29, wc = K exp(-A/T)."""
    wc = p[COMB_K_1_S] * math.exp(-p[COMB_A_K] / max(tc, 1.0))
    z = p[COMB_ZETA]
    root = math.sqrt(max(z * z - 1.0, 0.0))
    return wc * (z - root), wc * (z + root)


# --- the right-hand side, one function per component -----------------------------------------
# Each flow path returns its Flow; the control volumes balance the flows that cross their
# boundaries. A component writes its own derivatives into dy and, when `jac`, its entries of
# the W-matrix: dg the diagonal (the stiff terms of df/dy), wl[i, 0..2] the coupling of state i
# to the three pressures (p_comb, p_comp, p_res) through the orifice flows (see `rhs`). Every
# mass and enthalpy account is booked by the path whose flow it counts.

Flow = namedtuple("Flow", ("m", "h", "t_up", "dm_dp1", "dm_dp2"))
Flow.__doc__ = """A flow through one orifice from side 1 to side 2 (Eq 30-31): mass flow m [kg/s]
(negative: from 2 to 1), the enthalpy it carries h = m cp t_up [W] at the upstream temperature
t_up [K] (air's cp for every gas, App. B), and its slopes dm_dp1, dm_dp2 [kg/(s Pa)]."""


@compiled(inline="always")
def _couple(wl, i, d_comb, d_comp, d_res):
    """Row i of the W-matrix's pressure couplings: d(dy_i)/d(p_comb, p_comp, p_res)."""
    wl[i, 0], wl[i, 1], wl[i, 2] = d_comb, d_comp, d_res


@compiled(inline="always")
def air_flow(cda, p1, t1, p2, t2, p):
    """Air (and the combustion gas, with air's properties) through an orifice, Cd x area `cda`."""
    m, d1, d2 = orifice(cda, p1, t1, p2, t2, p[GAMMA_AIR], p[C1_AIR_S_SQRTK_M],
                        p[C2_AIR_S_SQRTK_M], p[PCR_AIR], p[PSI_LAM_AIR], p[LAMINAR_RATIO])
    t_up = t1 if m > 0.0 else t2
    return Flow(m, m * p[CP_AIR_J_KG_K] * t_up, t_up, d1, d2)


@compiled(inline="always")
def propane_flow(cda, p1, t1, p2, t2, p):
    """Propane through an orifice, Cd x area `cda` (its own gas constants, air's cp: App. B)."""
    m, d1, d2 = orifice(cda, p1, t1, p2, t2, p[GAMMA_PROPANE], p[C1_PROPANE_S_SQRTK_M],
                        p[C2_PROPANE_S_SQRTK_M], p[PCR_PROPANE], p[PSI_LAM_PROPANE],
                        p[LAMINAR_RATIO])
    t_up = t1 if m > 0.0 else t2
    return Flow(m, m * p[CP_AIR_J_KG_K] * t_up, t_up, d1, d2)


@compiled(inline="always")
def injectors(y, p, pc, tc, pr, tr, pb, dy, wl, jac):
    """The air injector (reservoir -> combustion chamber) and the propane injector (buffer ->
    chamber): valve opening (Eq 32) x check flap (Eq 34-36) x orifice law (Eq 30-31)."""
    crack, full = p[FLAP_CRACK_PA], p[FLAP_FULL_PA]
    cda = p[CD] * p[AIR_AREA_M2] * _clip01(y[AA]) * flap(pr - pc, crack, full)
    air = air_flow(cda, pr, tr, pc, tc, p)
    cda = p[CD] * p[FUEL_AREA_M2] * _clip01(y[AF]) * flap(pb - pc, crack, full)
    fuel = propane_flow(cda, pb, p[T_AMB_K], pc, tc, p)
    dy[ACC_MA] = air.m    # air injected
    dy[ACC_MF] = fuel.m   # propane injected
    dy[ACC_HF] = fuel.h   # and its enthalpy
    if jac:
        _couple(wl, ACC_MA, air.dm_dp2, 0.0, air.dm_dp1)
        _couple(wl, ACC_MF, fuel.dm_dp2, 0.0, 0.0)
        _couple(wl, ACC_HF, p[CP_AIR_J_KG_K] * fuel.t_up * fuel.dm_dp2, 0.0, 0.0)
    return air, fuel


@compiled(inline="always")
def ports(y, p, pc, tc, pp, tp, dy, wl, jac):
    """The exhaust valve (combustion chamber -> atmosphere) and the intake check valve
    (atmosphere -> compression chamber): valve opening (Eq 32) x orifice law (Eq 30-31)."""
    p_atm, t_amb = p[P_ATM_PA], p[T_AMB_K]
    exh = air_flow(p[CD] * p[EXH_AREA_M2] * _clip01(y[AX]), pc, tc, p_atm, t_amb, p)
    intake = air_flow(p[CD] * p[INT_AREA_M2] * _clip01(y[AI]), p_atm, t_amb, pp, tp, p)
    dy[ACC_MX] = exh.m       # exhausted
    dy[ACC_HX] = exh.h
    dy[ACC_MI] = intake.m    # drawn in
    dy[ACC_HI] = intake.h
    if jac:
        _couple(wl, ACC_MX, exh.dm_dp1, 0.0, 0.0)
        _couple(wl, ACC_HX, p[CP_AIR_J_KG_K] * exh.t_up * exh.dm_dp1, 0.0, 0.0)
        _couple(wl, ACC_MI, 0.0, intake.dm_dp2, 0.0)
        _couple(wl, ACC_HI, 0.0, p[CP_AIR_J_KG_K] * intake.t_up * intake.dm_dp2, 0.0)
    return exh, intake


@compiled(inline="always")
def check_valve_force(y, p):
    """The net force on the pump check valve's poppet [N] (Eq 37)."""
    return ((y[PP] - y[PR]) * p[CK_PISTON_AREA_M2]           # the pressure difference on it
            - p[CK_K_N_PER_M] * (y[XK] + p[CK_PRELOAD_M])    # preloaded spring
            - p[CK_DAMPING_N_S_M] * y[VK])                   # damper


@compiled(inline="always")
def check_valve(y, p, pp, tp, pr, tr, dy, dg, wl, jac):
    """The pump check valve (compression chamber -> reservoir, Eq 37-38): a preloaded
    mass-spring-damper poppet lifted by the pressure difference, resting on its seat or its lift
    stop while the net force holds it there; flow area min(2 pi r x, Av) plus a leak."""
    x, v = y[XK], y[VK]
    a_ck = min(2.0 * math.pi * p[CK_FACE_RADIUS_M] * max(x, 0.0), p[CK_FLOW_AREA_MAX_M2])
    pump = air_flow(p[CK_CD] * a_ck + p[CD] * p[CK_LEAK_AREA_M2], pp, tp, pr, tr, p)
    fk = check_valve_force(y, p)
    if (x <= 0.0 and fk <= 0.0 and v >= 0.0) or (x >= p[CK_X_MAX_M] and fk >= 0.0
                                                  and v <= 0.0):
        dy[XK] = 0.0  # on its seat or its lift stop, held there
        dy[VK] = 0.0
    else:
        dy[XK] = v
        dy[VK] = fk / p[CK_MASS_KG]  # Eq 37: M x'' = sum of forces
    dy[ACC_MP] = pump.m  # pumped into the reservoir
    if jac:
        dg[VK] = -p[CK_DAMPING_N_S_M] / p[CK_MASS_KG]
        _couple(wl, ACC_MP, 0.0, pump.dm_dp1, pump.dm_dp2)
    return pump


@compiled(inline="always")
def reservoir_outflows(u, p, pr, tr, dy, wl, jac):
    """What leaves the reservoir besides the injected air: a leak to the atmosphere (Eq 30-31)
    and the robot's draw, a mass-flow sink fading out as the reservoir nears atmospheric.
    Returns (leak, draw [kg/s], the enthalpy both carry out [W])."""
    leak = air_flow(p[CD] * p[RES_LEAK_AREA_M2], pr, tr, p[P_ATM_PA], p[T_AMB_K], p)
    m_draw = max(u[U_DRAW], 0.0) * _clip01((pr - p[P_ATM_PA]) / 5e3)
    h_out = (m_draw + leak.m) * p[CP_AIR_J_KG_K] * tr
    dy[ACC_MR] = m_draw + leak.m
    dy[ACC_HR] = h_out
    if jac:
        _couple(wl, ACC_MR, 0.0, 0.0, leak.dm_dp1)
        _couple(wl, ACC_HR, 0.0, 0.0, p[CP_AIR_J_KG_K] * tr * leak.dm_dp1)
    return leak, m_draw, h_out


@compiled(inline="always")
def buffer_fill(y, p, pb, dy):
    """The buffer's fill valve from the propane bottle (Fig 6-8, Eq 30-32; isothermal)."""
    t_amb = p[T_AMB_K]
    fill = propane_flow(p[CD] * p[BFV_AREA_M2] * _clip01(y[AB]), p[BUF_SUPPLY_P_PA], t_amb,
                        pb, t_amb, p)
    dy[ACC_MB] = fill.m
    return fill


@compiled(inline="always")
def combustion(y, p, tc, dy, dg, jac):
    """Heat release (Eq 28-29): the charge's energy E_c (Eq 22, put into the first stage at
    ignition by apply_event) passes two first-order stages at the poles of Eq 28, whose rate
    follows the chamber's temperature (Eq 29). Returns the heat release rate [W]."""
    p1, p2 = combustion_poles(tc, p)
    dy[E1] = -p1 * y[E1]                 # unburnt
    dy[E2] = p1 * y[E1] - p2 * y[E2]     # flame
    q_comb = p2 * y[E2]
    dy[ACC_QC] = q_comb
    if jac:
        dg[E1] = -p1
        dg[E2] = -p2
    return q_comb


@compiled(inline="always")
def combustion_chamber(y, p, tc, air, fuel, exh, q_comb, dy, dg, wl, jac):
    """The combustion chamber's control volume (Eq 13-14, 19-21): pressure from the energy balance,
    the mass, and the propane and products in it; outflows carry them by mass fraction. Its
    wall loses heat to ambient (README decision: quench of the hot residual)."""
    gm1, q, vc = p[GAMMA_AIR] - 1.0, y[Q], y[VC]
    q_wall = p[WALL_H_W_PER_K] * (tc - p[T_AMB_K])
    h_c = air.h + fuel.h - exh.h
    dy[PC] = (gm1 * (h_c + q_comb - q_wall) - p[GAMMA_AIR] * y[PC] * q) / vc  # Eq 13-14
    dy[MC] = air.m + fuel.m - exh.m                   # dm/dt = the flows, Eq 19-21
    mc = max(y[MC], 1e-15)
    out_c = max(exh.m, 0.0) + max(-fuel.m, 0.0) + max(-air.m, 0.0)
    dy[MFC] = max(fuel.m, 0.0) - y[MFC] / mc * out_c  # unburnt propane
    dy[MPC] = -y[MPC] / mc * out_c                    # products
    dy[ACC_QW] = q_wall
    if not jac:
        return
    cp = p[CP_AIR_J_KG_K]
    dg[PC] = (gm1 * cp * (air.t_up * air.dm_dp2 + fuel.t_up * fuel.dm_dp2
                          - exh.t_up * exh.dm_dp1) - p[GAMMA_AIR] * q) / vc
    mc_i = 1.0 / mc
    oc_c = ((exh.dm_dp1 if exh.m > 0.0 else 0.0) - (fuel.dm_dp2 if fuel.m < 0.0 else 0.0)
            - (air.dm_dp2 if air.m < 0.0 else 0.0))  # d out_c / d p_comb
    oc_r = -(air.dm_dp1 if air.m < 0.0 else 0.0)     # d out_c / d p_res
    _couple(wl, MC, air.dm_dp2 + fuel.dm_dp2 - exh.dm_dp1, 0.0, air.dm_dp1)
    _couple(wl, MFC, (fuel.dm_dp2 if fuel.m > 0.0 else 0.0) - y[MFC] * mc_i * oc_c, 0.0,
            -y[MFC] * mc_i * oc_r)
    _couple(wl, MPC, -y[MPC] * mc_i * oc_c, 0.0, -y[MPC] * mc_i * oc_r)


@compiled(inline="always")
def compression_chamber(y, p, intake, pump, dy, dg, wl, jac):
    """The compression chamber's control volume (Eq 13, 15, 19-21): in through the intake
    check valve, out through the pump check valve, compressed by the piston."""
    gm1, q = p[GAMMA_AIR] - 1.0, y[Q]
    vp = p[V_SUM_M3] - y[VC]
    dy[PP] = (gm1 * (intake.h - pump.h) + p[GAMMA_AIR] * y[PP] * q) / vp  # Eq 13, 15
    dy[MP] = intake.m - pump.m                        # dm/dt = the flows, Eq 19-21
    if jac:
        cp = p[CP_AIR_J_KG_K]
        dg[PP] = (gm1 * cp * (intake.t_up * intake.dm_dp2 - pump.t_up * pump.dm_dp1)
                  + p[GAMMA_AIR] * q) / vp
        _couple(wl, MP, 0.0, intake.dm_dp2 - pump.dm_dp1, -pump.dm_dp2)


@compiled(inline="always")
def reservoir(y, p, tr, air, pump, leak, m_draw, h_out, dy, dg, wl, jac):
    """The reservoir's control volume (Eq 13, 16, 19-21; a fixed volume): in from the pump,
    out to the air injector, the leak and the draw; heat loss to ambient (ch. 6 Eq 20)."""
    gm1 = p[GAMMA_AIR] - 1.0
    q_res = p[RES_HEAT_LOSS_W_PER_K] * (tr - p[T_AMB_K])               # ch. 6 Eq 20
    dy[PR] = gm1 * (pump.h - air.h - h_out - q_res) / p[V_RES_M3]       # Eq 13, 16
    dy[MR] = pump.m - air.m - m_draw - leak.m         # dm/dt = the flows, Eq 19-21
    dy[ACC_QR] = q_res
    if jac:
        dg[PR] = (gm1 * p[CP_AIR_J_KG_K] * (pump.t_up * pump.dm_dp2 - air.t_up * air.dm_dp1
                                            - tr * leak.dm_dp1) / p[V_RES_M3])
        _couple(wl, MR, -air.dm_dp2, pump.dm_dp1, pump.dm_dp2 - air.dm_dp1 - leak.dm_dp1)


@compiled(inline="always")
def propane_buffer(fuel, fill, dy, wl, jac):
    """The propane buffer's mass (isothermal, so its pressure is m R T / V: ch. 6 Eq 13)."""
    dy[MB] = fill.m - fuel.m
    if jac:
        _couple(wl, MB, -fuel.dm_dp2, 0.0, 0.0)


@compiled(inline="always")
def piston_net_pressure(y, p):
    """The net pressure on the liquid piston [Pa] (Eq 17)."""
    q = y[Q]
    return (y[PC] - y[PP]                                         # the chambers' pressures
            - diaphragm_pressure(y[VC] - p[V_COMB_MIN_M3], p)     # diaphragms, Eq 33
            - p[FRICTION_PA_S2_M6] * abs(q) * q                   # tube friction, Eq 17
            - p[DIAPHRAGM_DAMPING_PA_S_M3] * q)                   # damper (0 in the seed)


@compiled(inline="always")
def liquid_piston(y, p, dy, dg, jac):
    """The liquid piston (Eq 17-18): the inertance tube's water, driven by the chambers'
    pressure difference against the diaphragms (Eq 33), the tube's Darcy-Weisbach loss and a
    damper. On an end stop (put there by project_stops, so not moving into it) and pressed onto
    it, it is held; a trial stage past a stop while still moving into it flies on, so that the
    impact is located on a smooth path."""
    vc, q = y[VC], y[Q]
    dv = vc - p[V_COMB_MIN_M3]
    f = piston_net_pressure(y, p)
    if (dv <= 0.0 and f <= 0.0 and q >= 0.0) or (p[V_SUM_M3] - vc <= p[V_COMP_MIN_M3]
                                                 and f >= 0.0 and q <= 0.0):
        dy[VC] = 0.0  # held there by the net force (the restitution
        dy[Q] = 0.0   # rebound, 1e-4 of the impact speed, is not integrated)
    else:
        dy[VC] = q                      # Eq 18
        dy[Q] = f / p[INERTANCE_KG_M4]  # Eq 17: I dQ/dt = the net pressure
    dy[ACC_WD] = (p[FRICTION_PA_S2_M6] * abs(q) * q * q
                  + p[DIAPHRAGM_DAMPING_PA_S_M3] * q * q)  # power dissipated
    if jac:
        dg[Q] = (-(2.0 * p[FRICTION_PA_S2_M6] * abs(q) + p[DIAPHRAGM_DAMPING_PA_S_M3])
                 / p[INERTANCE_KG_M4])


@compiled(inline="always")
def _valve(y, dy, dg, ia, ida, u, wn, zeta, jac):
    """Second-order valve opening (Eq 32): a/u = wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    dy[ia] = y[ida]
    dy[ida] = wn * wn * (u - y[ia]) - 2.0 * zeta * wn * y[ida]
    if jac:
        dg[ida] = -2.0 * zeta * wn


@compiled(inline="always")
def valves(y, u, p, dy, dg, jac):
    """The five valves' openings (Eq 32, one damping ratio). The intake check valve is
    commanded open by its own pressure difference across `int_open_band_pa` (README decision)."""
    z = p[VALVE_ZETA]
    _valve(y, dy, dg, AA, DAA, u[U_AIR], p[AIR_WN_RAD_S], z, jac)
    _valve(y, dy, dg, AF, DAF, u[U_FUEL], p[FUEL_WN_RAD_S], z, jac)
    _valve(y, dy, dg, AX, DAX, u[U_EXH], p[EXH_WN_RAD_S], z, jac)
    _valve(y, dy, dg, AI, DAI, _clip01((p[P_ATM_PA] - y[PP]) / p[INT_OPEN_BAND_PA]),
           p[INT_WN_RAD_S], z, jac)
    _valve(y, dy, dg, AB, DAB, u[U_BFV], p[BFV_WN_RAD_S], z, jac)


@compiled(_nrt=False)
def rhs(y, u, p, dy, dg, wl, jac):
    """dy = f(y, u) and, if jac, the W-matrix of the Rosenbrock steps: dg its diagonal (the
    stiff terms of df/dy), wl[i, 0..2] the coupling of state i to the three pressures (p_comb,
    p_comp, p_res) through the orifice flows, for every mass (and mass or enthalpy account)
    those flows feed. A pressure relaxing stiffly through an open valve then carries the masses
    along with it instead of leaving them to an explicit update (W is lower block-triangular).
    Without jac, dg and wl are not touched."""
    tc, tp, tr = temperatures(y, p)
    pc, pp, pr = y[PC], y[PP], y[PR]
    pb = y[MB] * (p[R_PROPANE_J_KG_K] * p[T_AMB_K] / p[BUF_V_M3])  # isothermal buffer
    air, fuel = injectors(y, p, pc, tc, pr, tr, pb, dy, wl, jac)
    exh, intake = ports(y, p, pc, tc, pp, tp, dy, wl, jac)
    pump = check_valve(y, p, pp, tp, pr, tr, dy, dg, wl, jac)
    leak, m_draw, h_res_out = reservoir_outflows(u, p, pr, tr, dy, wl, jac)
    fill = buffer_fill(y, p, pb, dy)
    q_comb = combustion(y, p, tc, dy, dg, jac)
    combustion_chamber(y, p, tc, air, fuel, exh, q_comb, dy, dg, wl, jac)
    compression_chamber(y, p, intake, pump, dy, dg, wl, jac)
    reservoir(y, p, tr, air, pump, leak, m_draw, h_res_out, dy, dg, wl, jac)
    propane_buffer(fuel, fill, dy, wl, jac)
    liquid_piston(y, p, dy, dg, jac)
    valves(y, u, p, dy, dg, jac)


@compiled()
def outputs(y, p, out):
    """The per-sample output row (channels.OUTPUTS) from a state vector."""
    tc, tp, tr = temperatures(y, p)
    out[O_P_COMB_PA] = y[PC]
    out[O_P_COMP_PA] = y[PP]
    out[O_P_RES_PA] = y[PR]
    out[O_P_BUF_PA] = y[MB] * p[R_PROPANE_J_KG_K] * p[T_AMB_K] / p[BUF_V_M3]
    out[O_V_COMB_M3] = y[VC]
    out[O_V_COMP_M3] = p[V_SUM_M3] - y[VC]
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
    return 1e-6 * p[V_COMB_MIN_M3], 1e-6 * p[V_COMP_MIN_M3], 1e-6 * p[CK_X_MAX_M]


@compiled()
def _snap_volume(y, v_new, p):
    """Put the piston at v_new, compressing or expanding both chambers' gas isentropically by
    the (tolerance-sized) move, so pressure, mass and temperature stay consistent."""
    vc = y[VC]
    if v_new == vc:
        return
    g = p[GAMMA_AIR]
    y[PC] *= (vc / v_new) ** g
    y[PP] *= ((p[V_SUM_M3] - vc) / (p[V_SUM_M3] - v_new)) ** g
    y[VC] = v_new


@compiled()
def project_stops(y, p):
    """End stops (App. B restitution coefficients), applied where a step ends on a stop.

    A body within the contact tolerance of a stop, or past it, and moving into it, is put on
    the stop with its velocity reversed times the restitution; the kinetic energy lost is
    booked. Returns 1 if it changed a position or a velocity.
    """
    tol_lo, tol_hi, tol_x = _stop_tols(p)
    vmin, vmax = p[V_COMB_MIN_M3], p[V_SUM_M3] - p[V_COMP_MIN_M3]
    hit = 0
    vc, q0 = y[VC], y[Q]
    at_lo = vc < vmin + tol_lo and (q0 < 0.0 or vc < vmin)
    at_hi = vc > vmax - tol_hi and (q0 > 0.0 or vc > vmax)
    if at_lo or at_hi:
        _snap_volume(y, vmin if at_lo else vmax, p)
        if (at_lo and q0 < 0.0) or (at_hi and q0 > 0.0):
            y[Q] = -p[RESTITUTION] * q0
            y[ACC_WD] += 0.5 * p[INERTANCE_KG_M4] * (q0 * q0 - y[Q] * y[Q])
        hit = 1
    x, v0 = y[XK], y[VK]
    at_lo = x < tol_x and (v0 < 0.0 or x < 0.0)
    at_hi = x > p[CK_X_MAX_M] - tol_x and (v0 > 0.0 or x > p[CK_X_MAX_M])
    if at_lo or at_hi:
        y[XK] = 0.0 if at_lo else p[CK_X_MAX_M]
        if (at_lo and v0 < 0.0) or (at_hi and v0 > 0.0):
            y[VK] = -p[CK_RESTITUTION] * v0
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
    vmin, vmax = p[V_COMB_MIN_M3], p[V_SUM_M3] - p[V_COMP_MIN_M3]
    a, b, va, vb = y0[VC], y1[VC], y0[Q], y1[Q]
    if a >= vmin and b < vmin - tol_lo:
        th = min(th, _crossing(a, b, va, vb, h, vmin))
    if a <= vmax and b > vmax + tol_hi:
        th = min(th, _crossing(a, b, va, vb, h, vmax))
    a, b, va, vb = y0[XK], y1[XK], y0[VK], y1[VK]
    if a >= 0.0 and b < -tol_x:
        th = min(th, _crossing(a, b, va, vb, h, 0.0))
    xm = p[CK_X_MAX_M]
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
        m_b = min(y[MFC], max(m_air_free, 0.0) / p[AFR_STOICH])
        if m_b > 0.0:
            y[E1] += p[C_HR] * p[LHV_PROPANE_J_KG] * m_b * u[U_ESCALE]
            y[MFC] -= m_b
            y[MPC] += m_b * (1.0 + p[AFR_STOICH])
        return 1
    prev = u[ch]
    u[ch] = val
    # residual piston motion: the piston still moves when a cycle's injection starts
    if ((ch == U_AIR or ch == U_FUEL) and prev == 0.0 and val != 0.0
            and p[RESIDUAL_FLOW_M3_S] > 0.0):
        other = u[U_FUEL] if ch == U_AIR else u[U_AIR]
        if other == 0.0:
            y[Q] += p[RESIDUAL_FLOW_M3_S]
    return 0


@compiled()
def _err_norm(y0, y1, e, rtol, p):
    """The step's error in the max norm over the controlled states, each relative to
    rtol x (typical magnitude + size); 1 is the tolerance."""
    s = 0.0
    vmax = p[V_SUM_M3]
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


Work = namedtuple("Work", ("f0", "dg", "wl", "f1", "dg1", "wl1", "k0", "k1", "k2", "k3", "inv",
                           "wv", "ytmp", "y1", "err", "yi", "row"))
Work.__doc__ = """The integrator's arrays: f and W (dg, wl) at the step's start; f1, dg1, wl1 at
its end (f1 also the stages' f); the stages k0..k3, inv = 1 / (1 - g h dg), wv the stages' sum
of c_ij k_j, ytmp the stages' state; the step's solution y1 and error err; the interpolated
state yi and the output row."""


@compiled(inline="always")
def _work(y, n_out):
    """A Work for one `_advance` call (dg, wl zero: rhs writes only their stiff entries)."""
    nst = N_STATES
    return Work(np.empty(nst), np.zeros(nst), np.zeros((nst, 3)), np.empty(nst), np.zeros(nst),
                np.zeros((nst, 3)), np.empty(nst), np.empty(nst), np.empty(nst), np.empty(nst),
                np.empty(nst), np.empty(nst), np.empty(nst), np.empty(nst), np.empty(nst),
                y.copy(), np.empty(n_out))


@compiled(inline="always")
def _store_sample(out, cmd_out, j, row, u):
    """Sample j's output row and the command levels applied at it."""
    for c in range(row.shape[0]):
        out[j, c] = row[c]
    for c in range(cmd_out.shape[1]):
        cmd_out[j, c] = u[c]


@compiled(inline="always")
def _command_instant(y, u, p, j, e_ptr, ev_k, ev_ch, ev_val, w, out, cmd_out, stats):
    """Sample j at a command instant, where a step always ends: its output row (the state
    before the events), then its events, the commands in force, and f and W at the new state.
    Returns the index of the first event after sample j."""
    outputs(y, p, w.row)
    while e_ptr < ev_k.shape[0] and ev_k[e_ptr] == j:
        stats[2] += apply_event(y, u, ev_ch[e_ptr], ev_val[e_ptr], p)
        e_ptr += 1
    _store_sample(out, cmd_out, j, w.row, u)
    rhs(y, u, p, w.f0, w.dg, w.wl, True)
    stats[3] += 1
    return e_ptr


@compiled(inline="always")
def _ros34pw2_step(y, u, p, hh, w):
    """One ROS34PW2 step of size hh from y (f and W there in w.f0, w.dg, w.wl): the
    third-order solution in w.y1, its difference to the embedded second-order one in w.err.
    Three right-hand-side evaluations (the first stage's f is w.f0)."""
    nst = N_STATES
    k0, k1, k2, k3, inv, wv, ytmp = w.k0, w.k1, w.k2, w.k3, w.inv, w.wv, w.ytmp
    f0, f1, dg, wl, dtmp, wtmp = w.f0, w.f1, w.dg, w.wl, w.dg1, w.wl1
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
    y1, err = w.y1, w.err
    for i in range(nst):
        y1[i] = y[i] + (RW_B[0] * k0[i] + RW_B[1] * k1[i] + RW_B[2] * k2[i]
                        + RW_B[3] * k3[i])
        err[i] = RW_E[0] * k0[i] + RW_E[1] * k1[i] + RW_E[2] * k2[i] + RW_E[3] * k3[i]


@compiled(inline="always")
def _h_rejected(hh, en):
    """The step size to retry with after a step of hh failed with error norm en (> 1)."""
    return hh * max(0.2, 0.9 * en ** (-1.0 / 3.0)) if math.isfinite(en) else hh * 0.2


@compiled(inline="always")
def _h_accepted(hh, en):
    """The step size proposed after a step of hh passed with error norm en (<= 1)."""
    return hh * min(5.0, max(0.2, 0.9 * max(en, 1e-10) ** (-1.0 / 3.0)))


@compiled(inline="always")
def _dense_output(y, w, t, t_new, hh, j, n, stop_k, u, p, out, cmd_out):
    """Emit the samples inside (t, t_new] of an accepted step from y to w.y1 by cubic Hermite
    interpolation (third order, as the method); the one at the leg's end (stop_k) waits for
    its events. Returns the next sample to emit."""
    dt = SAMPLE_DT_S
    f0, f1, y1, yi = w.f0, w.f1, w.y1, w.yi
    n_out = OUT_STATES.shape[0]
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
        yi[VC] = min(max(yi[VC], p[V_COMB_MIN_M3]), p[V_SUM_M3] - p[V_COMP_MIN_M3])
        yi[XK] = min(max(yi[XK], 0.0), p[CK_X_MAX_M])
        outputs(yi, p, w.row)
        _store_sample(out, cmd_out, j, w.row, u)
        j += 1
    return j


@compiled(inline="always")
def _accept(y, w):
    """Take the step: the state, f and W at its end become the next step's start."""
    for i in range(N_STATES):
        y[i] = w.y1[i]
        w.f0[i] = w.f1[i]
        w.dg[i] = w.dg1[i]
    wl, wl1 = w.wl, w.wl1
    for m in range(COUPLED.shape[0]):
        i = COUPLED[m]
        wl[i, 0], wl[i, 1], wl[i, 2] = wl1[i, 0], wl1[i, 1], wl1[i, 2]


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
    _integrate(y, u, p, n, ev_k, ev_ch, ev_val, out, cmd_out, hstate, stats,
               _work(y, out.shape[1]))


@compiled(_nrt=False)
def _integrate(y, u, p, n, ev_k, ev_ch, ev_val, out, cmd_out, hstate, stats, w):
    """`_advance` with its arrays allocated (w, a Work)."""
    dt = SAMPLE_DT_S
    rtol = p[RTOL]
    hmax = p[H_MAX_S]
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
            e_ptr = _command_instant(y, u, p, j, e_ptr, ev_k, ev_ch, ev_val, w, out, cmd_out,
                                     stats)
            j += 1
            stop_k = ev_k[e_ptr] if e_ptr < n_ev else n
            at_stop = False
        t_stop = stop_k * dt
        # --- one adaptive ROS34PW2 step toward t_stop -----------------------------------------
        last = False
        hh = min(h, hmax)
        if t + hh >= t_stop - 1e-12:
            hh = t_stop - t
            last = True
        _ros34pw2_step(y, u, p, hh, w)
        stats[3] += 3
        en = _err_norm(y, w.y1, w.err, rtol, p)
        if not (en <= 1.0):
            stats[1] += 1
            h = _h_rejected(hh, en)
            if h < 1e-13:
                raise FloatingPointError("step size underflow")
            continue
        # an end stop passed inside the step: shorten the step to land on it (within the
        # contact tolerance), where the impact is applied
        th_hit = _impact_fraction(y, w.y1, hh, p)
        if th_hit < 1.0 and hh * th_hit > 1e-13:
            stats[1] += 1
            stats[4] += 1
            h = hh * th_hit
            continue
        stats[0] += 1
        t_new = t_stop if last else t + hh
        rhs(w.y1, u, p, w.f1, w.dg1, w.wl1, True)  # the end before any impact: samples use it
        stats[3] += 1
        j = _dense_output(y, w, t, t_new, hh, j, n, stop_k, u, p, out, cmd_out)
        _accept(y, w)
        hit = project_stops(y, p)
        if hit:  # an impact at the step's end: the next step starts after it
            rhs(y, u, p, w.f0, w.dg, w.wl, True)
            stats[3] += 1
        t = t_new
        if not last or hh >= h:  # a step cut short by t_stop leaves the proposal as it was
            h = _h_accepted(hh, en)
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
