# Defaults of train/adversary.py: a stealthy FDI attacker (SB3 PPO) against the RHPC reference
# defender.
# The one source of these defaults: AdversaryArgs (rhpc_env.lab.training.best_response) reads them,
# its fields declare the allowed values; every key is a flag (python train/adversary.py --help).
env: RHPC-Islanded-v0          # or RHPC-GridConnected-v0
defender: rhpc                 # the defender trained against: rhpc (paper's sigma), wmsr, median,
                               # traditional, rhpc-no-attention, or rhpc-tuned with defender_model
defender_model: null           # a trained defender's .zip (with defender: rhpc-tuned)
num_envs: 16                   # envs in the batched vector env
total_timesteps: 3000000       # env steps over all envs (about 6 min here)
n_steps: 1000                  # PPO rollout length per env: a whole episode (rollout 16,000)
batch_size: 4000
n_epochs: 5
learning_rate: 3.0e-4
gamma: 0.999                   # long horizon: a frozen value's damage builds up over seconds
gae_lambda: 1.0                # Monte-Carlo advantages: shorter ones learn to trade damage
                               # for fewer immediate alarms
ent_coef: 0.0
net_arch: [64, 64]
seed: 0                        # seeds PPO and the envs (env b gets seed + b)
checkpoint_every: 50000        # env steps between atomic checkpoints
eval_seeds: 64                 # held-out episodes per attacker in the final report
eval_seed_start: 100000        # held-out seeds: eval_seed_start .. + eval_seeds - 1
threads: 1                     # torch threads (more, on 2 shared cores, slows PPO many times)
out: runs/adversary            # root of the run folders; out/latest.json names the newest
run_name: null                 # the run's folder under out (null: <env>__seed<seed>__<UTC time>)
resume: false                  # continue the run out/latest.json (or run_name) names
overwrite: false               # with run_name: replace that run's folder
# env options (rhpc_env.envs.core.EnvOptions)
phi_max: 0.02                  # injection scale (x units); in rate or hold form the increment per step
injection_form: hold            # increments of the value the receiver gets (a = 0 freezes it)
knowledge: full                # links only, or the whole state (x, activation, ref)
lambda_alarm: 0.5              # reward penalty per alarm on its links
energy_cost: 0.0               # off: stealth comes from the alarm penalty
normalize: true                # VecNormalize observations and rewards (statistics saved)
log_std_init: -1.6             # initial log std of the Gaussian policy (hold form integrates
                               # the exploration noise into what the receiver sees)
alarm_budget: 0.01             # the report's stealth criterion: alarms per compromised link-step
