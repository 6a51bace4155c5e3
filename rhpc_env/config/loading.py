"""YAML to validated dataclasses: :func:`build_dataclass` turns parsed YAML into a dataclass of
the declared types, :func:`scenario_from_dict` and :func:`load_config` build and validate a
scenario (:mod:`rhpc_env.config.schema`).

:func:`build_dataclass` checks the shape and the types only (mappings into dataclasses, lists
into tuples of the declared length, no unknown or removed key, no required field missing, each
scalar of its annotated type, a Literal one of its values), in the one format of
:mod:`rhpc_env.errors` (``dgs[0].p_mw must be a finite number, got str '0.8'``); the ranges
declared beside the fields are checked by whoever owns the object (:func:`~rhpc_env.config.
schema.validate`, :func:`rhpc_env.cyber.attacks.validate_attack`, the training routines). The
file helpers of :mod:`rhpc_env.config.files` are re-exported here.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Union

from rhpc_env.config.fields import Bool, Choice, Float, Int, Rule, Str, join
from rhpc_env.config.files import (
    YAML_SUFFIXES,
    config_dir,
    packaged_names,
    read_yaml,
    resolve_path,
)
from rhpc_env.config.schema import ScenarioConfig, validate
from rhpc_env.errors import refuse

REMOVED_FIELDS = {
    "tertiary.period_steps": "removed: it was validated but never used, the tertiary dispatch "
                             "running once, at the forecast load, its time scale being far "
                             "longer than an episode; delete the key",
}
"""Keys a scenario may no longer set, with what to do instead (a ConfigError names them)."""

TYPE_RULES: dict[Any, Rule] = {float: Float(), int: Int(), str: Str(), bool: Bool()}
"""What a scalar of each annotated type accepts (the ranges come later, from the fields)."""


def build_dataclass(tp: Any, value: Any, path: str = "",
                    label: Callable[[str], str] = lambda name: name) -> Any:
    """Convert YAML data to ``tp`` (a dataclass, scalar, Optional, Literal, tuple or dict type);
    ``label`` turns a field's path into the name an error shows."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return build_dataclass(inner, value, path, label)
    if origin is Literal:
        return Choice(*typing.get_args(tp)).check(label(path), value)
    if origin is tuple:
        return _build_tuple(typing.get_args(tp), value, path, label)
    if origin is dict:
        key_tp, value_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise refuse(label(path), "a mapping", value, wrong_type=True)
        return {build_dataclass(key_tp, k, f"{path} key", label):
                build_dataclass(value_tp, v, f"{path}[{k!r}]", label) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return _build_fields(tp, value, path, label)
    if tp in TYPE_RULES:
        return TYPE_RULES[tp].check(label(path), value)
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # programming error


def _build_tuple(args: tuple[Any, ...], value: Any, path: str,
                 label: Callable[[str], str]) -> tuple[Any, ...]:
    """A tuple of ``args`` (``(T, ...)``: any length) from a YAML list."""
    if not isinstance(value, (list, tuple)):
        raise refuse(label(path), "a list", value, wrong_type=True)
    if len(args) == 2 and args[1] is Ellipsis:
        args = (args[0],) * len(value)
    elif len(value) != len(args):
        raise refuse(label(path), f"a list of {len(args)} items", value)
    return tuple(build_dataclass(a, v, f"{path}[{i}]", label)
                 for i, (a, v) in enumerate(zip(args, value, strict=True)))


def _build_fields(tp: Any, value: Any, path: str, label: Callable[[str], str]) -> Any:
    """The dataclass ``tp`` from a YAML mapping of its fields."""
    if not isinstance(value, dict):
        raise refuse(label(path) or tp.__name__, "a mapping", value, wrong_type=True)
    hints = typing.get_type_hints(tp)
    names = [f.name for f in dataclasses.fields(tp)]
    unknown = sorted(set(value) - set(names), key=str)
    for key in unknown:
        if join(path, str(key)) in REMOVED_FIELDS:
            where = join(path, str(key))
            raise refuse(label(where), f"absent ({REMOVED_FIELDS[where]})", value[key])
    if unknown:
        raise refuse(label(join(path, str(unknown[0]))),
                     f"a key of {path or tp.__name__}, one of {sorted(names)}", unknown[0])
    kwargs = {}
    for f in dataclasses.fields(tp):
        if f.name in value:
            kwargs[f.name] = build_dataclass(hints[f.name], value[f.name], join(path, f.name),
                                             label)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise refuse(label(join(path, f.name)), "set (it has no default)", got="nothing")
    return tp(**kwargs)


def scenario_from_dict(data: Any) -> ScenarioConfig:
    """Build and validate a scenario from plain data (as parsed from YAML)."""
    cfg = build_dataclass(ScenarioConfig, data, "")
    validate(cfg)
    return cfg


def load_config(name_or_path: str | Path = "islanded") -> ScenarioConfig:
    """Load and validate a scenario: a packaged name (``islanded``, ``grid_connected``) or a path.

    A relative ``load.csv_path`` or ``fdi.attack`` YAML path is resolved against the YAML
    file's folder.
    """
    path = resolve_path(name_or_path)
    cfg = scenario_from_dict(read_yaml(path))
    csv = cfg.load.csv_path
    if csv is not None and not Path(csv).is_absolute():
        cfg = dataclasses.replace(
            cfg, load=dataclasses.replace(cfg.load, csv_path=str(path.parent / csv))
        )
    attack = cfg.fdi.attack
    if attack is not None and Path(attack).suffix in YAML_SUFFIXES:
        attack_path = Path(attack) if Path(attack).is_absolute() else path.parent / attack
        if not attack_path.is_file():
            raise refuse("fdi.attack", "a packaged attack or an existing YAML file", attack,
                         got=f"file {str(attack_path)!r}, which does not exist")
        cfg = cfg.replace(fdi=dataclasses.replace(cfg.fdi, attack=str(attack_path)))
    return cfg


__all__ = ["REMOVED_FIELDS", "build_dataclass", "config_dir", "load_config", "packaged_names",
           "read_yaml", "resolve_path", "scenario_from_dict"]
