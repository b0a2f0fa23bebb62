# HIFLPC plant and controller parameters.
# Every entry: value, the range a run accepts [min, max], and where the value comes from in the
# seed (Willhite 2010; "Table 6-2" = chapter 6, table 2; "App. B" = the MATLAB script).
# Units are in the names; everything is SI. Override any key with `--set section.key=value`
# or, on the ROS graph, with the parameter of the same dotted name.

gas:
  p_atm_pa:            {value: 101353.0, min: 5.0e4, max: 1.2e5, source: "App. B P_atm = 101.353 kPa"}
  t_amb_k:             {value: 297.0, min: 200.0, max: 350.0, source: "App. B T_amb"}
  cp_air_j_kg_k:       {value: 1012.0, min: 900.0, max: 1200.0, source: "App. B cp_air (combustion products use air properties, App. B)"}
  cv_air_j_kg_k:       {value: 723.7, min: 600.0, max: 900.0, source: "App. B cv_air"}
  r_propane_j_kg_k:    {value: 188.56, min: 150.0, max: 250.0, source: "8.3145 J/(mol K) / 44.1 g/mol (ch. 6 Eq 13 R_propane)"}
  gamma_propane:       {value: 1.13, min: 1.05, max: 1.4, source: "propane cp/cv at 300 K (handbook)"}
  lhv_propane_j_kg:    {value: 46.35e6, min: 4.0e7, max: 5.0e7, source: "ch. 6 Eq 15, ch. 5 Eq 22"}
  afr_stoich:          {value: 15.63, min: 10.0, max: 20.0, source: "ch. 5 Eq 22: 16.63 kg mixture per kg propane"}

piston:
  inertance_kg_m4:     {value: 6.404e6, min: 1.0e5, max: 1.0e8, source: "Table 5-3, 6.404e-6 kg/mm^4"}
  a2_m2:               {value: 2.8502e-4, min: 1.0e-5, max: 1.0e-2, source: "Table 6-1 A2 = 285.02 mm^2"}
  l2_m:                {value: 1.8288, min: 0.1, max: 10.0, source: "Table 6-1 L2 = 1828.8 mm"}
  rho_kg_m3:           {value: 996.0, min: 500.0, max: 2000.0, source: "App. B water at 30 C"}
  friction_factor:     {value: 0.1488, min: 0.0, max: 1.0, source: "tuned within the seed's spread (Table 5-2 0.15; ch. 2-4 0.02-0.025); re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 0.134"}
  diaphragm_damping_pa_s_m3: {value: 0.0, min: 0.0, max: 1.0e9, source: "not in the seed (diagnosis candidate); 0 = the seed's model"}
  restitution:         {value: 1.0e-4, min: 0.0, max: 1.0, source: "App. B coeff_restitution1/2"}
  residual_flow_m3_s:  {value: 0.0, min: 0.0, max: 5.0e-3, source: "not in the seed: piston flow left at injection start (ch. 6.5 suspects it); 0 = the seed's model"}

diaphragm:
  # Eq 33: K_tot/2 = c3 dV^3 + c2 dV^2 + c1 dV + c0 [kPa/mm^3, dV in mm^3]; P = K_tot dV.
  c3_kpa_mm12:         {value: 4.3e-18, min: -1.0e-15, max: 1.0e-15, source: "ch. 5 Eq 33"}
  c2_kpa_mm9:          {value: -3.2e-12, min: -1.0e-9, max: 1.0e-9, source: "ch. 5 Eq 33"}
  c1_kpa_mm6:          {value: 2.4e-7, min: -1.0e-4, max: 1.0e-4, source: "ch. 5 Eq 33"}
  c0_kpa_mm3:          {value: 0.0074, min: 0.0, max: 1.0, source: "ch. 5 Eq 33"}
  stiffness_scale:     {value: 0.3205, min: 0.01, max: 10.0, source: "tuned: read literally, Eq 33 holds ~1 MPa at full stroke, Fig 5-8 about a fifth of that; re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 0.29"}

chambers:
  v_comb_min_m3:       {value: 8.83e-06, min: 1.0e-7, max: 1.0e-4, source: "tuned: the seed's V_comb,i (App. B VC1_min = 6000 mm^3 TUNED, ch. 6: plastic deformation and residual motion); re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 8.76e-6"}
  v_comb_init_m3:      {value: 8.83e-06, min: 1.0e-7, max: 1.0e-4, source: "tuned with v_comb_min_m3 (the piston starts at rest on its stop)"}
  v_comp_init_m3:      {value: 4.9182e-5, min: 1.0e-6, max: 1.0e-3, source: "App. B VP01 = hemisphere + 9.7 mm cylinder - 0.8 VC01 (Table 6-2 prints 5.398e4 mm^3 before the 0.8 VC01)"}
  v_comp_min_m3:       {value: 2.0e-8, min: 1.0e-9, max: 1.0e-5, source: "App. B VP1_min = 20 mm^3"}
  v_res_m3:            {value: 5.17e-4, min: 1.0e-5, max: 1.0e-1, source: "Tables 5-3, 6-1 (5.17e5 mm^3)"}

valves:
  cd:                  {value: 0.5, min: 0.05, max: 1.0, source: "App. B Cd2"}
  zeta:                {value: 1.0, min: 0.3, max: 5.0, source: "Table 5-2 damping ratio of all valves"}
  air_area_m2:         {value: 1.82e-6, min: 0.0, max: 1.0e-4, source: "Table 5-2 a_A/F"}
  air_wn_rad_s:        {value: 785.0, min: 10.0, max: 1.0e5, source: "Table 5-2 (App. B wnAF = 2 pi / 0.008)"}
  fuel_area_m2:        {value: 1.82e-6, min: 0.0, max: 1.0e-4, source: "Table 5-2 a_A/F (same Bosch injector)"}
  fuel_wn_rad_s:       {value: 785.0, min: 10.0, max: 1.0e5, source: "Table 5-2"}
  exh_area_m2:         {value: 7.854e-5, min: 0.0, max: 1.0e-3, source: "Table 5-2 a_exh (App. B mushroom valve minus stem)"}
  exh_wn_rad_s:        {value: 785.0, min: 10.0, max: 1.0e5, source: "Table 5-2"}
  int_area_m2:         {value: 2.801e-5, min: 0.0, max: 1.0e-3, source: "Table 5-2 a_in (App. B 24 holes of 0.048 in)"}
  int_wn_rad_s:        {value: 785.0, min: 10.0, max: 1.0e5, source: "Table 5-2"}
  int_open_band_pa:    {value: 2000.0, min: 1.0, max: 5.0e4, source: "decision: the intake check valve is commanded open over this pressure band (README)"}
  bfv_area_m2:         {value: 3.167e-6, min: 0.0, max: 1.0e-4, source: "App. B AvBFmax (10 holes of 0.025 in), read as the buffer fill valve"}
  bfv_wn_rad_s:        {value: 418.9, min: 10.0, max: 1.0e5, source: "App. B wnBF = 2 pi / 0.015"}
  flap_crack_pa:       {value: 27580.0, min: 0.0, max: 2.0e5, source: "ch. 5 Eq 34-36 injector check flaps"}
  flap_full_pa:        {value: 393000.0, min: 1.0e3, max: 2.0e6, source: "ch. 5 Eq 34-36"}

check_valve:
  mass_kg:             {value: 0.0184, min: 1.0e-4, max: 1.0, source: "Table 5-1 M_ck"}
  k_n_per_m:           {value: 583.3, min: 1.0, max: 1.0e5, source: "App. B kcheck1 (Table 5-1 prints N/mm; the code's unit is N/m)"}
  zeta:                {value: 0.05, min: 0.0, max: 5.0, source: "Table 5-1 (estimate)"}
  face_radius_m:       {value: 5.56e-3, min: 1.0e-4, max: 0.1, source: "Table 5-1 r_ck"}
  piston_area_m2:      {value: 9.70e-5, min: 1.0e-6, max: 1.0e-2, source: "Table 5-1 A_ck"}
  flow_area_max_m2:    {value: 1.1084e-4, min: 1.0e-6, max: 1.0e-2, source: "Table 5-1 Av"}
  preload_m:           {value: 6.5e-3, min: 0.0, max: 0.1, source: "Table 5-1 x0"}
  x_max_m:             {value: 5.9e-3, min: 1.0e-4, max: 0.1, source: "App. B max_travel_check1"}
  restitution:         {value: 1.0e-4, min: 0.0, max: 1.0, source: "App. B check1_restitution"}
  leak_area_m2:        {value: 0.0, min: 0.0, max: 1.0e-5, source: "not in the seed (diagnosis candidate)"}
  cd:                  {value: 0.0519, min: 0.01, max: 1.0, source: "tuned: the port's wire mesh (ch. 6) restricts the flow; App. B Cd2 = 0.5 is for bare orifices; re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 0.0535"}

combustion:
  k_1_s:               {value: 2600.0, min: 10.0, max: 1.0e6, source: "Table 6-2 K"}
  a_k:                 {value: 27.5, min: 0.0, max: 1.0e4, source: "Table 6-2 A"}
  zeta:                {value: 1.0, min: 1.0, max: 10.0, source: "ch. 5 Eq 28 (zeta >= 1), App. B zeta_comb"}
  c_hr:                {value: 0.917, min: 0.0, max: 1.5, source: "tuned: E_c counts burnable propane only; the seed's 0.62 (Table 6-2) multiplied all chamber mass; re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 0.874"}
  ignition_delay_s:    {value: 0.0, min: 0.0, max: 0.01, source: "not in the seed (diagnosis candidate)"}
  wall_h_w_per_k:      {value: 0.05, min: 0.0, max: 100.0, source: "decision (README): quench of the hot residual while the exhaust is open; App. B has 0"}

reservoir:
  heat_loss_w_per_k:   {value: 200.0, min: 0.0, max: 1.0e4, source: "App. B HT_coeff_Res = 200e6 uW/K (Table 6-2 H_res A_res, units garbled)"}
  leak_area_m2:        {value: 0.0, min: 0.0, max: 1.0e-5, source: "not in the seed (diagnosis candidate)"}

buffer:
  v_m3:                {value: 4.17e-5, min: 1.0e-6, max: 1.0e-2, source: "derived: ch. 6 Eq 13 with 1.562e-6 kg for 226.1 -> 224.0 kPa at 297 K"}
  supply_p_pa:         {value: 9.4e5, min: 1.0e5, max: 2.0e6, source: "propane vapour pressure at 297 K (Coleman 16.4 oz bottle, ch. 6)"}

initial:
  p_res_pa:            {value: 542000.0, min: 1.0e5, max: 1.5e6, source: "ch. 6 Fig 6-10: 542 kPa at the start of the run"}
  p_buf_pa:            {value: 234500.0, min: 1.0e5, max: 9.0e5, source: "decision (docs/calibration.md): Fig 6-12's 226.1 kPa is the buffer at the start of the example cycle, the model's cycle 4 (the one starting nearest 558.63 kPa); 4 earlier injections of ~2.1 kPa (Fig 6-12) put the run's start at 226.1 + 4 x 2.1 = 234.5 kPa"}

controller:
  # The Real-Time Workshop blocks (App. C) as pulses in each cycle, times from cycle start.
  freq_hz:             {value: 4.0, min: 0.2, max: 20.0, source: "ch. 6.4: 4 Hz open loop"}
  fuel_start_s:        {value: 0.0, min: 0.0, max: 0.2, source: "decision (README): propane first, it cannot flow once air lifts the chamber"}
  fuel_dur_s:          {value: 0.0122, min: 0.0, max: 0.2, source: "tuned: ~1.56e-6 kg propane in the cycle that starts at 558.63 kPa with the buffer at 226.1 kPa (ch. 6 Eq 14, Fig 6-12); re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix, was 14.1 ms"}
  air_start_s:         {value: 0.0176, min: 0.0, max: 0.2, source: "tuned: air follows the propane, which cannot flow once air lifts the chamber; re-fitted like for like (docs/calibration.md, issue 8) after the convergence fix (unchanged)"}
  air_dur_s:           {value: 0.0195, min: 0.0, max: 0.2, source: "App. B T_inj = 19.5 ms (TUNED)"}
  spark_delay_s:       {value: 0.002, min: 0.0, max: 0.1, source: "App. B T_delay: after the last injector closes"}
  spark_dur_s:         {value: 0.001, min: 1.0e-4, max: 0.01, source: "decision: 1 ms coil pulse"}
  exhaust_delay_s:     {value: 0.031, min: 0.0, max: 0.2, source: "App. B T_X_delay: after the spark"}
  exhaust_dur_s:       {value: 0.17, min: 0.001, max: 1.0, source: "App. B T_X = 0.2 s, shortened so it closes before the next 4 Hz injection (Fig 6-9)"}
  buf_on_pa:           {value: 2.125e5, min: 1.0e5, max: 9.0e5, source: "decision (docs/calibration.md): ch. 6.4, the first ten cycles (0-2.5 s) ran with the valve shut, so it opened in cycle 10; 212.5 kPa lies inside cycle 10's injection drop (213.5 -> 211.7 kPa)"}
  buf_off_pa:          {value: 2.345e5, min: 1.0e5, max: 9.0e5, source: "decision (docs/calibration.md): the top of the band is where the run started (initial.p_buf_pa); one 10 ms opening of the fill valve overshoots it (~5 MPa/s from the 940 kPa supply)"}
  period_s:            {value: 0.01, min: 1.0e-4, max: 0.1, source: "decision: controller update and command horizon (100 samples)"}

sensors:
  # noise: white, std in Pa; bandwidth: first-order low pass, 0 = ideal; gain/offset: calibration.
  combustion_noise_pa:     {value: 0.0, min: 0.0, max: 1.0e5, source: "ideal by default"}
  combustion_bandwidth_hz: {value: 0.0, min: 0.0, max: 5.0e4, source: "ideal by default"}
  compression_noise_pa:    {value: 0.0, min: 0.0, max: 1.0e5, source: "ideal by default"}
  compression_bandwidth_hz: {value: 0.0, min: 0.0, max: 5.0e4, source: "ideal by default"}
  reservoir_noise_pa:      {value: 0.0, min: 0.0, max: 1.0e5, source: "ideal by default"}
  reservoir_bandwidth_hz:  {value: 0.0, min: 0.0, max: 5.0e4, source: "ideal by default"}
  buffer_noise_pa:         {value: 0.0, min: 0.0, max: 1.0e5, source: "ideal by default"}
  buffer_bandwidth_hz:     {value: 0.0, min: 0.0, max: 5.0e4, source: "ideal by default"}
  # The transducer chain beyond noise and bandwidth (core/sensors.py, in this order: recess,
  # bandwidth, lag, calibration, offset jumps). Every default leaves the reading untouched;
  # `hiflpc diagnose --emit-config` writes fitted values of these keys (docs/diagnosis.md).
  combustion_gain: {value: 1.0, min: 0.5, max: 2.0, source: "ideal by default; calibration gain (ch. 6 transducer calibrations; diagnosis effect sensor_gain)"}
  combustion_offset_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; calibration offset (diagnosis effect sensor_gain)"}
  combustion_lag_s: {value: 0.0, min: 0.0, max: 0.1, source: "ideal by default; a further first-order lag, time constant (ch. 6 recessed mounting, DAQ filtering; diagnosis effect sensor_lag)"}
  combustion_jump_spark_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each spark (ch. 7.1 offset jumps from coil currents; diagnosis effect sensor_offset_jump)"}
  combustion_jump_inj_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each injector opening (ch. 7.1; sensor_offset_jump)"}
  combustion_jump_tau_s: {value: 0.1, min: 1.0e-3, max: 10.0, source: "decay time constant of the offset steps (sensor_offset_jump); no effect while both steps are 0"}
  compression_gain: {value: 1.0, min: 0.5, max: 2.0, source: "ideal by default; calibration gain (ch. 6 transducer calibrations; diagnosis effect sensor_gain)"}
  compression_offset_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; calibration offset (diagnosis effect sensor_gain)"}
  compression_lag_s: {value: 0.0, min: 0.0, max: 0.1, source: "ideal by default; a further first-order lag, time constant (ch. 6 recessed mounting, DAQ filtering; diagnosis effect sensor_lag)"}
  compression_jump_spark_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each spark (ch. 7.1 offset jumps from coil currents; diagnosis effect sensor_offset_jump)"}
  compression_jump_inj_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each injector opening (ch. 7.1; sensor_offset_jump)"}
  compression_jump_tau_s: {value: 0.1, min: 1.0e-3, max: 10.0, source: "decay time constant of the offset steps (sensor_offset_jump); no effect while both steps are 0"}
  compression_recess_v_seal_m3: {value: 1.0e-6, min: 1.0e-7, max: 1.0e-4, source: "chamber volume below which the diaphragm seals the sensor's recess (ch. 6.5 late-stroke spike; diagnosis effect sensor_dead_volume); no effect while the squeeze is 0"}
  compression_recess_squeeze_per_ml: {value: 0.0, min: 0.0, max: 1.0, source: "ideal by default (no recess); fraction of the sealed pocket displaced per mL of further stroke (ch. 6.5; sensor_dead_volume)"}
  reservoir_gain: {value: 1.0, min: 0.5, max: 2.0, source: "ideal by default; calibration gain (ch. 6 transducer calibrations; diagnosis effect sensor_gain)"}
  reservoir_offset_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; calibration offset (diagnosis effect sensor_gain)"}
  reservoir_lag_s: {value: 0.0, min: 0.0, max: 0.1, source: "ideal by default; a further first-order lag, time constant (ch. 6 recessed mounting, DAQ filtering; diagnosis effect sensor_lag)"}
  reservoir_jump_spark_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each spark (ch. 7.1 offset jumps from coil currents; diagnosis effect sensor_offset_jump)"}
  reservoir_jump_inj_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each injector opening (ch. 7.1; sensor_offset_jump)"}
  reservoir_jump_tau_s: {value: 0.1, min: 1.0e-3, max: 10.0, source: "decay time constant of the offset steps (sensor_offset_jump); no effect while both steps are 0"}
  buffer_gain: {value: 1.0, min: 0.5, max: 2.0, source: "ideal by default; calibration gain (ch. 6 transducer calibrations; diagnosis effect sensor_gain)"}
  buffer_offset_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; calibration offset (diagnosis effect sensor_gain)"}
  buffer_lag_s: {value: 0.0, min: 0.0, max: 0.1, source: "ideal by default; a further first-order lag, time constant (ch. 6 recessed mounting, DAQ filtering; diagnosis effect sensor_lag)"}
  buffer_jump_spark_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each spark (ch. 7.1 offset jumps from coil currents; diagnosis effect sensor_offset_jump)"}
  buffer_jump_inj_pa: {value: 0.0, min: -2.0e5, max: 2.0e5, source: "ideal by default; DC offset step at each injector opening (ch. 7.1; sensor_offset_jump)"}
  buffer_jump_tau_s: {value: 0.1, min: 1.0e-3, max: 10.0, source: "decay time constant of the offset steps (sensor_offset_jump); no effect while both steps are 0"}

numerics:
  rtol:                {value: 3.0e-4, min: 1.0e-9, max: 1.0e-2, source: "decision: step-size control tolerance, every state against rtol x (typical magnitude + size); the 14-cycle figures within 0.15 % of rtol 1e-7 (docs/calibration.md); was 1e-4 with fixed absolute floors"}
  laminar_ratio:       {value: 0.995, min: 0.9, max: 0.99999, source: "decision: orifice law blends to linear above this pressure ratio (Simscape practice)"}
  h_max_s:             {value: 5.0e-3, min: 1.0e-6, max: 1.0e-2, source: "decision: largest step; the figures no longer depend on it (h_max 10 us changes them by < 0.001 %, docs/calibration.md); was 1 ms"}
