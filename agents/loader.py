"""Re-export of :mod:`rhpc_env.policies.loader`: a trained Stable-Baselines3 model (``.zip``)
as a policy callable."""

from rhpc_env.policies.loader import (
    ALGOS,
    ObsNormalizer,
    SB3Policy,
    detect_algo,
    load_sb3_policy,
    normalizer_path,
)

__all__ = ["ALGOS", "ObsNormalizer", "SB3Policy", "detect_algo", "load_sb3_policy",
           "normalizer_path"]
