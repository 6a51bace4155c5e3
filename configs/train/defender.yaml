# Defaults of train/defender.py: the defender's attention sensitivities trained with RL against a
# population of attackers (no attack, the scripted attacks, the learned attackers so far), with a
# fresh best-response attacker trained against it after every round (fictitious self-play / PSRO).
# The one source of these defaults: DefenderArgs (rhpc_env.lab.training.population) reads them,
# its fields declare the allowed values; every key is a flag (python train/defender.py --help).
env: RHPC-Islanded-Defender-v0   # or RHPC-GridConnected-Defender-v0
policy: constant                 # constant: one sigma; state: sigma from the defender's observation
attacker_models: {}              # label -> learned attacker (.zip, run folder or root of runs)
rounds: 4                        # defender phase + best-response attacker phase per round
defender_steps: 600000           # env steps per defender phase
attacker_steps: 1000000          # env steps per best response (the adversary's recipe)
num_envs: 16
n_steps: 1000                    # a whole episode per env and rollout: Monte-Carlo returns
batch_size: 4000
n_epochs: 5
learning_rate: 3.0e-4
gamma: 0.999
gae_lambda: 1.0                  # sigma's effect on the band builds up over a second or more
log_std_init: -1.0
use_sde: true                    # gSDE: exploration noise held over a rollout, so that its effect
sde_sample_freq: -1              # on a slow loop shows in the return (per-step noise averages out)
net_arch: [64, 64]
seed: 0
sigma_per_node: false            # one sigma triple per DG instead of a global one
sigma_max: 10.0
meta_seeds: 8                    # seeds of the meta-strategy's evaluation after each round
meta_seed_start: 700000          # (training side, not held out)
meta_gain: 10.0                  # opponent weight = 1 + meta_gain * shortfall against the paper
eval_seeds: 64
eval_seed_start: 300000          # held-out seeds
attacker_eval_seeds: 4           # the best responses' own quick report (their eval_seeds)
threads: 1                        # torch threads (more, on 2 shared cores, slows PPO)
out: runs/defender               # root of the run folders; out/latest.json names the newest
run_name: null                   # the run's folder under out (null: <env>__seed<seed>__<UTC time>)
resume: false                    # continue the latest (or run_name's) run after its last round
overwrite: false                 # with run_name: replace that run's folder
