# Low-frequency sinusoid: phi = a * sin(2 pi f (t - t0) + theta), t0 = fdi.start_s.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: sinusoid
# Attacked dimensions (P, Q): 1.0 = injected, 0.0 = left alone.
dims: [1.0, 1.0]
# Amplitude [x].
a: 0.1
# Frequency f [Hz]: low enough (period 2 s) to look like a load trend.
freq_hz: 0.5
# true: a phase theta per link and dimension, uniform in [0, 2 pi), drawn at reset; false: 0.
random_phase: false
