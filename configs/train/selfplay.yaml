# Defaults of train/selfplay.py: attacker and defender trained together with RLlib (multi-agent
# PPO, one RLModule per role), the roles taking turns as RARL does (attacker first). Every key
# is also a command-line flag (python train/selfplay.py --help). Needs ray[rllib] in its own
# virtual environment (pip install -e ".[rllib]"; ray pins gymnasium 1.2.2).
env: RHPC-Islanded-v0          # PettingZoo id: RHPC-Islanded-v0 or RHPC-GridConnected-v0
phases: 4                      # phases, alternating the trained role: attacker, defender, ...
iters_per_phase: 3             # RLlib training iterations per phase
num_env_runners: 2             # Ray actors that sample (one env each by default)
num_envs_per_env_runner: 1
train_batch_size: 4000         # env steps per iteration (train_batch_size_per_learner)
minibatch_size: 500
num_epochs: 5
learning_rate: 3.0e-4
gamma: 0.99
gae_lambda: 0.95
entropy_coeff: 0.0
vf_clip_param: 10000.0         # episode returns reach -100s: RLlib's default 10 clips the value loss
net_arch: [64, 64]
seed: 0                        # RLlib's seed (each env runner's envs get their own from it)
episode_steps: 1000            # the scenario's 10 s; must exceed fdi.start_s / dt (200)
# env options (rhpc_env.envs.core.EnvOptions); observations are mean-std filtered per agent
predictor: null                # packet-loss predictor: null (the scenario's, lstm), hold or lstm
phi_max: 0.02                  # attacker's injection scale; in rate or hold form its increment per step
injection_form: rate            # attacker action form: direct, rate (increments of phi) or hold
knowledge: full                # attacker sees its links only, or the whole state
lambda_alarm: 0.02             # attacker's penalty per alarm on its links
energy_cost: 0.0
sigma_per_node: false          # defender: one sigma triple per DG instead of a global one
sigma_max: 10.0
eval_seeds: 4                  # held-out episodes per matchup in the final report
eval_seed_start: 400000        # held-out seeds: eval_seed_start .. + eval_seeds - 1
address: null                  # Ray cluster to join ("auto", "<head>:6379"); null: a local one
num_cpus: null                 # CPUs of the local cluster (null: max(cores, env runners))
threads: 1                     # torch threads of the driver (the learner)
out: runs/selfplay             # root of the run folders; out/latest.json names the newest
run_name: null                 # the run's folder under out (null: <env>__seed<seed>__<UTC time>)
resume: false                  # continue the run out/latest.json (or run_name) names
overwrite: false               # with run_name: replace that run's folder
# --measure-scaling: sampling throughput with each number of env runners (no training run)
measure_scaling: false
scaling_runners: [1, 2, 4]
scaling_steps: 3000            # env steps each runner samples per measurement (after a warm-up)
scaling_out: train/results     # writes selfplay_scaling.md and selfplay_scaling.json there
