"""Attack-free runs of the simulator, as the LSTM predictor's training and the detectors'
calibration read them: the broadcast increments x_j(k) of every member over a run.

The runs are the scenario's own (its delays and packet losses, its load profile) with the
scripted attack off, no external injection and the hold predictor, so that what is recorded is
what the nodes would broadcast without an adversary (:mod:`rhpc_env.lab.predictor_training`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from rhpc_env import sim
from rhpc_env.config import ScenarioConfig


def attack_free_trajectories(
    cfg: ScenarioConfig, seeds: Sequence[int], n_steps: int
) -> np.ndarray:
    """(n_runs, n_steps + 1, N, 2) broadcast increments x_j(k) of attack-free runs (hold
    predictor), one run per seed; the episode is lengthened to ``n_steps`` if shorter."""
    cfg = replace(cfg, episode_steps=max(cfg.episode_steps, n_steps),
                  fdi=replace(cfg.fdi, attack=None))
    params = sim.make_params(cfg, predictor="hold")
    state = sim.reset(params, sim.rngs_from_seeds(seeds),
                      attacked=np.zeros(len(seeds), dtype=bool))
    out = [state.x]
    for _ in range(n_steps):
        state, _ = sim.step(params, state)
        out.append(state.x)
    return np.stack(out, axis=1)


__all__ = ["attack_free_trajectories"]
