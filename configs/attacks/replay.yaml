# Replay: during [t0, t0 + record_s), t0 = fdi.start_s, the attacker records the true packet
# values and passes them unchanged; after that it replays the recording in a loop
# (phi = recorded - true), so the receiver sees stale data.
# Values are standardized increments x: dimensionless, a fraction of the sending DG's base power.
kind: replay
# Attacked dimensions (P, Q): 1.0 = replayed, 0.0 = left alone.
dims: [1.0, 1.0]
# Recording window [s] (rounded to whole steps, at least one).
record_s: 1.0
