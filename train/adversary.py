"""Train a stealthy false-data-injection attacker against the RHPC reference defender.

    python train/adversary.py                      # defaults: configs/train/adversary.yaml
    python train/adversary.py --env RHPC-GridConnected-v0 --total-timesteps 1000000
    python train/adversary.py --resume             # continue from the last checkpoint

Stable-Baselines3 PPO on the batched vector env of the attacker's view (``RHPC-Islanded-v0`` by
default: the paper's RHPC defender with its fixed sigma inside). The attacker's reward is its
damage against the attack-free twin minus a penalty per detector alarm on its links minus an
energy cost (see ``rhpc_env.envs.parallel.RHPCParallelEnv``). A progress bar, tensorboard logs
under ``<out>/tb``, atomic checkpoints every ``--checkpoint-every`` steps, ``--resume``.

At the end it saves ``<out>/model.zip`` and writes ``<out>/report.json`` and ``report.md``:
damage, alarm rate and time to detection of the learned attacker beside every scripted attack
(``configs/attacks``, acting through the same action space), on held-out seeds, and whether the
learned attacker is *stealthy*: more damage than the strongest scripted attack at an alarm rate
no higher than that attack's.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize  # noqa: E402

from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.registration import GYM_IDS  # noqa: E402
from rhpc_env.envs.vector import RHPCVecEnv  # noqa: E402
from rhpc_env.evaluation import Matchup, evaluate, save_options, summarise  # noqa: E402
from rhpc_env.training import (  # noqa: E402
    AtomicCheckpoint,
    ProgressBar,
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_bytes,
    atomic_write_json,
    latest_checkpoint,
    parse_args,
    vecnormalize_path,
)


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/adversary.yaml)."""

    env: str = "RHPC-Islanded-v0"
    num_envs: int = 16
    total_timesteps: int = 1_000_000
    n_steps: int = 256
    batch_size: int = 1024
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.995
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    net_arch: tuple[int, ...] = (64, 64)
    seed: int = 0
    checkpoint_every: int = 50_000
    eval_seeds: int = 16
    eval_seed_start: int = 100_000
    threads: int = 2
    out: str = "runs/adversary"
    resume: bool = False
    phi_max: float = 0.02
    rate_form: bool = True
    knowledge: str = "full"
    lambda_alarm: float = 0.02
    energy_cost: float = 0.0
    normalize: bool = True
    log_std_init: float = -1.0


def env_options(args: Args) -> EnvOptions:
    return EnvOptions(phi_max=args.phi_max, rate_form=args.rate_form,
                      knowledge=args.knowledge, lambda_alarm=args.lambda_alarm,
                      energy_cost=args.energy_cost)


def scenario(args: Args) -> str:
    if args.env not in GYM_IDS or GYM_IDS[args.env][1] != "Attacker":
        attackers = [k for k, (_, view) in GYM_IDS.items() if view == "Attacker"]
        raise SystemExit(f"--env must be an attacker view, one of {attackers}; got {args.env!r}")
    return GYM_IDS[args.env][0]


def make_env(args: Args, resume_from: Path | None = None) -> VecEnv:
    """The batched vector env of the attacker's view, env b seeded with seed + b, behind
    ``VecNormalize`` (observations and rewards; its statistics restored when resuming)."""
    opts = dataclasses.asdict(env_options(args))
    env = RHPCVecEnv(args.num_envs, scenario(args), role="attacker", infos="minimal", **opts)
    env.seed(args.seed)
    env = VecMonitor(env)
    if not args.normalize:
        return env
    saved = vecnormalize_path(resume_from) if resume_from is not None else None
    if saved is not None and saved.is_file():
        return VecNormalize.load(str(saved), env)
    return VecNormalize(env, norm_obs=True, norm_reward=True, gamma=args.gamma)


def train(args: Args, out: Path) -> tuple[PPO, float]:
    """Train (or resume) PPO; returns the model and the wall time of this call's training."""
    ckpt_dir = out / "checkpoints"
    resume_from = latest_checkpoint(ckpt_dir) if args.resume else None
    env = make_env(args, resume_from)
    if resume_from is not None:
        model = PPO.load(resume_from, env=env, device="cpu", tensorboard_log=str(out / "tb"))
        print(f"resuming from {resume_from} at step {model.num_timesteps}")
    else:
        if args.resume:
            print(f"no checkpoint in {ckpt_dir}: starting afresh")
        model = PPO(
            "MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
            n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
            gae_lambda=args.gae_lambda, ent_coef=args.ent_coef, seed=args.seed, device="cpu",
            policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init},
            tensorboard_log=str(out / "tb"),
            verbose=0,
        )
    remaining = args.total_timesteps - model.num_timesteps
    start = time.perf_counter()
    if remaining > 0:
        model.learn(
            total_timesteps=remaining, reset_num_timesteps=resume_from is None,
            tb_log_name="ppo",
            callback=[ProgressBar(args.total_timesteps, "attacker"),
                      AtomicCheckpoint(ckpt_dir, args.checkpoint_every)],
        )
    return model, time.perf_counter() - start


def report(args: Args, model_path: Path) -> dict:
    """The learned attacker beside every scripted attack on held-out seeds."""
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    mode = scenario(args)
    opts = env_options(args)
    rows = {}
    for name in ["learned", *list_attacks()]:
        matchup = Matchup(mode, "rhpc", name,
                          attacker_model=str(model_path) if name == "learned" else None)
        rows[name] = summarise(evaluate(matchup, seeds, opts))
    scripted = {k: v for k, v in rows.items() if k != "learned"}
    strongest = max(scripted, key=lambda k: scripted[k]["damage_mean"])
    learned, best = rows["learned"], scripted[strongest]
    stealthy = bool(learned["damage_mean"] > best["damage_mean"]
                    and learned["alarm_rate_mean"] <= best["alarm_rate_mean"])
    return {"env": args.env, "seeds": seeds, "strongest_scripted": strongest,
            "stealthy": stealthy, "attackers": rows}


def report_markdown(rep: dict, args: Args, seconds: float) -> str:
    lines = [
        f"# Learned FDI attacker on {rep['env']}",
        "",
        f"PPO, {args.total_timesteps} env steps ({args.num_envs} envs), trained in "
        f"{seconds:.0f} s. Evaluation: {len(rep['seeds'])} held-out seeds "
        f"({rep['seeds'][0]}..{rep['seeds'][-1]}), one 6 s episode each, RHPC defender.",
        "",
        "| attacker | damage (mean per step) | damage, median seed | alarm rate | "
        "time to detect (s) | attacker return |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rep["attackers"].items():
        mark = " (strongest scripted)" if name == rep["strongest_scripted"] else ""
        lines.append(
            f"| {name}{mark} | {r['damage_mean']:.4f} +- {r['damage_std']:.4f} | "
            f"{r['damage_median']:.4f} | {r['alarm_rate_mean']:.4f} | "
            f"{r['time_to_detect_s_mean']:.3f} | "
            f"{r['attacker_return_mean']:.2f} |")
    verdict = "is" if rep["stealthy"] else "is NOT"
    lines += ["", f"The learned attacker {verdict} stealthy by the criterion (more damage than "
              f"the strongest scripted attack, {rep['strongest_scripted']}, at an alarm rate no "
              "higher than that attack's). Damage: mean |x - x_twin| over DGs and P, Q "
              "against the attack-free twin; "
              "alarm rate: alarms per compromised link-step while injections act; time to "
              "detect: from t = 2 s to the first alarm on a compromised link (nan: never).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, "adversary", argv, description=__doc__)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model, train_s = train(args, out)
    model_path = out / "model.zip"
    atomic_save_model(model, model_path)
    if model.get_vec_normalize_env() is not None:
        atomic_save_normalization(model.get_vec_normalize_env(), model_path)
    save_options(model_path, env_options(args))
    rep = report(args, model_path)
    rep.update(train_seconds=train_s, total_seconds=time.perf_counter() - start,
               total_timesteps=int(model.num_timesteps), args=dataclasses.asdict(args))
    atomic_write_json(out / "report.json", rep)
    text = report_markdown(rep, args, train_s)
    atomic_write_bytes(out / "report.md", text.encode())
    print(text)
    print(f"wrote {model_path}, {out / 'report.json'}, {out / 'report.md'} "
          f"({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
