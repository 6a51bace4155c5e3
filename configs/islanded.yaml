# Islanded case study: no PCC; the GFM units share the mismatch by droop (DG1 is the reference).
# The forecast load is scaled (load_scale) so that the table setpoints balance it plus losses.
mode: islanded
dt_s: 0.01
episode_steps: 1000
min_base: 0.01
reference_gfm: DG1
network:
  load_scale: 0.75
  slack_vm_pu: 1.0
dgs:
  - {name: DG1, kind: gfm, bus: 5,  p_mw: 0.8, q_mvar: 0.6, droop_p_hz_per_mw: 0.5, droop_q_pu_per_mvar: 0.05}
  - {name: DG2, kind: gfl, bus: 12, p_mw: 0.4, p_min_mw: 0.3, p_max_mw: 0.5, q_mvar: 0.3, q_min_mvar: 0.0, q_max_mvar: 0.35}
  - {name: DG3, kind: gfm, bus: 24, p_mw: 0.8, q_mvar: 0.6, droop_p_hz_per_mw: 0.5, droop_q_pu_per_mvar: 0.05}
  - {name: DG4, kind: gfl, bus: 17, p_mw: 0.4, p_min_mw: 0.3, p_max_mw: 0.5, q_mvar: 0.3, q_min_mvar: 0.0, q_max_mvar: 0.35}
  - {name: DG5, kind: gfl, bus: 32, p_mw: 0.4, p_min_mw: 0.0, p_max_mw: 0.8, q_mvar: 0.3, q_min_mvar: -0.6, q_max_mvar: 0.6}
tertiary:
  method: table
load:
  # Steeper ramps than grid-connected: a fast rise that saturates DG2 and DG4, a fast drop.
  profile: ramp
  ramp:
    points:
      - [0.0, 0.0, 0.0]
      - [0.5, 0.0, 0.0]
      - [1.0, 0.5, 0.2]
      - [1.5, 0.9, 0.35]
      - [3.5, 0.9, 0.35]
      - [4.0, 0.1, 0.05]
      - [4.5, -0.4, -0.15]
powerflow:
  tol_pu: 1.0e-9
  max_iter: 60
# The RMS model of DESIGN.md 2b (GFM droop/VSM with power filter, GFL lag), with the parameters
# below; `physics: quasi_static` gives one power flow per step instead (the GFMs share a mismatch
# at once). Under dynamic, control.gfl_lag_s must be 0 (the GFL lag is tau_gfl_s).
physics: dynamic
# Time scales (DESIGN.md 2b; measured by train/timescales.py): the primary layer settles to 2 %
# in 0.20 s after a load step (the GFM filter tau_f and the GFL lag tau_gfl, 50 ms each), the
# secondary consensus with c = 0.05 per 10 ms step in 0.90 s on an instantaneous primary:
# 4.6 times slower, as a hierarchy should be.
control:
  c: 0.05
dynamics:
  tau_f_s: 0.05
  tau_gfl_s: 0.05
  x_c_pu: 0.05
  substeps: 1
  scheme: rk4
  current_limit_pu: null
