# Exponentially unbounded FDI (the paper's unbounded attack): phi = s * a * e^(b (t - t0)),
# t0 = fdi.start_s, capped at 1e12 in magnitude (and at max_abs if set) so that it stays finite.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: exponential
# Attacked dimensions (P, Q): 1.0 = injected, 0.0 = left alone.
dims: [1.0, 1.0]
# Initial value at t0 [x] (must be non-zero).
a: 0.05
# Growth rate b [1/s]: from start_s = 2 s to the end of a 6 s episode, 0.05 e^8 = 149.
b_per_s: 2.0
# Magnitude cap [x]; null = only the 1e12 cap.
max_abs: null
# true: a random +-1 sign per link and dimension, drawn at reset from the member's generator.
random_sign: false
