# Defaults of train/evaluate.py: the robustness matrix (defenders x attackers x modes).
# The one source of these defaults: MatrixArgs (rhpc_env.lab.training.matrix) reads them,
# its fields declare the allowed values; every key is a flag (python train/evaluate.py --help).
modes: [islanded, grid_connected]
defenders: [rhpc, rhpc-no-attention, traditional, wmsr, median]
attackers: [none, bias, ramp, sinusoid, exponential, replay, covert]
defender_models: {}            # label -> SB3 .zip of an RL-tuned defender (shown as a defender)
attacker_models: {}            # label -> SB3 .zip of a learned attacker (shown as an attacker)
seeds: 64                      # episodes per cell (held out: never trained on)
seed_start: 200000             # held-out seeds
episode_steps: 1000
out: results/evaluate
phi_max: 1.0                   # env options shared by every cell
injection_form: direct           # attacker action form: direct, rate or hold
exploit: null                  # an exploit.json of train/exploit.py (or its folder): adds an
                               # exploitability column (best-response damage) to its mode's table
