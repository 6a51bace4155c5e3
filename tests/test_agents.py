"""Policies over the action spaces: scripted attacks, the reference defender, the SB3 loader;
SB3 PPO on RHPC-Islanded-v0."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO, SAC

import rhpc_env
from agents import (
    NoAttack,
    ReferenceDefender,
    ScriptedAttackPolicy,
    detect_algo,
    load_sb3_policy,
    scripted_policies,
)
from agents._util import core_of
from rhpc_env.config import load_config
from rhpc_env.control.predictor import DEFAULT_WEIGHTS
from rhpc_env.cyber.attacks import list_attacks

PRED = "lstm" if DEFAULT_WEIGHTS.is_file() else "hold"  # see tests/test_envs.py
STEPS = 60
START = 0.2


def short_cfg(mode: str = "islanded", steps: int = STEPS):
    cfg = load_config(mode)
    return cfg.replace(episode_steps=steps, fdi=dataclasses.replace(cfg.fdi, start_s=START))


@pytest.mark.parametrize("attack", ["bias", "ramp", "sinusoid", "exponential", "covert"])
def test_scripted_policy_reproduces_the_sim_attack(attack):
    """The policy through the learned-attacker channel injects what the sim's scripted attack
    injects (same seed: same links, delays and losses), up to float32 action rounding."""
    learned = rhpc_env.parallel_env(short_cfg(), agents=("attacker",), predictor=PRED,
                                    phi_max=100.0)
    scripted = rhpc_env.parallel_env(short_cfg(), agents=("defender",), attacks=attack,
                                     predictor=PRED)
    policy = ScriptedAttackPolicy(learned, attack)
    defender = ReferenceDefender(scripted)
    obs, _ = learned.reset(seed=8)
    obs_d, _ = scripted.reset(seed=8)
    policy.reset()
    seen = 0.0
    for _ in range(STEPS):
        obs, _, _, _, info = learned.step({"attacker": policy(obs["attacker"])})
        obs_d, _, _, _, info_d = scripted.step({"defender": defender(obs_d["defender"])})
        phi, phi_ref = info["attacker"]["phi"], info_d["defender"]["phi"]
        np.testing.assert_allclose(phi, phi_ref, rtol=1e-6, atol=1e-9)
        seen = max(seen, float(np.abs(phi_ref).max()))
    assert seen > 0


def test_replay_policy_and_batched_use():
    steps = 160  # start 20 + 100 recorded steps (record_s = 1 s) + 40 replayed
    env = gym.make("RHPC-Islanded-v0", config=short_cfg(steps=steps), predictor=PRED,
                   max_episode_steps=steps)
    policy = ScriptedAttackPolicy(env, "replay")
    obs, _ = env.reset(seed=1)
    policy.reset()
    phis = []
    for _ in range(steps):
        obs, reward, *_, info = env.step(policy(obs))
        phis.append(np.abs(info["phi"]).max())
    record = policy.record_steps
    start = round(START / 0.01)
    assert max(phis[: start + record]) == 0  # recording passes packets unchanged
    assert max(phis[start + record:]) > 0  # then it replays stale values
    batch = np.stack([obs, obs])
    assert policy(batch).shape == (2, 10)
    pols = scripted_policies(env)
    assert sorted(pols) == list_attacks()
    for p in pols.values():
        a = p(obs)
        assert env.action_space.contains(a)


def test_scripted_policy_in_rate_form():
    env = rhpc_env.parallel_env(short_cfg(), agents=("attacker",), predictor=PRED,
                                injection_form="rate", phi_max=0.05)
    policy = ScriptedAttackPolicy(env, "bias")  # bias a = 0.1 needs two increments of 0.05
    obs, _ = env.reset(seed=0)
    for _ in range(STEPS):
        obs, _, _, _, info = env.step({"attacker": policy(obs["attacker"])})
    sl = env.core.obs_indices("attacker")
    np.testing.assert_allclose(obs["attacker"][sl["phi"]] * 0.05, 0.1, rtol=1e-6)


def test_reference_defender_is_the_configured_sigma():
    env = rhpc_env.parallel_env(short_cfg(), predictor=PRED)
    ref = ReferenceDefender(env)
    np.testing.assert_array_equal(ref(np.zeros(161)), np.zeros(3, np.float32))
    assert ref(np.zeros((4, 161))).shape == (4, 3)
    core = core_of(env)
    np.testing.assert_array_equal(core.sigma_ref, load_config("islanded").control.attention.sigma)
    other = ReferenceDefender(env, sigma=[1.0, 5.0, 10.0])
    np.testing.assert_allclose(
        rhpc_env.envs.core.action_to_sigma(other.action, core.sigma_ref, 10.0), [1, 5, 10],
        rtol=1e-6)
    per_node = rhpc_env.parallel_env(short_cfg(), predictor=PRED, sigma_per_node=True)
    assert ReferenceDefender(per_node)(np.zeros(161)).shape == (15,)
    # the defender view with the reference policy runs the paper's defender
    view = gym.make("RHPC-Islanded-Defender-v0", config=short_cfg(), predictor=PRED,
                    max_episode_steps=STEPS)
    policy = ReferenceDefender(view)
    obs, _ = view.reset(seed=0)
    total = 0.0
    for _ in range(STEPS):
        obs, reward, *_ = view.step(policy(obs))
        total += reward
    assert np.isfinite(total) and total <= 0
    assert np.all(NoAttack(env)(np.zeros((2, 72))) == 0)
    with pytest.raises(TypeError):
        core_of(object())


def test_ppo_learns_2048_steps_on_islanded_and_loader(tmp_path):
    env = gym.make("RHPC-Islanded-v0", predictor=PRED)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    path = tmp_path / "ppo_attacker.zip"
    model.save(path)
    assert detect_algo(path) == "PPO"
    policy = load_sb3_policy(path)
    obs, _ = env.reset(seed=0)
    action = policy(obs)
    assert env.action_space.contains(action)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, expected)
    assert policy(np.stack([obs, obs])).shape == (2,) + env.action_space.shape


def test_loader_detects_off_policy_algorithms(tmp_path):
    env = gym.make("RHPC-GridConnected-Defender-v0", predictor=PRED, episode_steps=20,
                   max_episode_steps=20)
    path = tmp_path / "sac.zip"
    SAC("MlpPolicy", env, learning_starts=10, buffer_size=100, seed=0, device="cpu").save(path)
    assert detect_algo(path) == "SAC"
    policy = load_sb3_policy(path, deterministic=True)
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(policy(obs))
    with pytest.raises(FileNotFoundError):
        load_sb3_policy(tmp_path / "missing.zip")
