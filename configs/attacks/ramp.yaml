# Ramp: phi = s * a * (t - t0), t0 = fdi.start_s, optionally clipped at +-max_abs.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: ramp
# Attacked dimensions (P, Q): 1.0 = injected, 0.0 = left alone.
dims: [1.0, 1.0]
# Slope [x per second]: 0.05 gives 0.2 after 4 s.
a: 0.05
# Magnitude cap [x]; null = unbounded.
max_abs: null
# true: a random +-1 sign per link and dimension, drawn at reset from the member's generator.
random_sign: false
