"""Registration of the environments with Gymnasium and PettingZoo (run by ``import rhpc_env``).

Gymnasium (``gymnasium.make(id)`` / ``gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")``), each with ``max_episode_steps=800`` (the scenarios'
T, ``ScenarioConfig.episode_steps``; the one time limit) and a ``vector_entry_point`` over the
batched core:

| id                              | view     | inside                                   |
|---------------------------------|----------|------------------------------------------|
| RHPC-Islanded-v0                | attacker | RHPC reference defender (fixed sigma)    |
| RHPC-GridConnected-v0           | attacker | RHPC reference defender                  |
| RHPC-Islanded-Defender-v0       | defender | scripted attack suite, one per episode   |
| RHPC-GridConnected-Defender-v0  | defender | scripted attack suite, one per episode   |

PettingZoo 1.27 has a registry (``pettingzoo.make("parallel" | "aec", id)``): ``RHPC-Islanded-v0``
and ``RHPC-GridConnected-v0`` in both its parallel and AEC registries (the two-agent env; the
PettingZoo env truncates itself at ``episode_steps``, so no ``max_cycles`` is registered).
Registering twice is a no-op.
"""

from __future__ import annotations

from rhpc_env.config import ScenarioConfig

EPISODE_STEPS = ScenarioConfig.episode_steps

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


def register_envs() -> None:
    """Register every id above (idempotent)."""
    import gymnasium

    for env_id, (config, view) in GYM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"rhpc_env.envs.single:{view}Env",
            vector_entry_point=f"rhpc_env.envs.vector:{view}VectorEnv",
            max_episode_steps=EPISODE_STEPS,
            kwargs={"config": config},
        )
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


__all__ = ["EPISODE_STEPS", "GYM_IDS", "PETTINGZOO_IDS", "register_envs"]
