"""Shared pieces of the training scripts in ``train/``: arguments, run folders, checkpoints.

* :func:`parse_args`: a frozen dataclass of arguments whose defaults come from a YAML file in
  ``configs/train/`` (``--config`` picks another), every field a ``--flag`` (``--help`` lists
  them with their defaults). Each script's ``validate`` (range rules built from :class:`Range`
  and the ``check_*`` helpers) raises a :class:`ConfigError` naming the flag and its allowed
  range; :func:`fail` exits with it like argparse (status 2, no traceback) before any work.
* Run folders (:func:`open_run`, :func:`begin_run`): ``--out`` is a root; each run writes
  ``<out>/<run name>/`` with its ``args.json``, and ``<out>/latest.json`` names the newest run
  started there. A new run never writes into a folder that holds anything (``--overwrite``
  replaces it); ``--resume`` continues the run ``latest.json`` (or ``--run-name``) names with
  its saved arguments, and refuses flags that would change what it computes. Refusals are a
  :class:`RunError`, raised before anything is written.
* :class:`AtomicCheckpoint` (a checkpoint per run after every N steps' rollouts and at the end,
  pruning only its own) and :func:`load_newest` (the newest checkpoint that loads, saying why
  newer ones were skipped) for ``--resume``; :class:`ProgressBar` (tqdm) whose total is what
  SB3 will run.
* :func:`atomic_save_model` / :func:`atomic_save_normalization` (and :mod:`rhpc_env.atomic`'s
  writers, re-exported): a temporary file in the same folder, then ``os.replace``, so that an
  interrupted run never leaves a torn file.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import json
import math
import re
import shutil
import sys
import typing
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, NoReturn, TypeVar

from stable_baselines3.common.callbacks import BaseCallback

from rhpc_env.atomic import (
    atomic_save,
    atomic_write_bytes,
    atomic_write_json,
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
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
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
        return int
    if inner is float:
        return float
    return str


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
    sys.stderr.write(f"{Path(sys.argv[0]).name}: error: {message}\n")
    raise SystemExit(2)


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


def check_ranges(args: Any, rules: Mapping[str, Range]) -> None:
    """A :class:`ConfigError` naming the first field of ``args`` outside its rule's range."""
    for name, rule in rules.items():
        value = getattr(args, name)
        if value not in rule:
            raise ConfigError(f"{flag(name)} must be {rule}, got {value!r}")


def check_layers(name: str, sizes: tuple[int, ...]) -> None:
    """Hidden layer sizes: a non-empty list of integers >= 1."""
    if not sizes or any(not isinstance(s, int) or s < 1 for s in sizes):
        raise ConfigError(f"{flag(name)} must be a non-empty list of layer sizes >= 1, "
                          f"got {list(sizes)}")


def check_rollout(n_steps: int, num_envs: int, batch_size: int) -> None:
    """PPO's mini-batches: ``batch_size`` must divide the rollout ``n_steps * num_envs`` (SB3
    otherwise trains on a truncated last mini-batch); SB3 needs ``batch_size > 1``."""
    rollout = n_steps * num_envs
    if 2 <= batch_size <= rollout and rollout % batch_size == 0:
        return
    sizes = [d for d in range(2, rollout + 1) if rollout % d == 0]
    near = sorted(sizes, key=lambda d: (abs(d - batch_size), d))[:2]
    hint = f"(e.g. {' or '.join(map(str, sorted(near)))})" if near else "(none exists)"
    raise ConfigError(f"--batch-size must be >= 2 and divide the rollout --n-steps * --num-envs "
                      f"= {n_steps} * {num_envs} = {rollout} {hint}, got {batch_size}")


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


def open_run(args: Any, given: Collection[str], run_name: str,
             may_change: Collection[str]) -> tuple[Any, Path]:
    """The run's final arguments and folder; writes nothing (:func:`begin_run` does). Validate
    the returned arguments: on ``--resume`` they are the saved ones with the given flags.

    A new run goes to ``<out>/<--run-name or run_name>``, which must be empty unless
    ``--overwrite``; an automatic name that exists gets a ``-2``, ``-3``... suffix. With
    ``--resume``: the run ``--run-name`` or ``<out>/latest.json`` names, its ``args.json``
    filling every flag not ``given``; a given flag outside ``may_change`` and :data:`RUN_FLAGS`
    that differs from the saved one is refused, listing the differences.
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
        return resumed_args(args, given, read_run_args(folder), may_change), folder
    if args.run_name is None:
        folder, n = root / run_name, 1
        while folder.exists():
            n += 1
            folder = root / f"{run_name}-{n}"
        return args, folder
    folder = root / args.run_name
    if folder.exists() and not folder.is_dir():
        raise RunError(f"--run-name: {folder} is a file, not a run folder")
    if folder.is_dir() and any(folder.iterdir()) and not args.overwrite:
        raise RunError(f"run folder {folder} already holds a run: pass --resume to continue it "
                       f"or --overwrite to replace it (or another --run-name)")
    return args, folder


def begin_run(args: Any, folder: Path) -> None:
    """Create the run folder (``--overwrite``: replace it; a new automatic name must not exist,
    so that two runs started in the same second do not share one), clear the temporaries a
    killed run left in it, write its ``args.json`` and point ``<out>/latest.json`` at it,
    atomically."""
    if args.overwrite and folder.is_dir():
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=args.resume or args.run_name is not None)
    remove_stale_temporaries(folder, recursive=True)  # what a killed run left half-written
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


def atomic_save_model(model: Any, path: Path) -> None:
    """``model.save`` to ``path`` (a .zip) atomically."""
    atomic_save(path, model.save, suffix=".zip")


def atomic_save_normalization(venv: Any, model_path: Path) -> None:
    """Save a ``VecNormalize``'s state for resuming (``<stem>.vecnormalize.pkl``) and its
    observation statistics for inference (``<stem>.obs_norm.npz``, read by
    :func:`agents.load_sb3_policy`), both beside ``model_path``, atomically."""
    import numpy as np

    from rhpc_env.policies.loader import ObsNormalizer, normalizer_path

    atomic_save(vecnormalize_path(model_path), venv.save)
    arrays = ObsNormalizer.from_vec_normalize(venv).to_arrays()

    def write_npz(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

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
    end of training, then point ``folder/latest.json`` at it. Keeps the newest ``keep`` of the
    checkpoints this callback wrote and never deletes any other file.

    Saving between rollouts (after SB3's update) makes a checkpoint a consistent state: its
    weights have learned from every step it counts."""

    def __init__(self, folder: Path, every: int, keep: int = 2) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.every = int(every)
        self.keep = int(keep)
        self.written: list[Path] = []
        self._next = 0
        self._saved_at = 0

    def _on_training_start(self) -> None:
        done = self.model.num_timesteps
        self._next = (done // self.every + 1) * self.every
        self._saved_at = done

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps >= self._next:
            self.save()
            self._next = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.model.num_timesteps > self._saved_at:
            self.save()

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
        if self.bar is not None:
            self.bar.close()


def announce_compile() -> None:
    """Say, before the first env of a process is built, that numba may compile first."""
    from rhpc_env.envs import kernels

    if not kernels.rewards.signatures:  # nothing compiled or loaded from the cache yet
        print("building the envs: numba compiles their kernels on the first run (about 30 s; "
              "cached afterwards)", flush=True)


__all__ = [
    "MAX_NUM_ENVS", "SEED", "AtomicCheckpoint", "ProgressBar", "Range", "RunError",
    "announce_compile",
    "atomic_save_model", "atomic_save_normalization", "atomic_write_bytes", "atomic_write_json",
    "begin_run", "check_choices", "check_layers", "check_ranges", "check_rollout",
    "checkpoints", "default_run_name", "env_mode", "explicit_flags", "fail",
    "flag", "latest_run", "load_newest", "load_script", "make_env_options", "model_file",
    "note_unreadable",
    "open_run",
    "parse_args", "planned_timesteps", "read_run_args", "resumed_args", "vecnormalize_path",
]
