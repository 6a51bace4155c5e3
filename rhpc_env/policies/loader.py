"""Load a trained Stable-Baselines3 model (a ``.zip`` from ``model.save``) as a policy callable.

    policy = load_sb3_policy("runs/attacker/model.zip")   # algorithm read from the zip
    action = policy(obs)                                   # (D,) -> (A,), or (B, D) -> (B, A)

The algorithm is detected from the zip's ``data`` (the module of its policy class; PPO vs A2C by
PPO's ``clip_range``) unless ``algo`` is given (a name such as "SAC" or an algorithm class).
Actions are deterministic by default (the mean of a Gaussian policy), clipped to the action space
by SB3 for Box spaces. A model trained behind ``VecNormalize`` keeps its observation statistics
in ``<stem>.obs_norm.npz`` beside the zip (the training scripts write it); when present it is
applied before ``predict``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("PPO", "A2C", "SAC", "TD3", "DDPG", "DQN")


def detect_algo(path: str | Path) -> str:
    """The SB3 algorithm name that saved ``path`` (read from its ``data`` JSON)."""
    with zipfile.ZipFile(path) as zf:
        data = json.loads(zf.read("data"))
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for name in ("sac", "td3", "dqn"):
        if f"stable_baselines3.{name}." in module:
            return name.upper()
    if "stable_baselines3.common.policies" in module:
        return "PPO" if "clip_range" in data else "A2C"
    raise ValueError(f"{path}: cannot tell the SB3 algorithm from policy module {module!r}; "
                     "pass algo=")


def _algo_class(algo: str | type) -> type:
    if not isinstance(algo, str):
        return algo
    import stable_baselines3

    name = algo.upper()
    if name not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {list(ALGOS)}")
    return getattr(stable_baselines3, name)


class SB3Policy:
    """A loaded SB3 model as ``policy(obs) -> action`` (see the module docstring).

    ``normalizer``: the observation statistics the model was trained with (a
    :class:`ObsNormalizer`, as ``VecNormalize`` kept them), applied before ``predict``.
    """

    def __init__(self, model: Any, deterministic: bool = True,
                 normalizer: ObsNormalizer | None = None) -> None:
        self.model = model
        self.deterministic = deterministic
        self.normalizer = normalizer
        self.observation_space = model.observation_space
        self.action_space = model.action_space

    def __call__(self, obs: Any) -> np.ndarray:
        obs = np.asarray(obs)
        if self.normalizer is not None:
            obs = self.normalizer(obs)
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return np.asarray(action)

    def reset(self) -> None:
        """Stateless (recurrent policies are not supported)."""


class ObsNormalizer:
    """clip((obs - mean) / sqrt(var + eps), +-clip): SB3 ``VecNormalize``'s observation map."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, clip: float, eps: float) -> None:
        self.mean, self.var, self.clip, self.eps = mean, var, float(clip), float(eps)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        z = (np.asarray(obs, dtype=np.float64) - self.mean) / np.sqrt(self.var + self.eps)
        return np.clip(z, -self.clip, self.clip).astype(np.float32)

    @classmethod
    def from_vec_normalize(cls, venv: Any) -> ObsNormalizer:
        return cls(venv.obs_rms.mean.copy(), venv.obs_rms.var.copy(), venv.clip_obs,
                   venv.epsilon)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "var": self.var, "clip": np.array(self.clip),
                "eps": np.array(self.eps)}

    @classmethod
    def load(cls, path: str | Path) -> ObsNormalizer:
        with np.load(path) as f:
            return cls(f["mean"], f["var"], float(f["clip"]), float(f["eps"]))


def normalizer_path(model_path: str | Path) -> Path:
    """Where the observation statistics of ``model.zip`` live: ``model.obs_norm.npz``."""
    path = Path(model_path)
    return path.with_name(f"{path.stem}.obs_norm.npz")


def load_sb3_policy(
    path: str | Path,
    algo: str | type | None = None,
    device: str = "cpu",
    deterministic: bool = True,
) -> SB3Policy:
    """Load ``path`` (an SB3 ``.zip``) as an :class:`SB3Policy`."""
    path = Path(path)
    if not path.is_file() and path.with_suffix(".zip").is_file():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no SB3 model at {path}")
    cls = _algo_class(algo if algo is not None else detect_algo(path))
    norm = normalizer_path(path)
    normalizer = ObsNormalizer.load(norm) if norm.is_file() else None
    return SB3Policy(cls.load(path, device=device), deterministic=deterministic,
                     normalizer=normalizer)


__all__ = ["ALGOS", "ObsNormalizer", "SB3Policy", "detect_algo", "load_sb3_policy",
           "normalizer_path"]
