"""Shared pieces of the training scripts in ``train/``: arguments, atomic files, SB3 callbacks.

* :func:`parse_args`: a frozen dataclass of arguments whose defaults come from a YAML file in
  ``configs/train/`` (``--config`` picks another), every field a ``--flag`` (``--help`` lists
  them with their defaults); unknown YAML keys or wrong types are a :class:`ConfigError`.
* :func:`atomic_save_model` / :func:`atomic_save_normalization` (and :mod:`rhpc_env.atomic`'s
  writers, re-exported): a temporary file in the same folder, then ``os.replace``, so that an
  interrupted run never leaves a torn file.
* :class:`ProgressBar` (tqdm) and :class:`AtomicCheckpoint` (every N steps, with ``latest.json``
  naming the newest checkpoint, and the ``VecNormalize`` statistics beside it) as
  Stable-Baselines3 callbacks; :func:`latest_checkpoint` finds it again for ``--resume``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from rhpc_env.atomic import (
    atomic_save,
    atomic_write_bytes,
    atomic_write_json,
    remove_stale_temporaries,
)
from rhpc_env.config import ConfigError, build_dataclass, read_yaml, resolve_path


def parse_args(cls: type, default_config: str, argv: list[str] | None = None,
               description: str | None = None) -> Any:
    """Build ``cls`` (a dataclass of arguments) from its YAML defaults and the command line."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=default_config)
    known, _ = pre.parse_known_args(argv)
    path = resolve_path(known.config, subdir="train")
    base = build_dataclass(cls, read_yaml(path) or {}, path.name)
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=default_config,
                        help=f"YAML of defaults: a name in configs/train or a path "
                             f"(default {default_config})")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = getattr(base, f.name)
        tp = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        if tp is bool:
            parser.add_argument(flag, default=default, action=argparse.BooleanOptionalAction,
                                help=f"(default {default})")
        elif typing.get_origin(tp) in (tuple, dict):
            parser.add_argument(flag, default=default, type=json.loads,
                                help=f"JSON (default {json.dumps(default)})")
        else:
            parser.add_argument(flag, default=default, type=_scalar(tp),
                                help=f"(default {default})")
    args = vars(parser.parse_args(argv))
    args.pop("config")
    try:
        return build_dataclass(cls, args, "arguments")
    except ConfigError as err:
        parser.error(str(err))


def _scalar(tp: Any) -> Any:
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    inner = args[0] if args else tp
    if inner is int:
        return int
    if inner is float:
        return float
    return str


def atomic_save_model(model: Any, path: Path) -> None:
    """``model.save`` to ``path`` (a .zip) atomically."""
    atomic_save(path, model.save, suffix=".zip")


def atomic_save_normalization(venv: Any, model_path: Path) -> None:
    """Save a ``VecNormalize``'s state for resuming (``<stem>.vecnormalize.pkl``) and its
    observation statistics for inference (``<stem>.obs_norm.npz``, read by
    :func:`agents.load_sb3_policy`), both beside ``model_path``, atomically."""
    import numpy as np

    from agents.loader import ObsNormalizer, normalizer_path

    atomic_save(vecnormalize_path(model_path), venv.save)
    arrays = ObsNormalizer.from_vec_normalize(venv).to_arrays()

    def write_npz(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_save(normalizer_path(model_path), write_npz)


def vecnormalize_path(model_path: Path) -> Path:
    return model_path.with_name(f"{model_path.stem}.vecnormalize.pkl")


def latest_checkpoint(folder: Path) -> Path | None:
    """The checkpoint ``latest.json`` in ``folder`` names, if it and the file exist."""
    index = folder / "latest.json"
    if not index.is_file():
        return None
    path = folder / json.loads(index.read_text())["file"]
    return path if path.is_file() else None


class ProgressBar(BaseCallback):
    """A tqdm bar over the run's total steps (resumed runs start where they left off)."""

    def __init__(self, total: int, desc: str = "training") -> None:
        super().__init__()
        self.total = total
        self.desc = desc
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=self.total, initial=self.model.num_timesteps, desc=self.desc,
                        unit="step", dynamic_ncols=True, mininterval=2.0)

    def _on_step(self) -> bool:
        self.bar.update(self.model.num_timesteps - self.bar.n)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class AtomicCheckpoint(BaseCallback):
    """Save the model every ``every`` steps to ``folder/ckpt_<steps>.zip`` (atomically), then
    point ``folder/latest.json`` at it (atomically); keep the newest ``keep`` checkpoints."""

    def __init__(self, folder: Path, every: int, keep: int = 2) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.every = int(every)
        self.keep = int(keep)
        self._next = None

    def _on_training_start(self) -> None:
        done = self.model.num_timesteps
        self._next = (done // self.every + 1) * self.every
        if self.folder.is_dir():  # a killed run may have left a half-written checkpoint
            remove_stale_temporaries(self.folder)

    def _on_step(self) -> bool:
        if self.model.num_timesteps >= self._next:
            self.save()
            self._next += self.every
        return True

    def save(self) -> Path:
        steps = self.model.num_timesteps
        path = self.folder / f"ckpt_{steps:09d}.zip"
        atomic_save_model(self.model, path)
        norm = self.model.get_vec_normalize_env()
        if norm is not None:
            atomic_save_normalization(norm, path)
        atomic_write_json(self.folder / "latest.json", {"file": path.name, "steps": steps})
        for old in sorted(self.folder.glob("ckpt_*.zip"))[:-self.keep]:
            for extra in old.parent.glob(f"{old.stem}.*"):
                extra.unlink(missing_ok=True)
        return path


__all__ = [
    "AtomicCheckpoint", "ProgressBar", "atomic_save_model", "atomic_save_normalization",
    "atomic_write_bytes", "atomic_write_json", "latest_checkpoint", "parse_args",
    "vecnormalize_path",
]
