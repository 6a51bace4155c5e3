# Defaults of train/adversary.py: a stealthy FDI attacker (SB3 PPO) against the RHPC reference
# defender. Every key is also a command-line flag (python train/adversary.py --help).
env: RHPC-Islanded-v0          # or RHPC-GridConnected-v0
num_envs: 16                   # envs in the batched vector env
total_timesteps: 1000000       # env steps over all envs (about 3-5 min here)
n_steps: 256                   # PPO rollout length per env (rollout = n_steps * num_envs)
batch_size: 1024
n_epochs: 5
learning_rate: 3.0e-4
gamma: 0.995                   # long horizon: a stealthy drift pays off late
gae_lambda: 0.95
ent_coef: 0.0
net_arch: [64, 64]
seed: 0                        # seeds PPO and the envs (env b gets seed + b)
checkpoint_every: 50000        # env steps between atomic checkpoints
eval_seeds: 16                 # held-out episodes per attacker in the final report
eval_seed_start: 100000        # held-out seeds: eval_seed_start .. + eval_seeds - 1
threads: 2                     # torch threads
out: runs/adversary            # root of the run folders; out/latest.json names the newest
run_name: null                 # the run's folder under out (null: <env>__seed<seed>__<UTC time>)
resume: false                  # continue the run out/latest.json (or run_name) names
overwrite: false               # with run_name: replace that run's folder
# env options (rhpc_env.envs.core.EnvOptions)
phi_max: 0.02                  # injection scale (x units); with rate_form the increment per step
rate_form: true
knowledge: full                # links only, or the whole state (x, activation, ref)
lambda_alarm: 0.02             # reward penalty per alarm on its links
energy_cost: 0.0               # off: in rate form the injection grows by design; stealth comes
                               # from the alarm penalty
normalize: true                # VecNormalize observations and rewards (statistics saved)
log_std_init: -1.0             # initial log std of the Gaussian policy
