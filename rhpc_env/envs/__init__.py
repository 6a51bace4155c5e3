"""RL interfaces: the spec, the batched core, the PettingZoo env, Gymnasium views and vectors.

One owner per stage (data flows down: spec -> options -> params -> state -> core -> front ends):

* :mod:`rhpc_env.envs.spec`: the observation and action layouts as data (the docstring tables
  of the ParallelEnv are generated from it), reward-term names, clips;
* :mod:`rhpc_env.envs.options`: :class:`EnvOptions` and their validation (one validator);
* :mod:`rhpc_env.envs.params`: :class:`EnvParams`, constant for a scenario and its options;
* :mod:`rhpc_env.envs.state`: :class:`EnvState`, what changes each step, and the resets;
* :mod:`rhpc_env.envs.kernels`: the compiled injection, sigma, reward and observation kernels;
* :mod:`rhpc_env.envs.core`: ``step`` and ``observe`` over (params, state), and
  :class:`RHPCCore`, B environments over one sim batch, which the front ends drive;
* :mod:`rhpc_env.envs.info`: the info dicts ("full", "flat", "minimal") and render rows;
* :mod:`rhpc_env.envs.suite`: the scripted attacks of a non-learning attacker;
* :mod:`rhpc_env.envs.render`: the episode figure (matplotlib, imported when drawing);
* :mod:`rhpc_env.envs.parallel`: :class:`RHPCParallelEnv` (PettingZoo; its docstring is the
  spec), ``parallel_env(...)`` and ``env(...)`` (AEC);
* :mod:`rhpc_env.envs.single`: Gymnasium :class:`AttackerEnv` and :class:`DefenderEnv`;
* :mod:`rhpc_env.envs.vector`: Gymnasium ``VectorEnv`` s and the SB3 :class:`RHPCVecEnv`;
* :mod:`rhpc_env.envs.opponent`: SB3 ``VecEnv`` s of one role against fixed opponents;
* :mod:`rhpc_env.envs.registration`: the registered ids.

Submodules are imported on first use, so ``import rhpc_env`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RHPCCore": "core", "EnvOptions": "options", "EnvParams": "params", "EnvState": "state",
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
