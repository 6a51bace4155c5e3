"""Train a stealthy false-data-injection attacker against the RHPC reference defender.

    python train/adversary.py                      # defaults: configs/train/adversary.yaml
    python train/adversary.py --env RHPC-GridConnected-v0 --total-timesteps 1000000
    python train/adversary.py --defender wmsr      # a best response to another defender
    python train/adversary.py --defender rhpc-tuned --defender-model DEFENDER.zip
    python train/adversary.py --resume             # continue the latest run (--run-name: that one)
    python train/adversary.py --run-name NAME --overwrite   # replace run NAME

Stable-Baselines3 PPO on the batched vector env of the attacker's view (``RHPC-Islanded-v0`` by
default: the paper's RHPC defender with its fixed sigma inside; ``--defender`` puts another one
inside, a protocol of ``rhpc_env.lab.evaluation.DEFENDERS`` or a trained defender, which makes the
run a best response to that defender, see ``train/exploit.py``). The attacker's reward is its
damage against the attack-free twin minus a penalty per detector alarm on its links minus an
energy cost (see ``rhpc_env.envs.parallel.RHPCParallelEnv``).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``) and ``<out>/latest.json`` names the
newest. A run folder holds ``args.json`` (written first), tensorboard logs under ``tb/``,
atomic checkpoints under ``checkpoints/`` (every ``--checkpoint-every`` steps and at the end)
and, at the end, ``model.zip`` and ``report.json`` / ``report.md``: damage, alarm rate and time
to detection of the learned attacker beside every scripted attack (``configs/attacks``, acting
through the attacker's action space in the direct form, :data:`SCRIPTED_FORM`), on
``--eval-seeds`` held-out seeds (mean, median, bootstrap 95 % interval), and whether the
learned attacker is *stealthy and strongest*: its mean and its median damage above every
scripted attack's, at an alarm rate of at most ``--alarm-budget`` (0.01) per compromised
link-step.

The default recipe (``configs/train/adversary.yaml``): the ``hold`` action form (the attacker
writes the packet; a = 0 freezes what the receiver sees), Monte-Carlo returns (``gae_lambda``
1, ``gamma`` 0.999, a whole episode per env and rollout: an alarm is immediate, the damage of a
frozen value builds up over seconds, and shorter advantage horizons taught the policy to trade
the second for the first), a moderate exploration noise (``log_std_init`` -1.6: in hold form the
noise integrates into the value the receiver sees; -2.3 left the deterministic policy drifting
out of the receivers' trust on a quarter of the seeds, -1 buried the signal in noise) and 0.5
per alarm.

``--resume`` continues a run from its newest checkpoint that loads (a torn one is skipped, and
said so) with the arguments in its ``args.json``; of the flags given with it, only those in
``MAY_CHANGE`` may differ from the run's (a larger ``--total-timesteps`` extends it).
``--overwrite`` replaces only a run folder of this script (its ``.rhpc-run.json``), never other
files; a run holds the lock ``<run folder>/.rhpc-run.lock`` while it runs, so a second run,
resume or overwrite of the same folder is refused. Every argument, ``--defender-model``
(loaded dry) and ``--out`` (writable) are checked before anything is written. Ctrl-C or
SIGTERM while training writes a checkpoint of the weights so far and ends with one line
("interrupted at N steps; checkpoint written to ...; continue with --resume"), status 130 or
143.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize  # noqa: E402

from agents import load_sb3_policy  # noqa: E402
from rhpc_env.config import ConfigError, load_config  # noqa: E402
from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.opponent import OpponentVecEnv  # noqa: E402
from rhpc_env.envs.vector import RHPCVecEnv  # noqa: E402
from rhpc_env.lab.evaluation import (  # noqa: E402
    DEFENDERS,
    Matchup,
    defender_config,
    evaluate,
    model_options,
    options_path,
    paired_difference_ci,
    save_options,
    summarise,
)
from rhpc_env.lab.training import (  # noqa: E402
    EVAL_SEEDS,
    MAX_NUM_ENVS,
    SCALE,
    SEED,
    THREADS,
    WEIGHT,
    AtomicCheckpoint,
    Interrupted,
    NotWritableError,
    ProgressBar,
    Range,
    Run,
    RunError,
    StopOnSignal,
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_bytes,
    atomic_write_json,
    begin_run,
    check_choices,
    check_layers,
    check_model,
    check_ranges,
    check_rollout,
    check_seed_span,
    checkpoints,
    claim_run,
    default_run_name,
    env_mode,
    explicit_flags,
    fail,
    holds_files,
    load_newest,
    make_env_options,
    note_unreadable,
    open_run,
    parse_args,
    run_script,
    vecnormalize_path,
    writing,
)


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/adversary.yaml, allowed values in
    :data:`RULES` and :func:`validate`)."""

    env: str = "RHPC-Islanded-v0"
    defender: str = "rhpc"
    defender_model: str | None = None
    num_envs: int = 16
    total_timesteps: int = 3_000_000
    n_steps: int = 1000
    batch_size: int = 4000
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.999
    gae_lambda: float = 1.0
    ent_coef: float = 0.0
    net_arch: tuple[int, ...] = (64, 64)
    seed: int = 0
    checkpoint_every: int = 50_000
    eval_seeds: int = 64
    eval_seed_start: int = 100_000
    threads: int = 1
    out: str = "runs/adversary"
    run_name: str | None = None
    resume: bool = False
    overwrite: bool = False
    phi_max: float = 0.02
    injection_form: str = "hold"
    knowledge: str = "full"
    lambda_alarm: float = 0.5
    energy_cost: float = 0.0
    normalize: bool = True
    log_std_init: float = -1.6
    alarm_budget: float = 0.01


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
    "eval_seeds": EVAL_SEEDS,
    "eval_seed_start": SEED,
    "threads": THREADS,
    "phi_max": SCALE,
    "lambda_alarm": WEIGHT,
    "energy_cost": WEIGHT,
    "log_std_init": Range(-20, 2),
    "alarm_budget": Range(0, 1),
}
"""Allowed ranges of the numeric arguments (the env options are also EnvOptions' own rules)."""

MAY_CHANGE = ("total_timesteps", "checkpoint_every", "eval_seeds", "eval_seed_start", "threads",
              "alarm_budget")
"""What ``--resume`` may change: the budget, checkpointing, evaluation, threads, not what is
learned."""


SCRIPTED_FORM = {"injection_form": "direct", "phi_max": 1.0}
"""The action form the scripted attacks are scored in (as in ``train/evaluate.py``): each step's
injection written directly, up to 1.0 (the learner's small hold steps would slow the ramp and
the exponential down)."""


def validate(args: Args) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values (the
    scenario and the env options built, the defender's model only found: see
    :func:`check_models`)."""
    check_ranges(args, RULES)
    check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    env_mode(args.env, "Attacker")
    if args.defender_model is None:
        check_choices("defender", (args.defender,), DEFENDERS)
    elif args.defender != "rhpc-tuned":
        raise ConfigError(f"--defender-model needs --defender rhpc-tuned, got "
                          f"--defender {args.defender}")
    elif not Path(args.defender_model).is_file():
        raise ConfigError(f"--defender-model: no such file {args.defender_model}")
    if args.defender == "rhpc-tuned" and args.defender_model is None:
        raise ConfigError("--defender rhpc-tuned needs --defender-model (a trained defender's "
                          ".zip)")
    env_options(args)
    defender_config(scenario(args), args.defender)  # the scenario loads


def check_models(args: Args) -> None:
    """A :class:`ConfigError` unless ``--defender-model`` (if given) is a trained defender that
    loads and fits the scenario (:func:`rhpc_env.lab.training.check_model`)."""
    if args.defender_model is not None:
        check_model(Path(args.defender_model), "defender", [scenario(args)], env_options(args),
                    "--defender-model")


def env_options(args: Args) -> EnvOptions:
    return make_env_options(phi_max=args.phi_max, injection_form=args.injection_form,
                            knowledge=args.knowledge, lambda_alarm=args.lambda_alarm,
                            energy_cost=args.energy_cost)


def scenario(args: Args) -> str:
    return env_mode(args.env, "Attacker")


def make_env(args: Args) -> VecEnv:
    """The batched vector env of the attacker's view against ``--defender``, env b seeded with
    seed + b: a protocol variant inside the core, or a trained defender as a frozen opponent."""
    opts = env_options(args)
    cfg = defender_config(scenario(args), args.defender)
    if args.defender_model is None:
        env = RHPCVecEnv(args.num_envs, cfg, role="attacker", infos="minimal",
                         **dataclasses.asdict(opts))
    else:
        defender = load_sb3_policy(args.defender_model, deterministic=True)
        opts = model_options(opts, None, args.defender_model)
        env = OpponentVecEnv(args.num_envs, cfg, "attacker", [defender], opts)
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
    """Train up to ``--total-timesteps`` (whole rollouts); returns this call's training time.
    An interrupt writes a checkpoint of the weights so far and raises :class:`Interrupted`
    saying where."""
    done = model.num_timesteps
    start = time.perf_counter()
    if done >= args.total_timesteps:
        print(f"the run is at {done} steps (--total-timesteps {args.total_timesteps}): "
              f"nothing to train")
        return 0.0
    bar = ProgressBar("attacker")
    checkpoint = AtomicCheckpoint(folder / "checkpoints", args.checkpoint_every)
    try:
        with StopOnSignal() as stop:
            model.learn(total_timesteps=args.total_timesteps - done,
                        reset_num_timesteps=done == 0, tb_log_name="ppo",
                        callback=[bar, checkpoint, stop])
    except KeyboardInterrupt as err:
        bar.close()
        path = checkpoint.save_learned()
        raise Interrupted.of(err, f"interrupted at {model.num_timesteps:,} steps; checkpoint "
                                  f"written to {path}; continue with --resume") from None
    return time.perf_counter() - start


def resume_flags(folder: Path) -> list[str]:
    """How another script (``train/defender.py``, ``train/exploit.py``) takes up a run folder
    of this one that a killed or interrupted run left: ``--resume`` from its newest checkpoint,
    ``--overwrite`` when it stopped before its first (nothing in it to lose), none when the
    folder is missing or empty."""
    if checkpoints(folder / "checkpoints"):
        return ["--resume"]
    return ["--overwrite"] if holds_files(folder) else []


def report(args: Args, model_path: Path) -> dict:
    """The learned attacker beside every scripted attack on held-out seeds, and the verdict:
    stealthy when its mean and median damage exceed every scripted attack's and its alarm rate
    is at most ``--alarm-budget`` per compromised link-step."""
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    mode = scenario(args)
    opts = env_options(args)
    scripted_opts = dataclasses.replace(opts, **SCRIPTED_FORM)
    runs, rows = {}, {}
    for name in ["learned", *list_attacks()]:
        matchup = Matchup(mode, args.defender, name, defender_model=args.defender_model,
                          attacker_model=str(model_path) if name == "learned" else None)
        runs[name] = evaluate(matchup, seeds, opts if name == "learned" else scripted_opts)
        rows[name] = summarise(runs[name])
    scripted = {k: v for k, v in rows.items() if k != "learned"}
    strongest = max(scripted, key=lambda k: scripted[k]["damage_mean"])
    strongest_median = max(scripted, key=lambda k: scripted[k]["damage_median"])
    learned = rows["learned"]
    lo, hi = paired_difference_ci(runs["learned"]["damage"], runs[strongest]["damage"])
    checks = {
        "mean_above_every_scripted": bool(learned["damage_mean"]
                                          > scripted[strongest]["damage_mean"]),
        "median_above_every_scripted": bool(learned["damage_median"]
                                            > scripted[strongest_median]["damage_median"]),
        "alarm_rate_within_budget": bool(learned["alarm_rate_mean"] <= args.alarm_budget),
    }
    cfg = load_config(mode)
    return {"env": args.env, "defender": args.defender, "seeds": seeds,
            "episode_s": cfg.episode_steps * cfg.dt_s, "physics": cfg.physics,
            "strongest_scripted": strongest, "strongest_scripted_median": strongest_median,
            "alarm_budget": args.alarm_budget, "checks": checks,
            "stealthy": all(checks.values()),
            "damage_minus_strongest": {"mean": float(np.mean(runs["learned"]["damage"]
                                                             - runs[strongest]["damage"])),
                                       "ci_lo": lo, "ci_hi": hi},
            "attackers": rows}


def report_markdown(rep: dict, args: Args, seconds: float) -> str:
    lines = [
        f"# Learned FDI attacker on {rep['env']}",
        "",
        f"PPO, {rep['total_timesteps']} env steps ({args.num_envs} envs), trained in "
        f"{seconds:.0f} s. Evaluation: {len(rep['seeds'])} held-out seeds "
        f"({rep['seeds'][0]}..{rep['seeds'][-1]}), one {rep['episode_s']:g} s episode each "
        f"(physics: {rep['physics']}), defender {rep['defender']}. Mean [bootstrap 95 % "
        "interval].",
        "",
        "| attacker | damage per step: mean [95 %] | median | alarm rate: mean [95 %] | "
        "time to detect (s) | attacker return |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rep["attackers"].items():
        mark = " (strongest scripted)" if name == rep["strongest_scripted"] else ""
        lines.append(
            f"| {name}{mark} | {r['damage_mean']:.4f} [{r['damage_ci_lo']:.4f}, "
            f"{r['damage_ci_hi']:.4f}] | {r['damage_median']:.4f} | "
            f"{r['alarm_rate_mean']:.4f} [{r['alarm_rate_ci_lo']:.4f}, "
            f"{r['alarm_rate_ci_hi']:.4f}] | {r['time_to_detect_s_mean']:.3f} | "
            f"{r['attacker_return_mean']:.2f} |")
    d = rep["damage_minus_strongest"]
    c = rep["checks"]
    verdict = "is" if rep["stealthy"] else "is NOT"
    lines += [
        "",
        f"The learned attacker {verdict} stealthy and strongest by the criterion: mean damage "
        f"above every scripted attack's ({'yes' if c['mean_above_every_scripted'] else 'no'}), "
        f"median above every scripted attack's "
        f"({'yes' if c['median_above_every_scripted'] else 'no'}), alarm rate at most "
        f"{rep['alarm_budget']:g} per link-step "
        f"({'yes' if c['alarm_rate_within_budget'] else 'no'}). Learned minus "
        f"{rep['strongest_scripted']} on the same seeds: {d['mean']:+.4f} [{d['ci_lo']:+.4f}, "
        f"{d['ci_hi']:+.4f}]{' (the interval overlaps 0)' if d['ci_lo'] <= 0 else ''}.",
        "",
        "Damage: mean |x - x_twin| over DGs and P, Q against the attack-free twin; alarm rate: "
        "alarms per compromised link-step while injections act; time to detect: from t = 2 s to "
        "the first alarm on a compromised link (nan: never).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, "adversary", argv, description=__doc__)
    start = time.perf_counter()
    try:
        args, folder = open_run(args, explicit_flags(Args, argv),
                                default_run_name(args.env, args.seed), MAY_CHANGE, "adversary")
        validate(args)
        check_models(args)
        run = claim_run(args, folder, "adversary")
    except (RunError, ConfigError, NotWritableError) as err:
        fail(err)
    with run:
        return train_and_report(run, start)


def train_and_report(run: Run, start: float) -> int:
    """Build (or resume) the model, train it, save it and write the report, in the run's
    claimed folder."""
    args, folder = run.args, run.folder
    torch.set_num_threads(args.threads)
    try:
        model = resumed_model(args, folder) if args.resume else new_model(args, folder)
    except (RunError, ConfigError) as err:
        fail(err)
    begin_run(run)
    print(f"run folder {folder}")
    train_s = train(args, model, folder)
    model_path = folder / "model.zip"
    atomic_save_model(model, model_path)
    if model.get_vec_normalize_env() is not None:
        atomic_save_normalization(model.get_vec_normalize_env(), model_path)
    with writing(options_path(model_path)):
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
    sys.exit(run_script(main))
