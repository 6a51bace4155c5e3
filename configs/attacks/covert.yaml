# Covert drift in the detectors' blind spot: phi(k) = phi(k-1) + s * rate from fdi.start_s on,
# optionally capped at +-max_abs. rate [x per step] is sized from the scenario's detectors:
# ||rate / residual_std||_2 = margin * min(cusum_drift, sqrt(chi2_threshold)), so that each
# step's increment stays under the CUSUM drift and the chi-square threshold.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: covert
# Attacked dimensions (P, Q): 1.0 = injected, 0.0 = left alone.
dims: [1.0, 1.0]
# Fraction (0, 1) of the detectors' per-step tolerance used by each step's increment.
margin: 0.5
# Magnitude cap [x]; null = keeps drifting (unbounded over a long enough episode).
max_abs: null
# true: a random +-1 sign per link and dimension, drawn at reset from the member's generator.
random_sign: false
