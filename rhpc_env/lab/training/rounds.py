"""The defender's rounds (``train/defender.py``), as in PSRO (Lanctot et al. 2017), on disk.

Each round: its meta-strategy (:func:`rhpc_env.lab.training.population.meta_strategy`), a
defender phase (PPO against the population, :func:`defender_phase`) and an attacker phase (a
fresh best response to the frozen defender, :func:`attacker_phase`), then ``state.json``. A
run folder holds ``rounds/round_<r>/`` (``meta.json``, ``defender.zip`` and the round's
attacker run ``attacker/``); :func:`resumed` continues after the newest round whose models
load, :func:`stopped_round` inside the round an interrupt stopped (its :data:`INTERRUPTED`
record). :func:`train_population` plays the rounds, keeps the selected round's defender and
writes the report (:func:`report`: the tuned defender beside the paper's sigma on held-out
seeds against every attacker).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import re
import shutil
import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from rhpc_env.lab.evaluation import (
    options_path,
    save_options,
)
from rhpc_env.lab.training.best_response import AdversaryArgs, best_response, takeover
from rhpc_env.lab.training.checkpoints import (
    AtomicCheckpoint,
    ProgressBar,
    load_newest,
    note_unreadable,
    planned_timesteps,
)
from rhpc_env.lab.training.interrupts import Interrupted, StopOnSignal
from rhpc_env.lab.training.population import (
    MAY_CHANGE,
    SCRIPT,
    DefenderArgs,
    attacker_file,
    attacker_scenario,
    check_models,
    env_options,
    meta_strategy,
    population_env,
    report,
    report_markdown,
    select_round,
    validate,
)
from rhpc_env.lab.training.runs import (
    Run,
    RunError,
    begin_run,
    claim_run,
    default_run_name,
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
from rhpc_env.policies.features import ConstantFeatures
from rhpc_env.policies.loader import normalizer_path

ROUND = re.compile(r"^round_(\d+)$")

INTERRUPTED = "interrupted.json"
"""A round folder's record of where an interrupt stopped it: ``{"phase": "defender",
"checkpoint": ..., "phase_end": <steps>}`` or ``{"phase": "attacker"}``."""


def claim(args: DefenderArgs, given: Collection[str]) -> Run:
    """The run folder of ``args`` claimed for this process, every argument and every
    ``--attacker-models`` model checked first; nothing is written before."""
    args, folder = open_run(args, given, default_run_name(args.env, args.seed), MAY_CHANGE,
                            SCRIPT)
    validate(args)
    check_models(args)
    return claim_run(args, folder, SCRIPT)


def train_population(run: Run, start: float) -> Path:
    """Play the rounds (continuing where a resumed run stopped), select the run's defender and
    write the report, in the run's claimed folder; returns the defender's path. A run that
    cannot continue is a :class:`RunError`."""
    args, folder = run.args, run.folder
    done, defender, stats = resumed(folder) if args.resume else (0, None, None)
    torch.set_num_threads(args.threads)
    begin_run(run)
    print(f"run folder {folder}")
    for r in range(done, args.rounds):
        defender, stats = play_round(args, folder, r, defender, stats,
                                     stopped_round(folder, r + 1) if r == done else None)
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
    return d_path


def new_model(args: DefenderArgs, env: VecEnv, folder: Path, seed: int) -> PPO:
    """A fresh PPO over sigma (gSDE exploration, Monte-Carlo returns) on the population env."""
    policy_kwargs = {"net_arch": list(args.net_arch), "log_std_init": args.log_std_init}
    if args.policy == "constant":
        policy_kwargs["features_extractor_class"] = ConstantFeatures
    return PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
               n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
               gae_lambda=args.gae_lambda, use_sde=args.use_sde,
               sde_sample_freq=args.sde_sample_freq, seed=seed, device="cpu",
               policy_kwargs=policy_kwargs, tensorboard_log=str(folder / "tb"), verbose=0)


def defender_phase(args: DefenderArgs, model: PPO | None, stats: VecNormalize | None,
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


def attacker_args(args: DefenderArgs, defender_path: Path, here: Path,
                  seed: int) -> tuple[AdversaryArgs, frozenset[str]]:
    """The best response's arguments in the round folder ``here`` (the adversary's recipe and
    defaults, ``--defender rhpc-tuned`` against ``defender_path``; continuing the run an
    interrupt left there), and the fields set here (compared on ``--resume``)."""
    run = here / "attacker"
    given = {"env": attacker_scenario(args), "defender": "rhpc-tuned",
             "defender_model": str(defender_path), "seed": seed,
             "total_timesteps": args.attacker_steps, "num_envs": args.num_envs,
             "n_steps": args.n_steps, "batch_size": args.batch_size, "n_epochs": args.n_epochs,
             "eval_seeds": args.attacker_eval_seeds, "threads": args.threads, "out": str(here),
             "run_name": run.name}
    mode = takeover(run)
    if mode is not None:
        given[mode] = True
    return dataclasses.replace(AdversaryArgs(), **given), frozenset(given)


def attacker_phase(args: DefenderArgs, defender_path: Path, here: Path, seed: int,
                   number: int) -> Path:
    """A fresh best response to the frozen defender
    (:func:`rhpc_env.lab.training.best_response.best_response`) in ``here/attacker/``
    (continuing the one an interrupt stopped); returns its model. An interrupt records the
    phase in :data:`INTERRUPTED` and raises :class:`Interrupted`."""
    attacker, given = attacker_args(args, defender_path, here, seed)
    try:
        return best_response(attacker, given)
    except KeyboardInterrupt as err:
        atomic_write_json(here / INTERRUPTED, {"phase": "attacker"})
        inner = err if isinstance(err, Interrupted) else Interrupted()
        raise Interrupted.of(err, f"round {number}'s attacker phase: {inner}") from None


# --------------------------------------------------------------------------------------------
# Rounds on disk


def rounds(folder: Path) -> list[Path]:
    """The run's round folders, newest first."""
    found = [p for p in (folder / "rounds").glob("round_*") if ROUND.match(p.name)]
    return sorted(found, key=lambda p: int(ROUND.match(p.name)[1]), reverse=True)


def round_folder(folder: Path, r: int) -> Path:
    """Round ``r``'s folder, ``rounds/round_<r>``."""
    return folder / "rounds" / f"round_{r:03d}"


def save_defender(args: DefenderArgs, path: Path, defender: PPO) -> None:
    """The model, its normalization statistics (for resuming and for inference) and its env
    options beside it, atomically."""
    atomic_save_model(defender, path)
    atomic_save_normalization(defender.get_vec_normalize_env(), path)
    with writing(options_path(path)):
        save_options(path, env_options(args), role="defender")


def save_state(folder: Path, r: int, defender: PPO, attacker_path: Path) -> None:
    """``state.json``: the rounds done and the steps of both models."""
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


def population(args: DefenderArgs, folder: Path, done: int) -> dict[str, Path]:
    """The learned attackers after ``done`` rounds: the given ones, then one per round."""
    learned = {label: attacker_file(path) for label, path in args.attacker_models.items()}
    for r in range(1, done + 1):
        learned[f"round_{r}"] = round_folder(folder, r) / "attacker" / "model.zip"
    return learned


def play_round(args: DefenderArgs, folder: Path, r: int, defender: PPO | None,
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


