"""The project's errors for bad input and their one message format, apart from the modules that
raise them (so that every module validating a config-like object, the communication graph
included, raises them without importing the others).

Every refusal reads ``NAME must be ALLOWED, got TYPE VALUE`` (:func:`refuse`), for example
``dgs[1].droop_p_hz_per_mw must be a finite number > 0, got float -0.5``; a rule across fields
may say what it found instead of a value (``got GFL 'DG5' unreachable``).
"""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of its allowed range."""


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value of the wrong type (a ConfigError and a TypeError, so that callers
    catching either, as Python's own keyword checks do, see it)."""


def refuse(name: str, allowed: str, value: Any = None, *, wrong_type: bool = False,
           got: str | None = None) -> ConfigError:
    """The error ``name must be allowed, got type value`` (raise it); ``got`` replaces the
    type and value by what a rule across fields found. A :class:`ConfigTypeError` where
    ``wrong_type``."""
    error = ConfigTypeError if wrong_type else ConfigError
    shown = f"{type(value).__name__} {value!r}" if got is None else got
    return error(f"{name} must be {allowed}, got {shown}")


__all__ = ["ConfigError", "ConfigTypeError", "refuse"]
