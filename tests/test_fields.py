"""The one validator (rhpc_env.config.fields): rules beside the fields, one error format."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from rhpc_env.config.fields import (
    Bool,
    Choice,
    Float,
    Int,
    Str,
    check,
    ranged,
    refuse,
    rule_of,
    rules,
)
from rhpc_env.errors import ConfigError, ConfigTypeError


@dataclass(frozen=True)
class Inner:
    gain: float = ranged(0.5, Float(0, low_open=True))


@dataclass(frozen=True)
class Outer:
    count: int = ranged(16, Int(1, 4096))
    rate: float = ranged(3e-4, Float(0, 1, low_open=True))
    form: str = ranged("hold", Choice("direct", "rate", "hold"))
    flag: bool = ranged(False, Bool())
    name: str | None = ranged(None, Str(optional=True))
    scale: float = ranged(1.0, Float(0, low_open=True, also=(Float(high=1e6),)))
    inner: Inner = field(default_factory=Inner)
    units: tuple[Inner, ...] = ()

    def __post_init__(self) -> None:
        check(self)


def test_defaults_pass_and_numpy_scalars_become_python_values():
    o = Outer(count=np.int64(3), rate=np.float32(0.25), flag=np.bool_(True))
    assert (o.count, o.flag) == (3, True)
    assert type(o.count) is int and type(o.rate) is float and type(o.flag) is bool


@pytest.mark.parametrize("kwargs, error, message", [
    ({"count": 0}, ConfigError, "count must be an integer in [1, 4096], got int 0"),
    ({"count": 2.0}, ConfigTypeError, "count must be an integer in [1, 4096], got float 2.0"),
    ({"count": True}, ConfigTypeError, "count must be an integer in [1, 4096], got bool True"),
    ({"rate": 0.0}, ConfigError, "rate must be a finite number in (0, 1], got float 0.0"),
    ({"rate": math.nan}, ConfigError, "rate must be a finite number in (0, 1], got float nan"),
    ({"rate": "0.1"}, ConfigTypeError, "rate must be a finite number in (0, 1], got str '0.1'"),
    ({"form": "x"}, ConfigError, "form must be one of 'direct', 'rate' or 'hold', got str 'x'"),
    ({"form": 1}, ConfigTypeError, "form must be one of 'direct', 'rate' or 'hold', got int 1"),
    ({"flag": 1}, ConfigTypeError, "flag must be a bool (True or False), got int 1"),
    ({"name": 3}, ConfigTypeError, "name must be a string or None, got int 3"),
    ({"scale": 0.0}, ConfigError, "scale must be a finite number > 0, got float 0.0"),
    ({"scale": 2e6}, ConfigError, "scale must be a finite number <= 1e+06, got float 2000000.0"),
    ({"scale": math.inf}, ConfigError, "scale must be a finite number > 0, got float inf"),
])
def test_each_refusal_names_the_field_and_the_allowed_values(kwargs, error, message):
    with pytest.raises(error) as caught:
        Outer(**kwargs)
    assert str(caught.value) == message
    assert isinstance(caught.value, ValueError)  # a ConfigError is a ValueError ...
    assert isinstance(caught.value, TypeError) == (error is ConfigTypeError)  # ... and its type


def test_paths_inside_nested_dataclasses_and_tuples():
    with pytest.raises(ConfigError, match=r"^inner\.gain must be a finite number > 0, got"):
        Outer(inner=Inner(gain=-1.0))
    bad = object.__new__(Inner)
    object.__setattr__(bad, "gain", -2.0)
    with pytest.raises(ConfigError, match=r"^units\[1\]\.gain must be"):
        Outer(units=(Inner(), bad))


def test_label_renames_what_an_error_shows():
    o = object.__new__(Outer)
    for name, value in dict(count=0, rate=0.1, form="hold", flag=False, name=None, scale=1.0,
                            inner=Inner(), units=()).items():
        object.__setattr__(o, name, value)
    with pytest.raises(ConfigError, match=r"^--count must be an integer"):
        check(o, label=lambda path: "--" + path.replace("_", "-"))


def test_rules_are_readable_from_the_class():
    assert rule_of(Outer, "count") == Int(1, 4096)
    assert rule_of(Outer, "inner") is None
    assert set(rules(Outer)) == {"count", "rate", "form", "flag", "name", "scale"}
    assert Int(1, 4096).describe() == "an integer in [1, 4096]"
    assert Float(0, 1, high_open=True).describe() == "a finite number in [0, 1)"


def test_refuse_builds_the_same_format_for_rules_across_fields():
    error = refuse("dgs[0].p_min_mw", "< p_max_mw = 1", 2.0)
    assert isinstance(error, ConfigError) and not isinstance(error, TypeError)
    assert str(error) == "dgs[0].p_min_mw must be < p_max_mw = 1, got float 2.0"
    assert isinstance(refuse("x", "a list", 3, wrong_type=True), ConfigTypeError)
