"""Registration of the environments with Gymnasium and PettingZoo (run by ``import rhpc_env``).

Gymnasium (``gymnasium.make(id)`` / ``gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")``), each with a ``vector_entry_point`` over the
batched core; episodes of ``episode_steps`` steps (1000 in the scenarios):

| id                              | view     | inside                                   |
|---------------------------------|----------|------------------------------------------|
| RHPC-Islanded-v0                | attacker | RHPC reference defender (fixed sigma)    |
| RHPC-GridConnected-v0           | attacker | RHPC reference defender                  |
| RHPC-Islanded-Defender-v0       | defender | scripted attack suite, one per episode   |
| RHPC-GridConnected-Defender-v0  | defender | scripted attack suite, one per episode   |

PettingZoo 1.27 has a registry (``pettingzoo.make("parallel" | "aec", id)``): ``RHPC-Islanded-v0``
and ``RHPC-GridConnected-v0`` in both its parallel and AEC registries (the two-agent env; the
PettingZoo env truncates itself at ``episode_steps``, so no ``max_cycles`` is registered;
``pettingzoo.make(kind, id, max_cycles=N)`` passes N, the env's name for ``episode_steps``).
Registering twice is a no-op.

One time limit: ``episode_steps``. The episode length is the env option ``episode_steps``
(default the scenario's ``ScenarioConfig.episode_steps``, 1000), and every env truncates
itself there, the Gymnasium views and vector envs as the PettingZoo env does. So the ids are
registered with ``max_episode_steps=None``: a registered limit would be a second one, out of
sight of the env's options, which ``gymnasium.make`` wraps around the env as a ``TimeLimit``
and ``make_vec`` passes to the vector entry point (``gymnasium.make(id, episode_steps=2000)``
was cut at 1000, and ``episode_steps=500`` ran on past its end on held random draws). The
length that code reading ``env.spec.max_episode_steps`` looks for (the usual place for an
episode length; SB3 itself reads none) stays right: :class:`EpisodeLimitSpec` writes each
env's own limit into the spec that ``make`` / ``make_vec`` give it (1000 by default, N with
``episode_steps=N``), so ``gymnasium.make(id).spec`` and a re-make from it agree with the env;
``gymnasium.spec(id).max_episode_steps``, the registry entry before any option, is None. An
explicit ``gymnasium.make(id, max_episode_steps=M)`` is Gymnasium's own ``TimeLimit`` on top
(M < episode_steps cuts the episodes at M, a larger M never acts, though the wrapper's spec
then says M); the vector envs take ``max_episode_steps`` as an argument, at most
``episode_steps`` (a larger one is a ValueError).

Without ``import rhpc_env``. Gymnasium 1.x (the project's range) has no plugin loader: its
``gymnasium.make`` only knows ids registered in the running process. Its replacement, the
module prefix, needs nothing else: ``gymnasium.make("rhpc_env:RHPC-Islanded-v0")`` (and
``make_vec``) imports ``rhpc_env`` first, in whatever process makes the env: RLlib's env
runners (``config.environment("rhpc_env:RHPC-Islanded-v0")``), ``AsyncVectorEnv`` workers,
TorchRL's ``GymEnv("rhpc_env:RHPC-Islanded-v0")``. (No ``gymnasium.envs`` entry point is
declared: Gymnasium 0.26-0.29 called one at import, 1.0 removed that loader, so on the supported
versions it would be dead.) PettingZoo's registry (1.27, 1.28) reads no
entry points and has no module prefix: ``import rhpc_env`` before ``pettingzoo.make``, or call
``rhpc_env.parallel_env(...)``.
"""

from __future__ import annotations

import copy
from typing import Any

GYM_IDS: dict[str, tuple[str, str]] = {
    "RHPC-Islanded-v0": ("islanded", "Attacker"),
    "RHPC-GridConnected-v0": ("grid_connected", "Attacker"),
    "RHPC-Islanded-Defender-v0": ("islanded", "Defender"),
    "RHPC-GridConnected-Defender-v0": ("grid_connected", "Defender"),
}

PETTINGZOO_IDS: dict[str, str] = {
    "RHPC-Islanded-v0": "islanded",
    "RHPC-GridConnected-v0": "grid_connected",
}


class EpisodeLimitSpec:
    """The ``spec`` attribute of the Gymnasium envs: the ``EnvSpec`` that ``gymnasium.make`` /
    ``make_vec`` assign, kept with ``max_episode_steps`` set to the env's own time limit (its
    ``max_episode_steps`` attribute, ``episode_steps``), since the ids register none."""

    def __get__(self, env: Any, owner: type | None = None) -> Any:
        return None if env is None else env.__dict__.get("_spec")

    def __set__(self, env: Any, spec: Any) -> None:
        if spec is not None:
            spec = copy.copy(spec)
            spec.max_episode_steps = env.max_episode_steps
        env.__dict__["_spec"] = spec


def register_envs() -> None:
    """Register every id above, Gymnasium's and PettingZoo's (idempotent)."""
    register_gymnasium_envs()
    register_pettingzoo_envs()


def register_gymnasium_envs() -> None:
    """Register the Gymnasium ids (idempotent)."""
    import gymnasium

    for env_id, (config, view) in GYM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"rhpc_env.envs.single:{view}Env",
            vector_entry_point=f"rhpc_env.envs.vector:{view}VectorEnv",
            max_episode_steps=None,  # the env's own: episode_steps (module docstring)
            kwargs={"config": config},
        )


def register_pettingzoo_envs() -> None:
    """Register the PettingZoo ids where PettingZoo has a registry (idempotent)."""
    try:
        import pettingzoo
    except ImportError:  # pragma: no cover - pettingzoo is a dependency
        return
    register = getattr(pettingzoo, "register", None)
    if register is None:  # pragma: no cover - PettingZoo < 1.27 has no registry
        return
    for env_id, config in PETTINGZOO_IDS.items():
        for kind, factory in (("parallel", "parallel_env"), ("aec", "env")):
            registry = pettingzoo.parallel_registry if kind == "parallel" else \
                pettingzoo.aec_registry
            if env_id in registry:
                continue
            register(kind, env_id, entry_point=f"rhpc_env.envs.parallel:{factory}",
                     kwargs={"config": config})


__all__ = [
    "EpisodeLimitSpec",
    "GYM_IDS",
    "PETTINGZOO_IDS",
    "register_envs",
    "register_gymnasium_envs",
    "register_pettingzoo_envs",
]
