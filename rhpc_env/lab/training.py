"""Shared pieces of the training scripts in ``train/``: arguments, run folders, checkpoints.

* :func:`parse_args`: a frozen dataclass of arguments whose defaults come from a YAML file in
  ``configs/train/`` (``--config`` picks another), every field a ``--flag`` (``--help`` lists
  them with their defaults; an int flag also takes ``1_000_000`` and ``1e6``, :func:`integer`).
  Each script's ``validate`` (range rules built from :class:`Range` and the ``check_*``
  helpers; :func:`check_model` dry-loads a model argument) raises a :class:`ConfigError`
  naming the flag and its allowed range; :func:`fail` exits with it like argparse (status 2, no
  traceback) before any work.
* Run folders: ``--out`` is a root; each run writes ``<out>/<run name>/`` and
  ``<out>/latest.json`` names the newest run started there. :func:`open_run` (reading only)
  picks the folder and, on ``--resume``, the run's saved arguments (refusing flags that would
  change what it computes); the script validates them; :func:`claim_run` checks that ``--out``
  is writable and takes the folder's lock, its :data:`RUN_LOCK` ``.rhpc-run.lock``
  (:class:`FolderLock`, an ``fcntl.flock`` held for the run's whole life and dropped by the
  kernel when the process dies, SIGKILL included), so that two runs never share a folder;
  :func:`begin_run` then writes it: its :data:`RUN_MARKER` (``.rhpc-run.json``, the script that
  runs it), its ``args.json`` and ``latest.json``. A new run takes only a missing or empty folder;
  ``--overwrite`` replaces only a run of the same script (:func:`check_run_folder`), never
  other files. Refusals are a :class:`RunError` (or :class:`NotWritableError`), raised before
  anything is written or deleted.
* :class:`AtomicCheckpoint` (a checkpoint per run after every N steps' rollouts, at the end and,
  :meth:`AtomicCheckpoint.save_learned`, when interrupted, pruning only its own) and
  :func:`load_newest` (the newest checkpoint that loads, saying why newer ones were skipped) for
  ``--resume``; :class:`ProgressBar` (tqdm) whose total is what SB3 will run.
* :func:`run_script`, each script's ``__main__``: SIGTERM stops a run as Ctrl-C does; the
  scripts then write a checkpoint and raise :class:`Interrupted`, which ends the command with
  one line (``interrupted at 12,345 steps; checkpoint written to ...; continue with
  --resume``) and status 130 (SIGINT) or 143 (SIGTERM); a :class:`WriteError` (a full disk)
  ends it with one line naming the file and the cause, status 1.
* :func:`atomic_save_model` / :func:`atomic_save_normalization`, :func:`atomic_write_json` /
  :func:`atomic_write_bytes` (:mod:`rhpc_env.atomic`'s writers): a temporary file in the same
  folder, then ``os.replace``, so that an interrupted run never leaves a torn file; an OSError
  is a :class:`WriteError` naming the file (:func:`writing`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import decimal
import fcntl
import importlib.util
import json
import math
import os
import re
import shutil
import signal
import sys
import threading
import typing
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, NoReturn, TypeVar

from stable_baselines3.common.callbacks import BaseCallback

from rhpc_env import atomic
from rhpc_env.atomic import (
    NotWritableError,
    atomic_save,
    check_writable_folder,
    remove_stale_temporaries,
)
from rhpc_env.config import ConfigError, build_dataclass, read_yaml, resolve_path
from rhpc_env.envs.core import EnvOptions
from rhpc_env.envs.registration import GYM_IDS

T = TypeVar("T")

# --------------------------------------------------------------------------------------------
# Arguments


def parse_args(cls: type, default_config: str, argv: list[str] | None = None,
               description: str | None = None,
               validate: Callable[[Any], None] | None = None) -> Any:
    """Build ``cls`` (a dataclass of arguments) from its YAML defaults and the command line,
    then ``validate`` it; a bad value exits with argparse's usage error (status 2)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=default_config)
    known, _ = pre.parse_known_args(argv)
    try:
        path = resolve_path(known.config, subdir="train")
        base = dataclasses.asdict(build_dataclass(cls, read_yaml(path) or {}, path.name))
    except ConfigError as err:
        pre.error(f"--config: {err}")
    parser = _parser(cls, default_config, description, base)
    args = vars(parser.parse_args(argv))
    args.pop("config")
    try:
        built = build_dataclass(cls, args, "")
        if validate is not None:
            validate(built)
    except ConfigError as err:  # build_dataclass's messages start with the field's name
        parser.error(re.sub(r"^(\w+)", lambda m: flag(m[1]), str(err)))
    return built


def explicit_flags(cls: type, argv: list[str] | None = None) -> frozenset[str]:
    """The fields of ``cls`` that the command line sets (``"config"`` for ``--config``)."""
    parsed = _parser(cls, "", None, None).parse_args(argv)
    return frozenset(vars(parsed))


def _parser(cls: type, default_config: str, description: str | None,
            defaults: Mapping[str, Any] | None) -> argparse.ArgumentParser:
    """The parser of ``cls``'s flags; with ``defaults`` None every default is suppressed (the
    namespace then holds only the flags given)."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Integer flags also take 1_000_000 or 1e6 (an "
                                            "integral value).")
    parser.add_argument("--config", default=default_config if defaults else argparse.SUPPRESS,
                        help=f"YAML of defaults: a name in configs/train or a path "
                             f"(default {default_config})")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = defaults[f.name] if defaults else argparse.SUPPRESS
        tp = hints[f.name]
        if tp is bool:
            parser.add_argument(flag(f.name), default=default,
                                action=argparse.BooleanOptionalAction,
                                help=f"(default {default})")
        elif typing.get_origin(tp) in (tuple, dict):
            parser.add_argument(flag(f.name), default=default, type=json.loads,
                                help=f"JSON (default {json.dumps(default)})")
        else:
            parser.add_argument(flag(f.name), default=default, type=_scalar(tp),
                                help=f"(default {default})")
    return parser


def _scalar(tp: Any) -> Any:
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    inner = args[0] if args else tp
    if inner is int:
        return integer
    if inner is float:
        return float
    return str


def integer(text: str) -> int:
    """An int flag's value: an integer, also written with underscores or in scientific
    notation when it is integral (``1_000_000``, ``1e6``, ``2.5e5``); argparse names the flag
    in the error for anything else (``1.5``)."""
    try:  # Python's own rules for underscores; Decimal's (exact) for the rest
        value = decimal.Decimal(int(text) if "_" in text else text)
    except (ValueError, decimal.DecimalException):  # an exponent past Decimal's range too
        value = None
    if value is None or not value.is_finite() or value != value.to_integral_value():
        raise argparse.ArgumentTypeError(f"must be an integer (e.g. 1000000, 1_000_000 or "
                                         f"1e6), got {text!r}")
    if value.copy_abs() >= 2**63:
        raise argparse.ArgumentTypeError(f"must be an integer below 2**63 in magnitude, got "
                                         f"{text!r}")
    return int(value)


def flag(name: str) -> str:
    """The command-line flag of an argument field: ``n_steps`` -> ``--n-steps``."""
    return "--" + name.replace("_", "-")


def load_script(path: Path) -> ModuleType:
    """The training script at ``path`` (``train/<name>.py``) as the module ``train_<name>``,
    loaded once per process and shared by whoever asks for it (a script that runs another one,
    as the defender's and the exploitability runs run ``train/adversary.py``)."""
    key = f"train_{Path(path).stem}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module  # dataclasses look their module up there
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[key]
            raise
    return sys.modules[key]


def fail(message: object) -> NoReturn:
    """Exit like argparse's ``parser.error``: ``<prog>: error: <message>``, status 2."""
    _say(f"error: {message}")
    raise SystemExit(2)


def _say(line: str) -> None:
    sys.stderr.write(f"{Path(sys.argv[0]).name}: {line}\n")


# --------------------------------------------------------------------------------------------
# Interrupts and write errors


class Interrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (SIGINT) or SIGTERM (:func:`run_script` turns SIGTERM into
    it); ``str()`` is the line :func:`run_script` says, ``signum`` the signal."""

    def __init__(self, signum: int = signal.SIGINT, message: str | None = None) -> None:
        super().__init__(message)
        self.signum = int(signum)
        self.message = message

    @classmethod
    def of(cls, cause: KeyboardInterrupt, message: str) -> Interrupted:
        """``message`` for the interrupt ``cause`` (a plain KeyboardInterrupt is Ctrl-C's)."""
        return cls(getattr(cause, "signum", signal.SIGINT), message)

    def __str__(self) -> str:
        return self.message or (f"interrupted ({signal.Signals(self.signum).name}) before it "
                                f"could write a checkpoint of the moment; --resume continues "
                                f"from the run's last checkpoint, if it has one")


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


def run_script(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Run a training script's ``main(argv)`` as a command (its ``__main__``): SIGTERM stops it
    as Ctrl-C does, and an interrupt (:class:`Interrupted`: the scripts write a checkpoint
    first) or a :class:`WriteError` ends it with one line on stderr instead of a traceback.
    Returns the exit status: ``main``'s, 128 + the signal's number (130 for Ctrl-C, 143 for
    SIGTERM), or 1 for a write error."""
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return main(argv)
    except (KeyboardInterrupt, SystemError) as err:
        cause = err if isinstance(err, KeyboardInterrupt) else err.__cause__ or err.__context__
        if not isinstance(cause, KeyboardInterrupt):  # a SystemError of its own
            raise
        stop = cause if isinstance(cause, Interrupted) else Interrupted()
        _say(str(stop))
        return 128 + stop.signum
    except WriteError as err:
        _say(f"error: {err}")
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)


def _terminate(signum: int, frame: object) -> None:
    raise Interrupted(signum)


class StopOnSignal(BaseCallback):
    """Inside ``with``, a SIGINT or SIGTERM stops training between two env steps (this callback
    raises :class:`Interrupted` there, or on leaving the block if training ended first): Python
    would raise Ctrl-C's KeyboardInterrupt wherever it lands, and one inside a numba kernel
    surfaces as a SystemError. A second signal raises at once; an ignored signal stays
    ignored; outside the main thread it changes nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.pending: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._note)
        return self

    def __exit__(self, kind: type | None, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        if kind is None and self.pending is not None:
            raise Interrupted(self.pending)

    def _note(self, signum: int, frame: object) -> None:
        if self.pending is not None:
            raise Interrupted(signum)
        self.pending = signum

    def _on_step(self) -> bool:
        if self.pending is not None:
            raise Interrupted(self.pending)
        return True


# --------------------------------------------------------------------------------------------
# Range rules


@dataclass(frozen=True)
class Range:
    """The allowed values of a finite number: ``lo`` and ``hi`` (None: unbounded), each
    inclusive unless ``lo_open`` / ``hi_open``."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        above = self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)
        below = self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)
        return above and below

    def __str__(self) -> str:
        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {self.lo}"
        if self.lo is None:
            return f"{'<' if self.hi_open else '<='} {self.hi}"
        return (f"in {'(' if self.lo_open else '['}{self.lo}, "
                f"{self.hi}{')' if self.hi_open else ']'}")


MAX_NUM_ENVS = 4096
"""Most envs of a training run's batched vector env (8,192 sim rows with the twins; each holds
its episode's random draws, about 0.9 MB at 1000 steps)."""

SEED = Range(0, 2**31 - 1)
"""Seeds (numpy's, torch's and the envs', with their offsets) stay well inside 32 bits."""

Rule = Range | tuple[Range, ...]
"""A numeric argument's allowed values: a :class:`Range`, or several that all hold (what the
value means, then a limit of what runs it), each refused with its own message."""

EVAL_SEEDS: Rule = (Range(1), Range(hi=MAX_NUM_ENVS))
"""Held-out seeds of one evaluation: they run as one batch of envs
(:func:`rhpc_env.lab.evaluation.evaluate`), bounded as a training batch is."""

THREADS: Rule = (Range(1), Range(hi=1024))
"""Torch threads (``torch.set_num_threads`` takes any number and fails later)."""

SCALE: Rule = (Range(0, lo_open=True), Range(hi=1_000_000))
"""An env option's scale (``phi_max``, ``sigma_max``): > 0 and small enough that the grid's
states stay in floating point (``phi_max`` 1e300 overflows inside ``step``)."""

WEIGHT: Rule = (Range(0), Range(hi=1_000_000))
"""A reward weight (``lambda_alarm``, ``energy_cost``) or gain: >= 0, with finite rewards."""

MAX_ROLLOUT = 2**22
"""Most steps of one PPO rollout (``--n-steps * --num-envs``): SB3's rollout buffer holds every
step's observation (1.6 GB at this size with 94 values)."""


def check_ranges(args: Any, rules: Mapping[str, Rule]) -> None:
    """A :class:`ConfigError` naming the first field of ``args`` outside its rule, and the
    range it is outside."""
    for name, rule in rules.items():
        value = getattr(args, name)
        for part in rule if isinstance(rule, tuple) else (rule,):
            if value not in part:
                raise ConfigError(f"{flag(name)} must be {part}, got {value!r}")


def check_layers(name: str, sizes: tuple[int, ...]) -> None:
    """Hidden layer sizes: a non-empty list of integers >= 1."""
    if not sizes or any(not isinstance(s, int) or s < 1 for s in sizes):
        raise ConfigError(f"{flag(name)} must be a non-empty list of layer sizes >= 1, "
                          f"got {list(sizes)}")


def check_rollout(n_steps: int, num_envs: int, batch_size: int) -> None:
    """PPO's rollout, at most :data:`MAX_ROLLOUT` steps, and its mini-batches: ``batch_size``
    must divide the rollout ``n_steps * num_envs`` (SB3 otherwise trains on a truncated last
    mini-batch); SB3 needs ``batch_size > 1``."""
    rollout = n_steps * num_envs
    if rollout > MAX_ROLLOUT:
        raise ConfigError(f"--n-steps * --num-envs must be <= {MAX_ROLLOUT} (the rollout "
                          f"buffer holds every step), got {n_steps} * {num_envs} = {rollout}")
    if 2 <= batch_size <= rollout and rollout % batch_size == 0:
        return
    sizes = [d for d in range(2, rollout + 1) if rollout % d == 0]
    near = sorted(sizes, key=lambda d: (abs(d - batch_size), d))[:2]
    hint = f"(e.g. {' or '.join(map(str, sorted(near)))})" if near else "(none exists)"
    raise ConfigError(f"--batch-size must be >= 2 and divide the rollout --n-steps * --num-envs "
                      f"= {n_steps} * {num_envs} = {rollout} {hint}, got {batch_size}")


def check_seed_span(start: str, count: str, args: Any) -> None:
    """Seeds ``args.<start>`` .. ``args.<start> + args.<count> - 1`` (held-out seeds, say)
    stay in :data:`SEED`."""
    last = getattr(args, start) + getattr(args, count) - 1
    if last not in SEED:
        raise ConfigError(f"{flag(start)} + {flag(count)} - 1 must be {SEED}, got {last}")


def check_choices(name: str, values: tuple[str, ...], allowed: Collection[str]) -> None:
    """A list flag: non-empty, every value one of ``allowed``."""
    bad = [v for v in values if v not in allowed]
    if bad or not values:
        got = repr(bad[0]) if bad else "an empty list"
        raise ConfigError(f"{flag(name)} must list values from {sorted(allowed)}, got {got}")


def env_mode(env_id: str, view: str) -> str:
    """The scenario of a registered env id of ``view`` (``"Attacker"`` or ``"Defender"``)."""
    ids = [k for k, (_, v) in GYM_IDS.items() if v == view]
    if env_id not in ids:
        raise ConfigError(f"--env must be {'an' if view[0] in 'AE' else 'a'} {view.lower()} "
                          f"view, one of {ids}; got {env_id!r}")
    return GYM_IDS[env_id][0]


def make_env_options(**options: Any) -> EnvOptions:
    """``EnvOptions(**options)``, its own validation errors naming the flag."""
    try:
        return EnvOptions(**options)
    except ValueError as err:
        name, _, rest = str(err).partition(" ")
        raise ConfigError(f"{flag(name) if name in options else name} {rest}") from None


# --------------------------------------------------------------------------------------------
# Run folders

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


def model_file(path: Path, files: tuple[str, ...]) -> Path | None:
    """The model ``path`` names: itself, the first of ``files`` in it (a run folder) or in the
    run ``latest.json`` names (a root of run folders; a :class:`RunError` when it has none)."""
    if path.is_file():
        return path
    if path.is_dir() and not (path / "args.json").is_file():
        path = path / latest_run(path)
    return next((path / f for f in files if (path / f).is_file()), None)


def check_model(path: Path, role: str, modes: Collection[str], options: EnvOptions, what: str,
                episode_steps: int | None = None) -> None:
    """A :class:`ConfigError` naming ``what`` (its flag and label) unless the trained model
    ``path`` can play ``role`` in each scenario of ``modes``: SB3 loads it, the files it needs
    lie beside it (:func:`rhpc_env.lab.evaluation.model_sidecars`: its env options and observation
    statistics) and it was trained as ``role`` in spaces of the size that role has there
    (:func:`rhpc_env.lab.evaluation.check_model_fits`; ``options``: the other role's env options,
    ``episode_steps`` the episodes'). A dry run of what the training or evaluation will load,
    made before any work."""
    from rhpc_env.lab.evaluation import Matchup, check_model_fits, matchup_core, model_sidecars
    from rhpc_env.policies.loader import load_sb3_policy

    try:
        policy = load_sb3_policy(path)
    except Exception as err:  # what zipfile, SB3 or torch raise for a file that is no model
        raise ConfigError(f"{what}: {path} is not an SB3 model that loads "
                          f"({type(err).__name__}: {err})".replace("\n", " ")) from None
    try:
        missing = [p.name for p in model_sidecars(path) if not p.is_file()]
    except ValueError as err:  # an env options file that is no JSON
        raise ConfigError(f"{what}: the env options beside {path} do not read ({err})") from None
    if missing:
        raise ConfigError(f"{what}: {path} has no {' or '.join(missing)} beside it (the training "
                          f"scripts write them with the model: copy them along)")
    for mode in modes:
        matchup = Matchup(mode, "rhpc", "none", **{f"{role}_model": str(path)})
        core = matchup_core(matchup, 1, options, episode_steps)
        try:
            check_model_fits(policy, core, role, path)
        except ValueError as err:
            raise ConfigError(f"{what}: {err}") from None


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


# --------------------------------------------------------------------------------------------
# Models, checkpoints, progress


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
        atomic_save(path, model.save, suffix=".zip")


def atomic_save_normalization(venv: Any, model_path: Path) -> None:
    """Save a ``VecNormalize``'s state for resuming (``<stem>.vecnormalize.pkl``) and its
    observation statistics for inference (``<stem>.obs_norm.npz``, read by
    :func:`rhpc_env.policies.load_sb3_policy`), both beside ``model_path``, atomically (a
    failure is a :class:`WriteError`)."""
    import numpy as np

    from rhpc_env.policies.loader import ObsNormalizer, normalizer_path

    with writing(vecnormalize_path(model_path)):
        atomic_save(vecnormalize_path(model_path), venv.save)
    arrays = ObsNormalizer.from_vec_normalize(venv).to_arrays()

    def write_npz(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    with writing(normalizer_path(model_path)):
        atomic_save(normalizer_path(model_path), write_npz)


def vecnormalize_path(model_path: Path) -> Path:
    return model_path.with_name(f"{model_path.stem}.vecnormalize.pkl")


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


__all__ = [
    "EVAL_SEEDS", "MAX_NUM_ENVS", "MAX_ROLLOUT", "RUN_LOCK", "RUN_MARKER", "SCALE", "SEED",
    "THREADS", "WEIGHT", "AtomicCheckpoint", "FolderLock", "Interrupted", "NotWritableError",
    "ProgressBar", "Range", "Rule", "Run", "RunError", "StopOnSignal", "WriteError",
    "atomic_save_model", "atomic_save_normalization", "atomic_write_bytes",
    "atomic_write_json", "begin_run", "check_choices", "check_layers", "check_model",
    "check_ranges", "check_rollout", "check_run_folder", "check_seed_span", "checkpoints",
    "claim_run", "default_run_name", "env_mode", "explicit_flags", "fail", "flag",
    "holds_files", "integer", "latest_run", "load_newest", "load_script", "make_env_options",
    "model_file",
    "note_unreadable", "open_run", "parse_args", "planned_timesteps", "read_run_args",
    "resumed_args", "run_owner", "run_script", "vecnormalize_path", "writing",
]
