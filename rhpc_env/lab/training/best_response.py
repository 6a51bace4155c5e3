"""The attacker's best response: PPO against one defender, the stealth report beside the
scripted attacks (``train/adversary.py``; the defender's rounds and the exploitability runs call
:func:`best_response` with typed arguments, never the script).

Stable-Baselines3 PPO on the batched vector env of the attacker's view against ``defender``: a
protocol of :data:`rhpc_env.lab.evaluation.DEFENDERS` inside the core, or a trained defender
as a frozen opponent (:func:`make_env`). A run goes into its run folder
(:mod:`rhpc_env.lab.training.runs`: :func:`claim` before any work), resumes from its newest
checkpoint that loads (:func:`resumed_model`), writes ``model.zip`` with its sidecar files and
``report.json`` / ``report.md`` (:func:`report`: the learned attacker beside every scripted
attack on held-out seeds, and whether it is stealthy and strongest).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

from rhpc_env.config import ConfigError, load_config
from rhpc_env.config.fields import Bool, Int, Str, ranged, refuse
from rhpc_env.cyber.attacks import list_attacks
from rhpc_env.envs.core import EnvOptions
from rhpc_env.envs.opponent import OpponentVecEnv
from rhpc_env.envs.vector import RHPCVecEnv
from rhpc_env.lab.evaluation import (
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
from rhpc_env.lab.training.args import (
    DISCOUNT,
    EVAL_SEEDS,
    FRACTION,
    LOG_STD,
    MAX_NUM_ENVS,
    SCALE,
    SEED,
    THREADS,
    WEIGHT,
    check_fields,
    check_layers,
    check_rollout,
    check_seed_span,
    env_mode,
    make_env_options,
    yaml_defaults,
)
from rhpc_env.lab.training.checkpoints import (
    AtomicCheckpoint,
    ProgressBar,
    checkpoints,
    load_newest,
    note_unreadable,
)
from rhpc_env.lab.training.interrupts import Interrupted, StopOnSignal
from rhpc_env.lab.training.models import check_model
from rhpc_env.lab.training.runs import (
    Run,
    begin_run,
    claim_run,
    default_run_name,
    holds_files,
    open_run,
)
from rhpc_env.lab.training.writes import (
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_bytes,
    atomic_write_json,
    vecnormalize_path,
    writing,
)
from rhpc_env.policies.loader import load_sb3_policy


@dataclass(frozen=True)
@yaml_defaults("adversary")
class AdversaryArgs:
    """A best response's arguments: defaults in ``configs/train/adversary.yaml``, allowed values
    beside each field and in :func:`validate`."""

    env: str = ranged(rule=Str())
    defender: str = ranged(rule=Str())
    defender_model: str | None = ranged(rule=Str(optional=True))
    num_envs: int = ranged(rule=Int(1, MAX_NUM_ENVS))
    total_timesteps: int = ranged(rule=Int(1))
    n_steps: int = ranged(rule=Int(1))
    batch_size: int = ranged(rule=Int())
    n_epochs: int = ranged(rule=Int(1))
    learning_rate: float = ranged(rule=DISCOUNT)
    gamma: float = ranged(rule=DISCOUNT)
    gae_lambda: float = ranged(rule=FRACTION)
    ent_coef: float = ranged(rule=FRACTION)
    net_arch: tuple[int, ...] = ranged()
    seed: int = ranged(rule=SEED)
    checkpoint_every: int = ranged(rule=Int(1))
    eval_seeds: int = ranged(rule=EVAL_SEEDS)
    eval_seed_start: int = ranged(rule=SEED)
    threads: int = ranged(rule=THREADS)
    out: str = ranged(rule=Str())
    run_name: str | None = ranged(rule=Str(optional=True))
    resume: bool = ranged(rule=Bool())
    overwrite: bool = ranged(rule=Bool())
    phi_max: float = ranged(rule=SCALE)
    injection_form: str = ranged(rule=Str())
    knowledge: str = ranged(rule=Str())
    lambda_alarm: float = ranged(rule=WEIGHT)
    energy_cost: float = ranged(rule=WEIGHT)
    normalize: bool = ranged(rule=Bool())
    log_std_init: float = ranged(rule=LOG_STD)
    alarm_budget: float = ranged(rule=FRACTION)


MAY_CHANGE = ("total_timesteps", "checkpoint_every", "eval_seeds", "eval_seed_start", "threads",
              "alarm_budget")
"""What ``--resume`` may change: the budget, checkpointing, evaluation, threads, not what is
learned."""

SCRIPT = "adversary"
"""The script whose runs these are (their run folders' marker)."""


SCRIPTED_FORM = {"injection_form": "direct", "phi_max": 1.0}
"""The action form the scripted attacks are scored in (as in ``train/evaluate.py``): each step's
injection written directly, up to 1.0 (the learner's small hold steps would slow the ramp and
the exponential down)."""


def validate(args: AdversaryArgs) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values (the
    scenario and the env options built, the defender's model only found: see
    :func:`check_models`)."""
    check_fields(args)
    check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    env_mode(args.env, "Attacker")
    if args.defender_model is None:
        if args.defender not in DEFENDERS:
            raise refuse("--defender", f"one of {sorted(DEFENDERS)}", args.defender)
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


def check_models(args: AdversaryArgs) -> None:
    """A :class:`ConfigError` unless ``--defender-model`` (if given) is a trained defender that
    loads and fits the scenario (:func:`rhpc_env.lab.training.check_model`)."""
    if args.defender_model is not None:
        check_model(Path(args.defender_model), "defender", [scenario(args)], env_options(args),
                    "--defender-model")


def env_options(args: AdversaryArgs) -> EnvOptions:
    """The attacker's env options the run trains in."""
    return make_env_options(phi_max=args.phi_max, injection_form=args.injection_form,
                            knowledge=args.knowledge, lambda_alarm=args.lambda_alarm,
                            energy_cost=args.energy_cost)


def scenario(args: AdversaryArgs) -> str:
    """The scenario of ``--env``."""
    return env_mode(args.env, "Attacker")


def make_env(args: AdversaryArgs) -> VecEnv:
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


def new_model(args: AdversaryArgs, folder: Path) -> PPO:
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


def resumed_model(args: AdversaryArgs, folder: Path) -> PPO:
    """The run's newest checkpoint that loads, with its ``VecNormalize`` statistics."""
    env = make_env(args)
    note_unreadable(folder / "checkpoints" / "latest.json")

    def load(path: Path) -> PPO:
        venv = VecNormalize.load(str(vecnormalize_path(path)), env) if args.normalize else env
        return PPO.load(path, env=venv, device="cpu", tensorboard_log=str(folder / "tb"))

    model, _ = load_newest(checkpoints(folder / "checkpoints"), load,
                           f"checkpoint in {folder / 'checkpoints'}")
    return model


def train(args: AdversaryArgs, model: PPO, folder: Path) -> float:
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


def takeover(folder: Path) -> str | None:
    """How a best response takes up a run folder that a killed or interrupted run left (the
    field to set): ``"resume"`` from its newest checkpoint, ``"overwrite"`` when it stopped
    before its first (nothing in it to lose), None when the folder is missing or empty."""
    if checkpoints(folder / "checkpoints"):
        return "resume"
    return "overwrite" if holds_files(folder) else None


def report(args: AdversaryArgs, model_path: Path) -> dict:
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


def report_markdown(rep: dict, args: AdversaryArgs, seconds: float) -> str:
    """``report.md``: the attackers' table and the verdict."""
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


def claim(args: AdversaryArgs, given: Collection[str]) -> Run:
    """The run folder of ``args`` claimed for this process, every argument checked first
    (:func:`~rhpc_env.lab.training.runs.open_run`: on ``--resume`` the saved arguments with the
    ``given`` fields, :func:`validate`, :func:`check_models`, then
    :func:`~rhpc_env.lab.training.runs.claim_run`); nothing is written before."""
    args, folder = open_run(args, given, default_run_name(args.env, args.seed), MAY_CHANGE,
                            SCRIPT)
    validate(args)
    check_models(args)
    return claim_run(args, folder, SCRIPT)


def best_response(args: AdversaryArgs, given: Collection[str] = (),
                  start: float | None = None) -> Path:
    """Train one best response as ``args`` say (``given``: the fields set explicitly, which
    ``--resume`` compares with the run's saved ones) and write its model and report; returns
    the model's path. A refusal (a :class:`~rhpc_env.lab.training.runs.RunError`,
    :class:`ConfigError` or :class:`~rhpc_env.atomic.NotWritableError`) comes before any
    work; an interrupt writes a checkpoint and raises
    :class:`~rhpc_env.lab.training.interrupts.Interrupted`."""
    start = time.perf_counter() if start is None else start
    with claim(args, given) as run:
        return train_and_report(run, start)


def train_and_report(run: Run, start: float) -> Path:
    """Build (or resume) the model, train it, save it and write the report, in the run's
    claimed folder; returns the model's path."""
    args, folder = run.args, run.folder
    torch.set_num_threads(args.threads)
    model = resumed_model(args, folder) if args.resume else new_model(args, folder)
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
    return model_path
