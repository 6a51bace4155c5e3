"""rhpc-env: an RL environment for resilient hierarchical power control of GFL/GFM microgrids.

``import rhpc_env`` registers the Gymnasium ids ``RHPC-Islanded-v0``, ``RHPC-GridConnected-v0``
(attacker views), ``RHPC-Islanded-Defender-v0``, ``RHPC-GridConnected-Defender-v0`` (defender
views) and the PettingZoo ids ``RHPC-Islanded-v0``, ``RHPC-GridConnected-v0``; see
:mod:`rhpc_env.envs.registration`. :func:`parallel_env` and :func:`env` build the two-agent
PettingZoo env (parallel / AEC).
"""

from typing import Any

from rhpc_env.config import ConfigError, ScenarioConfig, load_config
from rhpc_env.envs.registration import register_envs


def parallel_env(config: Any = "islanded", **kwargs: Any) -> Any:
    """The PettingZoo ParallelEnv :class:`rhpc_env.envs.parallel.RHPCParallelEnv`."""
    from rhpc_env.envs.parallel import parallel_env as factory

    return factory(config, **kwargs)


def env(config: Any = "islanded", **kwargs: Any) -> Any:
    """The PettingZoo AEC env (``parallel_to_aec`` of :func:`parallel_env`)."""
    from rhpc_env.envs.parallel import env as factory

    return factory(config, **kwargs)


register_envs()

__all__ = ["ConfigError", "ScenarioConfig", "env", "load_config", "parallel_env"]
__version__ = "0.1.0"
