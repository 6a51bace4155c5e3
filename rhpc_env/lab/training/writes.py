"""The files a training run writes, atomically, a failure one :class:`WriteError`.

:mod:`rhpc_env.atomic` is the one atomic writer (a temporary file in the same folder, then
``os.replace``: an interrupted run never leaves a torn file); these wrap it so that an OSError
becomes a :class:`WriteError` naming the file, which ends a command with one line
(:func:`rhpc_env.lab.training.interrupts.run_script`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rhpc_env import atomic


class WriteError(Exception):
    """A file of a run that could not be written (a full disk, a folder gone read-only): the
    message names the file and the cause."""


@contextlib.contextmanager
def writing(path: Path) -> Iterator[None]:
    """Turn an OSError inside into a :class:`WriteError` naming ``path`` and the cause."""
    try:
        yield
    except OSError as err:
        raise WriteError(f"cannot write {path}: {err.strerror or err}") from err


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """:func:`rhpc_env.atomic.atomic_write_bytes`, a failure a :class:`WriteError`."""
    with writing(path):
        atomic.atomic_write_bytes(path, data)


def atomic_write_json(path: Path, obj: Any) -> None:
    """:func:`rhpc_env.atomic.atomic_write_json`, a failure a :class:`WriteError`."""
    with writing(path):
        atomic.atomic_write_json(path, obj)


def atomic_save_model(model: Any, path: Path) -> None:
    """``model.save`` to ``path`` (a .zip) atomically; a failure is a :class:`WriteError`."""
    with writing(path):
        atomic.atomic_save(path, model.save, suffix=".zip")


def atomic_save_normalization(venv: Any, model_path: Path) -> None:
    """Save a ``VecNormalize``'s state for resuming (``<stem>.vecnormalize.pkl``) and its
    observation statistics for inference (``<stem>.obs_norm.npz``, read by
    :func:`rhpc_env.policies.load_sb3_policy`), both beside ``model_path``, atomically (a
    failure is a :class:`WriteError`)."""
    import numpy as np

    from rhpc_env.policies.loader import ObsNormalizer, normalizer_path

    with writing(vecnormalize_path(model_path)):
        atomic.atomic_save(vecnormalize_path(model_path), venv.save)
    arrays = ObsNormalizer.from_vec_normalize(venv).to_arrays()

    def write_npz(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    with writing(normalizer_path(model_path)):
        atomic.atomic_save(normalizer_path(model_path), write_npz)


def vecnormalize_path(model_path: Path) -> Path:
    """The ``VecNormalize`` state saved beside ``model_path`` (for resuming)."""
    return model_path.with_name(f"{model_path.stem}.vecnormalize.pkl")
