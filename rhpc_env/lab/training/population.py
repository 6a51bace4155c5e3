"""The defender against a population of attackers (``train/defender.py``'s arguments and
opponents): who it meets, how often, and which round's defender the run keeps.

The population: no attack, every scripted attack of ``configs/attacks`` (in the action form the
evaluation uses) and every learned attacker so far (those given with ``--attacker-models`` and
one best response per finished round); :func:`population_env` splits the envs over them, each
env drawing its opponent per episode with the meta-strategy's weights. :func:`meta_strategy`
(PSRO's meta-solver, with multiplicative weights) grows an opponent's weight with the
defender's shortfall against the paper's sigma there; :func:`select_round` keeps the round's
defender that fell least short against its worst opponent. The rounds themselves are
:mod:`rhpc_env.lab.training.rounds`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from rhpc_env.config import ConfigError, load_config
from rhpc_env.config.fields import Bool, Choice, Int, Str, ranged, refuse
from rhpc_env.cyber.attacks import list_attacks
from rhpc_env.envs.core import EnvOptions
from rhpc_env.envs.opponent import ConcatVecEnv, OpponentVecEnv
from rhpc_env.lab.evaluation import (
    Matchup,
    evaluate,
    model_options,
    paired_difference_ci,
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
from rhpc_env.lab.training.models import check_model
from rhpc_env.lab.training.runs import RunError, model_file
from rhpc_env.policies import NoAttack, ScriptedAttackPolicy, load_sb3_policy

POLICIES = ("state", "constant")
"""What sigma is a function of: ``constant`` (one learned sigma) or ``state`` (the defender's
observation)."""


@dataclass(frozen=True)
@yaml_defaults("defender")
class DefenderArgs:
    """The population training's arguments: defaults in ``configs/train/defender.yaml``,
    allowed values beside each field and in :func:`validate`."""

    env: str = ranged(rule=Str())
    policy: str = ranged(rule=Choice(*POLICIES))
    attacker_models: dict[str, str] = ranged()
    rounds: int = ranged(rule=Int(1))
    defender_steps: int = ranged(rule=Int(1))
    attacker_steps: int = ranged(rule=Int(1))
    num_envs: int = ranged(rule=Int(2, MAX_NUM_ENVS))
    n_steps: int = ranged(rule=Int(1))
    batch_size: int = ranged(rule=Int())
    n_epochs: int = ranged(rule=Int(1))
    learning_rate: float = ranged(rule=DISCOUNT)
    gamma: float = ranged(rule=DISCOUNT)
    gae_lambda: float = ranged(rule=FRACTION)
    log_std_init: float = ranged(rule=LOG_STD)
    use_sde: bool = ranged(rule=Bool())
    sde_sample_freq: int = ranged(rule=Int(-1))
    net_arch: tuple[int, ...] = ranged()
    seed: int = ranged(rule=SEED)
    sigma_per_node: bool = ranged(rule=Bool())
    sigma_max: float = ranged(rule=SCALE)
    meta_seeds: int = ranged(rule=EVAL_SEEDS)
    meta_seed_start: int = ranged(rule=SEED)
    meta_gain: float = ranged(rule=WEIGHT)
    eval_seeds: int = ranged(rule=EVAL_SEEDS)
    eval_seed_start: int = ranged(rule=SEED)
    attacker_eval_seeds: int = ranged(rule=EVAL_SEEDS)
    threads: int = ranged(rule=THREADS)
    out: str = ranged(rule=Str())
    run_name: str | None = ranged(rule=Str(optional=True))
    resume: bool = ranged(rule=Bool())
    overwrite: bool = ranged(rule=Bool())


MAY_CHANGE = ("rounds", "eval_seeds", "eval_seed_start", "threads")
"""What ``--resume`` may change: the number of rounds, evaluation, threads."""

SCRIPT = "defender"
"""The script whose runs these are (their run folders' marker)."""


def validate(args: DefenderArgs) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values (the
    scenario and the env options built, the attackers only found: see :func:`check_models`)."""
    check_fields(args)
    check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    load_config(scenario(args))
    top = max(args.seed + 1000 * (args.rounds - 1) + 500 + args.num_envs - 1,
              args.meta_seed_start + args.seed + 1000 * args.rounds + args.meta_seeds - 1)
    if not SEED.admits(top):
        raise refuse(f"the last seed of --seed {args.seed} with --rounds {args.rounds} and "
                     f"--meta-seed-start {args.meta_seed_start} (1000 more per round)",
                     SEED.describe(), top)
    for label, given in args.attacker_models.items():
        if attacker_file(given) is None:
            raise ConfigError(f"--attacker-models: {label!r}: no attacker at {given!r} (a .zip, "
                              "a train/adversary.py run folder or the root of such folders)")
    env_options(args)


def check_models(args: DefenderArgs) -> None:
    """A :class:`ConfigError` unless every ``--attacker-models`` model is a trained attacker
    that loads and fits the scenario (:func:`rhpc_env.lab.training.models.check_model`)."""
    for label, given in args.attacker_models.items():
        check_model(attacker_file(given), "attacker", [scenario(args)], env_options(args),
                    f"--attacker-models: {label!r}")


def attacker_file(given: str) -> Path | None:
    """The attacker ``given`` names: a ``.zip``, a run folder's ``model.zip`` or that of the run
    a root's ``latest.json`` names (None when there is none)."""
    try:
        return model_file(Path(given), ("model.zip",))
    except RunError:
        return None


def scenario(args: DefenderArgs) -> str:
    """The scenario of ``--env`` (a defender view)."""
    return env_mode(args.env, "Defender")


def attacker_scenario(args: DefenderArgs) -> str:
    """The attacker view of the defender's scenario (where the best responses train)."""
    return {"RHPC-Islanded-Defender-v0": "RHPC-Islanded-v0",
            "RHPC-GridConnected-Defender-v0": "RHPC-GridConnected-v0"}[args.env]


def env_options(args: DefenderArgs) -> EnvOptions:
    """The defender's env options (sigma's shape and bound)."""
    return make_env_options(sigma_per_node=args.sigma_per_node, sigma_max=args.sigma_max)


SCRIPTED = ("none", *list_attacks())
"""The scripted part of the population: no attack and every packaged attack."""


def scripted_opponent(name: str) -> Any:
    """A factory (core -> policy) of a scripted opponent over the attacker's action space."""
    if name == "none":
        return NoAttack
    return lambda core: ScriptedAttackPolicy(core, name)


def population_env(args: DefenderArgs, learned: dict[str, Path], weights: dict[str, float],
                   seed: int) -> VecEnv:
    """The defender's training env. Opponent ``name`` is met with probability proportional to
    ``weights[name]`` (the meta-strategy; names ``none``, the scripted attacks and
    ``learned:<label>``): ``num_envs`` envs split over the scripted group (in the evaluation's
    env options) and the learned attackers (grouped by the env options each was trained with)
    in proportion to their groups' weights, each env drawing its opponent per episode."""
    base = env_options(args)
    groups: dict[EnvOptions, list] = {base: [(n, scripted_opponent(n)) for n in SCRIPTED]}
    for label, path in learned.items():
        opts = model_options(base, str(path), None)
        policy = load_sb3_policy(path, deterministic=True)
        groups.setdefault(opts, []).append((f"learned:{label}", lambda core, p=policy: p))
    group_weights = [[weights[name] for name, _ in members] for members in groups.values()]
    sizes = split(args.num_envs, [sum(w) for w in group_weights])
    parts = [OpponentVecEnv(n, scenario(args), "defender", [f for _, f in members], opts,
                            factories=True, weights=w)
             for (opts, members), w, n in zip(groups.items(), group_weights, sizes, strict=True)
             if n > 0]
    env = parts[0] if len(parts) == 1 else ConcatVecEnv(parts)
    env.seed(seed)
    return VecMonitor(env)


def meta_strategy(args: DefenderArgs, defender_path: Path | None, learned: dict[str, Path],
                  previous: dict[str, dict[str, float]], seed: int) -> dict[str, dict[str, float]]:
    """The next round's opponent weights, from the defender's shortfall against the paper's
    sigma (a regret-driven meta-solver in the spirit of PSRO, with multiplicative weights): for
    every opponent, the mean episodic reward of both on ``meta_seeds`` training-side seeds (from
    ``meta_seed_start``, never the held-out ones), shortfall = max(0, paper - tuned) / |paper|,
    weight = previous weight (1 for a new opponent) * (1 + ``meta_gain`` * shortfall). Without a
    defender yet (round 1) every weight is 1. The population-average reward alone trades the
    attacks the defender loses to for those it wins big on; the weights grow on the first until
    it does no worse than the paper's sigma there, and they do not fall back when it does (the
    defender would forget them)."""
    names = list(SCRIPTED) + [f"learned:{label}" for label in learned]
    if defender_path is None:
        return {n: {"weight": 1.0} for n in names}
    seeds = [args.meta_seed_start + seed + i for i in range(args.meta_seeds)]
    mode, opts = scenario(args), env_options(args)
    out = {}
    for name in names:
        a_model = str(learned[name.split(":", 1)[1]]) if name.startswith("learned:") else None
        attacker = "learned" if a_model else name
        paper = evaluate(Matchup(mode, "rhpc", attacker, attacker_model=a_model), seeds, opts)
        tuned = evaluate(Matchup(mode, "rhpc-tuned", attacker, defender_model=str(defender_path),
                                 attacker_model=a_model), seeds, opts)
        p, t = (float(np.mean(r["defender_return"])) for r in (paper, tuned))
        shortfall = max(0.0, p - t) / max(abs(p), 1e-9)
        before = previous.get(name, {}).get("weight", 1.0)
        out[name] = {"paper": p, "tuned": t, "shortfall": shortfall,
                     "weight": before * (1.0 + args.meta_gain * shortfall)}
    return out


def select_round(metas: dict[int, dict[str, dict[str, float]]]) -> int:
    """The round whose defender fell least short of the paper's sigma against its worst
    opponent in the meta evaluation after it (training-side seeds), ties to the later round:
    model selection on validation seeds, the held-out ones stay untouched."""
    worst = {r: max(v["shortfall"] for v in meta.values()) for r, meta in metas.items()}
    return min(sorted(worst, reverse=True), key=lambda r: worst[r])


def split(total: int, weights: list[int]) -> list[int]:
    """``total`` envs over groups in proportion to ``weights`` (largest remainders), each group
    at least one env while there are envs to give (taken from the largest)."""
    n = len(weights)
    if total < n:
        return [1] * total + [0] * (n - total)
    exact = np.asarray(weights, dtype=float) * total / max(sum(weights), 1)
    sizes = np.floor(exact).astype(int)
    for g in np.argsort(-(exact - sizes), kind="stable")[: total - int(sizes.sum())]:
        sizes[g] += 1
    for g in np.flatnonzero(sizes == 0):
        sizes[int(np.argmax(sizes))] -= 1
        sizes[g] = 1
    return sizes.tolist()


# --------------------------------------------------------------------------------------------
# Report


def report(args: DefenderArgs, defender_path: Path, learned: dict[str, Path]) -> dict:
    """Paper's sigma and the tuned defender on the held-out seeds against every attacker."""
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    mode = scenario(args)
    attackers = [(a, None) for a in ["none", *list_attacks()]]
    attackers += [(f"learned:{label}", str(path)) for label, path in learned.items()]
    rows: dict[str, dict[str, dict]] = {"paper sigma": {}, "RL-tuned": {}}
    comparison: dict[str, dict] = {}
    opts = env_options(args)
    for name, a_model in attackers:
        attacker = "learned" if a_model else name
        runs = {}
        for label, defender, d_model in (("paper sigma", "rhpc", None),
                                         ("RL-tuned", "rhpc-tuned", str(defender_path))):
            m = Matchup(mode, defender, attacker, defender_model=d_model, attacker_model=a_model)
            runs[label] = evaluate(m, seeds, opts)
            rows[label][name] = summarise(runs[label])
        diff = runs["RL-tuned"]["defender_return"] - runs["paper sigma"]["defender_return"]
        lo, hi = paired_difference_ci(runs["RL-tuned"]["defender_return"],
                                      runs["paper sigma"]["defender_return"])
        comparison[name] = {"difference_mean": float(np.mean(diff)), "ci_lo": lo, "ci_hi": hi,
                            "tuned_at_least_paper": bool(np.mean(diff) >= 0),
                            "interval_overlaps_zero": bool(lo <= 0 <= hi)}
    return {"env": args.env, "policy": args.policy, "seeds": seeds, "defenders": rows,
            "comparison": comparison}


def report_markdown(rep: dict, seconds: float, args: DefenderArgs) -> str:
    """``report.md``: both defenders against every attacker, and the verdict."""
    attackers = list(rep["defenders"]["paper sigma"])
    lines = [f"# RL-tuned defender on {rep['env']} (policy: {rep['policy']})", "",
             f"{rep['rounds']} rounds ({args.defender_steps} defender env steps against the "
             f"population, then a best-response attacker of {args.attacker_steps} env steps), "
             f"{seconds:.0f} s; the defender of round {rep['selected_round']} (worst shortfall "
             f"against the paper on the meta seeds, by round: "
             + ", ".join(f"{r} {v:.0%}" for r, v in rep["worst_shortfall"].items())
             + f"). Evaluation: {len(rep['seeds'])} held-out seeds "
             f"({rep['seeds'][0]}..{rep['seeds'][-1]}); reward mean [bootstrap 95 % interval], "
             "median; the difference is tuned - paper on the same seeds (paired interval).", "",
             "| attacker | paper sigma: reward | RL-tuned: reward | tuned - paper [95 %] | "
             "paper: damage | tuned: damage | paper: alarm rate | tuned: alarm rate |",
             "|---|---|---|---|---|---|---|---|"]
    for a in attackers:
        p, t = rep["defenders"]["paper sigma"][a], rep["defenders"]["RL-tuned"][a]
        c = rep["comparison"][a]
        mark = "" if c["tuned_at_least_paper"] else " (tuned worse)"
        if c["interval_overlaps_zero"]:
            mark += " (interval overlaps 0)"
        lines.append(
            f"| {a} | {cell(p, 'defender_return', 1)} | {cell(t, 'defender_return', 1)} | "
            f"{c['difference_mean']:+.1f} [{c['ci_lo']:+.1f}, {c['ci_hi']:+.1f}]{mark} | "
            f"{p['damage_mean']:.4f} | {t['damage_mean']:.4f} | {p['alarm_rate_mean']:.4f} | "
            f"{t['alarm_rate_mean']:.4f} |")
    worse = [a for a in attackers if not rep["comparison"][a]["tuned_at_least_paper"]]
    verdict = ("The tuned defender's mean reward is at least the paper sigma's against every "
               "attacker." if not worse else
               f"The tuned defender's mean reward is below the paper sigma's against: "
               f"{', '.join(worse)}.")
    lines += ["", verdict, "", "Reward: the defender's episodic reward (higher is better; see "
              "the env docstring). 'learned:round_r': the best response trained against the "
              "tuned defender of round r; other 'learned:' entries were given with "
              "--attacker-models.", ""]
    return "\n".join(lines)


def cell(row: dict, key: str, digits: int) -> str:
    """``mean [lo, hi], median m`` of a summarised metric."""
    f = f".{digits}f"
    return (f"{row[key + '_mean']:{f}} [{row[key + '_ci_lo']:{f}}, {row[key + '_ci_hi']:{f}}], "
            f"median {row[key + '_median']:{f}}")
