"""Re-export of :mod:`rhpc_env.policies.features`. Models saved before the move pickled their
features extractor as ``agents.policies.ConstantFeatures``; this name keeps them loading."""

from rhpc_env.policies.features import ConstantFeatures

__all__ = ["ConstantFeatures"]
