"""Train the defender's attention sensitivities with RL against a population of attackers.

    python train/defender.py                       # defaults: configs/train/defender.yaml
    python train/defender.py --attacker-models '{"adversary": "runs/adversary"}'
    python train/defender.py --policy state        # sigma from the observation, beside the default
    python train/defender.py --resume              # continue the latest run after its last round
    python train/defender.py --resume --rounds 6   # ... and extend it to 6 rounds

Each round has two phases, as in PSRO (Lanctot et al. 2017): the defender (SB3 PPO over
sigma_1..3, or per node) trains against the population, one opponent drawn per env and episode:
no attack, every scripted attack of ``configs/attacks`` (in the action form the evaluation uses)
and every learned attacker so far (those given with ``--attacker-models`` and one per finished
round); then a fresh best-response attacker is trained against the frozen defender by
``train/adversary.py`` (its recipe and defaults; ``--defender rhpc-tuned``) and joins the
population. The meta-strategy (how often each opponent is drawn) is uniform in round 1; from
round 2 on, each opponent's weight is multiplied by 1 + ``meta_gain`` times the last defender's
shortfall against the paper's sigma there (:func:`meta_strategy`, on training-side seeds,
written to ``rounds/round_<r>/meta.json``): the population-average reward alone trades the
attacks it loses to for those it wins big on. The run's defender is the round's defender that
fell least short against its worst opponent in those evaluations (:func:`select_round`;
``selection.json`` holds the last one). PPO explores with gSDE noise held over each rollout
(``use_sde``: per-step noise on sigma averages out in a loop that reacts over a second), on
Monte-Carlo returns, behind a ``VecNormalize`` whose statistics carry over the rounds.
``--policy constant`` (default) learns one sigma (the policy sees a constant,
:class:`agents.policies.ConstantFeatures`); ``--policy state`` makes sigma a function of the
defender's observation (detector statistics, spreads, attention weights). On the default
budget the constant one is the better of the two (``train/results/defender_report.md`` and
``defender_state_report.md``).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``; ``<out>/latest.json`` names the newest):
``args.json`` first, after every round ``rounds/round_<r>/`` (``defender.zip``, atomically, and
the round's attacker run ``attacker/`` with its ``model.zip``) and ``state.json``, at the end
``defender.zip`` and the report. ``--resume`` continues after the newest round whose two models
load (a torn one is skipped, and said so), with the arguments in the run's ``args.json``; of
the flags given with it only those in ``MAY_CHANGE`` may differ from the run's (a larger
``--rounds`` extends it). Ctrl-C or SIGTERM in a round's defender phase writes a checkpoint of
the defender so far (``rounds/round_<r>/checkpoints/``), in its attacker phase the attacker's
run writes one, and ``rounds/round_<r>/interrupted.json`` records the phase: ``--resume``
continues that round there (a round a crash left unfinished is redone whole); the command
ends with one line, status 130 or 143. ``--overwrite`` replaces only a run folder of this
script, a running run's folder (locked: its ``.rhpc-run.lock``) is refused, and every
argument, every ``--attacker-models`` model (loaded dry: its sidecar files, its role, its
spaces) and ``--out`` (writable) are checked before anything is written.

The report (``report.json``, ``report.md``) sets the tuned defender beside the paper's fixed
sigma on ``--eval-seeds`` held-out seeds (never used in training), against no attack, every
scripted attack and every learned attacker of the population: the defender's episodic reward
(mean, median, bootstrap 95 % interval, and the paired interval of the difference), the damage
and the alarm rate.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize  # noqa: E402

from agents import NoAttack, ScriptedAttackPolicy, load_sb3_policy  # noqa: E402
from agents.loader import normalizer_path  # noqa: E402
from agents.policies import ConstantFeatures  # noqa: E402
from rhpc_env.config import ConfigError, load_config  # noqa: E402
from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.opponent import ConcatVecEnv, OpponentVecEnv  # noqa: E402
from rhpc_env.lab.evaluation import (  # noqa: E402
    Matchup,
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
    check_layers,
    check_model,
    check_ranges,
    check_rollout,
    check_seed_span,
    claim_run,
    default_run_name,
    env_mode,
    explicit_flags,
    fail,
    load_newest,
    load_script,
    make_env_options,
    model_file,
    note_unreadable,
    open_run,
    parse_args,
    planned_timesteps,
    run_script,
    vecnormalize_path,
    writing,
)

POLICIES = ("state", "constant")


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/defender.yaml, allowed values in
    :data:`RULES` and :func:`validate`)."""

    env: str = "RHPC-Islanded-Defender-v0"
    policy: str = "constant"
    attacker_models: dict[str, str] = field(default_factory=dict)
    rounds: int = 4
    defender_steps: int = 600_000
    attacker_steps: int = 1_000_000
    num_envs: int = 16
    n_steps: int = 1000
    batch_size: int = 4000
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.999
    gae_lambda: float = 1.0
    log_std_init: float = -1.0
    use_sde: bool = True
    sde_sample_freq: int = -1
    net_arch: tuple[int, ...] = (64, 64)
    seed: int = 0
    sigma_per_node: bool = False
    sigma_max: float = 10.0
    meta_seeds: int = 8
    meta_seed_start: int = 700_000
    meta_gain: float = 10.0
    eval_seeds: int = 64
    eval_seed_start: int = 300_000
    attacker_eval_seeds: int = 4
    threads: int = 1
    out: str = "runs/defender"
    run_name: str | None = None
    resume: bool = False
    overwrite: bool = False


RULES = {
    "rounds": Range(1),
    "defender_steps": Range(1),
    "attacker_steps": Range(1),
    "num_envs": Range(2, MAX_NUM_ENVS),
    "n_steps": Range(1),
    "n_epochs": Range(1),
    "learning_rate": Range(0, 1, lo_open=True),
    "gamma": Range(0, 1, lo_open=True),
    "gae_lambda": Range(0, 1),
    "log_std_init": Range(-20, 2),
    "sde_sample_freq": Range(-1),
    "seed": SEED,
    "sigma_max": SCALE,
    "meta_seeds": EVAL_SEEDS,
    "meta_seed_start": SEED,
    "meta_gain": WEIGHT,
    "eval_seeds": EVAL_SEEDS,
    "eval_seed_start": SEED,
    "attacker_eval_seeds": EVAL_SEEDS,
    "threads": THREADS,
}
"""Allowed ranges of the numeric arguments (sigma_max also EnvOptions' own rule)."""

MAY_CHANGE = ("rounds", "eval_seeds", "eval_seed_start", "threads")
"""What ``--resume`` may change: the number of rounds, evaluation, threads."""

ROUND = re.compile(r"^round_(\d+)$")

INTERRUPTED = "interrupted.json"
"""A round folder's record of where an interrupt stopped it: ``{"phase": "defender",
"checkpoint": ..., "phase_end": <steps>}`` or ``{"phase": "attacker"}``."""


def validate(args: Args) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values (the
    scenario and the env options built, the attackers only found: see :func:`check_models`)."""
    check_ranges(args, RULES)
    check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    load_config(scenario(args))
    if args.policy not in POLICIES:
        raise ConfigError(f"--policy must be one of {list(POLICIES)}, got {args.policy!r}")
    top = max(args.seed + 1000 * (args.rounds - 1) + 500 + args.num_envs - 1,
              args.meta_seed_start + args.seed + 1000 * args.rounds + args.meta_seeds - 1)
    if top not in SEED:
        raise ConfigError(f"--seed {args.seed} with --rounds {args.rounds} and --meta-seed-start "
                          f"{args.meta_seed_start}: the run's seeds (1000 more per round) would "
                          f"reach {top}, past {SEED}")
    for label, given in args.attacker_models.items():
        if attacker_file(given) is None:
            raise ConfigError(f"--attacker-models: {label!r}: no attacker at {given!r} (a .zip, "
                              "a train/adversary.py run folder or the root of such folders)")
    env_options(args)


def check_models(args: Args) -> None:
    """A :class:`ConfigError` unless every ``--attacker-models`` model is a trained attacker
    that loads and fits the scenario (:func:`rhpc_env.lab.training.check_model`)."""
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


def scenario(args: Args) -> str:
    return env_mode(args.env, "Defender")


def attacker_scenario(args: Args) -> str:
    """The attacker view of the defender's scenario (where the best responses train)."""
    return {"RHPC-Islanded-Defender-v0": "RHPC-Islanded-v0",
            "RHPC-GridConnected-Defender-v0": "RHPC-GridConnected-v0"}[args.env]


def env_options(args: Args) -> EnvOptions:
    return make_env_options(sigma_per_node=args.sigma_per_node, sigma_max=args.sigma_max)


def new_model(args: Args, env: VecEnv, folder: Path, seed: int) -> PPO:
    policy_kwargs = {"net_arch": list(args.net_arch), "log_std_init": args.log_std_init}
    if args.policy == "constant":
        policy_kwargs["features_extractor_class"] = ConstantFeatures
    return PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
               n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
               gae_lambda=args.gae_lambda, use_sde=args.use_sde,
               sde_sample_freq=args.sde_sample_freq, seed=seed, device="cpu",
               policy_kwargs=policy_kwargs, tensorboard_log=str(folder / "tb"), verbose=0)


# --------------------------------------------------------------------------------------------
# The population


SCRIPTED = ("none", *list_attacks())
"""The scripted part of the population: no attack and every packaged attack."""


def scripted_opponent(name: str):
    """A factory (core -> policy) of a scripted opponent over the attacker's action space."""
    if name == "none":
        return NoAttack
    return lambda core: ScriptedAttackPolicy(core, name)


def population_env(args: Args, learned: dict[str, Path], weights: dict[str, float],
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


def meta_strategy(args: Args, defender_path: Path | None, learned: dict[str, Path],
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


def defender_phase(args: Args, model: PPO | None, stats: VecNormalize | None,
                   learned: dict[str, Path], weights: dict[str, float], seed: int,
                   folder: Path, number: int, end: int | None = None) -> PPO:
    """Train the defender of round ``number`` against the population until ``end`` env steps
    (default: ``defender_steps`` more, in whole rollouts), behind a ``VecNormalize``
    (observations and rewards) that carries ``stats`` (the running statistics of the rounds
    before) on. An interrupt writes a checkpoint of the defender so far into the round's
    ``checkpoints/`` and its :data:`INTERRUPTED` record, then raises :class:`Interrupted`."""
    env = VecNormalize(population_env(args, learned, weights, seed), gamma=args.gamma)
    if stats is not None:
        env.obs_rms, env.ret_rms = stats.obs_rms, stats.ret_rms
    if model is None:
        model = new_model(args, env, folder, seed)
    else:
        model.set_env(env)
    if end is None:
        end = planned_timesteps(model.num_timesteps, model.num_timesteps + args.defender_steps,
                                args.n_steps * args.num_envs)
    here = round_folder(folder, number)
    bar, checkpoint = ProgressBar(f"round {number} defender"), AtomicCheckpoint(
        here / "checkpoints", None)
    try:
        with StopOnSignal() as stop:
            model.learn(total_timesteps=end - model.num_timesteps, reset_num_timesteps=False,
                        tb_log_name="defender", callback=[bar, checkpoint, stop])
    except KeyboardInterrupt as err:
        bar.close()
        path = checkpoint.save_learned()
        atomic_write_json(here / INTERRUPTED, {"phase": "defender", "phase_end": end,
                                               "checkpoint": str(path.relative_to(here))})
        raise Interrupted.of(err, f"interrupted in round {number}'s defender phase at "
                                  f"{model.num_timesteps:,} steps; checkpoint written to {path}; "
                                  f"continue with --resume") from None
    return model


def attacker_argv(args: Args, defender_path: Path, here: Path, seed: int) -> list[str]:
    """``train/adversary.py``'s command line for the best response in the round folder
    ``here``."""
    return ["--env", attacker_scenario(args), "--defender", "rhpc-tuned",
            "--defender-model", str(defender_path), "--seed", str(seed),
            "--total-timesteps", str(args.attacker_steps), "--num-envs", str(args.num_envs),
            "--n-steps", str(args.n_steps), "--batch-size", str(args.batch_size),
            "--n-epochs", str(args.n_epochs), "--eval-seeds", str(args.attacker_eval_seeds),
            "--threads", str(args.threads), "--out", str(here), "--run-name", "attacker"]


def attacker_phase(args: Args, defender_path: Path, here: Path, seed: int, number: int) -> Path:
    """A fresh best response to the frozen defender, trained by ``train/adversary.py`` into
    ``here/attacker/`` (continuing the one an interrupt stopped); returns its model. An
    interrupt records the phase in :data:`INTERRUPTED` and raises :class:`Interrupted`."""
    adversary = load_script(ROOT / "train" / "adversary.py")
    run = here / "attacker"
    argv = attacker_argv(args, defender_path, here, seed) + adversary.resume_flags(run)
    try:
        code = adversary.main(argv)
    except KeyboardInterrupt as err:
        atomic_write_json(here / INTERRUPTED, {"phase": "attacker"})
        inner = err if isinstance(err, Interrupted) else Interrupted()
        raise Interrupted.of(err, f"round {number}'s attacker phase: {inner}") from None
    if code != 0 or not (run / "model.zip").is_file():
        raise RunError(f"the attacker phase in {run} did not finish (exit {code})")
    return run / "model.zip"


# --------------------------------------------------------------------------------------------
# Rounds on disk


def rounds(folder: Path) -> list[Path]:
    """The run's round folders, newest first."""
    found = [p for p in (folder / "rounds").glob("round_*") if ROUND.match(p.name)]
    return sorted(found, key=lambda p: int(ROUND.match(p.name)[1]), reverse=True)


def round_folder(folder: Path, r: int) -> Path:
    return folder / "rounds" / f"round_{r:03d}"


def save_defender(args: Args, path: Path, defender: PPO) -> None:
    """The model, its normalization statistics (for resuming and for inference) and its env
    options beside it, atomically."""
    atomic_save_model(defender, path)
    atomic_save_normalization(defender.get_vec_normalize_env(), path)
    with writing(options_path(path)):
        save_options(path, env_options(args), role="defender")


def save_state(folder: Path, r: int, defender: PPO, attacker_path: Path) -> None:
    atomic_write_json(folder / "state.json", {
        "rounds_done": r, "round": f"rounds/round_{r:03d}",
        "defender_steps": int(defender.num_timesteps),
        "attacker_steps": int(json.loads((attacker_path.parent / "report.json").read_text())[
            "total_timesteps"])})


def load_defender(path: Path, folder: Path) -> tuple[PPO, VecNormalize]:
    """A saved defender (of the run in ``folder``) and its normalization statistics."""
    defender = PPO.load(path, device="cpu", tensorboard_log=str(folder / "tb"))
    with open(vecnormalize_path(path), "rb") as f:
        stats = pickle.load(f)  # a VecNormalize without its env (SB3's own format)
    return defender, stats


def resumed(folder: Path) -> tuple[int, PPO | None, VecNormalize | None]:
    """(rounds done, defender, its normalization statistics) of the newest round whose
    defender, statistics and attacker all load; (0, None, None) for a run that an interrupt
    stopped in its first round (:func:`stopped_round` continues it)."""
    note_unreadable(folder / "state.json")

    def load(path: Path) -> tuple[int, PPO, VecNormalize]:
        PPO.load(path / "attacker" / "model.zip", device="cpu")  # the round's attacker loads
        defender, stats = load_defender(path / "defender.zip", folder)
        return int(ROUND.match(path.name)[1]), defender, stats

    try:
        (done, defender, stats), _ = load_newest(rounds(folder), load,
                                                 f"finished round in {folder / 'rounds'}")
    except RunError:
        if not (round_folder(folder, 1) / INTERRUPTED).is_file():
            raise
        return 0, None, None
    print(f"resuming after round {done}")
    return done, defender, stats


@dataclass
class Stopped:
    """Where an interrupt stopped a round: its phase, its opponent weights, the defender to go
    on with (the defender phase's checkpoint, or the round's defender) and, in the defender
    phase, the step count the phase ends at."""

    phase: str
    meta: dict[str, dict[str, float]]
    defender: PPO
    stats: VecNormalize
    end: int | None


def stopped_round(folder: Path, number: int) -> Stopped | None:
    """Where an interrupt stopped round ``number`` (its :data:`INTERRUPTED` record); None when
    none did, or when what it needs does not load (said so: the round is redone whole)."""
    here = round_folder(folder, number)
    record = here / INTERRUPTED
    if not record.is_file():
        return None
    try:
        stop = json.loads(record.read_text())
        phase = stop["phase"]
        saved = here / (stop["checkpoint"] if phase == "defender" else "defender.zip")
        defender, stats = load_defender(saved, folder)
        return Stopped(phase, read_meta(folder, number), defender, stats,
                       stop["phase_end"] if phase == "defender" else None)
    except Exception as err:  # a torn record, checkpoint or meta.json: redo the round
        print(f"{record}: cannot continue round {number} ({type(err).__name__}: {err})")
        return None


def last_defender(folder: Path, r: int) -> Path | None:
    """The defender of round ``r`` (None before the first)."""
    return round_folder(folder, r) / "defender.zip" if r > 0 else None


def read_meta(folder: Path, r: int) -> dict[str, dict[str, float]]:
    """The meta-strategy round ``r`` trained with ({} before the first)."""
    return json.loads((round_folder(folder, r) / "meta.json").read_text()) if r > 0 else {}


def population(args: Args, folder: Path, done: int) -> dict[str, Path]:
    """The learned attackers after ``done`` rounds: the given ones, then one per round."""
    learned = {label: attacker_file(path) for label, path in args.attacker_models.items()}
    for r in range(1, done + 1):
        learned[f"round_{r}"] = round_folder(folder, r) / "attacker" / "model.zip"
    return learned


# --------------------------------------------------------------------------------------------
# Report


def report(args: Args, defender_path: Path, learned: dict[str, Path]) -> dict:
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


def report_markdown(rep: dict, seconds: float, args: Args) -> str:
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


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, "defender", argv, description=__doc__)
    start = time.perf_counter()
    try:
        args, folder = open_run(args, explicit_flags(Args, argv),
                                default_run_name(args.env, args.seed), MAY_CHANGE, "defender")
        validate(args)
        check_models(args)
        run = claim_run(args, folder, "defender")
    except (RunError, ConfigError, NotWritableError) as err:
        fail(err)
    with run:
        return train_and_report(run, start)


def train_and_report(run: Run, start: float) -> int:
    """Play the rounds (continuing where a resumed run stopped), select the run's defender and
    write the report, in the run's claimed folder."""
    args, folder = run.args, run.folder
    try:
        done, defender, stats = resumed(folder) if args.resume else (0, None, None)
    except RunError as err:
        fail(err)
    torch.set_num_threads(args.threads)
    begin_run(run)
    print(f"run folder {folder}")
    try:
        for r in range(done, args.rounds):
            defender, stats = play_round(args, folder, r, defender, stats,
                                         stopped_round(folder, r + 1) if r == done else None)
    except RunError as err:
        fail(err)
    total = max(done, args.rounds)
    learned = population(args, folder, total)
    final = folder / "selection.json"
    meta = meta_strategy(args, last_defender(folder, total), learned, read_meta(folder, total),
                         args.seed + 1000 * total)
    atomic_write_json(final, meta)
    metas = {r: read_meta(folder, r) for r in range(2, total + 1)} | {total + 1: meta}
    chosen = select_round(metas) - 1
    print(f"the defender of round {chosen} fell least short of the paper's sigma on the meta "
          f"seeds: it is the run's defender")
    train_s = time.perf_counter() - start
    d_path = folder / "defender.zip"
    source = round_folder(folder, chosen) / "defender.zip"
    for path in (source, options_path(source), normalizer_path(source), vecnormalize_path(source)):
        atomic_write_bytes(folder / path.name, path.read_bytes())
    rep = report(args, d_path, learned)
    rep.update(rounds=total, selected_round=chosen, train_seconds=train_s,
               worst_shortfall={r - 1: max(v["shortfall"] for v in m.values())
                                for r, m in metas.items()},
               args=dataclasses.asdict(args))
    atomic_write_json(folder / "report.json", rep)
    text = report_markdown(rep, train_s, args)
    atomic_write_bytes(folder / "report.md", text.encode())
    print(text)
    print(f"wrote {d_path}, {folder / 'report.md'} ({time.perf_counter() - start:.0f} s)")
    return 0


def play_round(args: Args, folder: Path, r: int, defender: PPO | None,
               stats: VecNormalize | None, stopped: Stopped | None
               ) -> tuple[PPO, VecNormalize]:
    """Round ``r + 1``: its meta-strategy, the defender phase, the attacker phase, then
    ``state.json``; from where an interrupt ``stopped`` it, or whole (an unfinished round
    folder is removed first). Returns the round's defender and its statistics."""
    seed = args.seed + 1000 * r
    here = round_folder(folder, r + 1)
    learned = population(args, folder, r)
    if stopped is not None:
        print(f"continuing round {r + 1} in its {stopped.phase} phase")
        meta = stopped.meta
        defender, stats = stopped.defender, stopped.stats
    else:
        if here.exists():  # a round a killed run left unfinished is redone whole
            print(f"redoing round {r + 1}: removing the unfinished {here}")
            shutil.rmtree(here)
        meta = meta_strategy(args, last_defender(folder, r), learned, read_meta(folder, r), seed)
        atomic_write_json(here / "meta.json", meta)
    print(f"round {r + 1} opponent weights: "
          + ", ".join(f"{k} {v['weight']:.2f}" for k, v in meta.items()))
    if stopped is None or stopped.phase == "defender":
        defender = defender_phase(args, defender, stats, learned,
                                  {k: v["weight"] for k, v in meta.items()}, seed, folder, r + 1,
                                  stopped.end if stopped else None)
        stats = defender.get_vec_normalize_env()
        save_defender(args, here / "defender.zip", defender)
    attacker = attacker_phase(args, here / "defender.zip", here, seed + 500, r + 1)
    torch.set_num_threads(args.threads)
    save_state(folder, r + 1, defender, attacker)
    (here / INTERRUPTED).unlink(missing_ok=True)
    return defender, stats


if __name__ == "__main__":
    sys.exit(run_script(main))
