"""Train a stealthy false-data-injection attacker against the RHPC reference defender.

    python train/adversary.py                      # defaults: configs/train/adversary.yaml
    python train/adversary.py --env RHPC-GridConnected-v0 --total-timesteps 1000000
    python train/adversary.py --resume             # continue the latest run (--run-name: that one)
    python train/adversary.py --run-name NAME --overwrite   # replace run NAME

Stable-Baselines3 PPO on the batched vector env of the attacker's view (``RHPC-Islanded-v0`` by
default: the paper's RHPC defender with its fixed sigma inside). The attacker's reward is its
damage against the attack-free twin minus a penalty per detector alarm on its links minus an
energy cost (see ``rhpc_env.envs.parallel.RHPCParallelEnv``).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``) and ``<out>/latest.json`` names the
newest. A run folder holds ``args.json`` (written first), tensorboard logs under ``tb/``,
atomic checkpoints under ``checkpoints/`` (every ``--checkpoint-every`` steps and at the end)
and, at the end, ``model.zip`` and ``report.json`` / ``report.md``: damage, alarm rate and time
to detection of the learned attacker beside every scripted attack (``configs/attacks``, acting
through the same action space), on held-out seeds, and whether the learned attacker is
*stealthy*: more damage than the strongest scripted attack at an alarm rate no higher than
that attack's.

``--resume`` continues a run from its newest checkpoint that loads (a torn one is skipped, and
said so) with the arguments in its ``args.json``; of the flags given with it, only those in
``MAY_CHANGE`` may differ from the run's (a larger ``--total-timesteps`` extends it).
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

from rhpc_env.config import ConfigError, load_config  # noqa: E402
from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.vector import RHPCVecEnv  # noqa: E402
from rhpc_env.evaluation import Matchup, evaluate, save_options, summarise  # noqa: E402
from rhpc_env.training import (  # noqa: E402
    MAX_NUM_ENVS,
    SEED,
    AtomicCheckpoint,
    ProgressBar,
    Range,
    RunError,
    announce_compile,
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_bytes,
    atomic_write_json,
    begin_run,
    check_layers,
    check_ranges,
    check_rollout,
    checkpoints,
    default_run_name,
    env_mode,
    explicit_flags,
    fail,
    load_newest,
    make_env_options,
    note_unreadable,
    open_run,
    parse_args,
    vecnormalize_path,
)


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/adversary.yaml, allowed values in
    :data:`RULES` and :func:`validate`)."""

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
    run_name: str | None = None
    resume: bool = False
    overwrite: bool = False
    phi_max: float = 0.02
    rate_form: bool = True
    knowledge: str = "full"
    lambda_alarm: float = 0.02
    energy_cost: float = 0.0
    normalize: bool = True
    log_std_init: float = -1.0


RULES = {
    "num_envs": Range(1, MAX_NUM_ENVS),
    "total_timesteps": Range(1),
    "n_steps": Range(1),
    "n_epochs": Range(1),
    "learning_rate": Range(0, 1, lo_open=True),
    "gamma": Range(0, 1, lo_open=True),
    "gae_lambda": Range(0, 1),
    "ent_coef": Range(0, 1),
    "seed": SEED,
    "checkpoint_every": Range(1),
    "eval_seeds": Range(1),
    "eval_seed_start": SEED,
    "threads": Range(1),
    "log_std_init": Range(-20, 2),
}
"""Allowed ranges of the numeric arguments (the env options are EnvOptions' own rules)."""

MAY_CHANGE = ("total_timesteps", "checkpoint_every", "eval_seeds", "eval_seed_start", "threads")
"""What ``--resume`` may change: the budget, checkpointing, evaluation, threads, not what is
learned."""


def validate(args: Args) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values."""
    check_ranges(args, RULES)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    env_mode(args.env, "Attacker")
    env_options(args)


def env_options(args: Args) -> EnvOptions:
    return make_env_options(phi_max=args.phi_max, rate_form=args.rate_form,
                            knowledge=args.knowledge, lambda_alarm=args.lambda_alarm,
                            energy_cost=args.energy_cost)


def scenario(args: Args) -> str:
    return env_mode(args.env, "Attacker")


def make_env(args: Args) -> VecEnv:
    """The batched vector env of the attacker's view, env b seeded with seed + b."""
    opts = dataclasses.asdict(env_options(args))
    env = RHPCVecEnv(args.num_envs, scenario(args), role="attacker", infos="minimal", **opts)
    env.seed(args.seed)
    return VecMonitor(env)


def new_model(args: Args, folder: Path) -> PPO:
    """A fresh PPO on the env, behind ``VecNormalize`` (observations and rewards) if asked."""
    env = make_env(args)
    if args.normalize:
        env = VecNormalize(env, norm_obs=True, norm_reward=True, gamma=args.gamma)
    return PPO(
        "MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
        n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
        gae_lambda=args.gae_lambda, ent_coef=args.ent_coef, seed=args.seed, device="cpu",
        policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init},
        tensorboard_log=str(folder / "tb"),
        verbose=0,
    )


def resumed_model(args: Args, folder: Path) -> PPO:
    """The run's newest checkpoint that loads, with its ``VecNormalize`` statistics."""
    env = make_env(args)
    note_unreadable(folder / "checkpoints" / "latest.json")

    def load(path: Path) -> PPO:
        venv = VecNormalize.load(str(vecnormalize_path(path)), env) if args.normalize else env
        return PPO.load(path, env=venv, device="cpu", tensorboard_log=str(folder / "tb"))

    model, _ = load_newest(checkpoints(folder / "checkpoints"), load,
                           f"checkpoint in {folder / 'checkpoints'}")
    return model


def train(args: Args, model: PPO, folder: Path) -> float:
    """Train up to ``--total-timesteps`` (whole rollouts); returns this call's training time."""
    done = model.num_timesteps
    start = time.perf_counter()
    if done >= args.total_timesteps:
        print(f"the run is at {done} steps (--total-timesteps {args.total_timesteps}): "
              f"nothing to train")
        return 0.0
    model.learn(total_timesteps=args.total_timesteps - done, reset_num_timesteps=done == 0,
                tb_log_name="ppo",
                callback=[ProgressBar("attacker"),
                          AtomicCheckpoint(folder / "checkpoints", args.checkpoint_every)])
    return time.perf_counter() - start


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
    cfg = load_config(mode)
    return {"env": args.env, "seeds": seeds, "episode_s": cfg.episode_steps * cfg.dt_s,
            "physics": cfg.physics, "strongest_scripted": strongest, "stealthy": stealthy,
            "attackers": rows}


def report_markdown(rep: dict, args: Args, seconds: float) -> str:
    lines = [
        f"# Learned FDI attacker on {rep['env']}",
        "",
        f"PPO, {rep['total_timesteps']} env steps ({args.num_envs} envs), trained in "
        f"{seconds:.0f} s. Evaluation: {len(rep['seeds'])} held-out seeds "
        f"({rep['seeds'][0]}..{rep['seeds'][-1]}), one {rep['episode_s']:g} s episode each "
        f"(physics: {rep['physics']}), RHPC defender.",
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
    start = time.perf_counter()
    try:
        args, folder = open_run(args, explicit_flags(Args, argv),
                                default_run_name(args.env, args.seed), MAY_CHANGE)
        validate(args)
        torch.set_num_threads(args.threads)
        announce_compile()
        model = resumed_model(args, folder) if args.resume else new_model(args, folder)
    except (RunError, ConfigError) as err:
        fail(err)
    begin_run(args, folder)
    print(f"run folder {folder}")
    train_s = train(args, model, folder)
    model_path = folder / "model.zip"
    atomic_save_model(model, model_path)
    if model.get_vec_normalize_env() is not None:
        atomic_save_normalization(model.get_vec_normalize_env(), model_path)
    save_options(model_path, env_options(args), role="attacker")
    rep = report(args, model_path)
    rep.update(train_seconds=train_s, total_seconds=time.perf_counter() - start,
               total_timesteps=int(model.num_timesteps), args=dataclasses.asdict(args))
    atomic_write_json(folder / "report.json", rep)
    text = report_markdown(rep, args, train_s)
    atomic_write_bytes(folder / "report.md", text.encode())
    print(text)
    print(f"wrote {model_path}, {folder / 'report.json'}, {folder / 'report.md'} "
          f"({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
