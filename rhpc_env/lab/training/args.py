"""Training arguments: one frozen dataclass per routine, its defaults the packaged YAML.

Each routine's arguments (:class:`~rhpc_env.lab.training.best_response.AdversaryArgs` and the
others) are a frozen dataclass whose fields declare their allowed values beside them
(:func:`rhpc_env.config.fields.ranged`) and whose defaults are written once, in the packaged
``configs/train/<name>.yaml`` (:func:`yaml_defaults` fills them in; a key missing there or one
without a field stops the import). :func:`parse_args` builds the arguments from those defaults,
``--config`` (another YAML) and the command line, every field a ``--flag`` (an int flag also
takes ``1_000_000`` and ``1e6``: :func:`integer`), then runs the routine's ``validate``: the
field rules (:func:`check` with ``label=flag``: "--num-envs must be an integer in [1, 4096],
got int 0") and the rules across fields below, each raising with
:func:`~rhpc_env.config.fields.refuse`. :func:`fail` exits like argparse (status 2, one line).
"""

from __future__ import annotations

import argparse
import dataclasses
import decimal
import json
import re
import sys
import typing
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from rhpc_env.config import ConfigError, build_dataclass, read_yaml, resolve_path
from rhpc_env.config.fields import Float, Int, check, ranged, refuse
from rhpc_env.envs.core import EnvOptions
from rhpc_env.envs.registration import GYM_IDS

T = TypeVar("T")

# --------------------------------------------------------------------------------------------
# Shared rules

MAX_NUM_ENVS = 4096
"""Most envs of a training run's batched vector env (8,192 sim rows with the twins; each holds
its episode's random draws, about 0.9 MB at 1000 steps)."""

SEED = Int(0, 2**31 - 1)
"""Seeds (numpy's, torch's and the envs', with their offsets) stay well inside 32 bits."""

EVAL_SEEDS = Int(1, also=(Int(high=MAX_NUM_ENVS),))
"""Held-out seeds of one evaluation: they run as one batch of envs
(:func:`rhpc_env.lab.evaluation.evaluate`), bounded as a training batch is."""

THREADS = Int(1, also=(Int(high=1024),))
"""Torch threads (``torch.set_num_threads`` takes any number and fails later)."""

SCALE = Float(0, low_open=True, also=(Float(high=1_000_000),))
"""An env option's scale (``phi_max``, ``sigma_max``): > 0 and small enough that the grid's
states stay in floating point (``phi_max`` 1e300 overflows inside ``step``)."""

WEIGHT = Float(0, also=(Float(high=1_000_000),))
"""A reward weight (``lambda_alarm``, ``energy_cost``) or gain: >= 0, with finite rewards."""

FRACTION = Float(0, 1)
"""A number in [0, 1] (``gae_lambda``, an alarm budget)."""

DISCOUNT = Float(0, 1, low_open=True)
"""A discount or a learning rate: in (0, 1]."""

LOG_STD = Float(-20, 2)
"""The initial log standard deviation of a Gaussian policy."""

MAX_ROLLOUT = 2**22
"""Most steps of one PPO rollout (``--n-steps * --num-envs``): SB3's rollout buffer holds every
step's observation (1.6 GB at this size with 94 values)."""


# --------------------------------------------------------------------------------------------
# Defaults and the command line


def yaml_defaults(config: str) -> Callable[[type[T]], type[T]]:
    """A class decorator (put it under ``@dataclass``): every field's default is its value in
    the packaged ``configs/train/<config>.yaml`` (the rule declared beside it kept); the
    class's ``CONFIG`` names that file. A field the YAML lacks, or a YAML key with no field, is
    a :class:`TypeError` at import: the two agree key for key."""

    def fill(cls: type[T]) -> type[T]:
        path = resolve_path(config, subdir="train")
        values = read_yaml(path) or {}
        hints = typing.get_type_hints(cls)
        names = list(cls.__annotations__)
        if set(values) != set(names):
            raise TypeError(f"{path} and {cls.__name__} disagree: keys "
                            f"{sorted(set(values) ^ set(names))} are in only one of them")
        for name in names:
            value = build_dataclass(hints[name], values[name], f"{path.name}: {name}")
            declared = cls.__dict__.get(name)
            rule = declared.metadata.get("rule") if isinstance(declared, dataclasses.Field) \
                else None
            if isinstance(value, dict):
                setattr(cls, name, ranged(rule=rule, default_factory=lambda v=value: dict(v)))
            else:
                setattr(cls, name, ranged(value, rule))
        cls.CONFIG = config
        return cls

    return fill


def parse_args(cls: type[T], default_config: str, argv: list[str] | None = None,
               description: str | None = None,
               validate: Callable[[Any], None] | None = None) -> T:
    """Build ``cls`` (a dataclass of arguments) from its defaults, ``--config`` (a YAML of
    defaults, ``default_config`` unless given) and the command line, then ``validate`` it; a
    bad value exits with argparse's usage error (status 2)."""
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


def _scalar(tp: Any) -> Callable[[str], Any]:
    """The argparse type of a scalar field (``int | None`` is an int flag)."""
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


def check_fields(args: Any) -> None:
    """Every field rule of ``args``, the field named by its flag."""
    check(args, label=flag)


def fail(message: object) -> NoReturn:
    """Exit like argparse's ``parser.error``: ``<prog>: error: <message>``, status 2."""
    say(f"error: {message}")
    raise SystemExit(2)


def say(line: str) -> None:
    """One line on stderr, after the command's name (as argparse writes its errors)."""
    sys.stderr.write(f"{Path(sys.argv[0]).name}: {line}\n")


# --------------------------------------------------------------------------------------------
# Rules across fields


def check_layers(name: str, sizes: tuple[int, ...]) -> None:
    """Hidden layer sizes: a non-empty list of integers >= 1."""
    if not sizes or any(not isinstance(s, int) or s < 1 for s in sizes):
        raise refuse(flag(name), "a non-empty list of layer sizes >= 1", list(sizes))


def check_rollout(n_steps: int, num_envs: int, batch_size: int) -> None:
    """PPO's rollout, at most :data:`MAX_ROLLOUT` steps, and its mini-batches: ``batch_size``
    must divide the rollout ``n_steps * num_envs`` (SB3 otherwise trains on a truncated last
    mini-batch); SB3 needs ``batch_size > 1``."""
    rollout = n_steps * num_envs
    if rollout > MAX_ROLLOUT:
        raise refuse(f"--n-steps * --num-envs = {n_steps} * {num_envs}",
                     f"<= {MAX_ROLLOUT} (the rollout buffer holds every step)", rollout)
    if 2 <= batch_size <= rollout and rollout % batch_size == 0:
        return
    sizes = [d for d in range(2, rollout + 1) if rollout % d == 0]
    near = sorted(sizes, key=lambda d: (abs(d - batch_size), d))[:2]
    hint = f"(e.g. {' or '.join(map(str, sorted(near)))})" if near else "(none exists)"
    raise refuse("--batch-size", f">= 2 and divide the rollout --n-steps * --num-envs = "
                 f"{n_steps} * {num_envs} = {rollout} {hint}", batch_size)


def check_seed_span(start: str, count: str, args: Any) -> None:
    """Seeds ``args.<start>`` .. ``args.<start> + args.<count> - 1`` (held-out seeds, say)
    stay in :data:`SEED`."""
    last = getattr(args, start) + getattr(args, count) - 1
    if not SEED.admits(last):
        raise refuse(f"{flag(start)} + {flag(count)} - 1", SEED.describe(), last)


def check_choices(name: str, values: tuple[str, ...], allowed: Collection[str]) -> None:
    """A list flag: non-empty, every value one of ``allowed``."""
    if not values or any(v not in allowed for v in values):
        raise refuse(flag(name), f"a non-empty list of values from {sorted(allowed)}",
                     list(values))


def env_mode(env_id: str, view: str) -> str:
    """The scenario of a registered env id of ``view`` (``"Attacker"`` or ``"Defender"``)."""
    ids = [k for k, (_, v) in GYM_IDS.items() if v == view]
    if env_id not in ids:
        raise refuse("--env", f"{'an' if view[0] in 'AE' else 'a'} {view.lower()} view, one of "
                     f"{ids}", env_id)
    return GYM_IDS[env_id][0]


def make_env_options(**options: Any) -> EnvOptions:
    """``EnvOptions(**options)``, its own validation errors naming the flag."""
    try:
        return EnvOptions(**options)
    except ValueError as err:
        name, _, rest = str(err).partition(" ")
        raise ConfigError(f"{flag(name) if name in options else name} {rest}") from None
