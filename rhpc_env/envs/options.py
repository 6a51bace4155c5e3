"""The env options and their validation: what every front end's keyword arguments may be.

Owns :class:`EnvOptions` (each option's range declared beside it, checked by the one validator
:func:`rhpc_env.config.fields.check`: a wrong type is a ``ConfigTypeError``, a value out of range
a ``ConfigError``, both "NAME must be ALLOWED, got TYPE VALUE"), the rules across values
(:func:`check_attacks`, :func:`check_links`, and the scenario-dependent ones of
:func:`resolve_config`, through :func:`rhpc_env.config.fields.refuse`), the removed options, and
the arguments beside the options: ``info`` (:func:`check_info_mode`) and ``reset(options=...)``
(:func:`reset_options`).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium import logger

from rhpc_env.config import MAX_EPISODE_STEPS, ScenarioConfig
from rhpc_env.config.fields import Bool, Choice, Float, Int, check, ranged, refuse
from rhpc_env.cyber.attacks import list_attacks
from rhpc_env.envs.spec import INJECTION_FORMS, PHI_CAP
from rhpc_env.envs.suite import NONE

USE_CONFIG = "config"
"""``compromised_links``' default: the scenario's ``fdi.links``."""
OPTION_LIMIT = 1e6
"""Upper end of the float options' ranges but ``phi_max``'s (``sigma_max``, the reward costs,
``freq_scale_hz``): far above any useful value, and low enough that nothing derived from them
overflows inside ``step``."""
OPTION_FLOOR = 1e-6
"""Lower end of the positive float options' ranges (``phi_max``, ``sigma_max``,
``freq_scale_hz``), whose reciprocals the step uses."""
RESET_OPTIONS = ("attack",)
"""The keys of ``reset(options=...)`` the core reads (the vector envs add ``reset_mask``)."""
INFO_MODES = ("full", "flat", "minimal")
"""The front ends' ``info`` argument: "full" the nested dict of the spec, "flat" the same content
one level deep with only numbers and numpy arrays (keys ``"grid.vm_pu"``, ``"reward_terms.band"``,
``"attack_id"``), "minimal" an empty dict (the cheapest)."""
REMOVED_OPTIONS = {
    "rate_form": "pass injection_form='rate' (rate_form=True) or 'direct'",
    "blas_threads": "nothing in reset or step calls BLAS any more (the LSTM and the power flow "
                    "are compiled), so there is nothing to limit: drop the argument",
}
"""Env options that no longer exist, with what to pass instead."""
LINKS_ALLOWED = "'config', None or a list of (sender, receiver) pairs of DG names"


def check_info_mode(mode: Any) -> str:
    """``mode`` if it is one of :data:`INFO_MODES`, else a ConfigError naming them."""
    return Choice(*INFO_MODES).check("info", mode)


def check_attacks(value: Any) -> str | tuple[str, ...] | None:
    """The ``attacks`` option: None, ``"suite"``, or one attack or a non-empty list of attacks,
    each ``"none"``, a packaged name (:func:`rhpc_env.cyber.attacks.list_attacks`) or the path of
    an existing YAML file; else a ConfigTypeError or ConfigError naming the option (and the
    item of a list) and what it allows."""
    if value is None or (isinstance(value, str) and value == "suite"):
        return value
    names = (value,) if isinstance(value, str) else value
    packaged = list_attacks()
    one = f"'none', a packaged attack {packaged} or a YAML file"
    if not isinstance(names, (list, tuple)) or not names or not all(
            isinstance(n, str) for n in names):
        raise refuse("attacks", f"None, 'suite', {one}, or a non-empty list of these (without "
                     "'suite')", value, wrong_type=True)
    for k, name in enumerate(names):
        where = "attacks" if isinstance(value, str) else f"attacks[{k}]"
        if Path(name).suffix in (".yaml", ".yml"):
            if not Path(name).is_file():
                raise refuse(where, "the path of an existing YAML file", name)
        elif name != NONE and name not in packaged:
            raise refuse(where, one, name)
    return str(value) if isinstance(value, str) else tuple(str(n) for n in names)


def check_links(value: Any) -> Any:
    """The ``compromised_links`` option: ``"config"``, None, or a list of (sender, receiver)
    pairs of two different DG names, returned as a tuple of tuples (the names are checked
    against the scenario by :func:`resolve_config`); else a ConfigTypeError or ConfigError."""
    if value is None or (isinstance(value, str) and value == USE_CONFIG):
        return value
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise refuse("compromised_links", LINKS_ALLOWED, value, wrong_type=True)
    pairs = []
    for k, pair in enumerate(value):
        if not (isinstance(pair, (list, tuple, np.ndarray)) and len(pair) == 2
                and all(isinstance(end, str) for end in pair)):
            raise refuse("compromised_links", LINKS_ALLOWED, value, wrong_type=True)
        if pair[0] == pair[1]:
            raise refuse(f"compromised_links[{k}]", "a (sender, receiver) pair of two "
                         "different DGs", pair)
        pairs.append((str(pair[0]), str(pair[1])))
    return tuple(pairs)


@dataclass(frozen=True)
class EnvOptions:
    """Keyword options shared by every front end (see the ParallelEnv docstring, "Arguments").

    Checked at construction (the rule beside each field, :func:`check_attacks`,
    :func:`check_links`): a value of the wrong type is a ConfigTypeError (a TypeError), one out
    of its range a ConfigError (a ValueError), each naming the option and what it allows; numpy
    scalars are stored as Python ones."""

    predictor: str | None = ranged(None, Choice("hold", "lstm", optional=True))
    attacks: str | tuple[str, ...] | None = None
    compromised_links: Any = USE_CONFIG
    per_node: int | None = ranged(None, Int(0, optional=True))
    episode_steps: int | None = ranged(None, Int(1, MAX_EPISODE_STEPS, optional=True))
    phi_max: float = ranged(1.0, Float(OPTION_FLOOR, PHI_CAP))  # the cap on the injection
    injection_form: Literal["direct", "rate", "hold"] = ranged(
        "direct", Choice(*INJECTION_FORMS))
    knowledge: Literal["links", "full"] = ranged("links", Choice("links", "full"))
    sigma_max: float = ranged(10.0, Float(OPTION_FLOOR, OPTION_LIMIT))
    sigma_per_node: bool = ranged(False, Bool())
    lambda_alarm: float = ranged(0.1, Float(0.0, OPTION_LIMIT))
    energy_cost: float = ranged(0.01, Float(0.0, OPTION_LIMIT))
    false_alarm_cost: float = ranged(0.1, Float(0.0, OPTION_LIMIT))
    freq_scale_hz: float = ranged(0.1, Float(OPTION_FLOOR, OPTION_LIMIT))
    twin: bool | None = ranged(None, Bool(optional=True))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> EnvOptions:
        """The options from an env constructor's keyword arguments; an unknown name is a
        TypeError listing the options (and the closest one, for a typo)."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in kwargs:
            if key in REMOVED_OPTIONS:
                raise TypeError(f"got an unexpected keyword argument {key!r}: the env option "
                                f"{key!r} was removed; {REMOVED_OPTIONS[key]}")
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                # Python's own wording first: libraries that probe optional keywords (TorchRL's
                # GymEnv passes frameskip) match "unexpected keyword argument '<name>'".
                raise TypeError(f"got an unexpected keyword argument {key!r}: unknown env option "
                                f"{key!r}{hint}; the options are {names}")
        return cls(**kwargs)

    def __post_init__(self) -> None:
        check(self)
        object.__setattr__(self, "attacks", check_attacks(self.attacks))
        object.__setattr__(self, "compromised_links", check_links(self.compromised_links))


def resolve_config(cfg: ScenarioConfig, options: EnvOptions) -> ScenarioConfig:
    """The scenario with the options that change it applied (validated).

    The options that depend on the scenario are checked here, each error naming the option:
    ``compromised_links`` must name the scenario's DGs and ``per_node`` must not exceed its
    ``fdi.f`` (the f-local bound). ``fdi.attack`` is cleared: scripted attacks are run by the
    core's :class:`~rhpc_env.envs.suite.AttackSuite` (whose names
    :func:`rhpc_env.envs.suite.resolve_attack_names` takes from the scenario before this).
    """
    fdi = cfg.fdi
    names = [dg.name for dg in cfg.dgs]
    if options.compromised_links != USE_CONFIG:
        for k, (src, dst) in enumerate(options.compromised_links or ()):
            if src not in names or dst not in names:
                raise refuse(f"compromised_links[{k}]", f"a pair of DGs of the scenario, {names}",
                             (src, dst))
        fdi = dataclasses.replace(fdi, links=options.compromised_links)
    if options.per_node is not None:
        if options.per_node > fdi.f:
            raise refuse("per_node", f"an integer in [0, {fdi.f}] (the scenario's fdi.f: the "
                         "f-local bound of compromised links per receiver) or None",
                         options.per_node)
        fdi = dataclasses.replace(fdi, per_node=options.per_node)
    changes: dict[str, Any] = {"fdi": dataclasses.replace(fdi, attack=None)}
    if options.episode_steps is not None:
        changes["episode_steps"] = options.episode_steps
    return cfg.replace(**changes)


def reset_options(options: Any, allowed: Sequence[str]) -> dict[str, Any]:
    """``reset(options=...)`` as a dict: None -> {}; anything but a mapping is a TypeError.

    An unknown key close to an allowed one (a typo, ``"atack"``) is a ValueError naming both;
    any other unknown key is ignored with a warning (PettingZoo's API test passes
    ``{"options": 1}`` and expects it to be accepted, as Gymnasium envs do).
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise TypeError(f"reset options must be a dict (keys {list(allowed)}) or None, got "
                        f"{type(options).__name__} {options!r}")
    for key in options:
        if key in allowed:
            continue
        close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
        if close:
            raise ValueError(f"unknown reset option {key!r} (did you mean {close[0]!r}?); "
                             f"allowed keys are {list(allowed)}")
        logger.warn(f"reset option {key!r} is not used; the allowed keys are {list(allowed)}")
    return dict(options)


__all__ = [
    "INFO_MODES",
    "OPTION_FLOOR",
    "OPTION_LIMIT",
    "REMOVED_OPTIONS",
    "RESET_OPTIONS",
    "USE_CONFIG",
    "EnvOptions",
    "check_attacks",
    "check_info_mode",
    "check_links",
    "reset_options",
    "resolve_config",
]
