"""Reference policies: the paper's RHPC defender (fixed sigma) and the no-attack attacker.

:class:`ReferenceDefender` acts over the defender's action space ([-1, 1]^3, or ^(3 N) with
``sigma_per_node``). The env maps an action a to sigma piecewise linearly through the scenario's
sigma (``control.attention.sigma``, the paper's value): a = 0 is that sigma exactly, so the
reference defender's action is all zeros. Another fixed sigma can be given; it is mapped with
:func:`rhpc_env.envs.core.sigma_to_action` (exact up to float32 rounding of the action).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rhpc_env.envs.core import sigma_to_action
from rhpc_env.policies._util import core_of


class ReferenceDefender:
    """``policy(obs) -> action``: the fixed sigma, for one observation (D,) or a batch (B, D)."""

    def __init__(self, env: Any, sigma: np.ndarray | None = None) -> None:
        core = core_of(env)
        self.sigma_ref = core.sigma_ref.copy()
        self.sigma_max = core.options.sigma_max
        self.per_node = core.options.sigma_per_node
        self.n = core.N
        sig = self.sigma_ref if sigma is None else np.asarray(sigma, dtype=float)
        if self.per_node:
            sig = np.broadcast_to(sig, (self.n, 3))
        elif sig.shape != (3,):
            raise ValueError(f"sigma must have shape (3,) for a global sigma, got {sig.shape}")
        self.sigma = np.array(sig, dtype=float)
        self.action = sigma_to_action(self.sigma, self.sigma_ref, self.sigma_max).astype(
            np.float32).reshape(-1)

    def __call__(self, obs: Any) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim <= 1:
            return self.action.copy()
        return np.broadcast_to(self.action, obs.shape[:-1] + self.action.shape).copy()

    def reset(self) -> None:
        """Stateless (for the common policy interface)."""


class NoAttack:
    """``policy(obs) -> zeros``: the attacker that injects nothing."""

    def __init__(self, env: Any) -> None:
        self.dim = int(core_of(env).action_spaces["attacker"].shape[0])

    def __call__(self, obs: Any) -> np.ndarray:
        obs = np.asarray(obs)
        return np.zeros(obs.shape[:-1] + (self.dim,), dtype=np.float32)

    def reset(self) -> None:
        """Stateless."""


__all__ = ["NoAttack", "ReferenceDefender"]
