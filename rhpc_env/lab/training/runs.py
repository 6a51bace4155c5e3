"""Run folders: where a run writes, who holds it, and what ``--resume`` continues.

``--out`` is a root; each run writes ``<out>/<run name>/`` and ``<out>/latest.json`` names the
newest run started there. :func:`open_run` (reading only) picks the folder and, on
``--resume``, the run's saved arguments (refusing flags that would change what it computes);
the routine validates them; :func:`claim_run` checks that ``--out`` is writable and takes the
folder's lock, its :data:`RUN_LOCK` ``.rhpc-run.lock`` (:class:`FolderLock`, an ``fcntl.flock``
held for the run's whole life and dropped by the kernel when the process dies, SIGKILL
included), so that two runs never share a folder; :func:`begin_run` then writes it: its
:data:`RUN_MARKER` (``.rhpc-run.json``, the script that runs it), its ``args.json`` and
``latest.json``. A new run takes only a missing or empty folder; ``--overwrite`` replaces only a
run of the same script (:func:`check_run_folder`), never other files. Refusals are a
:class:`RunError` (or :class:`~rhpc_env.atomic.NotWritableError`), raised before anything is
written or deleted.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import json
import os
import re
import shutil
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rhpc_env.atomic import check_writable_folder, remove_stale_temporaries
from rhpc_env.config import ConfigError, build_dataclass
from rhpc_env.lab.training.args import flag
from rhpc_env.lab.training.writes import atomic_write_json, writing

RUN_FLAGS = frozenset({"out", "run_name", "resume", "overwrite"})
"""Fields that say where a run goes, not what it computes: never compared on --resume."""


class RunError(Exception):
    """A run that cannot start as asked; the message says why and what to pass instead."""


RUN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]*$")

RUN_MARKER = ".rhpc-run.json"
"""The file that makes a folder a run folder, ``{"script": "<name>"}``: the training script
(``train/<name>.py``) that started the run, written by :func:`begin_run` before anything else
(``args.json`` alone does not make one)."""


def _check_run_flags(args: Any) -> None:
    """``--out``, ``--run-name``, ``--resume`` and ``--overwrite`` make sense together."""
    if not args.out or Path(args.out).is_file():
        raise RunError(f"--out must be a folder (the root of the run folders), got {args.out!r}")
    if args.run_name is not None and not RUN_NAME.match(args.run_name):
        raise RunError("--run-name must be a folder name of letters, digits, '.', '_' and '-' "
                       f"(not starting with '.' or '-'), got {args.run_name!r}")
    if args.overwrite and args.resume:
        raise RunError("--overwrite and --resume exclude each other")
    if args.overwrite and args.run_name is None:
        raise RunError("--overwrite needs --run-name (a new run gets a new folder)")


def default_run_name(env_id: str, seed: int) -> str:
    """``<env>__seed<seed>__<UTC time>``, e.g. ``RHPC-Islanded-v0__seed0__20250101T120000Z``."""
    now = datetime.datetime.now(datetime.timezone.utc)
    return f"{env_id}__seed{seed}__{now:%Y%m%dT%H%M%SZ}"


def open_run(args: Any, given: Collection[str], run_name: str, may_change: Collection[str],
             script: str) -> tuple[Any, Path]:
    """The run's final arguments and folder; reads only (:func:`claim_run` locks the folder,
    :func:`begin_run` writes it). Validate the returned arguments (on ``--resume`` they are the
    saved ones with the given flags), then claim the folder.

    A new run goes to ``<out>/<--run-name or run_name>`` (an automatic name that exists gets a
    ``-2``, ``-3``... suffix when claimed); the folder must be missing or empty, or hold a run
    of ``train/<script>.py`` with ``--overwrite`` (:func:`check_run_folder`). With
    ``--resume``: the run ``--run-name`` or ``<out>/latest.json`` names, its ``args.json``
    filling every flag not ``given``; a given flag outside ``may_change`` and
    :data:`RUN_FLAGS` that differs from the saved one is refused, listing the differences.
    """
    _check_run_flags(args)
    root = Path(args.out)
    if args.resume:
        if "config" in given:
            raise RunError("--config cannot be combined with --resume: a resumed run keeps the "
                           "arguments in its args.json (pass changed flags explicitly)")
        try:
            folder = root / (args.run_name or latest_run(root))
        except RunError as err:
            raise RunError(f"nothing to resume: {err}; start a run without --resume") from None
        check_run_folder(folder, script, resume=True, overwrite=False)
        return resumed_args(args, given, read_run_args(folder), may_change), folder
    folder = root / (args.run_name or run_name)
    if args.run_name is not None:
        check_run_folder(folder, script, resume=False, overwrite=args.overwrite)
    return args, folder


def run_owner(folder: Path) -> str | None:
    """The script whose run ``folder`` holds (its :data:`RUN_MARKER`; None without one)."""
    try:
        owner = json.loads((folder / RUN_MARKER).read_text())["script"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return owner if isinstance(owner, str) else None


def check_run_folder(folder: Path, script: str, resume: bool, overwrite: bool) -> None:
    """A :class:`RunError` unless ``train/<script>.py`` may use ``folder`` as asked: a new run
    takes a folder that is missing or empty; ``--overwrite`` replaces only a run of the same
    script (its :data:`RUN_MARKER`), never other files; ``--resume`` continues any run but
    another script's (one from before the marker has none)."""
    if folder.exists() and not folder.is_dir():
        raise RunError(f"{folder} is a file, not a run folder")
    owner, ours = run_owner(folder), f"train/{script}.py"
    if resume:
        if owner not in (None, script):
            raise RunError(f"cannot resume {folder}: it holds a run of train/{owner}.py, not of "
                           f"{ours}")
        return
    if not holds_files(folder):
        return
    if owner == script:
        if overwrite:
            return
        raise RunError(f"run folder {folder} already holds a run: pass --resume to continue it "
                       f"or --overwrite to replace it (or another --run-name)")
    if owner is not None:
        held = f"a run of train/{owner}.py"
    elif (folder / "args.json").is_file():
        held = f"a run without its {RUN_MARKER} (from before runs were marked, or not ours)"
    else:
        held = f"files but no run (no {RUN_MARKER})"
    refusal = f"--overwrite replaces only a run of {ours}; " if overwrite else ""
    raise RunError(f"run folder {folder} holds {held}: {refusal}pick another --run-name or "
                   f"--out, or empty the folder yourself")


class FolderLock:
    """An exclusive ``fcntl.flock`` on a lock file, held until :meth:`release`; the kernel drops
    it when the process ends, however it ends (SIGKILL included). The lock file stays empty and
    is never deleted (deleting a lock file that another process has open would let two holders
    in); :meth:`holder` finds the holding process in ``/proc/locks``."""

    def __init__(self, fd: int) -> None:
        self._fd: int | None = fd

    @classmethod
    def take(cls, path: Path) -> FolderLock | None:
        """The lock on ``path`` (created if missing), or None while another holder has it."""
        with writing(path):
            fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        return cls(fd)

    @staticmethod
    def holder(path: Path) -> str:
        """The process that holds the lock on ``path`` ("another process" where
        ``/proc/locks`` does not say)."""
        try:
            st = path.stat()
            locks = Path("/proc/locks").read_text().splitlines()
        except OSError:
            return "another process"
        inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
        pids = [f[4] for f in map(str.split, locks) if f[1:2] == ["FLOCK"] and f[5:6] == [inode]]
        return f"process {pids[0]}" if pids else "another process"

    def release(self) -> None:
        """Drop the lock (closing the file does)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


RUN_LOCK = ".rhpc-run.lock"
"""A run folder's lock file (:class:`FolderLock`), held by the process running there; a folder
that holds nothing else is empty."""


def holds_files(folder: Path) -> bool:
    """Whether ``folder`` holds anything besides its :data:`RUN_LOCK`."""
    return folder.is_dir() and any(p.name != RUN_LOCK for p in folder.iterdir())


@dataclass
class Run:
    """A run folder this process holds (:func:`claim_run`): the run's arguments, its folder,
    the script running it and the folder's lock, released when a ``with run:`` block ends."""

    args: Any
    folder: Path
    script: str
    lock: FolderLock

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc: object) -> None:
        self.lock.release()


def claim_run(args: Any, folder: Path, script: str) -> Run:
    """Take the folder :func:`open_run` chose for this process, before anything is written in
    it or deleted: ``--out`` must accept files (a :class:`NotWritableError` naming it), the
    folder's lock (its :data:`RUN_LOCK`, created with the folder if missing) must be free (a
    :class:`RunError` naming the process that holds it: two runs never share a folder, and a
    running run is neither resumed nor overwritten), and the folder is checked again under the
    lock (:func:`check_run_folder`). An automatic name (no ``--run-name``) that exists moves on
    to the next free suffix."""
    check_writable_folder(folder.parent, "--out")
    if args.run_name is None and not args.resume:
        folder, lock = _new_folder(folder)
    else:
        with writing(folder):
            folder.mkdir(exist_ok=True)
        lock = FolderLock.take(folder / RUN_LOCK)
    if lock is None:
        raise RunError(f"run folder {folder} is in use by {FolderLock.holder(folder / RUN_LOCK)} "
                       f"(it holds {folder / RUN_LOCK}): wait for that run to end, or pick "
                       f"another --run-name")
    try:
        check_run_folder(folder, script, args.resume, args.overwrite)
    except RunError:
        lock.release()
        raise
    return Run(args, folder, script, lock)


def _new_folder(folder: Path) -> tuple[Path, FolderLock]:
    """The first of ``folder``, ``folder-2``, ``folder-3``... that did not exist, created, and
    its lock (``mkdir`` claims a name atomically: two runs started in the same second get two;
    one that a named run locked first is left to it)."""
    n = 1
    while True:
        candidate = folder if n == 1 else folder.with_name(f"{folder.name}-{n}")
        n += 1
        with writing(candidate):
            try:
                candidate.mkdir()
            except FileExistsError:
                continue
        lock = FolderLock.take(candidate / RUN_LOCK)
        if lock is not None:
            return candidate, lock


def begin_run(run: Run) -> None:
    """Write the claimed run's folder: empty it with ``--overwrite`` (a run of the same script,
    :func:`claim_run` checked; its lock stays), clear the temporaries a killed run left in it,
    then write its :data:`RUN_MARKER` and ``args.json`` and point ``<out>/latest.json`` at it,
    each atomically."""
    args, folder = run.args, run.folder
    with writing(folder):
        if args.overwrite:
            for child in folder.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                elif child.name != RUN_LOCK:
                    child.unlink()
        remove_stale_temporaries(folder, recursive=True)  # what a killed run left half-written
    atomic_write_json(folder / RUN_MARKER, {"script": run.script})
    atomic_write_json(folder / "args.json", dataclasses.asdict(args))
    atomic_write_json(folder.parent / "latest.json", {"run": folder.name})


def latest_run(root: Path) -> str:
    """The run ``<root>/latest.json`` names; if it is unreadable or names no folder, the run
    folder whose ``args.json`` was written last (saying so)."""
    index = root / "latest.json"
    try:
        name = json.loads(index.read_text())["run"]
        if RUN_NAME.match(name) and (root / name / "args.json").is_file():
            return name
        problem = f"names {name!r}, which is no run folder with an args.json"
    except FileNotFoundError:
        problem = "does not exist"
    except (ValueError, KeyError, TypeError) as err:
        problem = f"is unreadable ({type(err).__name__}: {err})"
    runs = sorted(root.glob("*/args.json"), key=lambda p: p.stat().st_mtime)
    if not runs:
        raise RunError(f"no run in {root} (no folder there has an args.json)")
    print(f"{index} {problem}: taking the run started last, {runs[-1].parent.name}")
    return runs[-1].parent.name


def read_run_args(folder: Path) -> dict[str, Any]:
    """A run folder's ``args.json``."""
    path = folder / "args.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"cannot resume {folder}: it has no args.json (no run was started "
                       f"there)") from None
    except ValueError as err:
        raise RunError(f"cannot resume {folder}: its args.json is unreadable ({err}); pass "
                       f"--run-name {folder.name} --overwrite to replace the run") from None
    if not isinstance(saved, dict):
        raise RunError(f"cannot resume {folder}: its args.json is not a mapping")
    return saved


def resumed_args(args: Any, given: Collection[str], saved: Mapping[str, Any],
                 may_change: Collection[str]) -> Any:
    """``args`` with every field not ``given`` (and not in :data:`RUN_FLAGS`) taken from
    ``saved``; a :class:`RunError` listing the given fields that differ from ``saved`` and are
    not in ``may_change``."""
    merged, diffs = dataclasses.asdict(args), []
    for name, value in merged.items():
        if name in RUN_FLAGS or name not in saved:
            continue
        ours, theirs = json.dumps(value), json.dumps(saved[name])
        if name not in given:
            merged[name] = saved[name]
        elif ours != theirs and name not in may_change:
            diffs.append(f"  {flag(name)}: run has {theirs}, command line has {ours}")
    if diffs:
        free = ", ".join(flag(n) for n in may_change)
        raise RunError("cannot resume: the command line changes the run's arguments\n"
                       + "\n".join(diffs)
                       + f"\nonly {free} may change on --resume; start a new run for the others")
    try:
        return build_dataclass(type(args), merged, "args.json")
    except ConfigError as err:
        raise RunError(f"cannot resume: {err}") from None


def model_file(path: Path, files: tuple[str, ...]) -> Path | None:
    """The model ``path`` names: itself, the first of ``files`` in it (a run folder) or in the
    run ``latest.json`` names (a root of run folders; a :class:`RunError` when it has none)."""
    if path.is_file():
        return path
    if path.is_dir() and not (path / "args.json").is_file():
        path = path / latest_run(path)
    return next((path / f for f in files if (path / f).is_file()), None)
