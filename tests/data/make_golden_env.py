"""Record the golden rollouts of the env layer: ``python tests/data/make_golden_env.py``.

Writes ``tests/data/golden_env.npz``, which ``tests/test_golden.py`` compares the current
code against: what the RL front ends return (observations, rewards, reward terms, episode ends)
over random-action rollouts, so that an optimisation of the env layer (its kernels, the core's
bookkeeping) can be checked to change nothing. Re-run it only when a change of the env's
semantics is intended, and say so in the commit.

The recording was made with the env layer as it was before its compiled kernels (commit 9324e9c,
whole-batch numpy): ``git worktree add /tmp/wt 9324e9c && PYTHONPATH=/tmp/wt python
tests/data/make_golden_env.py``. The cases avoid the two places where the kernels' commit
changed the semantics on purpose: a compromised link listed twice, and injections so large that
received - phi no longer gives the value sent (phi_max 1e12).

Cases: the PettingZoo env with both agents (default options; rate form, full knowledge and
per-node sigma; grid-connected; fixed links), NaN actions every 97 steps and actions up to 1.3
times the box; the attacker's vector env at B = 4 with next-step autoreset (episodes of 100
steps) and at B = 16 (32 sim rows: the power flow's BLAS path) with same-step autoreset; the
defender's vector env at B = 30 (the scripted suite). Stored per step (float64): for every
member a fingerprint of each role's observation (its projection on a fixed random vector), the
reward, the reward terms, terminated and truncated.
"""

from __future__ import annotations

import dataclasses
import sys
import warnings
from pathlib import Path
from unittest import mock

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # after PYTHONPATH: a worktree of an older commit comes first

import rhpc_env  # noqa: E402
from rhpc_env.control import predictor  # noqa: E402
from rhpc_env.envs.core import cached_params  # noqa: E402
from rhpc_env.envs.vector import AttackerVectorEnv, DefenderVectorEnv  # noqa: E402

PATH = Path(__file__).with_name("golden_env.npz")
LSTM_WEIGHTS = Path(__file__).with_name("lstm_golden.npz")  # as in make_golden.py
TERMS = ("band", "tracking", "freq", "false_alarms", "damage", "own_alarms", "energy")

CASES: dict[str, dict] = {
    "parallel-default": dict(kind="parallel", steps=650),
    "parallel-rate-full-pernode": dict(kind="parallel", steps=300, injection_form="rate",
                                       knowledge="full", sigma_per_node=True, phi_max=0.05),
    "parallel-grid": dict(kind="parallel", steps=250, config="grid_connected"),
    # two links into DG2: the scenario's f is raised to 2 (f only bounds the links per receiver)
    "parallel-links": dict(kind="parallel", steps=250, fdi_f=2,
                           compromised_links=[("DG1", "DG2"), ("DG3", "DG2"), ("DG2", "DG4")]),
    "attacker-b4-nextstep": dict(kind="attacker", n=4, steps=250, max_episode_steps=100),
    "attacker-b16-samestep": dict(kind="attacker", n=16, steps=120, max_episode_steps=50,
                                  autoreset_mode="SameStep", injection_form="rate", phi_max=0.05),
    "defender-b30": dict(kind="defender", n=30, steps=120, max_episode_steps=60),
}


def recorded_config(name: str):
    """The scenario as recorded: the quasi-static physics, 600-step episodes and c = 0.3 (the
    defaults then), so that the recording pins that model bit for bit."""
    cfg = rhpc_env.load_config(name).replace(physics="quasi_static", episode_steps=600)
    return cfg.replace(control=dataclasses.replace(cfg.control, c=0.3))


def fingerprint(obs: np.ndarray, salt: int) -> np.ndarray:
    """(B,) projection of float64(obs) (B, dim) on a fixed random vector."""
    obs = np.asarray(obs, dtype=np.float64).reshape(len(obs), -1)
    return obs @ np.random.default_rng(1000 + salt).normal(size=obs.shape[1])


def _terms(info: dict) -> np.ndarray:
    """(7,) or (7, B) the reward terms of ``TERMS`` (NaN for the attacker's, when it does not
    learn)."""
    terms = info["reward_terms"]
    shape = np.shape(terms["band"])
    return np.stack([np.broadcast_to(np.asarray(terms.get(k, np.nan), dtype=float), shape)
                     for k in TERMS])


def run_parallel(case: dict) -> dict[str, np.ndarray]:
    opts = {k: v for k, v in case.items() if k not in ("kind", "steps", "config", "fdi_f")}
    cfg = recorded_config(case.get("config", "islanded"))
    if "fdi_f" in case:
        cfg = cfg.replace(fdi=dataclasses.replace(cfg.fdi, f=case["fdi_f"]))
    env = rhpc_env.parallel_env(cfg, **opts)
    rng = np.random.default_rng(7)
    obs, _ = env.reset(seed=3)
    rows: dict[str, list] = {"obs": [], "reward": [], "terms": [], "done": []}

    def record(o):
        rows["obs"].append([fingerprint(o[a][None], i)[0]
                            for i, a in enumerate(env.possible_agents)])

    record(obs)
    for k in range(case["steps"]):
        act = {a: rng.uniform(-1.3, 1.3, env.action_space(a).shape) for a in env.agents}
        if k % 97 == 5:
            act = {a: np.full(env.action_space(a).shape, np.nan) for a in env.agents}
        obs, rew, term, trunc, info = env.step(act)
        record(obs)
        rows["reward"].append([rew[a] for a in env.possible_agents])
        rows["terms"].append(_terms(info[env.possible_agents[0]]))
        done = any(term.values()) or any(trunc.values())
        rows["done"].append([float(any(term.values())), float(any(trunc.values()))])
        if done:
            obs, _ = env.reset(seed=k)
            record(obs)
    return {key: np.array(value, dtype=float) for key, value in rows.items()}


def run_vector(case: dict) -> dict[str, np.ndarray]:
    cls = AttackerVectorEnv if case["kind"] == "attacker" else DefenderVectorEnv
    opts = {k: v for k, v in case.items() if k not in ("kind", "steps", "n")}
    env = cls(case["n"], config=recorded_config("islanded"), **opts)
    rng = np.random.default_rng(11)
    obs, _ = env.reset(seed=5)
    rows: dict[str, list] = {"obs": [fingerprint(obs, 0)], "reward": [], "terms": [],
                             "done": []}
    for _ in range(case["steps"]):
        obs, rew, term, trunc, info = env.step(rng.uniform(-1.2, 1.2, env.action_space.shape))
        rows["obs"].append(fingerprint(obs, 0))
        rows["reward"].append(rew)
        rows["terms"].append(_terms(info))
        rows["done"].append(np.stack([term, trunc]).astype(float))
    return {key: np.array(value, dtype=float) for key, value in rows.items()}


def run_case(case: dict) -> dict[str, np.ndarray]:
    """The case with the recorded LSTM weights (``make_golden.LSTM_WEIGHTS``) in place of the
    shipped ones; the env's params cache is cleared around it so no other weights leak in."""
    cached_params.cache_clear()
    try:
        with mock.patch.object(predictor, "DEFAULT_WEIGHTS", LSTM_WEIGHTS):
            return run_parallel(case) if case["kind"] == "parallel" else run_vector(case)
    finally:
        cached_params.cache_clear()


def main() -> None:
    warnings.filterwarnings("ignore")
    arrays = {}
    for name, case in CASES.items():
        for key, value in run_case(case).items():
            arrays[f"{name}/{key}"] = value
    np.savez_compressed(PATH, **arrays)
    print(f"wrote {PATH} ({PATH.stat().st_size / 1e3:.0f} kB, {len(CASES)} cases)")


if __name__ == "__main__":
    main()
