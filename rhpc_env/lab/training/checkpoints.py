"""Checkpoints of a training run, and its progress bar.

:class:`AtomicCheckpoint`
(an SB3 callback) writes a checkpoint per run after every N steps' rollouts, at the end and,
:meth:`AtomicCheckpoint.save_learned`, when interrupted, pruning only its own;
:func:`load_newest` loads the newest checkpoint that loads for ``--resume``, saying why newer
ones were skipped; :class:`ProgressBar` (tqdm) counts the steps SB3 will run.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from stable_baselines3.common.callbacks import BaseCallback

from rhpc_env.lab.training.runs import RunError
from rhpc_env.lab.training.writes import (
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_json,
    vecnormalize_path,
)

T = TypeVar("T")


CHECKPOINT = re.compile(r"^ckpt_(\d+)\.zip$")


def checkpoints(folder: Path) -> list[Path]:
    """The checkpoints in ``folder``, newest (most steps) first."""
    found = [p for p in Path(folder).glob("ckpt_*.zip") if CHECKPOINT.match(p.name)]
    return sorted(found, key=lambda p: int(CHECKPOINT.match(p.name)[1]), reverse=True)


def note_unreadable(index: Path) -> None:
    """Say so when an index file (``latest.json``, ``state.json``) exists but does not parse:
    resuming scans its folder instead, so it is never needed."""
    try:
        json.loads(index.read_text())
    except FileNotFoundError:
        return
    except ValueError as err:
        print(f"{index} is unreadable ({type(err).__name__}: {err}): scanning its folder")


def load_newest(candidates: list[Path], load: Callable[[Path], T], what: str) -> tuple[T, Path]:
    """``load`` the first of ``candidates`` (newest first) that loads; print which one and why
    the newer ones were skipped; a :class:`RunError` listing every failure if none loads.
    Deletes nothing."""
    skipped = []
    for path in candidates:
        try:
            loaded = load(path)
        except Exception as err:  # a torn or foreign file fails in many ways (zip, pickle, torch)
            skipped.append(f"{path.name} ({type(err).__name__}: {err})".replace("\n", " "))
            continue
        note = f"; skipped newer: {', '.join(skipped)}" if skipped else ""
        print(f"resuming from {path}{note}")
        return loaded, path
    listing = "".join(f"\n  {s}" for s in skipped) or " (there are none)"
    raise RunError(f"cannot resume: no {what} loads{listing}\nnothing was deleted; start a new "
                   f"run (without --resume) or replace this one with --run-name NAME "
                   f"--overwrite")


class AtomicCheckpoint(BaseCallback):
    """Save the model to ``folder/ckpt_<steps>.zip`` (atomically; the ``VecNormalize``
    statistics beside it) at the first rollout boundary after every ``every`` steps and at the
    end of training (``every`` None: only when :meth:`save_learned` asks), then point
    ``folder/latest.json`` at it. Keeps the newest ``keep`` of the checkpoints this callback
    wrote and never deletes any other file.

    Saving between rollouts (after SB3's update) makes a checkpoint a consistent state: its
    weights have learned from every step it counts. :meth:`save_learned` keeps that when
    training stops early."""

    def __init__(self, folder: Path, every: int | None, keep: int = 2) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.every = None if every is None else int(every)
        self.keep = int(keep)
        self.written: list[Path] = []
        self._next = 0
        self._saved_at = 0
        self._learned = 0
        self._collecting = False

    def _on_training_start(self) -> None:
        done = self.model.num_timesteps
        if self.every is not None:
            self._next = (done // self.every + 1) * self.every
        self._saved_at = self._learned = done

    def _on_rollout_start(self) -> None:
        self._learned, self._collecting = self.model.num_timesteps, True
        if self.every is not None and self.model.num_timesteps >= self._next:
            self.save()
            self._next = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_rollout_end(self) -> None:
        self._collecting = False

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.every is not None and self.model.num_timesteps > self._saved_at:
            self.save()

    def save_learned(self) -> Path:
        """The checkpoint of a training stopped early (an interrupt): the weights as they are,
        counting only the steps they have learned from (a rollout cut short is dropped and
        collected again on resume; one stopped in its update counts)."""
        if self._collecting:
            self.model.num_timesteps = self._learned
        return self.save()

    def save(self) -> Path:
        from rhpc_env.policies.loader import normalizer_path

        steps = self.model.num_timesteps
        path = self.folder / f"ckpt_{steps:09d}.zip"
        atomic_save_model(self.model, path)
        norm = self.model.get_vec_normalize_env()
        if norm is not None:
            atomic_save_normalization(norm, path)
        atomic_write_json(self.folder / "latest.json", {"file": path.name, "steps": steps})
        self._saved_at = steps
        if path not in self.written:
            self.written.append(path)
        for old in self.written[:-self.keep]:
            for extra in (old, vecnormalize_path(old), normalizer_path(old)):
                extra.unlink(missing_ok=True)
        self.written = self.written[-self.keep:]
        return path


def planned_timesteps(done: int, target: int, rollout: int) -> int:
    """The step count SB3's on-policy ``learn`` ends at: whole rollouts until ``target``."""
    return done + max(0, -(-(target - done) // rollout)) * rollout


class ProgressBar(BaseCallback):
    """A tqdm bar over the steps this ``learn`` call will actually run (SB3 runs whole
    rollouts, so ``total_timesteps`` rounded up), starting where a resumed run left off. The
    bar and its clock start after the first env step, so the ETA leaves out numba's compile."""

    def __init__(self, desc: str = "training") -> None:
        super().__init__()
        self.desc = desc
        self.bar = None
        self.total = 0
        self._start = 0

    def _on_training_start(self) -> None:
        self._start = self.model.num_timesteps
        rollout = self.model.n_steps * self.model.n_envs
        self.total = planned_timesteps(self._start, self.locals["total_timesteps"], rollout)

    def _on_step(self) -> bool:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, initial=self._start, desc=self.desc, unit="step",
                            dynamic_ncols=True, mininterval=2.0)
        self.bar.update(self.model.num_timesteps - self.bar.n)
        return True

    def _on_training_end(self) -> None:
        self.close()

    def close(self) -> None:
        """Close the bar (at the end of training, or where it stops early)."""
        if self.bar is not None:
            self.bar.close()
