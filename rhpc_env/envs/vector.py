"""Batched front ends: a Gymnasium ``VectorEnv`` and a Stable-Baselines3 ``VecEnv`` over the core.

Both step B = ``num_envs`` microgrids in one ``sim.step`` call (:class:`RHPCCore`), restart
finished members alone with ``sim.reset_members``, and seed member b with ``seed + b`` (an int
seed) or ``seed[b]`` (a list), so member b follows exactly the trajectory of a single env reset
with that seed (up to the power flow's ~1e-9 tolerance).

* :class:`AttackerVectorEnv` / :class:`DefenderVectorEnv` (``vector_entry_point`` of the
  registered ids: ``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``).
  ``autoreset_mode``: ``NEXT_STEP`` (default, Gymnasium's): the step after a member ends
  returns its reset observation (reward 0, not terminated or truncated) and ignores its action;
  ``SAME_STEP``: a member that ends is reset in the same step, its last observation and info in
  ``info["final_obs"]`` / ``info["final_info"]`` (masks ``_final_obs`` / ``_final_info``);
  ``DISABLED``: no autoreset (restart members with ``reset(options={"reset_mask": mask})``,
  Gymnasium's convention). Truncation at ``episode_steps`` (the option, default the scenario's
  1000; the ids register no ``max_episode_steps``, see :mod:`rhpc_env.envs.registration`), or
  earlier at ``max_episode_steps`` when given (at most ``episode_steps``: a larger one is a
  ValueError, as the episode's random draws end there); ``env.spec.max_episode_steps`` reports
  the limit. info is a dict of arrays with the
  env axis first (the ParallelEnv's keys); ``info="flat"``: one level, only numpy arrays
  (``"grid.vm_pu"`` (B, 33), ``"attack_id"`` (B,), ...), ``"minimal"``: ``{}`` (plus the
  SAME_STEP ``final_*`` keys). Both classes derive from ``gymnasium.vector.VectorEnv`` directly
  (their shared code is a plain mixin), so tools that look at the direct bases (skrl's
  ``wrap_env``) see a Gymnasium vector env.
* :class:`RHPCVecEnv`, a ``stable_baselines3.common.vec_env.VecEnv``: SB3's same-step
  autoreset with ``infos[b]["terminal_observation"]`` and ``infos[b]["TimeLimit.truncated"]``;
  ``infos="full"`` gives every member its full info dict (the ParallelEnv's keys), ``"flat"``
  the flat one, ``"minimal"`` only SB3's keys (faster at large B).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from stable_baselines3.common.vec_env import VecEnv

from rhpc_env.config import ScenarioConfig
from rhpc_env.config.fields import Int
from rhpc_env.envs.core import RHPCCore
from rhpc_env.envs.options import (
    INFO_MODES,
    RESET_OPTIONS,
    EnvOptions,
    check_info_mode,
    reset_options,
)
from rhpc_env.envs.registration import EpisodeLimitSpec


def _seeds(seed: int | list[int | None] | None, n: int) -> list[int | None]:
    if seed is None:
        return [None] * n
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + b for b in range(n)]
    seeds = list(seed)
    if len(seeds) != n:
        raise ValueError(f"need {n} seeds, got {len(seeds)}")
    return seeds


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """``mode`` as an AutoresetMode (its value, e.g. "SameStep", or its name, "SAME_STEP")."""
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        if mode in (m.value, m.name) or str(mode).lower() == m.name.lower():
            return m
    allowed = [m.value for m in AutoresetMode] + [m.name for m in AutoresetMode]
    raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {allowed}, "
                     f"got {mode!r}")


def time_limit(max_episode_steps: Any, horizon: int) -> int:
    """The step at which a vector env truncates: ``max_episode_steps``, an integer in [1,
    ``horizon``] (the episode's ``episode_steps``), or None for ``horizon``; a larger value is a
    ValueError (the episode's random draws end at its horizon; pass ``episode_steps``)."""
    limit = Int(1, horizon, optional=True).check("max_episode_steps", max_episode_steps)
    return horizon if limit is None else limit


class _RoleVectorMixin:
    """One learning role, B members, over the batched core (see the module docstring).

    A plain mixin (not a VectorEnv): the public classes list it before ``VectorEnv`` as their
    direct bases, so ``VectorEnv`` is a direct base of each (skrl's wrapper detection reads
    ``__bases__``)."""

    role: str = ""
    default_options: dict[str, Any] = {}
    spec = EpisodeLimitSpec()

    def __init__(
        self,
        num_envs: int = 1,
        config: str | Path | ScenarioConfig = "islanded",
        *,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        info: str = "full",
        **options: Any,
    ) -> None:
        self.info_mode = check_info_mode(info)
        opts = EnvOptions.from_kwargs(**{**self.default_options, **options})
        self.core = RHPCCore(config, num_envs, learners=(self.role,), options=opts)
        self.num_envs = self.core.B
        self.max_episode_steps = time_limit(max_episode_steps, self.core.T)
        mode = _autoreset_mode(autoreset_mode)
        self.autoreset_mode = mode
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": 10,
                         "autoreset_mode": mode}
        self.single_observation_space = self.core.observation_spaces[self.role]
        self.single_action_space = self.core.action_spaces[self.role]
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._prev_done = np.zeros(num_envs, dtype=bool)
        self._renderer = None
        if render_mode is not None:
            from rhpc_env.envs.render import EpisodeRenderer

            self._renderer = EpisodeRenderer(self.core, render_mode, row=0)

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        options = reset_options(options, (*RESET_OPTIONS, "reset_mask"))
        mask = options.pop("reset_mask", None)
        if mask is not None:  # AutoresetMode.DISABLED: restart the masked members only
            mask = np.asarray(mask, dtype=bool)
            seeds = _seeds(seed, self.num_envs)
            self.core.seed([s if m else None for s, m in zip(seeds, mask, strict=True)])
            self.core.reset_rows(mask, options)
            self._prev_done &= ~mask
        else:
            self.core.seed(_seeds(seed, self.num_envs))
            self.core.reset(options)
            self._prev_done[:] = False
        if self._renderer is not None:
            self._renderer.reset()
        return self.core.observe(self.role), self.core.info(None, self.info_mode)

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        core = self.core
        kw = {f"{self.role}_action": actions}
        rewards, terminated, _ = core.step(**kw)
        reward = rewards[self.role]
        truncated = core.state.k[: self.num_envs] >= self.max_episode_steps
        final: dict[str, Any] = {}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            restart = self._prev_done
            if restart.any():
                core.reset_rows(restart)
                reward = np.where(restart, 0.0, reward)
                terminated = terminated & ~restart
                truncated = truncated & ~restart
            self._prev_done = terminated | truncated
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            done = terminated | truncated
            if done.any():
                last_obs = core.observe(self.role)
                final_obs = np.full(self.num_envs, None, dtype=object)
                for b in np.flatnonzero(done):
                    final_obs[b] = last_obs[b]
                final = {"final_obs": final_obs, "_final_obs": done,
                         "final_info": core.info(None, self.info_mode), "_final_info": done}
                core.reset_rows(done)
        obs = core.observe(self.role)
        info = core.info(None, self.info_mode)
        info.update(final)
        if self._renderer is not None:
            if core.state.k[0] == 0:
                self._renderer.reset()
            else:
                self._renderer.record()
        return obs, reward, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """The figure of member 0's episode so far (a one-element tuple), in rgb_array mode."""
        if self._renderer is None:
            gym.logger.warn("render() called without render_mode='rgb_array'")
            return None
        return (self._renderer.render(),)

    def close_extras(self, **kwargs: Any) -> None:
        # getattr: VectorEnv.__del__ closes an env whose constructor raised (Gymnasium 1.2)
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()


class AttackerVectorEnv(_RoleVectorMixin, VectorEnv):
    """B attacker views (:class:`rhpc_env.envs.single.AttackerEnv`) in one batch."""

    role = "attacker"


class DefenderVectorEnv(_RoleVectorMixin, VectorEnv):
    """B defender views (:class:`rhpc_env.envs.single.DefenderEnv`) in one batch."""

    role = "defender"
    default_options = {"attacks": "suite"}


class RHPCVecEnv(VecEnv):
    """Stable-Baselines3 ``VecEnv`` of B attacker or defender views over the batched core.

    ``role``: "attacker" (RHPC reference defender inside) or "defender" (scripted attack suite
    inside, unless ``attacks`` says otherwise). Seeds: ``seed(s)`` gives member b the seed
    s + b at the next ``reset()`` (SB3's convention); unseeded members draw from OS entropy.
    Episodes end at termination (power-flow failure) or after ``max_episode_steps`` (default
    and most: ``episode_steps``); a finished member is reset in the same step and its last
    observation is ``infos[b]["terminal_observation"]``. ``step_async`` takes the (num_envs,
    dim) array SB3 passes; another shape is a ValueError at ``step_wait``, before any step.
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: str | Path | ScenarioConfig = "islanded",
        *,
        role: Literal["attacker", "defender"] = "attacker",
        max_episode_steps: int | None = None,
        infos: Literal["full", "flat", "minimal"] = "full",
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        if role not in ("attacker", "defender"):
            raise ValueError(f"role must be 'attacker' or 'defender', got {role!r}")
        if infos not in INFO_MODES:
            raise ValueError(f"infos must be one of {list(INFO_MODES)}, got {infos!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        defaults = {"attacks": "suite"} if role == "defender" else {}
        self.role = role
        self.core = RHPCCore(config, num_envs, learners=(role,),
                             options=EnvOptions.from_kwargs(**{**defaults, **options}))
        self.max_episode_steps = time_limit(max_episode_steps, self.core.T)
        self.infos_mode = infos
        self.render_mode = render_mode
        self._renderer = None
        if render_mode is not None:
            from rhpc_env.envs.render import EpisodeRenderer

            self._renderer = EpisodeRenderer(self.core, render_mode, row=0)
        self._actions: Any = None
        self._started = False
        super().__init__(num_envs, self.core.observation_spaces[role],
                         self.core.action_spaces[role])

    def reset(self) -> np.ndarray:
        if not self._started or any(s is not None for s in self._seeds):
            self.core.seed(self._seeds)
            self._started = True
        opts = self._options[0] if self._options and self._options[0] else None
        self.core.reset(opts)
        self.reset_infos = self._infos()
        self._reset_seeds()
        self._reset_options()
        if self._renderer is not None:
            self._renderer.reset()
        return self.core.observe(self.role)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        core = self.core
        kw = {f"{self.role}_action": self._actions}
        rewards, terminated, _ = core.step(**kw)
        truncated = core.state.k[: self.num_envs] >= self.max_episode_steps
        done = terminated | truncated
        obs = core.observe(self.role)
        infos = self._infos()
        if done.any():
            for b in np.flatnonzero(done):
                infos[b]["terminal_observation"] = obs[b]
                infos[b]["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
            core.reset_rows(done)
            obs = core.observe(self.role)
        if self._renderer is not None:
            if core.state.k[0] == 0:
                self._renderer.reset()
            else:
                self._renderer.record()
        return obs, rewards[self.role].astype(np.float32), done, infos

    def _infos(self) -> list[dict[str, Any]]:
        if self.infos_mode == "minimal":
            return [{} for _ in range(self.num_envs)]
        return [self.core.info(b, self.infos_mode) for b in range(self.num_envs)]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()

    def get_images(self) -> list[np.ndarray | None]:
        """Member 0's figure (other members: None), in rgb_array mode."""
        images: list[np.ndarray | None] = [None] * self.num_envs
        if self._renderer is not None:
            images[0] = self._renderer.render()
        return images

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self, attr_name) if hasattr(self, attr_name) else getattr(
            self.core, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None,
                   **method_kwargs: Any) -> list[Any]:
        method = getattr(self, method_name) if hasattr(self, method_name) else getattr(
            self.core, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


__all__ = ["AttackerVectorEnv", "DefenderVectorEnv", "RHPCVecEnv", "time_limit"]
