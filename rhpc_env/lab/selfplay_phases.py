"""Self-play's phases on disk: per-iteration and per-phase statistics, phase checkpoints, resume.

A run folder (:mod:`rhpc_env.lab.training`'s run folders) holds, after every phase,
``phases/phase_<p>/`` (RLlib's ``save_to_path`` into a hidden temporary folder, renamed when
complete, with the phases' statistics in ``selfplay.json``) and ``state.json``
(:func:`save_phase`). :func:`resume_phase` restores the newest phase that restores (a damaged
one is skipped, and said so); :func:`remove_stale_phase_folders` clears the temporaries a killed
run left.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rhpc_env.atomic import atomic_write_json
from rhpc_env.lab.rllib import ROLES, digests
from rhpc_env.lab.training import load_newest, note_unreadable

PHASE = re.compile(r"^phase_(\d+)$")
"""A complete phase checkpoint's folder name."""


def iteration_stats(result: dict) -> dict:
    """One training iteration's episodes, each role's summed episode return (the callbacks of
    :func:`rhpc_env.lab.rllib.episode_stats_callbacks`), env steps and seconds."""
    runners = result.get("env_runners", {})
    stats = runners.get("selfplay", {})
    sums = stats.get("return_sum", {})
    return {"episodes": int(stats.get("episodes", 0)),
            "return_sum": {role: float(sums.get(role, 0.0)) for role in ROLES},
            "env_steps": int(runners.get("num_env_steps_sampled", 0)),
            "seconds": float(result.get("time_this_iter_s", 0.0))}


def phase_summary(number: int, role: str, iters: list[dict], algo: Any) -> dict:
    """Phase ``number``'s record: its iterations' totals, each role's mean episode reward over
    the episodes it completed (None without one) and the weights' digests after it."""
    episodes = sum(it["episodes"] for it in iters)
    mean = {r: (sum(it["return_sum"][r] for it in iters) / episodes if episodes else None)
            for r in ROLES}
    return {"phase": number, "trained": role, "iterations": len(iters),
            "training_iteration": int(algo.iteration),
            "env_steps": sum(it["env_steps"] for it in iters), "episodes": episodes,
            "mean_episode_reward": mean, "seconds": sum(it["seconds"] for it in iters),
            "weights": digests(algo)}


def phase_folders(folder: Path) -> list[Path]:
    """The run's complete phase checkpoints, newest first."""
    found = [p for p in (folder / "phases").glob("phase_*") if PHASE.match(p.name) and p.is_dir()]
    return sorted(found, key=lambda p: int(PHASE.match(p.name)[1]), reverse=True)


def remove_stale_phase_folders(folder: Path) -> None:
    """Delete the hidden temporary checkpoint folders a killed run left in ``phases/``."""
    for tmp in (folder / "phases").glob(".phase_*"):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)


def save_phase(algo: Any, folder: Path, number: int, history: list[dict], initial: dict) -> Path:
    """RLlib's checkpoint of the algorithm after phase ``number`` into a hidden temporary
    folder beside ``phases/phase_<number>``, with the statistics so far (``selfplay.json``),
    then renamed into place; then ``state.json``."""
    phases = folder / "phases"
    phases.mkdir(parents=True, exist_ok=True)
    final = phases / f"phase_{number:03d}"
    tmp = Path(tempfile.mkdtemp(dir=phases, prefix=f".{final.name}."))
    try:
        algo.save_to_path(str(tmp))
        atomic_write_json(tmp / "selfplay.json", {"phases_done": number, "history": history,
                                                  "initial_weights": initial})
        if final.exists():  # a phase redone after a resume that found it unreadable
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_json(folder / "state.json", {
        "phases_done": number, "phase": f"phases/{final.name}",
        "trained_next": ROLES[number % 2], "training_iteration": int(algo.iteration)})
    return final


def resume_phase(algo: Any, folder: Path) -> tuple[int, list[dict], dict]:
    """Restore ``algo`` from the newest phase checkpoint that restores; (phases done, their
    statistics, the initial weight digests)."""
    note_unreadable(folder / "state.json")

    def load(path: Path) -> tuple[int, list[dict], dict]:
        saved = json.loads((path / "selfplay.json").read_text())
        algo.restore_from_path(str(path))
        return int(PHASE.match(path.name)[1]), saved["history"], saved["initial_weights"]

    (done, history, initial), _ = load_newest(phase_folders(folder), load,
                                              f"phase checkpoint in {folder / 'phases'}")
    print(f"resuming after phase {done} (training iteration {algo.iteration})")
    return done, history, initial
