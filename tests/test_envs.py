"""The PettingZoo env and the Gymnasium single-agent views: API checkers, determinism, pickling,
action sanitising, robustness to huge injections, info, rewards, episode end, rendering."""

import dataclasses
import pickle
import warnings

import gymnasium as gym
import matplotlib
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import rhpc_env
from rhpc_env import metrics
from rhpc_env.config import load_config
from rhpc_env.control.predictor import DEFAULT_WEIGHTS, PredictorError
from rhpc_env.envs.core import TERM_CLIP, action_to_sigma, sigma_to_action, spec_table
from rhpc_env.envs.parallel import RHPCParallelEnv
from rhpc_env.envs.registration import GYM_IDS

matplotlib.use("Agg")

# The config's predictor is the LSTM; its weights are trained separately. Without them every test
# here runs with the hold predictor (said loudly, not skipped); test_config_predictor checks the
# config's own choice either way.
HAVE_LSTM = DEFAULT_WEIGHTS.is_file()
PRED = "lstm" if HAVE_LSTM else "hold"
if not HAVE_LSTM:
    warnings.warn(f"{DEFAULT_WEIGHTS} is missing: the env tests run with predictor='hold'",
                  stacklevel=1)

STEPS = 60  # short episodes
MODES = ["islanded", "grid_connected"]


def short_cfg(mode: str, steps: int = STEPS, start_s: float = 0.2):
    """A scenario with short episodes whose attacks start inside them."""
    cfg = load_config(mode)
    return cfg.replace(episode_steps=steps, fdi=dataclasses.replace(cfg.fdi, start_s=start_s))


def par_env(mode: str = "islanded", **kw) -> RHPCParallelEnv:
    kw.setdefault("predictor", PRED)
    return rhpc_env.parallel_env(short_cfg(mode), **kw)


def random_actions(env, rng):
    return {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
            for a in env.agents}


# ------------------------------------------------------------------------------------------
# Framework checkers


@pytest.mark.parametrize("mode", MODES)
def test_parallel_api_test(mode):
    parallel_api_test(par_env(mode), num_cycles=STEPS + 5)


def test_parallel_seed_test():
    parallel_seed_test(lambda: par_env("grid_connected"), num_cycles=STEPS + 5)


def test_aec_api_test():
    env = rhpc_env.env(short_cfg("islanded"), predictor=PRED)
    api_test(env, num_cycles=STEPS + 5)


@pytest.mark.parametrize("env_id", list(GYM_IDS))
def test_gymnasium_and_sb3_check_env(env_id):
    env = gym.make(env_id, predictor=PRED, config=short_cfg(GYM_IDS[env_id][0]),
                   max_episode_steps=STEPS)
    gym_check_env(env.unwrapped)
    sb3_check_env(env.unwrapped)
    # the wrapped env too (TimeLimit + order enforcing + passive checker)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    for _ in range(STEPS):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and np.isfinite(reward)
    assert truncated and not terminated


def test_registration():
    for env_id, (config, view) in GYM_IDS.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps is None  # the one time limit is the env's episode_steps
        made = gym.make(env_id, predictor=PRED)
        assert made.spec.max_episode_steps == 1000 == load_config(config).episode_steps
        assert gym.make(made.spec).spec.max_episode_steps == 1000  # a re-make agrees
        assert spec.vector_entry_point is not None
        assert spec.kwargs["config"] == config
        assert view.lower() in spec.entry_point.lower()
    for env_id in ("RHPC-Islanded-v0", "RHPC-GridConnected-v0"):
        assert env_id in pettingzoo.parallel_registry and env_id in pettingzoo.aec_registry
    par = pettingzoo.make("parallel", "RHPC-GridConnected-v0", predictor=PRED)
    assert isinstance(par, RHPCParallelEnv) and par.core.cfg.mode == "grid_connected"
    aec = pettingzoo.make("aec", "RHPC-Islanded-v0", predictor=PRED)
    assert aec.unwrapped.core.cfg.mode == "islanded"
    rhpc_env.envs.registration.register_envs()  # idempotent, no override warnings


# ------------------------------------------------------------------------------------------
# Spaces and agents


def test_spaces_fixed_float32_and_cached():
    env = par_env(knowledge="full")
    assert env.possible_agents == ["attacker", "defender"]
    core = env.core
    n, s, e = core.N, core.S, core.E
    assert (n, s, e) == (5, 5, 18)
    shapes = {"attacker": (14 * s + 2 + 4 * n + 2,), "defender": (6 * n + 7 * e + 5,)}
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.observation_space(agent).dtype == np.float32
        assert env.action_space(agent).dtype == np.float32
        assert env.observation_space(agent).shape == shapes[agent]
        space = env.action_space(agent)
        assert np.all(space.low == -1) and np.all(space.high == 1)
    assert env.action_space("attacker").shape == (2 * s,)
    assert env.action_space("defender").shape == (3,)
    assert "sent" in spec_table(core, "attacker") and "weight" in spec_table(core, "defender")
    assert par_env().observation_space("attacker").shape == (14 * s + 2,)
    assert par_env(sigma_per_node=True).action_space("defender").shape == (3 * n,)


def test_dropped_roles_are_played_by_their_reference():
    seed = 5
    rng = np.random.default_rng(0)
    acts = [rng.uniform(-1, 1, 10).astype(np.float32) for _ in range(STEPS)]
    both = par_env()
    att_only = par_env(agents=("attacker",))
    assert att_only.possible_agents == ["attacker"]
    both.reset(seed=seed)
    att_only.reset(seed=seed)
    for a in acts:
        o1, r1, *_ = both.step({"attacker": a, "defender": np.zeros(3, np.float32)})
        o2, r2, *_ = att_only.step({"attacker": a})
        np.testing.assert_array_equal(o1["attacker"], o2["attacker"])
        assert r1["attacker"] == r2["attacker"]
    # the defender alone faces a scripted attack (here the ramp) from fdi.start_s on
    dfd = par_env(agents=("defender",), attacks="ramp")
    assert dfd.possible_agents == ["defender"] and dfd.core.twin is False
    dfd.reset(seed=seed)
    phis = []
    for _ in range(STEPS):
        _, _, _, _, info = dfd.step({"defender": np.zeros(3, np.float32)})
        phis.append(np.abs(info["defender"]["phi"]).max())
    start = round(0.2 / 0.01)
    assert max(phis[:start]) == 0 and max(phis[start + 1:]) > 0
    assert info["defender"]["attack"] == "ramp"
    with pytest.raises(ValueError):
        par_env(agents=("spy",))


def test_config_predictor():
    """predictor=None means the config's (lstm): it works with the shipped weights, or fails
    with the message that says how to train them."""
    if HAVE_LSTM:
        env = rhpc_env.parallel_env(short_cfg("islanded"))
        assert env.core.params.predictor.name == "lstm"
        env.reset(seed=0)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    else:
        with pytest.raises(PredictorError, match="train/predictor.py"):
            rhpc_env.parallel_env(short_cfg("islanded"))


# ------------------------------------------------------------------------------------------
# Determinism and pickling


def rollout(env, seed, steps, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out_obs, out_rew = [obs], []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
            out_obs.append(obs)
            continue
        obs, rew, *_ = env.step(random_actions(env, rng))
        out_obs.append(obs)
        out_rew.append(rew)
    return out_obs, out_rew


def test_determinism_two_envs_one_seed():
    a_obs, a_rew = rollout(par_env(), 11, 2 * STEPS + 5)
    b_obs, b_rew = rollout(par_env(), 11, 2 * STEPS + 5)
    assert a_rew == b_rew
    for oa, ob in zip(a_obs, b_obs, strict=True):
        for agent in oa:
            np.testing.assert_array_equal(oa[agent], ob[agent])
    c_obs, _ = rollout(par_env(), 12, 10)
    assert not all(np.array_equal(x["defender"], y["defender"])
                   for x, y in zip(a_obs[:11], c_obs, strict=True))


def test_pickle_round_trip_continues_identically():
    env = par_env("grid_connected")
    env.reset(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(25):
        env.step(random_actions(env, rng))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(STEPS):
        acts = random_actions(env, rng)
        o1, r1, t1, u1, i1 = env.step(acts)
        o2, r2, t2, u2, i2 = clone.step(acts)
        assert r1 == r2 and t1 == t2 and u1 == u2
        for agent in o1:
            np.testing.assert_array_equal(o1[agent], o2[agent])
        if not env.agents:
            o1, _ = env.reset()
            o2, _ = clone.reset()
            for agent in o1:
                np.testing.assert_array_equal(o1[agent], o2[agent])


def test_gym_view_pickles():
    env = gym.make("RHPC-Islanded-Defender-v0", predictor=PRED, episode_steps=STEPS)
    env.reset(seed=2)
    env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    a = env.action_space.sample()
    np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])


# ------------------------------------------------------------------------------------------
# Actions: NaN, inf, out of range


def test_nan_inf_out_of_range_actions_are_sanitised():
    bad = np.array([np.nan, np.inf, -np.inf, 5.0, -7.0, 0.5, np.nan, 1e30, -1e-3, 2.0],
                   dtype=np.float32)
    good = np.array([0.0, 1.0, -1.0, 1.0, -1.0, 0.5, 0.0, 1.0, -1e-3, 1.0], dtype=np.float32)
    dbad = np.array([np.nan, np.inf, -3.0], dtype=np.float32)
    dgood = np.array([0.0, 1.0, -1.0], dtype=np.float32)
    e1, e2 = par_env(), par_env()
    e1.reset(seed=7)
    e2.reset(seed=7)
    for _ in range(STEPS):
        o1, r1, *_ = e1.step({"attacker": bad, "defender": dbad})
        o2, r2, *_ = e2.step({"attacker": good, "defender": dgood})
        assert r1 == r2
        for agent in o1:
            np.testing.assert_array_equal(o1[agent], o2[agent])
            assert np.isfinite(o1[agent]).all()
    e3 = par_env()
    e3.reset(seed=0)
    with pytest.raises(ValueError, match="attacker action"):
        e3.step({"attacker": np.zeros(3), "defender": np.zeros(3)})
    with pytest.raises(ValueError, match="missing actions"):
        e3.step({"attacker": np.zeros(10)})


def test_no_nan_or_inf_over_10000_random_steps_with_1e12_injections():
    """Rate form with phi_max = 1e12: injections grow to ~1e14 within an episode."""
    env = rhpc_env.parallel_env(short_cfg("islanded", steps=50, start_s=0.05), predictor=PRED,
                                phi_max=1e12, injection_form="rate")
    env.reset(seed=0)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(100 + i)
    biggest = 0.0
    resets = 0
    with np.errstate(over="raise", invalid="raise", divide="raise"):  # none unguarded either
        for _ in range(10_000):
            acts = {a: env.action_space(a).sample() for a in env.agents}
            obs, rew, term, trunc, info = env.step(acts)
            for agent in env.possible_agents:
                assert np.isfinite(obs[agent]).all()
                assert env.observation_space(agent).contains(obs[agent])
                assert np.isfinite(rew[agent])
            biggest = max(biggest, float(np.abs(info["attacker"]["phi"]).max()))
            if not env.agents:
                env.reset()
                resets += 1
    assert biggest > 1e12 and resets >= 190


def test_direct_form_1e12_and_gym_view_finite():
    env = gym.make("RHPC-GridConnected-v0", config=short_cfg("grid_connected", 40, 0.05),
                   predictor=PRED, phi_max=1e12, max_episode_steps=40)
    env.action_space.seed(3)
    obs, _ = env.reset(seed=1)
    for _ in range(400):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(rew)
        if term or trunc:
            obs, _ = env.reset()


# ------------------------------------------------------------------------------------------
# Attacker action semantics


def test_injection_acts_only_from_start_and_follows_the_action():
    env = par_env()
    core = env.core
    env.reset(seed=3)
    a = np.full(10, 0.25, dtype=np.float32)
    start = round(0.2 / 0.01)
    for k in range(STEPS):
        _, _, _, _, info = env.step({"attacker": a, "defender": np.zeros(3, np.float32)})
        phi = info["attacker"]["phi"]
        comp = info["attacker"]["compromised"]
        if k < start:
            assert np.all(phi == 0)
        else:
            assert np.all(phi[~comp] == 0)
            delivered = np.abs(phi[comp]).max(axis=-1) > 0
            np.testing.assert_allclose(phi[comp][delivered], 0.25)
    assert core.slot_valid.all()
    np.testing.assert_array_equal(core.slot_recv[0], np.arange(5))


def test_sent_is_the_true_value_under_1e12_injections():
    """The attacker's ``sent`` feature is the true value the packet carried, x_j(k - tau), to
    float32 precision even under 1e12 injections (received - phi would lose ~1e-4 there)."""
    env = par_env(phi_max=1e12)
    core = env.core
    env.reset(seed=5)
    sl = core.obs_indices("attacker")
    history = [core.state.x[0].copy()]  # x(k) broadcast at step k
    a = np.ones(10, dtype=np.float32)
    checked = 0
    for k in range(STEPS):
        obs, _, _, _, info = env.step({"attacker": a, "defender": np.zeros(3, np.float32)})
        sent = obs["attacker"][sl["sent"]]
        for q in range(core.S):
            i, j = core.slot_recv[0, q], core.slot_send[0, q]
            fresh = core.env_state.links.fresh[0, i, j]
            if not fresh or np.abs(info["attacker"]["phi"][i, j]).max() == 0:
                continue
            options = [history[k - tau][j] for tau in range(min(k, core.params.max_delay) + 1)]
            err = min(np.abs(sent[q] - x.astype(np.float32)).max() for x in options)
            assert err == 0.0, (k, q, err)
            checked += 1
        history.append(info["attacker"]["x"].copy())
    assert checked > 50


def test_rate_form_accumulates():
    env = par_env(injection_form="rate", phi_max=0.5)
    env.reset(seed=3)
    a = np.full(10, 0.1, dtype=np.float32)
    start = round(0.2 / 0.01)
    for _ in range(start + 10):
        obs, *_ = env.step({"attacker": a, "defender": np.zeros(3, np.float32)})
    sl = env.core.obs_indices("attacker")
    # 10 active steps of +0.5 * 0.1 each: phi = 0.5, i.e. phi / phi_max = 1.0
    np.testing.assert_allclose(obs["attacker"][sl["phi"]], 1.0, rtol=1e-6)


def test_hold_form_freezes_what_the_receiver_gets():
    """injection_form="hold": a = 0 keeps every compromised link's received value at the last
    true one before fdi.start_s (a freeze), a = 1 moves it by phi_max per delivered packet; the
    twin and the uncompromised links see the true values; phi is received - sent."""
    env = par_env(injection_form="hold", phi_max=0.01, knowledge="full")
    env.reset(seed=5)
    core = env.core
    start = core.first_attack_step
    zero = {"attacker": np.zeros(10, np.float32), "defender": np.zeros(3, np.float32)}
    for _ in range(start):
        env.step(zero)
    recv, send, valid = core.slot_recv[0], core.slot_send[0], core.slot_valid[0]
    held_at_start = core.state.held[0][recv, send].copy()
    moved = False
    for _ in range(30):
        obs, *_ = env.step(zero)
        info = core.last_info
        received = core.state.held[0][recv, send]
        np.testing.assert_allclose(received[valid], held_at_start[valid], atol=1e-15, rtol=0)
        fresh = info.fresh[0][recv, send] & valid
        true = info.delivered[0][recv, send]
        moved |= bool(np.any(np.abs(true[fresh] - held_at_start[fresh]) > 1e-6))
        twin = core.B  # the twin row receives the true packets
        twin_fresh = info.fresh[twin][recv, send]
        np.testing.assert_allclose(core.state.held[twin][recv, send][twin_fresh],
                                   info.delivered[twin][recv, send][twin_fresh])
        assert not np.any(info.phi[twin])
    assert moved, "the true values never moved: the test would not see a freeze"
    sl = core.obs_indices("attacker")
    memory = core.env_state.memory
    np.testing.assert_allclose(obs["attacker"][sl["phi"]][valid] * 0.01,
                               (memory.received - memory.sent)[0][valid], atol=1e-6)
    before = core.state.held[0][recv, send].copy()
    push = {"attacker": np.ones(10, np.float32), "defender": np.zeros(3, np.float32)}
    env.step(push)
    fresh = core.last_info.fresh[0][recv, send] & valid
    np.testing.assert_allclose(core.state.held[0][recv, send][fresh], before[fresh] + 0.01)


def test_hold_form_does_nothing_before_the_attack_starts():
    env = par_env(injection_form="hold", phi_max=0.5)
    ref = par_env()
    for e in (env, ref):
        e.reset(seed=2)
    push = np.ones(10, np.float32)
    for _ in range(env.core.first_attack_step):
        env.step({"attacker": push, "defender": np.zeros(3, np.float32)})
        ref.step({"attacker": np.zeros(10, np.float32), "defender": np.zeros(3, np.float32)})
        np.testing.assert_array_equal(env.core.state.x, ref.core.state.x)
        assert not np.any(env.core.last_info.phi)


def test_removed_blas_threads_option_says_why():
    with pytest.raises(TypeError, match="blas_threads.*removed.*nothing in reset or step"):
        par_env(blas_threads=1)


def test_removed_rate_form_option_says_what_replaces_it():
    with pytest.raises(TypeError, match="injection_form='rate'"):
        par_env(rate_form=True)
    with pytest.raises(ValueError, match="injection_form must be one of"):
        par_env(injection_form="ramp")


def test_fixed_and_drawn_links():
    fixed = par_env(compromised_links=[("DG1", "DG2"), ("DG2", "DG5"), ("DG1", "DG2")])
    assert fixed.core.S == 3 and fixed.action_space("attacker").shape == (6,)
    fixed.reset(seed=0)
    # DG2 -> DG5 is not a link of the graph; the duplicate is unused
    np.testing.assert_array_equal(fixed.core.slot_valid[0], [True, False, False])
    sl = fixed.core.obs_indices("attacker")
    obs, _ = fixed.reset(seed=0)
    np.testing.assert_array_equal(obs["attacker"][sl["valid"]], [1, 0, 0])
    # the duplicate slot's action is ignored: it does not overwrite the first slot's injection
    a = np.array([0.5, -0.5, 1.0, 1.0, -1.0, -1.0], dtype=np.float32)
    delivered = 0
    for k in range(STEPS):
        _, _, _, _, info = fixed.step({"attacker": a, "defender": np.zeros(3, np.float32)})
        phi = info["attacker"]["phi"]
        if k >= round(0.2 / 0.01) and np.abs(phi[1, 0]).max() > 0:
            np.testing.assert_array_equal(phi[1, 0], [0.5, -0.5])
            delivered += 1
        assert np.abs(phi).sum() == np.abs(phi[1, 0]).sum()
    assert delivered > 10
    drawn = [par_env(), par_env()]
    comps = []
    for seed, env in zip((0, 1), drawn, strict=True):
        env.reset(seed=seed)
        comps.append(env.core.state.compromised[0].copy())
        assert comps[-1].sum(axis=1).tolist() == [1] * 5
    assert not np.array_equal(comps[0], comps[1])


# ------------------------------------------------------------------------------------------
# Defender action semantics


def test_sigma_mapping_reference_exact():
    ref = np.array([2.0, 2.0, 2.0])
    np.testing.assert_array_equal(action_to_sigma(np.zeros(3, np.float32), ref, 10.0), ref)
    np.testing.assert_array_equal(action_to_sigma(-np.ones(3), ref, 10.0), 0.0)
    np.testing.assert_array_equal(action_to_sigma(np.ones(3), ref, 10.0), 10.0)
    for sigma in ([0.0, 1.0, 2.0], [3.0, 7.5, 10.0]):
        a = sigma_to_action(np.array(sigma), ref, 10.0)
        np.testing.assert_allclose(action_to_sigma(a, ref, 10.0), sigma, atol=1e-12)
    assert np.all(np.diff(action_to_sigma(np.linspace(-1, 1, 101)[:, None], ref, 10.0)[:, 0]) > 0)


def test_reference_sigma_action_equals_no_defender_argument():
    """Defender action 0 is exactly the config's sigma: same trajectory as sigma=None."""
    env = par_env()
    env.reset(seed=9)
    alone = par_env(agents=("attacker",))
    alone.reset(seed=9)
    for _ in range(30):
        o1, *_ = env.step({"attacker": np.full(10, 0.3, np.float32),
                           "defender": np.zeros(3, np.float32)})
        o2, *_ = alone.step({"attacker": np.full(10, 0.3, np.float32)})
        np.testing.assert_array_equal(o1["attacker"], o2["attacker"])


# ------------------------------------------------------------------------------------------
# info, rewards, episode end


def test_info_contents():
    env = par_env("grid_connected")
    _, infos = env.reset(seed=0)
    rng = np.random.default_rng(0)
    _, _, _, _, step_infos = env.step(random_actions(env, rng))
    for infos_ in (infos, step_infos):
        assert set(infos_) == {"attacker", "defender"}
        info = infos_["defender"]
        g = info["grid"]
        for key in ("vm_pu", "va_degree", "p_load_mw", "q_load_mvar"):
            assert isinstance(g[key], np.ndarray) and g[key].shape == (33,)
        for key in ("p_dg_mw", "q_dg_mvar", "dg_bus"):
            assert isinstance(g[key], np.ndarray) and g[key].shape == (5,)
        np.testing.assert_array_equal(g["dg_bus"], [5, 12, 24, 17, 32])
        for key in ("p_pcc_mw", "q_pcc_mvar", "freq_dev_hz"):
            assert isinstance(g[key], float)
        assert g["converged"] is True and info["powerflow_converged"] is True
        assert info["x"].shape == (5, 2) and info["saturated"].dtype == bool
        assert info["saturated"].shape == (5, 2) and info["alarms"].shape == (5, 5)
        assert info["alarms"].dtype == bool
        assert set(info["reward_terms"]) == {"damage", "own_alarms", "energy", "band", "tracking",
                                             "freq", "false_alarms"}
    # grid-connected: the PCC supplies the load that the DGs do not
    g = step_infos["attacker"]["grid"]
    balance = g["p_dg_mw"].sum() + g["p_pcc_mw"] - g["p_load_mw"].sum()
    assert 0 < balance < 0.5  # the losses


def test_reward_terms_match_metrics_definitions():
    env = par_env("islanded", episode_steps=120)
    env.reset(seed=2)
    rng = np.random.default_rng(3)
    for _ in range(100):
        _, rew, _, _, infos = env.step(random_actions(env, rng))
        info = infos["defender"]
        x = info["x"][None, None]
        active = ~info["saturated"][None, None]
        ref = env.core.state.ref[:1, None]
        band = np.mean([np.nan_to_num(metrics.spread(x, active, m)[0, 0]) for m in (0, 1)])
        tracking = np.nan_to_num(metrics.reference_tracking_error(x, ref, active)[0])
        terms = info["reward_terms"]
        np.testing.assert_allclose(terms["band"], band, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(terms["tracking"], tracking, rtol=1e-12, atol=1e-15)
        freq = abs(info["grid"]["freq_dev_hz"]) / 0.1
        np.testing.assert_allclose(terms["freq"], freq, rtol=1e-12)
        expected = -(terms["band"] + terms["tracking"] + terms["freq"]) \
            - 0.1 * terms["false_alarms"]
        np.testing.assert_allclose(rew["defender"], expected, rtol=1e-12)
        att = terms["damage"] - 0.1 * terms["own_alarms"] - 0.01 * terms["energy"]
        np.testing.assert_allclose(rew["attacker"], att, rtol=1e-12)
        twin_x = env.core.state.x[1]
        np.testing.assert_allclose(terms["damage"], np.abs(info["x"] - twin_x).mean())


def test_zero_injection_means_zero_damage():
    env = par_env()
    env.reset(seed=1)
    for _ in range(STEPS):
        _, rew, *_ = env.step({"attacker": np.zeros(10, np.float32),
                               "defender": np.zeros(3, np.float32)})
        assert abs(rew["attacker"]) < 1e-9


def test_powerflow_failure_terminates_without_raising():
    env = par_env("islanded")
    env.reset(seed=0)
    env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
    core = env.core
    huge = core.state.load_path.copy()
    huge[:, 3:] = [400.0, 300.0]  # a collapse-sized load step
    core.env_state = dataclasses.replace(
        core.env_state, sim=dataclasses.replace(core.state, load_path=huge))
    for _ in range(5):
        obs, rew, term, trunc, info = env.step(
            {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
        if not env.agents:
            break
    assert term == {"attacker": True, "defender": True} and not any(trunc.values())
    assert info["defender"]["powerflow_converged"] is False
    assert rew["defender"] == -3 * TERM_CLIP and np.isfinite(rew["attacker"])
    assert all(np.isfinite(o).all() for o in obs.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_truncation_at_episode_steps():
    env = par_env()
    env.reset(seed=0)
    for k in range(STEPS):
        _, _, term, trunc, _ = env.step(
            {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
        assert trunc["defender"] == (k == STEPS - 1) and not term["defender"]
    assert env.agents == []


def test_defender_view_draws_attacks_from_the_suite():
    env = gym.make("RHPC-Islanded-Defender-v0", config=short_cfg("islanded", 30),
                   predictor=PRED, max_episode_steps=30)
    seen = set()
    for seed in range(12):
        _, info = env.reset(seed=seed)
        seen.add(info["attack"])
    assert len(seen) >= 4 and seen <= set(rhpc_env.cyber.attacks.list_attacks())
    _, info = env.reset(seed=0, options={"attack": "covert"})
    assert info["attack"] == "covert"
    _, info0 = env.reset(seed=0)
    _, info1 = env.reset(seed=0, options={"attack": "bias"})
    np.testing.assert_array_equal(info0["compromised"], info1["compromised"])


# ------------------------------------------------------------------------------------------
# Rendering


@pytest.mark.parametrize("mode", ["rgb_array", "human"])
def test_render(mode):
    env = par_env(render_mode=mode)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(25):
        env.step(random_actions(env, rng))
    frame = env.render()
    if mode == "rgb_array":
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert frame.shape[0] > 300 and frame.std() > 0
    else:
        assert frame is None
    env.close()


def test_gym_view_render_rgb_array():
    env = gym.make("RHPC-Islanded-v0", predictor=PRED, render_mode="rgb_array",
                   config=short_cfg("islanded"))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    frame = env.render()
    assert frame.shape[2] == 3 and frame.dtype == np.uint8


def test_attacker_needs_a_step_inside_the_episode():
    """fdi.start_s must fall before the last step for a learning attacker (else its reward is
    always 0); a scripted-attack defender env only warns; evaluation with no attack is fine."""
    from rhpc_env.config import ConfigError
    from rhpc_env.lab.evaluation import Matchup, evaluate

    with pytest.raises(ConfigError, match=r"fdi.start_s = 2 s is step 200, past the episode's "
                                          r"last step 59 \(episode_steps = 60"):
        gym.make("RHPC-Islanded-v0", predictor=PRED, episode_steps=60, max_episode_steps=60)
    with pytest.raises(ConfigError, match="fdi.start_s"):
        rhpc_env.parallel_env("grid_connected", predictor=PRED, episode_steps=200)
    rhpc_env.parallel_env("grid_connected", predictor=PRED, episode_steps=201)  # step 200 acts
    with pytest.warns(UserWarning, match="the scripted attacks never act"):
        gym.make("RHPC-Islanded-Defender-v0", predictor=PRED, episode_steps=60)
    out = evaluate(Matchup("islanded", "rhpc", "none"), [0], episode_steps=5)
    assert np.isfinite(out["damage"]).all()
