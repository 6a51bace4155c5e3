"""Policies over the action spaces: scripted attacks, the reference defender, the SB3 loader;
SB3 PPO on RHPC-Islanded-v0; the library never imports the top-level ``agents`` package, whose
names re-export :mod:`rhpc_env.policies`."""

import ast
import base64
import dataclasses
import importlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO, SAC

import agents
import agents.policies
import rhpc_env
import rhpc_env.policies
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
from rhpc_env.policies.features import ConstantFeatures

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


# --------------------------------------------------------------------------------------------
# The library never imports the top-level ``agents`` package (it re-exports rhpc_env.policies)

LIBRARY = Path(rhpc_env.__file__).parent
FAKE_AGENTS = 'raise ImportError("a user\'s own agents package, not the project\'s")\n'
BESIDE_FAKE_AGENTS = """
import json, sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import rhpc_env, rhpc_env.lab.evaluation, rhpc_env.policies.features, rhpc_env.lab.training
from rhpc_env.lab.evaluation import Matchup, evaluate

out = evaluate(Matchup("islanded", "rhpc", "bias"), [0, 1], episode_steps=205)
stats = SimpleNamespace(obs_rms=SimpleNamespace(mean=np.zeros(2), var=np.ones(2)), clip_obs=10.0,
                        epsilon=1e-8, save=lambda path: open(path, "wb").close())
rhpc_env.lab.training.atomic_save_normalization(stats, Path("m.zip"))
print(json.dumps({"damage": out["damage"].tolist(), "agents": "agents" in sys.modules}))
"""


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or absolute ``from ... import`` in ``path`` names, in
    functions included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_no_library_module_imports_agents():
    offenders = {str(p.relative_to(LIBRARY)): sorted(m for m in imported_modules(p)
                                                     if m.split(".")[0] == "agents")
                 for p in LIBRARY.rglob("*.py")}
    assert {p: m for p, m in offenders.items() if m} == {}


def test_evaluate_runs_beside_a_users_own_agents_package(tmp_path):
    (tmp_path / "agents").mkdir()
    (tmp_path / "agents" / "__init__.py").write_text(FAKE_AGENTS)
    proc = subprocess.run([sys.executable, "-c", BESIDE_FAKE_AGENTS], cwd=tmp_path,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not result["agents"] and len(result["damage"]) == 2
    assert all(np.isfinite(result["damage"]))
    assert (tmp_path / "m.obs_norm.npz").is_file()


@pytest.mark.parametrize("module", ["loader", "reference", "scripted", "features", "_util"])
def test_agents_names_are_the_library_objects(module):
    ours = importlib.import_module(f"rhpc_env.policies.{module}")
    theirs = importlib.import_module(f"agents.{'policies' if module == 'features' else module}")
    assert ours.__all__ and all(getattr(theirs, n) is getattr(ours, n) for n in ours.__all__)
    assert all(getattr(agents, n) is getattr(rhpc_env.policies, n) for n in agents.__all__)


def test_model_pickled_with_agents_policies_constant_features_still_loads(tmp_path):
    """A model saved before the move names ``agents.policies.ConstantFeatures``."""
    env = gym.make("RHPC-Islanded-Defender-v0", predictor=PRED, episode_steps=20)
    path = tmp_path / "constant.zip"
    ConstantFeatures.__module__ = "agents.policies"  # as cloudpickle saw it before the move
    try:
        PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu",
            policy_kwargs={"features_extractor_class": ConstantFeatures}).save(path)
    finally:
        ConstantFeatures.__module__ = "rhpc_env.policies.features"
    with zipfile.ZipFile(path) as zf:
        kwargs = json.loads(zf.read("data"))["policy_kwargs"][":serialized:"]
    assert b"agents.policies" in base64.b64decode(kwargs)
    model = PPO.load(path, device="cpu")
    assert type(model.policy.features_extractor) is ConstantFeatures


def test_the_scripted_policy_runs_the_sim_s_waveform_code():
    """The waveforms are written once (rhpc_env.cyber.attacks): the policy holds a ScriptedAttack
    of its config, clocked from the same first attacked step, and computes no waveform itself."""
    from rhpc_env.cyber.attacks import ScriptedAttack, first_attack_step
    from rhpc_env.policies import scripted

    env = rhpc_env.parallel_env(short_cfg(), agents=("attacker",), predictor=PRED)
    policy = ScriptedAttackPolicy(env, "exponential")
    assert isinstance(policy.attack, ScriptedAttack) and policy.attack.cfg is policy.cfg
    assert policy.attack.k_start == first_attack_step(START, 0.01) == 20
    source = Path(scripted.__file__).read_text()
    assert not any(law in source for law in ("sin(", "exp(", "EXP_CAP", "covert_rate"))
