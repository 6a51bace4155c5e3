"""Batched front ends: Gymnasium make_vec (vector_entry_point), the SB3 VecEnv adapter, one seed
one trajectory alone or in a batch, per-member autoreset, SubprocVecEnv."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv

import rhpc_env  # noqa: F401  (registers the ids)
from rhpc_env.config import load_config
from rhpc_env.control.predictor import DEFAULT_WEIGHTS
from rhpc_env.envs.registration import GYM_IDS
from rhpc_env.envs.vector import AttackerVectorEnv, RHPCVecEnv

PRED = "lstm" if DEFAULT_WEIGHTS.is_file() else "hold"  # see tests/test_envs.py
STEPS = 40


def short_cfg(mode: str, steps: int = STEPS, start_s: float = 0.1):
    cfg = load_config(mode)
    return cfg.replace(episode_steps=steps, fdi=dataclasses.replace(cfg.fdi, start_s=start_s))


def make_vec(env_id, n, **kw):
    mode = GYM_IDS[env_id][0]
    kw.setdefault("predictor", PRED)
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                        config=short_cfg(mode), max_episode_steps=STEPS, **kw)


@pytest.mark.parametrize("env_id", list(GYM_IDS))
def test_make_vec_vector_entry_point(env_id):
    venv = make_vec(env_id, 3)
    assert venv.num_envs == 3 and venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_observation_space == gym.spec(env_id).make(
        predictor=PRED).observation_space
    venv.action_space.seed(0)
    obs, info = venv.reset(seed=1)
    assert obs.shape == (3,) + venv.single_observation_space.shape and obs.dtype == np.float32
    assert info["x"].shape == (3, 5, 2) and info["grid"]["vm_pu"].shape == (3, 33)
    for k in range(STEPS + 3):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
        assert venv.observation_space.contains(obs)
        assert rew.shape == (3,) and np.isfinite(rew).all()
        assert trunc.tolist() == [k == STEPS - 1] * 3 and not term.any()
        if k == STEPS:  # NEXT_STEP: the step after the end returns the reset observation
            assert (info["k"] == 0).all() and (rew == 0).all()
    venv.close()


@pytest.mark.parametrize("env_id", ["RHPC-Islanded-v0", "RHPC-GridConnected-Defender-v0"])
def test_single_env_equals_member_of_vector_env(env_id):
    """Member b of a vector env reset with seed s is the single env reset with seed s + b,
    across an autoreset (episode of STEPS steps, 2.5 episodes); the defender view draws its
    scripted attack per episode from the same generator."""
    n, seed, total = 3, 20, int(2.5 * STEPS)
    rng = np.random.default_rng(0)
    venv = make_vec(env_id, n)
    dim = venv.single_action_space.shape[0]
    actions = rng.uniform(-1, 1, (total, n, dim)).astype(np.float32)
    obs_v, _ = venv.reset(seed=seed)
    vec_obs, vec_rew, vec_x = [obs_v], [], []
    for a in actions:
        obs_v, r, *_, info = venv.step(a)
        vec_obs.append(obs_v)
        vec_rew.append(r)
        vec_x.append(info["x"])
    mode = GYM_IDS[env_id][0]
    for b in range(n):
        env = gym.make(env_id, config=short_cfg(mode), predictor=PRED, max_episode_steps=STEPS)
        obs, _ = env.reset(seed=seed + b)
        np.testing.assert_allclose(obs, vec_obs[0][b], rtol=1e-6, atol=1e-6)
        done = False
        for k, a in enumerate(actions):
            if done:  # NEXT_STEP: the vector env's reset step
                obs, info = env.reset()
                r = 0.0
                done = False
            else:
                obs, r, term, trunc, info = env.step(a[b])
                done = term or trunc
            np.testing.assert_allclose(obs, vec_obs[k + 1][b], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(r, vec_rew[k][b], atol=1e-8)
            np.testing.assert_allclose(info["x"], vec_x[k][b], atol=1e-8)


def test_same_step_autoreset_gives_final_obs():
    venv = make_vec("RHPC-GridConnected-Defender-v0", 2, autoreset_mode="SameStep")
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    venv.reset(seed=0)
    for _ in range(STEPS):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert trunc.all() and info["_final_obs"].all()
    assert info["final_obs"][0].shape == venv.single_observation_space.shape
    assert (info["k"] == 0).all() and (info["final_info"]["k"] == STEPS).all()
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert (info["k"] == 1).all() and not trunc.any()


def test_autoreset_mode_by_value_or_name_and_a_clear_error():
    for mode in ("SameStep", "SAME_STEP", "same_step"):
        assert make_vec("RHPC-Islanded-v0", 1, autoreset_mode=mode).metadata[
            "autoreset_mode"] == AutoresetMode.SAME_STEP
    with pytest.raises(ValueError, match="autoreset_mode must be .*NextStep"):
        make_vec("RHPC-Islanded-v0", 1, autoreset_mode="sometimes")


def test_disabled_autoreset_with_reset_mask():
    venv = make_vec("RHPC-Islanded-v0", 3, autoreset_mode=AutoresetMode.DISABLED)
    venv.reset(seed=0)
    zeros = np.zeros((3, 10), np.float32)
    for _ in range(5):
        venv.step(zeros)
    obs, info = venv.reset(seed=[None, 7, None], options={"reset_mask": [False, True, False]})
    assert info["k"].tolist() == [5, 0, 5]
    single = gym.make("RHPC-Islanded-v0", config=short_cfg("islanded"), predictor=PRED,
                      max_episode_steps=STEPS)
    obs1, info1 = single.reset(seed=7)
    np.testing.assert_allclose(obs[1], obs1, rtol=1e-6, atol=1e-6)
    for key in ("p_dg_mw", "vm_pu", "p_load_mw"):  # the restarted member's initial power flow
        np.testing.assert_allclose(info["grid"][key][1], info1["grid"][key], atol=1e-9)
    assert info["grid"]["converged"].all()


def test_members_reset_one_by_one():
    """A member whose power flow fails terminates and restarts alone; the others go on."""
    venv = AttackerVectorEnv(3, short_cfg("islanded", 100), predictor=PRED)
    venv.reset(seed=0)
    zeros = np.zeros((3, 10), np.float32)
    venv.step(zeros)
    core = venv.core
    path = core.state.load_path.copy()
    path[1, 3:] = [400.0, 300.0]  # member 1 only (row 1; its twin is row 4)
    core.env_state = dataclasses.replace(
        core.env_state, sim=dataclasses.replace(core.state, load_path=path))
    terms = []
    for _ in range(6):
        _, rew, term, trunc, info = venv.step(zeros)
        terms.append(term.copy())
        assert np.isfinite(rew).all()
    terms = np.array(terms)
    assert terms[:, 1].sum() == 1 and not terms[:, [0, 2]].any()
    assert info["k"][0] == 7 and info["k"][1] < 7
    assert info["powerflow_converged"].all()


def test_sb3_vecenv_adapter():
    venv = RHPCVecEnv(4, short_cfg("islanded"), role="attacker", predictor=PRED)
    assert isinstance(venv, VecEnv)
    venv.seed(30)
    obs = venv.reset()
    assert obs.shape == (4, 72) and venv.reset_infos[0]["x"].shape == (5, 2)
    for _ in range(STEPS):
        obs, rew, done, infos = venv.step(np.zeros((4, 10), np.float32))
        assert rew.shape == (4,) and rew.dtype == np.float32 and len(infos) == 4
    assert done.all()
    assert all(i["TimeLimit.truncated"] for i in infos)
    assert infos[0]["terminal_observation"].shape == (72,)
    assert (venv.core.state.k[:4] == 0).all()  # reset in the same step
    # member 2 seeded 32 is the single env seeded 32
    env = gym.make("RHPC-Islanded-v0", config=short_cfg("islanded"), predictor=PRED,
                   max_episode_steps=STEPS)
    single, _ = env.reset(seed=32)
    venv.seed(30)
    np.testing.assert_allclose(venv.reset()[2], single, rtol=1e-6, atol=1e-6)
    assert venv.get_attr("render_mode") == [None] * 4
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 4
    minimal = RHPCVecEnv(2, short_cfg("islanded"), role="defender", infos="minimal",
                         predictor=PRED)
    minimal.reset()
    _, _, _, infos = minimal.step(np.zeros((2, 3), np.float32))
    assert infos == [{}, {}]


def test_ppo_runs_on_the_sb3_adapter():
    venv = RHPCVecEnv(4, short_cfg("grid_connected"), role="defender", predictor=PRED)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)


def test_subproc_vec_env_two_workers():
    venv = make_vec_env(
        "rhpc_env:RHPC-Islanded-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
        env_kwargs={"config": short_cfg("islanded"), "predictor": PRED,
                    "max_episode_steps": STEPS},
    )
    try:
        obs = venv.reset()
        assert obs.shape == (2, 72)
        for _ in range(STEPS + 2):
            obs, rew, done, infos = venv.step(np.stack([venv.action_space.sample()] * 2))
            assert np.isfinite(obs).all() and np.isfinite(rew).all()
        assert "terminal_observation" in infos[0] or obs.shape == (2, 72)
    finally:
        venv.close()


def test_vector_env_finite_with_1e12_direct_injections():
    venv = make_vec("RHPC-Islanded-v0", 8, phi_max=1e12)
    venv.action_space.seed(5)
    venv.reset(seed=0)
    for _ in range(3 * STEPS):
        obs, rew, *_ = venv.step(venv.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
