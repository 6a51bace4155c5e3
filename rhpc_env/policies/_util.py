"""Helpers shared by the policies: find the batched core behind any front end."""

from __future__ import annotations

from typing import Any


def core_of(env: Any) -> Any:
    """The :class:`rhpc_env.envs.core.RHPCCore` behind a ParallelEnv, its AEC conversion, a
    Gymnasium view (wrapped or not), a vector env, the SB3 adapter, or a core itself."""
    seen = 0
    obj = env
    while seen < 16:
        core = getattr(obj, "core", None)
        if core is not None:
            return core
        if hasattr(obj, "observe") and hasattr(obj, "layouts"):
            return obj
        nxt = getattr(obj, "unwrapped", None)
        if nxt is None or nxt is obj:
            nxt = getattr(obj, "env", None)
        if nxt is None or nxt is obj:
            break
        obj = nxt
        seen += 1
    raise TypeError(f"{type(env).__name__} is not an rhpc_env environment (no .core found)")


__all__ = ["core_of"]
