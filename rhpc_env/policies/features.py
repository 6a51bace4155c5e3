"""Policy building blocks for Stable-Baselines3 models of the agents.

* :class:`ConstantFeatures`: a features extractor that ignores the observation, so that the
  policy on top of it learns one constant action (a state-independent sigma for the defender,
  ``train/defender.py --policy constant``) while the model keeps the env's observation space
  and loads and evaluates like any other. Models saved before it moved here name it
  ``agents.policies.ConstantFeatures`` in their pickled ``policy_kwargs``; that path re-exports
  this class, so they still load.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


class ConstantFeatures(BaseFeaturesExtractor):
    """One feature, always 1: the policy and value heads see nothing of the observation."""

    def __init__(self, observation_space: gym.Space) -> None:
        super().__init__(observation_space, features_dim=1)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return torch.ones(observations.shape[0], 1, dtype=observations.dtype,
                          device=observations.device)


__all__ = ["ConstantFeatures"]
