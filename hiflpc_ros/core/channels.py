"""The one place that names every state, input and output channel of the HIFLPC model.

Everything else (the compiled kernel, the CSV writer, the ROS messages, the bag exporter, the
gap diagnosis) indexes through these tuples, so a channel is renamed or added here only.
All quantities are SI: Pa, m^3, kg, K, s, J, W.
"""

# --- integrated states: (name, description) --------------------------------------------------
STATES = (
    ("p_comb_pa", "combustion chamber pressure (Eq 13/14)"),
    ("m_comb_kg", "gas mass in the combustion chamber"),
    ("m_fuel_comb_kg", "unburnt propane in the combustion chamber"),
    ("m_prod_comb_kg", "combustion products in the combustion chamber"),
    ("p_comp_pa", "compression (pump) chamber pressure (Eq 15)"),
    ("m_comp_kg", "air mass in the compression chamber"),
    ("p_res_pa", "reservoir pressure (Eq 16)"),
    ("m_res_kg", "air mass in the reservoir"),
    ("m_buf_kg", "propane in the buffer tank (isothermal tank, Fig 6-8: P = m R T / V)"),
    ("v_comb_m3", "combustion chamber volume; V_comp = V_sum - V_comb (Eq 18)"),
    ("q_m3_s", "liquid piston volume flow, dV_comb/dt (Eq 17)"),
    ("x_check_m", "pump check valve lift (Eq 37)"),
    ("v_check_m_s", "pump check valve velocity"),
    ("a_air", "air injector opening, 0..1 (Eq 32)"),
    ("da_air_1_s", "air injector opening rate"),
    ("a_fuel", "propane injector opening, 0..1 (Eq 32)"),
    ("da_fuel_1_s", "propane injector opening rate"),
    ("a_exh", "exhaust valve opening, 0..1 (Eq 32)"),
    ("da_exh_1_s", "exhaust valve opening rate"),
    ("a_int", "intake check valve opening, 0..1 (Eq 32, pressure-commanded)"),
    ("da_int_1_s", "intake check valve opening rate"),
    ("a_bfv", "propane buffer regulating valve opening, 0..1 (Eq 32)"),
    ("da_bfv_1_s", "buffer regulating valve opening rate"),
    ("e_unburnt_j", "combustion energy not yet in the flame stage (first pole of Eq 28)"),
    ("e_flame_j", "combustion energy in the flame stage (second pole of Eq 28)"),
    # accumulators: integrals that close the mass and energy books; never error-controlled
    ("acc_q_comb_j", "heat released by combustion so far"),
    ("acc_q_res_loss_j", "heat lost from the reservoir (ch. 6 Eq 20)"),
    ("acc_q_wall_loss_j", "heat lost through the combustion chamber wall"),
    ("acc_w_diss_j", "piston viscous, diaphragm damping and collision losses"),
    ("acc_h_comb_out_j", "net enthalpy leaving the combustion chamber through the exhaust"),
    ("acc_h_comp_in_j", "net enthalpy entering the compression chamber from the intake"),
    ("acc_h_res_out_j", "enthalpy leaving the reservoir by draw and leak"),
    ("acc_h_fuel_in_j", "enthalpy entering the combustion chamber with propane"),
    ("acc_m_fuel_in_kg", "propane injected into the combustion chamber"),
    ("acc_m_air_in_kg", "air injected from the reservoir"),
    ("acc_m_pumped_kg", "air pumped into the reservoir through the check valve (and its leak)"),
    ("acc_m_exh_kg", "net mass out of the exhaust"),
    ("acc_m_intake_kg", "net mass in through the intake"),
    ("acc_m_res_out_kg", "mass out of the reservoir by draw and leak"),
    ("acc_m_buf_fill_kg", "propane into the buffer from the supply"),
)
STATE_NAMES = tuple(n for n, _ in STATES)
N_STATES = len(STATES)
FIRST_ACCUMULATOR = STATE_NAMES.index("acc_q_comb_j")
# the mass accumulators, and the period-mean mass flows derived from them (`state` topic)
FLOW_SOURCES = tuple((n, d) for n, d in STATES if n.startswith("acc_m_") and n.endswith("_kg"))
FLOW_CHANNELS = tuple("mdot_" + n[len("acc_m_"):-len("_kg")] + "_kg_s" for n, _ in FLOW_SOURCES)

# --- commands: the inputs the controller sends (actuation events) ----------------------------
COMMANDS = (
    ("spark", "spark plug (rising edge ignites the charge)"),
    ("air_inj", "air injector solenoid, 0/1"),
    ("fuel_inj", "propane injector solenoid, 0/1"),
    ("exhaust", "exhaust valve solenoid, 0/1"),
    ("buf_valve", "propane buffer regulating solenoid (Parker Series 9), 0/1"),
    ("draw_kg_s", "air drawn from the reservoir by the robot, kg/s (>= 0)"),
)
COMMAND_NAMES = tuple(n for n, _ in COMMANDS)
N_COMMANDS = len(COMMANDS)
BINARY_COMMANDS = COMMAND_NAMES[:5]

# --- per-sample outputs of the kernel (one row every 1e-4 s) ---------------------------------
OUTPUTS = (
    ("p_comb_pa", "combustion chamber pressure, true"),
    ("p_comp_pa", "compression chamber pressure, true"),
    ("p_res_pa", "reservoir pressure, true"),
    ("p_buf_pa", "propane buffer pressure, true"),
    ("v_comb_m3", "combustion chamber volume"),
    ("v_comp_m3", "compression chamber volume"),
    ("q_m3_s", "liquid piston flow"),
    ("x_check_m", "pump check valve lift"),
    ("t_comb_k", "combustion chamber gas temperature"),
    ("t_comp_k", "compression chamber gas temperature"),
    ("t_res_k", "reservoir gas temperature"),
    ("qdot_comb_w", "combustion heat release rate"),
    ("a_air", "air injector opening"),
    ("a_fuel", "propane injector opening"),
    ("a_exh", "exhaust valve opening"),
    ("a_int", "intake check valve opening"),
    ("m_fuel_in_kg", "propane injected so far"),
    ("e_release_j", "heat released so far"),
)
OUTPUT_NAMES = tuple(n for n, _ in OUTPUTS)
N_OUTPUTS = len(OUTPUTS)

# --- the sensors (the rig's transducers, seed ch. 6) ------------------------------------------
SENSORS = (
    # (sensor id, output channel it reads, part number, ROS frame_id)
    ("combustion", "p_comb_pa", "Optrand AutoPSI C22294-Q", "combustion_chamber"),
    ("compression", "p_comp_pa", "Kulite XTL-190-300A", "compression_chamber"),
    ("reservoir", "p_res_pa", "Festo SDE-16-10V", "reservoir"),
    ("buffer", "p_buf_pa", "Festo SDE-16-10V", "propane_buffer"),
)
SENSOR_NAMES = tuple(s[0] for s in SENSORS)
# The three chamber sensors the rig's DAQ logged at 10 kHz (seed ch. 6): each has its own
# FluidPressure topic and a row in `pressures`, and they are the sensors the gap diagnosis
# compares. The buffer tank's sensor is read by the controller and recorded in `state`.
PRESSURE_SENSORS = ("combustion", "compression", "reservoir")
SENSOR_OUTPUT = {s[0]: s[1] for s in SENSORS}      # sensor -> output channel it reads
SENSOR_FRAME = {s[0]: s[3] for s in SENSORS}       # sensor -> ROS frame_id

# --- the recorded/exported sample row (CSV, bag export, diagnosis input) ---------------------
CSV_COLUMNS = ("t_s", "p_comb_pa", "p_comp_pa", "p_res_pa", "p_buf_pa",
               "spark", "air_inj", "fuel_inj", "exhaust")

# --- per-cycle performance figures (summary JSON, cycle_report topic) -------------------------
CYCLE_FIELDS = ("index", "p_res_start_pa", "p_res_end_pa", "fuel_kg", "e_fuel_j", "e_adb_j",
                "e_iso_j", "eff_adb", "eff_iso", "peak_comb_pa", "peak_comp_pa")

# --- the sample grid: sample k is at t = k * SAMPLE_DT_S ----------------------------------------
SAMPLE_RATE_HZ = 10_000
SAMPLE_DT_S = 1.0 / SAMPLE_RATE_HZ
SAMPLE_NS = 1_000_000_000 // SAMPLE_RATE_HZ   # 100000 ns, exact


def sample_index(t_s: float) -> int:
    """The sample nearest to time t_s (where a command stamped t_s takes effect)."""
    return int(round(t_s / SAMPLE_DT_S))


def index_map(names):
    """Name -> index for one of the tuples above."""
    return {n: i for i, n in enumerate(names)}


S = index_map(STATE_NAMES)
C = index_map(COMMAND_NAMES)
O = index_map(OUTPUT_NAMES)
SENSOR_INDEX = index_map(SENSOR_NAMES)
