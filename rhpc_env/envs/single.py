"""Gymnasium single-agent views of the microgrid: the attacker's and the defender's.

* :class:`AttackerEnv` (``RHPC-Islanded-v0``, ``RHPC-GridConnected-v0``): the learner is the
  attacker; the defender inside is the RHPC reference (the scenario's fixed sigma).
* :class:`DefenderEnv` (``RHPC-Islanded-Defender-v0``, ``RHPC-GridConnected-Defender-v0``):
  the learner is the defender; the attacker inside is the scripted attack suite of
  ``configs/attacks`` (``attacks="suite"``), one attack drawn per episode from ``np_random``
  (``info["attack"]`` names it; ``reset(options={"attack": name})`` forces one).

Spaces, rewards, info and options are those of the agent of the same name in
:class:`rhpc_env.envs.parallel.RHPCParallelEnv` (its docstring is the spec); both views are the
batched core with B = 1. ``info``: "full" (default, the spec's nested dict), "flat" (one level,
only numpy arrays and scalars: ``"grid.vm_pu"``, ``"reward_terms.damage"``, ``"attack_id"``, ...;
for TorchRL, skrl, Tianshou) or "minimal" (``{}``), e.g. ``gymnasium.make(id, info="flat")``.

Episode end: ``terminated`` when a power flow fails (``info["powerflow_converged"]`` False),
``truncated`` after ``episode_steps`` steps (the scenario's, 1000 = 10 s, or the option): the
view truncates itself, so ``gymnasium.make(id, episode_steps=N)`` ends its episodes at step N
exactly, whatever N. This is the one time limit: the ids are registered without
``max_episode_steps`` (Gymnasium adds no ``TimeLimit``), and ``env.spec.max_episode_steps``
reports ``episode_steps`` (see :mod:`rhpc_env.envs.registration`). An explicit
``gymnasium.make(id, max_episode_steps=M)`` still wraps Gymnasium's ``TimeLimit`` around the
view: M < episode_steps cuts the episodes at M, a larger M never acts. Stepping on after the
truncation without ``reset`` holds the last random draws (the time feature stays 1) and warns
once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.envs.core import RHPCCore
from rhpc_env.envs.options import EnvOptions, check_info_mode
from rhpc_env.envs.registration import EpisodeLimitSpec


class _RoleEnv(gym.Env):
    """One learning role over the batched core with B = 1 (see the module docstring)."""

    role: str = ""
    default_options: dict[str, Any] = {}
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}
    spec = EpisodeLimitSpec()

    def __init__(
        self,
        config: str | Path | ScenarioConfig = "islanded",
        render_mode: str | None = None,
        info: str = "full",
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.info_mode = check_info_mode(info)
        opts = EnvOptions.from_kwargs(**{**self.default_options, **options})
        self.core = RHPCCore(config, 1, learners=(self.role,), options=opts,
                             batched_actions=False)
        self.observation_space = self.core.observation_spaces[self.role]
        self.action_space = self.core.action_spaces[self.role]
        self.render_mode = render_mode
        self._renderer = None
        self._warned_horizon = False
        if render_mode is not None:
            from rhpc_env.envs.render import EpisodeRenderer

            self._renderer = EpisodeRenderer(self.core, render_mode)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.core.rngs[0] = self.np_random
        self.core.reset(options)
        if self._renderer is not None:
            self._renderer.reset()
        return self.core.observe(self.role)[0], self.core.info(0, self.info_mode)

    @property
    def max_episode_steps(self) -> int:
        """The step at which the view truncates: ``episode_steps``."""
        return self.core.T

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.role == "attacker":
            rewards, terminated, truncated = self.core.step(attacker_action=action)
        else:
            rewards, terminated, truncated = self.core.step(defender_action=action)
        obs = self.core.observe(self.role)[0]
        info = self.core.info(0, self.info_mode)
        if self._renderer is not None:
            self._renderer.record()
        if not self._warned_horizon and self.core.state.k[0] > self.core.T:
            gym.logger.warn(
                f"step {int(self.core.state.k[0])} is past the scenario's episode_steps = "
                f"{self.core.T}, where the episode was truncated: call reset(); stepping on "
                "holds the last random draws (and the time feature stays 1)")
            self._warned_horizon = True
        return obs, float(rewards[self.role][0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self) -> np.ndarray | None:
        if self._renderer is None:
            gym.logger.warn("render() called without a render_mode (pass render_mode='rgb_array')")
            return None
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()


class AttackerEnv(_RoleEnv):
    """The attacker's view: learnable FDI against the RHPC reference defender.

    Observation and action: the ``attacker`` agent of
    :class:`rhpc_env.envs.parallel.RHPCParallelEnv` (Box float32; action in [-1, 1]^(2 S), the
    injections on the S compromised-link slots, scaled by ``phi_max``; NaN -> 0, +-inf and
    out-of-range values clipped). Reward: damage against the attack-free twin - lambda_alarm *
    alarms on its links - energy_cost * energy. Arguments: ``config`` (scenario name, YAML path
    or ScenarioConfig), ``render_mode``, ``info`` ("full", "flat", "minimal") and the keyword
    options of the ParallelEnv.

    Version history: v0, initial version (the ``info`` argument added within v0).
    """

    role = "attacker"


class DefenderEnv(_RoleEnv):
    """The defender's view: tune the attention sensitivities against the scripted attack suite.

    Observation and action: the ``defender`` agent of
    :class:`rhpc_env.envs.parallel.RHPCParallelEnv` (action in [-1, 1]^3, or ^(3 N) with
    ``sigma_per_node``, a = 0 being the scenario's sigma). Reward: -(error band of the active
    DGs + reference tracking error + |Delta f| / freq_scale_hz) - false_alarm_cost * false
    alarms. The attacker is one of ``attacks`` (default ``"suite"``: every packaged attack)
    drawn per episode. Arguments: ``config``, ``render_mode``, ``info`` and the ParallelEnv's
    keyword options.

    Version history: v0, initial version (the ``info`` argument added within v0).
    """

    role = "defender"
    default_options = {"attacks": "suite"}


__all__ = ["AttackerEnv", "DefenderEnv"]
