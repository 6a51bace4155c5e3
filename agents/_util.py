"""Re-export of :mod:`rhpc_env.policies._util`: find the batched core behind any front end."""

from rhpc_env.policies._util import core_of

__all__ = ["core_of"]
