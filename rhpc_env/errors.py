"""The project's errors for bad input, apart from the modules that raise them (so that every
module validating a config-like object imports them without importing the others)."""


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of its allowed range."""


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value of the wrong type (a ConfigError and a TypeError, so that callers
    catching either, as Python's own keyword checks do, see it)."""


__all__ = ["ConfigError", "ConfigTypeError"]
