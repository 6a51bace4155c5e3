"""RL interfaces: the batched core, the PettingZoo env, Gymnasium views and vector adapters.

* :mod:`rhpc_env.envs.core`: :class:`RHPCCore`, B environments over one sim batch;
* :mod:`rhpc_env.envs.parallel`: :class:`RHPCParallelEnv` (PettingZoo; its docstring is the
  spec), ``parallel_env(...)`` and ``env(...)`` (AEC);
* :mod:`rhpc_env.envs.single`: Gymnasium :class:`AttackerEnv` and :class:`DefenderEnv`;
* :mod:`rhpc_env.envs.vector`: Gymnasium ``VectorEnv`` s and the SB3 :class:`RHPCVecEnv`;
* :mod:`rhpc_env.envs.registration`: the registered ids.

Submodules are imported on first use, so ``import rhpc_env`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RHPCCore": "core", "EnvOptions": "core",
    "RHPCParallelEnv": "parallel", "parallel_env": "parallel", "env": "parallel",
    "AttackerEnv": "single", "DefenderEnv": "single",
    "AttackerVectorEnv": "vector", "DefenderVectorEnv": "vector", "RHPCVecEnv": "vector",
    "register_envs": "registration",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"rhpc_env.envs.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'rhpc_env.envs' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
