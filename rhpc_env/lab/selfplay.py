"""Self-play: the attacker and the defender trained together with RLlib, roles in turn
(``train/selfplay.py``).

Owns the run's arguments (:class:`SelfPlayArgs`, defaults in ``configs/train/selfplay.yaml``),
the phase loop (:func:`train_and_report`), the final evaluation (:func:`evaluate_final`) and the
report. The RLlib plumbing is :mod:`rhpc_env.lab.rllib`, the phase checkpoints
:mod:`rhpc_env.lab.selfplay_phases`, the sampling benchmark
:mod:`rhpc_env.lab.selfplay_scaling`.

Training runs in ``phases`` phases of ``iters_per_phase`` iterations; phase 1 trains the
attacker, phase 2 the defender, and so on (RARL, Pinto et al. 2017): ``policies_to_train``
names the phase's role, the other role keeps acting with its (stochastic) policy and its weights
do not change (its observation statistics keep updating: the filter is per agent, not per
trained module).

The report gives, per phase, the mean episode reward of each role over the episodes that phase
completed, then the final policies (deterministic: the Gaussian's mean) on held-out seeds,
scored by :func:`rhpc_env.lab.evaluation.evaluate` (the damage and detection metrics of every
other evaluation): the attacker against the paper's fixed sigma (the RHPC reference) and against
the trained defender, and the trained defender beside the paper's sigma without attack.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rhpc_env.atomic import atomic_write_bytes, atomic_write_json
from rhpc_env.config import load_config
from rhpc_env.config.fields import Bool, Float, Int, Str, ranged, refuse
from rhpc_env.cyber.attacks import first_attack_step
from rhpc_env.envs.registration import PETTINGZOO_IDS
from rhpc_env.lab import rllib
from rhpc_env.lab.evaluation import Matchup, evaluate
from rhpc_env.lab.rllib import ROLES
from rhpc_env.lab.selfplay_phases import (
    iteration_stats,
    phase_folders,
    phase_summary,
    remove_stale_phase_folders,
    resume_phase,
    save_phase,
)
from rhpc_env.lab.training import (
    Run,
    RunError,
    begin_run,
    claim_run,
    default_run_name,
    open_run,
)
from rhpc_env.lab.training.args import (
    DISCOUNT,
    FRACTION,
    MAX_NUM_ENVS,
    SCALE,
    SEED,
    THREADS,
    WEIGHT,
    check_fields,
    check_layers,
    check_seed_span,
    make_env_options,
    yaml_defaults,
)

SCRIPT = "selfplay"
"""The script whose runs these are (their run folders' marker, the YAML of the defaults)."""


@dataclass(frozen=True)
@yaml_defaults(SCRIPT)
class SelfPlayArgs:
    """The run's arguments: defaults in ``configs/train/selfplay.yaml``, allowed values beside
    each field and in :func:`validate`."""

    env: str = ranged(rule=Str())
    phases: int = ranged(rule=Int(1))
    iters_per_phase: int = ranged(rule=Int(1))
    num_env_runners: int = ranged(rule=Int(0, 1024))
    num_envs_per_env_runner: int = ranged(rule=Int(1, MAX_NUM_ENVS))
    train_batch_size: int = ranged(rule=Int(2))
    minibatch_size: int = ranged(rule=Int(1))
    num_epochs: int = ranged(rule=Int(1))
    learning_rate: float = ranged(rule=DISCOUNT)
    gamma: float = ranged(rule=DISCOUNT)
    gae_lambda: float = ranged(rule=FRACTION)
    entropy_coeff: float = ranged(rule=Float(0))
    vf_clip_param: float = ranged(rule=Float(0, low_open=True))
    net_arch: tuple[int, ...] = ranged()
    seed: int = ranged(rule=SEED)
    episode_steps: int = ranged(rule=Int(1, 1_000_000))
    predictor: str | None = ranged(rule=Str(optional=True))
    phi_max: float = ranged(rule=SCALE)
    injection_form: str = ranged(rule=Str())
    knowledge: str = ranged(rule=Str())
    lambda_alarm: float = ranged(rule=WEIGHT)
    energy_cost: float = ranged(rule=WEIGHT)
    sigma_per_node: bool = ranged(rule=Bool())
    sigma_max: float = ranged(rule=SCALE)
    eval_seeds: int = ranged(rule=Int(0, also=(Int(high=MAX_NUM_ENVS),)))
    eval_seed_start: int = ranged(rule=SEED)
    address: str | None = ranged(rule=Str(optional=True))
    num_cpus: int | None = ranged(rule=Int(1, optional=True))
    threads: int = ranged(rule=THREADS)
    out: str = ranged(rule=Str())
    run_name: str | None = ranged(rule=Str(optional=True))
    resume: bool = ranged(rule=Bool())
    overwrite: bool = ranged(rule=Bool())
    measure_scaling: bool = ranged(rule=Bool())
    scaling_runners: tuple[int, ...] = ranged()
    scaling_steps: int = ranged(rule=Int(1))
    scaling_out: str = ranged(rule=Str())


MAY_CHANGE = ("phases", "eval_seeds", "eval_seed_start", "threads", "num_env_runners",
              "address", "num_cpus")
"""What ``--resume`` may change: the number of phases, evaluation, where it runs."""


# --------------------------------------------------------------------------------------------
# Arguments


def validate(args: SelfPlayArgs) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values (the field
    rules, then the rules across fields; the scenario loaded and the env options built)."""
    check_fields(args)
    if args.eval_seeds:
        check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    if args.minibatch_size > args.train_batch_size:
        raise refuse("--minibatch-size", f"an integer in [1, --train-batch-size = "
                     f"{args.train_batch_size}]", args.minibatch_size)
    if not args.scaling_runners or any(not isinstance(n, int) or n < 1
                                       for n in args.scaling_runners):
        raise refuse("--scaling-runners", "a non-empty list of integers >= 1",
                     list(args.scaling_runners))
    mode = scenario(args)
    env_options(args)
    cfg = load_config(mode)
    first = first_attack_step(cfg.fdi.start_s, cfg.dt_s)
    if args.episode_steps <= first:
        raise refuse("--episode-steps", f"> {first} (the attacker acts from fdi.start_s, step "
                     f"{first} of {mode})", args.episode_steps)


def scenario(args: SelfPlayArgs) -> str:
    """The scenario of ``--env`` (a PettingZoo id)."""
    if args.env not in PETTINGZOO_IDS:
        raise refuse("--env", f"a PettingZoo id, one of {list(PETTINGZOO_IDS)}", args.env)
    return PETTINGZOO_IDS[args.env]


def env_options(args: SelfPlayArgs) -> dict[str, Any]:
    """The env's keyword options (checked by EnvOptions, its errors naming the flag)."""
    options = {"predictor": args.predictor, "episode_steps": args.episode_steps,
               "phi_max": args.phi_max, "injection_form": args.injection_form,
               "knowledge": args.knowledge, "lambda_alarm": args.lambda_alarm,
               "energy_cost": args.energy_cost, "sigma_per_node": args.sigma_per_node,
               "sigma_max": args.sigma_max}
    make_env_options(**options)
    return options


def ppo_config(args: SelfPlayArgs, num_env_runners: int) -> Any:
    """The run's PPOConfig (:func:`rhpc_env.lab.rllib.algo_config`) on ``num_env_runners``."""
    env_config = {"scenario": scenario(args), "options": env_options(args), "info": "minimal"}
    return rllib.algo_config(args, env_config, num_env_runners)


def start_ray(args: SelfPlayArgs, runners: int) -> None:
    """Ray for the run (:func:`rhpc_env.lab.rllib.init_ray`): ``--address`` or a local cluster."""
    rllib.init_ray(args.address, args.num_cpus, runners)


# --------------------------------------------------------------------------------------------
# The run


def selfplay(args: SelfPlayArgs, given: frozenset[str], start: float) -> None:
    """Open the run folder (new, or ``--resume``: the run's arguments with the flags in
    ``given`` that :data:`MAY_CHANGE`), claim it, then train, evaluate and report; a
    :class:`RunError`, :class:`ConfigError` or ``NotWritableError`` before any work."""
    args, folder = open_run(args, given, default_run_name(args.env, args.seed), MAY_CHANGE,
                            SCRIPT)
    validate(args)
    if args.resume and not phase_folders(folder):
        raise RunError(f"cannot resume: no phase checkpoint in {folder / 'phases'} (the run "
                       f"stopped before its first phase ended); nothing was deleted; start a "
                       f"new run (without --resume) or replace this one with --run-name "
                       f"{folder.name} --overwrite")
    rllib.require_ray()
    with claim_run(args, folder, SCRIPT) as run:
        train_and_report(run, start)


def train_and_report(run: Run, start: float) -> None:
    """Train the phases (after the last one a resumed run saved), evaluate the final policies
    and write the report, in the run's claimed folder."""
    import ray
    import torch

    args, folder = run.args, run.folder
    torch.set_num_threads(args.threads)
    start_ray(args, args.num_env_runners)
    algo = ppo_config(args, args.num_env_runners).build_algo()
    try:
        if args.resume:
            done, history, initial = resume_phase(algo, folder)
        else:
            done, history, initial = 0, [], rllib.digests(algo)
        begin_run(run)
        remove_stale_phase_folders(folder)
        print(f"run folder {folder}; env runner processes {rllib.runner_pids(algo)} (driver "
              f"{os.getpid()})", flush=True)
        for p in range(done, args.phases):
            history.append(train_phase(algo, args, p))
            path = save_phase(algo, folder, p + 1, history, initial)
            print(f"saved {path}", flush=True)
        train_s = time.perf_counter() - start
        evaluation = evaluate_final(algo, args)
        pids = rllib.runner_pids(algo)
    finally:
        algo.stop()
        ray.shutdown()
    rep = {"env": args.env, "phases": len(history), "resumed": args.resume,
           "env_steps": sum(ph["env_steps"] for ph in history),
           "train_seconds": train_s, "history": history, "initial_weights": initial,
           "evaluation": evaluation, "env_runner_pids": pids, "driver_pid": os.getpid(),
           "final_checkpoint": f"phases/phase_{len(history):03d}",
           "args": dataclasses.asdict(args)}
    atomic_write_json(folder / "report.json", rep)
    text = report_markdown(rep)
    atomic_write_bytes(folder / "report.md", text.encode())
    print(text)
    print(f"wrote {folder / 'report.md'} ({time.perf_counter() - start:.0f} s)")


def train_phase(algo: Any, args: SelfPlayArgs, p: int) -> dict:
    """Phase ``p + 1``: ``ROLES[p % 2]`` alone trained for ``iters_per_phase`` iterations; its
    summary (:func:`rhpc_env.lab.selfplay_phases.phase_summary`)."""
    role = ROLES[p % 2]
    rllib.train_only(algo, role)
    iters = []
    for i in range(args.iters_per_phase):
        it = iteration_stats(algo.train())
        iters.append(it)
        means = ", ".join(f"{r} {it['return_sum'][r] / it['episodes']:.2f}"
                          for r in ROLES) if it["episodes"] else "no episode ended"
        print(f"phase {p + 1}/{args.phases} ({role}) iteration {i + 1}/"
              f"{args.iters_per_phase}: {it['env_steps']} env steps, "
              f"{it['episodes']} episodes ({means}), {it['seconds']:.1f} s", flush=True)
    return phase_summary(p + 1, role, iters, algo)


# --------------------------------------------------------------------------------------------
# Evaluation of the final policies

MATCHUPS = (("trained", "paper sigma"), ("trained", "trained"), ("none", "paper sigma"),
            ("none", "trained"))
"""The final evaluation's (attacker, defender) pairs."""

REPORT_METRICS = {"attacker_reward": "attacker_return", "defender_reward": "defender_return",
                  "damage": "damage", "own_alarms": "own_alarms",
                  "false_alarms": "false_alarms", "collapsed": "collapsed",
                  "alarm_rate": "alarm_rate", "time_to_detect_s": "time_to_detect_s"}
"""A matchup's report key -> the per-seed metric of :func:`rhpc_env.lab.evaluation.evaluate`
whose mean over the seeds it is."""


def mean_or_none(values: np.ndarray) -> float | None:
    """The mean of the finite values, None without one."""
    v = np.asarray(values, dtype=float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else None


def evaluate_final(algo: Any, args: SelfPlayArgs) -> dict:
    """The trained policies (deterministic) in each of :data:`MATCHUPS` on the held-out seeds,
    one episode each, scored by :func:`rhpc_env.lab.evaluation.evaluate`: the means of
    :data:`REPORT_METRICS` (an attacker's reward None without attack)."""
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    if not seeds:
        return {"seeds": [], "matchups": []}
    filters = rllib.obs_filters(algo)
    trained = {role: rllib.deterministic_policy(algo, role, filters) for role in ROLES}
    options = make_env_options(**env_options(args))
    matchups = []
    for a_name, d_name in MATCHUPS:
        attacked = a_name == "trained"
        own_defender = d_name == "trained"
        matchup = Matchup(scenario(args), "rhpc-tuned" if own_defender else "rhpc",
                          "learned" if attacked else "none")
        result = evaluate(matchup, seeds, options,
                          attacker=trained["attacker"] if attacked else None,
                          defender=trained["defender"] if own_defender else None,
                          alarm_counts=True)
        row = {key: mean_or_none(result[metric]) for key, metric in REPORT_METRICS.items()}
        if not attacked:
            row["attacker_reward"] = None
        matchups.append({"attacker": a_name, "defender": d_name, **row})
    return {"seeds": seeds, "matchups": matchups}


# --------------------------------------------------------------------------------------------
# Report


def fmt(value: float | None, digits: int = 2) -> str:
    """A number for the report's tables ('-' for None)."""
    return "-" if value is None else f"{value:.{digits}f}"


def report_markdown(rep: dict) -> str:
    """The run's ``report.md``: the phases, then the final policies' matchups."""
    args = rep["args"]
    lines = [f"# Self-play (RLlib multi-agent PPO) on {rep['env']}", "",
             f"{rep['phases']} phases of {args['iters_per_phase']} iterations (attacker first), "
             f"{rep['env_steps']} env steps, {args['num_env_runners']} env runners, "
             f"{rep['train_seconds']:.0f} s of training in this process"
             f"{' (resumed)' if rep['resumed'] else ''}.", "",
             "Mean episode reward of each role over the episodes completed in the phase "
             "(the trained role learns, the other acts with its frozen policy):", "",
             "| phase | trained | iterations | env steps | episodes | attacker reward | "
             "defender reward |", "|---|---|---|---|---|---|---|"]
    for ph in rep["history"]:
        m = ph["mean_episode_reward"]
        lines.append(f"| {ph['phase']} | {ph['trained']} | {ph['iterations']} | "
                     f"{ph['env_steps']} | {ph['episodes']} | {fmt(m['attacker'])} | "
                     f"{fmt(m['defender'])} |")
    ev = rep["evaluation"]
    if ev["seeds"]:
        lines += ["", f"Final policies (deterministic) on {len(ev['seeds'])} held-out seeds "
                  f"({ev['seeds'][0]}..{ev['seeds'][-1]}), one episode each, means:", "",
                  "| attacker | defender | attacker reward | defender reward | damage per step | "
                  "alarms on attacked links | alarm rate | false alarms | collapsed |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for m in ev["matchups"]:
            lines.append(f"| {m['attacker']} | {m['defender']} | {fmt(m['attacker_reward'])} | "
                         f"{fmt(m['defender_reward'])} | {fmt(m['damage'], 4)} | "
                         f"{fmt(m['own_alarms'], 1)} | {fmt(m['alarm_rate'], 3)} | "
                         f"{fmt(m['false_alarms'], 1)} | {fmt(m['collapsed'])} |")
        lines += ["", "'paper sigma': the RHPC reference defender (action 0, the scenario's "
                  "sigma); 'none': no attack. Scored by rhpc_env.lab.evaluation.evaluate: "
                  "rewards are episode sums (see the env docstring); alarms are counts per "
                  "episode, those on attacked links while the injections act; the alarm rate "
                  "is per attacked link-step.", ""]
    return "\n".join(lines) + "\n"
