"""A Stable-Baselines3 ``VecEnv`` for one learning role against fixed opponent policies.

RARL-style training (``train/defender.py``) alternates two learners: each trains while the other
is frozen. :class:`OpponentVecEnv` is the batched core with both roles external: the ``role``
being trained acts through SB3, the other role through one of ``opponents`` (callables
``policy(obs_batch) -> action_batch``, e.g. :class:`agents.ScriptedAttackPolicy`, a loaded SB3
model, :class:`agents.ReferenceDefender`), drawn per env and per episode from the env's own
generator (``seed + b`` for env b, the opponent draw from a generator of its own). The
attack-free twin always runs, so both rewards are defined whichever role learns. Finished
envs are reset in the same step (``terminal_observation`` in their info), as SB3 expects.
The learner's actions must be the (num_envs, dim) array SB3 passes and each opponent's a
batch of the same shape (nothing is reshaped); another shape is a ValueError before any step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from rhpc_env.config import ScenarioConfig
from rhpc_env.envs.core import RHPCCore, flat_action
from rhpc_env.envs.options import EnvOptions

Policy = Callable[[np.ndarray], np.ndarray]
OTHER = {"attacker": "defender", "defender": "attacker"}


def _probabilities(weights: Sequence[float], n: int) -> np.ndarray:
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights must be {n} finite values >= 0 with a positive sum, got "
                         f"{list(weights)}")
    return w / w.sum()


class OpponentVecEnv(VecEnv):
    """B envs of ``role`` against ``opponents`` (a list of policies, or of factories
    ``core -> policy`` for policies that need the core, such as the scripted attacks), drawn
    uniformly or with probabilities proportional to ``weights``."""

    def __init__(
        self,
        num_envs: int,
        config: str | Path | ScenarioConfig,
        role: str,
        opponents: Sequence[Policy | Callable[[RHPCCore], Policy]],
        options: EnvOptions | None = None,
        factories: bool = False,
        weights: Sequence[float] | None = None,
    ) -> None:
        if role not in OTHER:
            raise ValueError(f"role must be 'attacker' or 'defender', got {role!r}")
        if not opponents:
            raise ValueError("need at least one opponent policy")
        opts = dataclasses.replace(options or EnvOptions(), twin=True)
        self.core = RHPCCore(config, num_envs, learners=("attacker", "defender"), options=opts)
        self.role = role
        self.other = OTHER[role]
        self.opponents = [make(self.core) for make in opponents] if factories else list(opponents)
        self.weights = None if weights is None else _probabilities(weights, len(self.opponents))
        self._what = [f"the {self.other} actions of opponent {i} ({type(p).__name__}, for "
                      f"{num_envs} envs)" for i, p in enumerate(self.opponents)]
        self._pick = np.zeros(num_envs, dtype=np.int64)
        self._rng = np.random.default_rng()
        self._seeds: list[int | None] = [None] * num_envs
        self._actions: np.ndarray | None = None
        super().__init__(num_envs, self.core.observation_spaces[role],
                         self.core.action_spaces[role])

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Env b gets seed + b at the next reset; the opponent draws use seed as well."""
        if seed is None:
            return self._seeds
        self._seeds = [seed + b for b in range(self.num_envs)]
        self._rng = np.random.default_rng([seed, 0x0BB0])
        return self._seeds

    def _draw(self, mask: np.ndarray) -> None:
        """Draw the opponents of the envs in ``mask``; a whole-batch restart resets them."""
        n = int(mask.sum())
        picks = (self._rng.integers(0, len(self.opponents), size=n) if self.weights is None
                 else self._rng.choice(len(self.opponents), size=n, p=self.weights))
        self._pick[mask] = picks
        if mask.all():
            for policy in self.opponents:
                if hasattr(policy, "reset"):
                    policy.reset()

    def reset(self) -> np.ndarray:
        self.core.seed(self._seeds)
        self._seeds = [None] * self.num_envs
        self.core.reset()
        self._draw(np.ones(self.num_envs, dtype=bool))
        return self.core.observe(self.role)

    def _opponent_actions(self) -> np.ndarray:
        obs = self.core.observe(self.other)
        actions = np.zeros((self.num_envs,) + self.core.action_spaces[self.other].shape,
                           dtype=np.float32)
        for index, policy in enumerate(self.opponents):
            rows = self._pick == index
            if rows.any():
                actions[rows] = flat_action(policy(obs), actions.shape,
                                            self._what[index]).reshape(actions.shape)[rows]
        return actions

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        core = self.core
        kw = {f"{self.role}_action": self._actions, f"{self.other}_action":
              self._opponent_actions()}
        rewards, terminated, _ = core.step(**kw)
        truncated = core.state.k[: self.num_envs] >= core.T
        done = terminated | truncated
        obs = core.observe(self.role)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done.any():
            for b in np.flatnonzero(done):
                infos[b]["terminal_observation"] = obs[b]
                infos[b]["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
            core.reset_rows(done)
            self._draw(done)
            obs = core.observe(self.role)
        return obs, rewards[self.role].astype(np.float32), done, infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self, attr_name, None)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None,
                   **kwargs: Any) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*args, **kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


class ConcatVecEnv(VecEnv):
    """Several SB3 ``VecEnv`` of the same spaces as one: env b of the whole is env b - offset of
    the part it falls in. For a learner facing opponents that need different env options (the
    scripted attacks in the evaluation's direct form, learned attackers in the form they were
    trained in), each part an :class:`OpponentVecEnv` of its own; the parts' sizes fix how
    often each group of opponents is met."""

    def __init__(self, parts: Sequence[VecEnv]) -> None:
        if not parts:
            raise ValueError("need at least one VecEnv")
        first = parts[0]
        for p in parts[1:]:
            if p.observation_space != first.observation_space or \
                    p.action_space != first.action_space:
                raise ValueError("every part must have the same observation and action spaces")
        self.parts = list(parts)
        self._bounds = np.cumsum([0] + [p.num_envs for p in parts])
        super().__init__(int(self._bounds[-1]), first.observation_space, first.action_space)

    def _slices(self) -> list[slice]:
        return [slice(int(a), int(b)) for a, b in zip(self._bounds[:-1], self._bounds[1:],
                                                       strict=True)]

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Part p gets seed + its offset, so env b of the whole is seeded with seed + b."""
        if seed is None:
            return [s for p in self.parts for s in p.seed(None)]
        return [s for p, sl in zip(self.parts, self._slices(), strict=True)
                for s in p.seed(seed + sl.start)]

    def reset(self) -> np.ndarray:
        return np.concatenate([p.reset() for p in self.parts])

    def step_async(self, actions: np.ndarray) -> None:
        for p, sl in zip(self.parts, self._slices(), strict=True):
            p.step_async(actions[sl])

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        out = [p.step_wait() for p in self.parts]
        return (np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out]),
                np.concatenate([o[2] for o in out]), [i for o in out for i in o[3]])

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def _each(self, indices: Any) -> list[tuple[VecEnv, int]]:
        where = []
        for b in self._get_indices(indices):
            p = int(np.searchsorted(self._bounds, b, side="right") - 1)
            where.append((self.parts[p], b - int(self._bounds[p])))
        return where

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [part.get_attr(attr_name, [b])[0] for part, b in self._each(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for part, b in self._each(indices):
            part.set_attr(attr_name, value, [b])

    def env_method(self, method_name: str, *args: Any, indices: Any = None,
                   **kwargs: Any) -> list[Any]:
        return [part.env_method(method_name, *args, indices=[b], **kwargs)[0]
                for part, b in self._each(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [part.env_is_wrapped(wrapper_class, [b])[0] for part, b in self._each(indices)]
