"""Atomic file writes: a temporary file in the target's folder, then ``os.replace``.

The package's one atomic writer: the training library (:mod:`rhpc_env.lab.training.writes`)
wraps it only to turn an OSError into a ``WriteError`` naming the file.

An interrupted run (a crash, a kill) leaves either the old file or the new one, never a torn
one, and at most a hidden temporary file (``.<name>.<8 random characters>[suffix]``) behind, which
:func:`remove_stale_temporaries` clears when a run resumes in that folder.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_save(path: Path, save: Callable[[str], None], suffix: str = "") -> None:
    """Call ``save(tmp_path)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        save(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}(\.[^.]+)?$")
"""The names :func:`atomic_save` gives its temporaries (``tempfile.mkstemp``'s 8 characters)."""


def remove_stale_temporaries(folder: Path, recursive: bool = False) -> list[Path]:
    """Delete the temporaries an interrupted :func:`atomic_save` left in ``folder`` (and, with
    ``recursive``, in its subfolders; call it only where no other process is writing); returns
    what was deleted."""
    folder = Path(folder)
    found = folder.rglob(".*") if recursive else folder.glob(".*")
    stale = [f for f in found if f.is_file() and _TEMPORARY.match(f.name)]
    for f in stale:
        f.unlink(missing_ok=True)
    return stale


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_save(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=float) + "\n").encode())


def check_writable_folder(folder: Path, what: str) -> None:
    """Raise :class:`NotWritableError` naming ``what`` (a flag such as ``--out``) unless
    ``folder`` (created if missing) accepts a file; probes with a temporary file that is
    removed at once. Call it before any work, so that a read-only or missing
    output folder is refused up front instead of after the results are computed."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".write-probe.")
        os.close(fd)
        Path(tmp).unlink()
    except OSError as err:
        raise NotWritableError(f"{what}: cannot write into {folder} ({err.strerror or err})") \
            from None


class NotWritableError(Exception):
    """An output folder that does not accept files; the message names the flag and the folder."""
