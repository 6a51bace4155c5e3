"""One validator for every config-like object: the scenario, the attacks, the env options and
the training arguments.

A field's allowed values are declared once, beside the field, as a :class:`Rule` in its
dataclass metadata (:func:`ranged`)::

    @dataclass(frozen=True)
    class Args:
        num_envs: int = ranged(16, Int(1, 4096))
        learning_rate: float = ranged(3e-4, Float(0, 1, low_open=True))
        form: str = ranged("hold", Choice("direct", "rate", "hold"))

:func:`check` walks an object (and the dataclasses, tuples and mappings inside it), tests every
ruled field and stores the value as a plain Python ``bool``/``int``/``float``/``str`` (numpy
scalars are converted). Every refusal has one format, naming the field (its path, such as
``dgs[1].p_max_mw``, or whatever ``label`` makes of it, such as ``--num-envs``) and the allowed
values::

    dgs[1].droop_p_hz_per_mw must be a finite number > 0, got float -0.5

A value of the wrong type raises :class:`~rhpc_env.errors.ConfigTypeError` (a ``ConfigError``
and a ``TypeError``), one out of range :class:`~rhpc_env.errors.ConfigError` (a ``ValueError``).
Rules across fields (a minimum below its maximum, a bus not taken twice) stay with the object
that owns them and raise the same errors through :func:`refuse`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from rhpc_env.errors import ConfigError, ConfigTypeError, refuse

Kind = Literal["bool", "int", "float", "choice", "str", "each"]


@dataclass(frozen=True)
class Rule:
    """What a scalar field accepts: a ``kind`` of value, for numbers in [low, high] (None:
    unbounded; open ends with ``low_open``/``high_open``), for choices one of ``choices``, and
    None too where ``optional``. ``also``: further rules that must all hold, each refused with
    its own message (what the value means, then a limit of what runs it).

    Kinds: "bool" (``bool`` or ``numpy.bool_``), "int" (``int`` or a numpy integer; neither a
    bool nor a float, not even an integral one such as 300.0), "float" (any real number but a
    bool, finite), "choice" (one of ``choices``; where they are numbers, any real number but a
    bool equal to one of them, stored as that choice), "str" (any string) and "each" (a tuple or
    list whose every item ``item`` allows, item i named ``name[i]``; stored as a tuple).
    """

    kind: Kind
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[Any, ...] = ()
    optional: bool = False
    also: tuple[Rule, ...] = ()
    item: Rule | None = None

    def describe(self) -> str:
        """The allowed values in words, e.g. "an integer in [1, 4096] or None"."""
        if self.kind == "choice":
            items = (["None"] if self.optional else []) + [repr(c) for c in self.choices]
            text = items[0] if len(items) == 1 else (
                "one of " + ", ".join(items[:-1]) + " or " + items[-1])
            return text
        if self.kind == "each":
            assert self.item is not None
            return "a list of items each " + self.item.describe() + (
                " or None" if self.optional else "")
        text = {"bool": "a bool (True or False)", "int": "an integer", "str": "a string",
                "float": "a finite number"}[self.kind]
        text += self._bounds()
        return text + (" or None" if self.optional else "")

    def _bounds(self) -> str:
        def number(x: float) -> str:
            return str(int(x)) if self.kind == "int" else f"{x:g}"

        if self.low is not None and self.high is not None:
            return (f" in {'(' if self.low_open else '['}{number(self.low)}, "
                    f"{number(self.high)}{')' if self.high_open else ']'}")
        if self.low is not None:
            return f" {'>' if self.low_open else '>='} {number(self.low)}"
        if self.high is not None:
            return f" {'<' if self.high_open else '<='} {number(self.high)}"
        return ""

    def check(self, name: str, value: Any) -> Any:
        """``value`` as a plain Python value if this rule (and every rule in ``also``) allows
        it; else a ConfigTypeError (wrong type) or ConfigError (out of range), naming ``name``."""
        if value is None and self.optional:
            return None
        plain = self._plain(name, value)
        for rule in self.also:
            rule.check(name, plain)
        return plain

    def _plain(self, name: str, value: Any) -> Any:
        def refused(error: type[ConfigError]) -> ConfigError:
            return error(f"{name} must be {self.describe()}, got {type(value).__name__} "
                         f"{value!r}")

        if self.kind == "choice":
            numbers = all(_is_number(c) for c in self.choices)
            if not (_is_number(value) if numbers else isinstance(
                    value, tuple({type(c) for c in self.choices}))):
                raise refused(ConfigTypeError)
            if value not in self.choices:
                raise refused(ConfigError)
            return self.choices[self.choices.index(value)]
        if self.kind == "each":
            if not isinstance(value, (tuple, list)):
                raise refused(ConfigTypeError)
            assert self.item is not None
            return tuple(self.item.check(f"{name}[{i}]", v) for i, v in enumerate(value))
        if self.kind == "str":
            if not isinstance(value, str):
                raise refused(ConfigTypeError)
            return str(value)
        is_bool = isinstance(value, (bool, np.bool_))
        if self.kind == "bool":
            if not is_bool:
                raise refused(ConfigTypeError)
            return bool(value)
        if not (_is_number(value) and (self.kind == "float" or isinstance(
                value, (int, np.integer)))):
            raise refused(ConfigTypeError)
        if not self.admits(float(value)):
            raise refused(ConfigError)
        return int(value) if self.kind == "int" else float(value)

    def admits(self, value: float) -> bool:
        """Whether a number lies in [low, high] (open ends as declared); NaN and +-inf never
        do (a float rule is for finite numbers)."""
        if not math.isfinite(value):
            return False
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above and below


def _is_number(value: Any) -> bool:
    """A real number that is not a bool (Python's or numpy's)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))


def Bool(*, optional: bool = False) -> Rule:  # noqa: N802 (a rule's constructor, read as a type)
    """True or False."""
    return Rule("bool", optional=optional)


def Int(low: int | None = None, high: int | None = None, *, optional: bool = False,  # noqa: N802
        also: tuple[Rule, ...] = ()) -> Rule:
    """An integer in [low, high] (None: unbounded)."""
    return Rule("int", low, high, optional=optional, also=also)


def Float(low: float | None = None, high: float | None = None, *, low_open: bool = False,  # noqa: N802
          high_open: bool = False, optional: bool = False, also: tuple[Rule, ...] = ()) -> Rule:
    """A finite number in [low, high] (open ends with ``low_open``/``high_open``)."""
    return Rule("float", low, high, low_open, high_open, optional=optional, also=also)


def Choice(*choices: Any, optional: bool = False) -> Rule:  # noqa: N802
    """One of ``choices``."""
    return Rule("choice", choices=tuple(choices), optional=optional)


def OneOf(literal: Any, *, optional: bool = False) -> Rule:  # noqa: N802
    """One of the values of the ``Literal`` type ``literal`` (its annotation's own list)."""
    return Choice(*typing.get_args(literal), optional=optional)


def Str(*, optional: bool = False) -> Rule:  # noqa: N802
    """Any string."""
    return Rule("str", optional=optional)


def Each(item: Rule, *, optional: bool = False) -> Rule:  # noqa: N802
    """A tuple (or list) whose every item ``item`` allows: ``Each(Float(0))`` for (2.0, 2.0)."""
    return Rule("each", optional=optional, item=item)


def ranged(default: Any = dataclasses.MISSING, rule: Rule | None = None, *,
           default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with its allowed values ``rule`` declared beside it."""
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={"rule": rule} if rule is not None else {})


def rule_of(cls: Any, name: str) -> Rule | None:
    """The rule declared for field ``name`` of dataclass ``cls`` (None: none declared)."""
    return next(f.metadata.get("rule") for f in dataclasses.fields(cls) if f.name == name)


def rules(cls: Any) -> dict[str, Rule]:
    """Every declared rule of dataclass ``cls``, by field name."""
    return {f.name: f.metadata["rule"] for f in dataclasses.fields(cls) if "rule" in f.metadata}


def join(path: str, name: str) -> str:
    """``path.name`` (``name`` alone at the top)."""
    return f"{path}.{name}" if path else name


def check(obj: Any, path: str = "", label: Callable[[str], str] = lambda name: name) -> None:
    """Test every ruled field of ``obj`` (a dataclass instance, frozen or not) and of the
    dataclasses inside it (fields, tuples, mappings), storing the plain values; the first
    refusal raises (see the module docstring). ``label`` turns a field's path into the name
    an error shows (the training scripts show ``--num-envs``)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        where = join(path, f.name)
        rule = f.metadata.get("rule")
        if rule is not None:
            plain = rule.check(label(where), value)
            if plain is not value:
                object.__setattr__(obj, f.name, plain)
        _check_inside(value, where, label)


def _check_inside(value: Any, path: str, label: Callable[[str], str]) -> None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        check(value, path, label)
    elif isinstance(value, tuple):
        for i, item in enumerate(value):
            _check_inside(item, f"{path}[{i}]", label)
    elif isinstance(value, Mapping):
        for key, item in value.items():
            _check_inside(item, f"{path}[{key!r}]", label)


__all__ = ["Bool", "Choice", "Each", "Float", "Int", "OneOf", "Rule", "Str", "check", "join",
           "ranged", "refuse", "rule_of", "rules"]
