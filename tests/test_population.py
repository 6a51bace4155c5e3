"""The pieces of population training (train/defender.py, rhpc_env.lab.training.population):
ConcatVecEnv, ConstantFeatures, the split of envs over opponent groups, the meta-strategy and
the selection of the run's defender."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from agents import NoAttack, ScriptedAttackPolicy
from agents.policies import ConstantFeatures
from rhpc_env.config import load_config
from rhpc_env.envs.core import EnvOptions
from rhpc_env.envs.opponent import ConcatVecEnv, OpponentVecEnv
from rhpc_env.lab.training import population


def short_cfg():
    cfg = load_config("islanded")
    return cfg.replace(episode_steps=30, fdi=dataclasses.replace(cfg.fdi, start_s=0.1))


def opponent_env(n: int, opponents: list, **options) -> OpponentVecEnv:
    return OpponentVecEnv(n, short_cfg(), "defender", opponents, EnvOptions(**options),
                          factories=True)


def test_concat_vec_env_is_its_parts_side_by_side():
    """Env b of the whole steps exactly as env b - offset of its part does on its own."""
    ramp = [lambda core: ScriptedAttackPolicy(core, "ramp")]
    parts = [opponent_env(2, [NoAttack]), opponent_env(3, ramp, injection_form="hold",
                                                       phi_max=0.02)]
    alone = [opponent_env(2, [NoAttack]), opponent_env(3, ramp, injection_form="hold",
                                                       phi_max=0.02)]
    whole = ConcatVecEnv(parts)
    assert whole.num_envs == 5
    whole.seed(10)
    alone[0].seed(10)
    alone[1].seed(12)
    obs = whole.reset()
    ref = np.concatenate([e.reset() for e in alone])
    np.testing.assert_array_equal(obs, ref)
    rng = np.random.default_rng(0)
    for _ in range(35):  # across the autoreset at step 30
        a = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
        o, r, d, infos = whole.step(a)
        o0, r0, d0, _ = alone[0].step(a[:2])
        o1, r1, d1, _ = alone[1].step(a[2:])
        np.testing.assert_array_equal(o, np.concatenate([o0, o1]))
        np.testing.assert_array_equal(r, np.concatenate([r0, r1]))
        np.testing.assert_array_equal(d, np.concatenate([d0, d1]))
        assert len(infos) == 5
    assert whole.get_attr("role") == ["defender"] * 5
    assert whole.env_is_wrapped(object) == [False] * 5


def test_concat_vec_env_refuses_parts_of_other_spaces():
    defender = opponent_env(1, [NoAttack])
    attacker = OpponentVecEnv(1, short_cfg(), "attacker", [lambda obs: np.zeros((1, 3))])
    with pytest.raises(ValueError, match="same observation and action spaces"):
        ConcatVecEnv([defender, attacker])
    with pytest.raises(ValueError, match="at least one"):
        ConcatVecEnv([])


def test_constant_features_make_the_action_independent_of_the_observation():
    env = opponent_env(2, [NoAttack])
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu", seed=0,
                policy_kwargs={"features_extractor_class": ConstantFeatures})
    obs = np.random.default_rng(1).normal(size=(6,) + env.observation_space.shape)
    actions, _ = model.predict(obs.astype(np.float32), deterministic=True)
    np.testing.assert_allclose(actions, np.repeat(actions[:1], 6, axis=0), atol=1e-6)
    with torch.no_grad():
        feats = model.policy.extract_features(torch.as_tensor(obs, dtype=torch.float32),
                                              model.policy.pi_features_extractor)
    assert feats.shape == (6, 1) and torch.all(feats == 1)


@pytest.mark.parametrize("total, weights, sizes", [
    (16, [7], [16]),
    (16, [7, 1], [14, 2]),
    (16, [30, 1], [15, 1]),
    (16, [7, 3], [11, 5]),
    (2, [7, 1], [1, 1]),
    (1, [7, 1], [1, 0]),
    (16, [7, 1, 1], [12, 2, 2]),
])
def test_split_gives_each_group_its_share_and_at_least_one_env(total, weights, sizes):
    split = population.split
    got = split(total, weights)
    assert got == sizes and sum(got) == total


def test_select_round_takes_the_least_worst_shortfall_ties_to_the_later():
    select = population.select_round
    meta = {  # key r: the evaluation of round r - 1's defender
        2: {"a": {"shortfall": 0.3}, "b": {"shortfall": 0.0}},
        3: {"a": {"shortfall": 0.1}, "b": {"shortfall": 0.05}},
        4: {"a": {"shortfall": 0.0}, "b": {"shortfall": 0.2}},
        5: {"a": {"shortfall": 0.1}, "b": {"shortfall": 0.0}},
    }
    assert select(meta) == 5  # worst 0.1 at keys 3 and 5: the later one


def test_meta_weights_multiply_and_start_at_one(monkeypatch):
    """The meta-strategy multiplies each opponent's weight by 1 + gain * shortfall (no falling
    back once the defender catches up), a new opponent starting at 1."""
    script = population
    returns = {"rhpc": {"none": -100.0, "bias": -100.0}, "rhpc-tuned": {"none": -150.0,
                                                                         "bias": -90.0}}

    def fake_evaluate(matchup, seeds, opts):
        return {"defender_return": np.full(len(seeds), returns[matchup.defender][
            matchup.attacker])}

    monkeypatch.setattr(script, "evaluate", fake_evaluate)
    monkeypatch.setattr(script, "SCRIPTED", ("none", "bias"))
    args = script.DefenderArgs(meta_seeds=2, meta_gain=10.0)
    first = script.meta_strategy(args, None, {}, {}, 0)
    assert first == {"none": {"weight": 1.0}, "bias": {"weight": 1.0}}
    meta = script.meta_strategy(args, Path("d.zip"), {}, {"none": {"weight": 2.0}}, 0)
    assert meta["none"]["shortfall"] == pytest.approx(0.5)
    assert meta["none"]["weight"] == pytest.approx(2.0 * 6.0)
    assert meta["bias"]["shortfall"] == 0.0 and meta["bias"]["weight"] == 1.0
