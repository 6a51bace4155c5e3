"""The project's error for bad input, apart from the modules that raise it (so that
:mod:`rhpc_env.config` and :mod:`rhpc_env.cyber.graph`, which validates the graph part of a
config, import it without importing each other)."""


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of its allowed range."""


__all__ = ["ConfigError"]
