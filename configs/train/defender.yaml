# Defaults of train/defender.py: RL tuning of the defender's attention sensitivities, RARL-style
# (defender and attacker trained in turn, each against the other frozen).
env: RHPC-Islanded-Defender-v0   # or RHPC-GridConnected-Defender-v0
rounds: 2                        # defender phase + attacker phase per round
defender_steps: 150000           # env steps per defender phase
attacker_steps: 50000            # env steps per attacker phase
num_envs: 16
n_steps: 128
batch_size: 1024
n_epochs: 5
learning_rate: 3.0e-4
gamma: 0.99
net_arch: [64, 64]
seed: 0
sigma_per_node: false            # one sigma triple per DG instead of a global one
sigma_max: 10.0
eval_seeds: 8
eval_seed_start: 300000          # held-out seeds
threads: 2
out: runs/defender               # root of the run folders; out/latest.json names the newest
run_name: null                   # the run's folder under out (null: <env>__seed<seed>__<UTC time>)
resume: false                    # continue the latest (or run_name's) run after its last round
overwrite: false                 # with run_name: replace that run's folder
