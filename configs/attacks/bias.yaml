# Constant bias: phi = s * a on every compromised link from fdi.start_s on.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: bias
# Attacked dimensions (P, Q): 1.0 = injected, 0.0 = left alone.
dims: [1.0, 1.0]
# Bias value [x]: 0.1 = 10 % of the sender's base power.
a: 0.1
# true: a random +-1 sign per link and dimension, drawn at reset from the member's generator.
random_sign: false
