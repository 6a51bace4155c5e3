"""Bad input gets a clear error early, and every config the validator accepts runs (issues 9, 18).

Each test here failed on the code before it: a silently dropped ``fdi.attack``, unknown names and
options accepted, unbounded lengths and buffers, pandapower's traceback for a feeder that does
not solve, islanded OPF episodes that collapsed, CSV columns read by position, the LSTM's shared
scratch across threads, and numpy broadcast errors for a model of another size. Issue 18: the
registered time limit that overrode ``episode_steps``, env options coerced or ignored (201.5,
'300', 'no', 'nosuch', 1e300), actions of the wrong shape reshaped and unknown agents ignored,
and 56 s of numba compilation without a word (the graph checks are in ``tests/test_graph.py``).
"""

import dataclasses
import sys
import threading
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import yaml

import rhpc_env
from rhpc_env.config import MAX_EPISODE_STEPS, ConfigError, config_dir, load_config
from rhpc_env.cyber.attacks import attack_from_dict
from rhpc_env.envs.core import EnvOptions, RHPCCore
from rhpc_env.grid.dispatch import dispatch
from rhpc_env.grid.loads import LoadProfile


def scenario_yaml(tmp_path, name="islanded", **changes):
    """A copy of a packaged scenario with top-level sections updated, as a YAML path."""
    data = yaml.safe_load((config_dir() / f"{name}.yaml").read_text())
    for key, value in changes.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_scenario_fdi_attack_is_honoured_by_the_rl_envs(tmp_path):
    path = scenario_yaml(tmp_path, fdi={"attack": "exponential"})
    env = rhpc_env.parallel_env(path, agents=["defender"])
    assert env.core.attack_names == ("exponential",)
    env.reset(seed=0)
    zero = np.zeros(env.action_space("defender").shape)
    injected = 0.0
    for _ in range(250):  # past fdi.start_s = 2 s
        _, _, _, _, info = env.step({"defender": zero})
        injected = max(injected, float(np.abs(info["defender"]["phi"]).max()))
    assert info["defender"]["attack"] == "exponential"
    assert injected > 0


def test_unknown_fdi_attack_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"fdi\.attack must be a packaged attack, one of "
                                          r".*'exponential'.*got str 'nope'"):
        load_config(scenario_yaml(tmp_path, fdi={"attack": "nope"}))


def test_fixed_links_respect_the_f_local_bound(tmp_path):
    links = [["DG2", "DG3"], ["DG4", "DG3"], ["DG5", "DG3"]]
    with pytest.raises(ConfigError, match=r"fdi\.links must be at most f = 1 compromised links "
                                          r"into each receiver .*got DG3 with 3 compromised"):
        load_config(scenario_yaml(tmp_path, fdi={"links": links}))
    with pytest.raises(ConfigError, match="got DG3 with 2 compromised links"):
        RHPCCore("islanded", 1, options=EnvOptions(
            compromised_links=[("DG2", "DG3"), ("DG4", "DG3")]))
    ok = load_config(scenario_yaml(tmp_path, fdi={"links": links, "f": 3, "per_node": 1}))
    assert len(ok.fdi.links) == 3


def test_fdi_attack_yaml_path_is_resolved_beside_the_config(tmp_path):
    (tmp_path / "mine.yaml").write_text("kind: bias\na: 0.05\n")
    cfg = load_config(scenario_yaml(tmp_path, fdi={"attack": "mine.yaml"}))
    assert cfg.fdi.attack == str(tmp_path / "mine.yaml")
    with pytest.raises(ConfigError, match=r"fdi\.attack must be .*, got file '.*missing"):
        load_config(scenario_yaml(tmp_path, fdi={"attack": "missing.yaml"}))


@pytest.mark.parametrize("make", [
    lambda: rhpc_env.parallel_env("islanded"),
    lambda: gymnasium.make("RHPC-Islanded-Defender-v0"),
    lambda: gymnasium.make_vec("RHPC-Islanded-v0", num_envs=2,
                               vectorization_mode="vector_entry_point"),
], ids=["parallel", "gymnasium", "vector"])
def test_misspelt_reset_option_is_an_error(make):
    env = make()
    with pytest.raises(ValueError, match="unknown reset option 'atack' \\(did you mean "
                                         "'attack'\\?\\)"):
        env.reset(seed=0, options={"atack": "bias"})
    with pytest.warns(UserWarning, match="reset option 'colour' is not used"):
        env.reset(seed=0, options={"colour": 1})
    with pytest.raises(TypeError, match="reset options must be a dict"):
        env.reset(seed=0, options="bias")
    env.reset(seed=0, options={})  # an empty dict is fine


def test_unknown_env_option_is_a_clear_error():
    with pytest.raises(TypeError, match="unknown env option 'knowlege' \\(did you mean "
                                        "'knowledge'\\?\\); the options are"):
        gymnasium.make("RHPC-Islanded-v0", knowlege="full")


def test_actions_not_a_dict_is_a_clear_error():
    env = rhpc_env.parallel_env("islanded")
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"actions must be a dict \{agent: action\}"):
        env.step([np.zeros(env.action_space(a).shape) for a in env.agents])


def test_episode_steps_has_an_upper_bound(tmp_path):
    with pytest.raises(ConfigError, match=f"episode_steps must be an integer in \\[1, "
                                          f"{MAX_EPISODE_STEPS}\\], got int 10000000"):
        load_config(scenario_yaml(tmp_path, episode_steps=10**7))
    with pytest.raises(ValueError, match=r"episode_steps must be an integer in \[1, 1000000\] "
                                         r"or None, got int 10000000"):
        EnvOptions(episode_steps=10**7)


def test_batch_that_would_not_fit_in_memory_is_refused():
    with pytest.raises(ValueError, match=r"num_envs = 4096 x episode_steps = 1000000 needs"):
        RHPCCore("islanded", 4096, learners=("attacker",),
                 options=EnvOptions(episode_steps=MAX_EPISODE_STEPS))


def test_replay_record_window_has_an_upper_bound():
    with pytest.raises(ConfigError, match=r"record_s must be a finite number in \(0, 60\]"):
        attack_from_dict({"kind": "replay", "record_s": 1e7})


def test_feeder_that_does_not_solve_is_a_config_error(tmp_path):
    path = scenario_yaml(tmp_path, network={"load_scale": 1e6})
    with pytest.raises(ConfigError, match="network.load_scale = 1000000.0"):
        rhpc_env.parallel_env(path)


def test_islanded_opf_episodes_run(tmp_path):
    path = scenario_yaml(tmp_path, tertiary={"method": "opf"})
    cfg = load_config(path)
    plan = dispatch(cfg)
    gfm = [i for i, dg in enumerate(cfg.dgs) if dg.kind == "gfm"]
    # the GFMs share Q by their (equal) droops; no base near min_base
    assert plan.q_dg_mvar[gfm[0]] == pytest.approx(plan.q_dg_mvar[gfm[1]], rel=1e-6)
    assert np.abs(plan.q_dg_mvar).min() > 5 * cfg.min_base
    env = rhpc_env.parallel_env(cfg, agents=["defender"], attacks="none")
    zero = np.zeros(env.action_space("defender").shape)
    for seed in range(2):
        env.reset(seed=seed)
        largest = 0.0
        while env.agents:
            _, _, term, _, info = env.step({"defender": zero})
            largest = max(largest, float(np.abs(info["defender"]["x"]).max()))
        assert not term["defender"] and info["defender"]["k"] == cfg.episode_steps
        assert largest < 2.0


def test_csv_profile_columns_are_read_by_header_name(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("dq_mvar,t_s,dp_mw\n0,0,0\n0.1,1,0.5\n")
    prof = LoadProfile(rhpc_env.config.LoadConfig(profile="csv", csv_path=str(f)), 0.01)
    assert prof.sample(100, np.random.default_rng(0))[100].tolist() == pytest.approx([0.5, 0.1])


def test_csv_profile_without_header_is_an_error(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("0,0,0\n1,0.5,0.1\n")
    with pytest.raises(ConfigError, match="needs a header line naming the columns"):
        LoadProfile(rhpc_env.config.LoadConfig(profile="csv", csv_path=str(f)), 0.01)


def _lstm_rollout(seed: int, start: threading.Barrier | None = None) -> np.ndarray:
    env = rhpc_env.parallel_env("islanded", predictor="lstm")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    if start is not None:
        start.wait()
    xs = []
    for _ in range(200):
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.agents}
        _, _, _, _, info = env.step(actions)
        xs.append(info["attacker"]["x"].copy())
    return np.array(xs)


def test_lstm_predictor_envs_step_alike_in_two_threads():
    alone = {seed: _lstm_rollout(seed) for seed in (0, 1)}
    threaded: dict[int, np.ndarray] = {}
    start = threading.Barrier(2)
    threads = [threading.Thread(
        target=lambda s=s: threaded.__setitem__(s, _lstm_rollout(s, start))) for s in (0, 1)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # switch threads often, so that their steps interleave
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    for seed in (0, 1):
        np.testing.assert_array_equal(threaded[seed], alone[seed])


@pytest.fixture(scope="module")
def full_knowledge_attacker(tmp_path_factory):
    """An (untrained) SB3 PPO attacker of the full-knowledge view, saved as the scripts do."""
    from stable_baselines3 import PPO

    from rhpc_env.envs.vector import RHPCVecEnv
    from rhpc_env.lab.evaluation import save_options

    opts = EnvOptions(knowledge="full")
    venv = RHPCVecEnv(1, "islanded", role="attacker", infos="minimal", knowledge="full")
    path = tmp_path_factory.mktemp("model") / "attacker.zip"
    PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu").save(path)
    save_options(path, opts, role="attacker")
    return path


def test_model_of_another_observation_size_names_both_sizes(full_knowledge_attacker):
    from agents import load_sb3_policy
    from rhpc_env.lab.evaluation import Matchup, check_model_fits, evaluate

    core = RHPCCore("islanded", 1)
    full = RHPCCore("islanded", 1, options=EnvOptions(knowledge="full"))
    n_full = full.observation_spaces["attacker"].shape[0]
    n_links = core.observation_spaces["attacker"].shape[0]
    with pytest.raises(ValueError, match=(
            f"this model expects an observation of {n_full} values \\(attacker, "
            f"knowledge=full\\); this env gives {n_links} \\(attacker, knowledge=links\\)")):
        check_model_fits(load_sb3_policy(full_knowledge_attacker), core, "attacker",
                         full_knowledge_attacker)
    # evaluate() applies the model's recorded options, so the same model fits there
    result = evaluate(Matchup("islanded", "rhpc", "learned",
                              attacker_model=str(full_knowledge_attacker)), [0],
                      episode_steps=205)  # the attack starts at step 200
    assert np.isfinite(result["damage"]).all()


def test_attacker_model_as_defender_is_refused(full_knowledge_attacker):
    from rhpc_env.lab.evaluation import Matchup, evaluate

    with pytest.raises(ValueError, match="is a trained attacker model; it cannot play the "
                                         "defender"):
        evaluate(Matchup("islanded", "rhpc-tuned", "none",
                         defender_model=str(full_knowledge_attacker)), [0], episode_steps=5)


def test_dispatch_error_is_a_config_error():
    from rhpc_env.grid.dispatch import DispatchError

    assert issubclass(DispatchError, ConfigError)


# --------------------------------------------------------------------------------------------
# Issue 18: episode_steps is the one time limit; strict option types and ranges; strict action
# shapes; the communication graph's connectivity and W-MSR's F; a word while numba compiles.


def _steps_to_end(env, batched: bool) -> tuple[int, bool]:
    """Steps until the episode ends (member 0 for a vector env) and whether it was truncated."""
    action = np.zeros(env.action_space.shape, np.float32)
    env.reset(seed=0)
    for k in range(1, 2 * 2000 + 1):
        _, _, terminated, truncated, _ = env.step(action)
        end = (terminated[0] or truncated[0]) if batched else (terminated or truncated)
        if end:
            return k, bool(truncated[0] if batched else truncated)
    return k, False


@pytest.mark.parametrize("steps", [500, 2000])
@pytest.mark.parametrize("kind", ["make", "make_vec"])
def test_episode_steps_is_the_time_limit_of_make_and_make_vec(kind, steps):
    from gymnasium.utils.env_checker import check_env

    kw = dict(episode_steps=steps, predictor="hold", info="minimal")
    if kind == "make":
        env = gymnasium.make("RHPC-Islanded-v0", **kw)
        check_env(env.unwrapped)  # Gymnasium's checker still passes
    else:
        env = gymnasium.make_vec("RHPC-Islanded-v0", num_envs=2,
                                 vectorization_mode="vector_entry_point", **kw)
    assert env.spec.max_episode_steps == steps  # what SB3 and RLlib read
    assert gymnasium.spec("RHPC-Islanded-v0").max_episode_steps is None  # no second limit
    assert _steps_to_end(env, kind == "make_vec") == (steps, True)


def test_vector_envs_refuse_a_time_limit_past_episode_steps():
    from rhpc_env.envs.vector import RHPCVecEnv

    with pytest.raises(ValueError, match=r"max_episode_steps must be an integer in \[1, 300\]"):
        gymnasium.make_vec("RHPC-Islanded-v0", num_envs=2, vectorization_mode="vector_entry_point",
                           predictor="hold", episode_steps=300, max_episode_steps=400)
    with pytest.raises(TypeError, match="max_episode_steps must be an integer"):
        RHPCVecEnv(2, "islanded", predictor="hold", max_episode_steps=100.0)
    vec = gymnasium.make_vec("RHPC-Islanded-v0", num_envs=2, predictor="hold", info="minimal",
                             vectorization_mode="vector_entry_point", episode_steps=300,
                             max_episode_steps=250)  # shorter is Gymnasium's meaning: allowed
    assert vec.spec.max_episode_steps == 250 and _steps_to_end(vec, True) == (250, True)


BAD_OPTIONS = [
    # (option, value, error, what the message must say)
    ("episode_steps", 201.5, TypeError, r"episode_steps must be an integer in \[1, 1000000\] or"),
    ("episode_steps", 300.0, TypeError, "episode_steps must be an integer"),  # no floats at all
    ("episode_steps", "300", TypeError, "episode_steps must be an integer"),
    ("episode_steps", True, TypeError, "episode_steps must be an integer"),
    ("episode_steps", 0, ValueError, r"episode_steps must be an integer in \[1, 1000000\]"),
    ("per_node", 1.7, TypeError, "per_node must be an integer >= 0 or None"),
    ("per_node", -1, ValueError, "per_node must be an integer >= 0"),
    ("sigma_per_node", "yes", TypeError, r"sigma_per_node must be a bool \(True or False\)"),
    ("sigma_per_node", 1, TypeError, "sigma_per_node must be a bool"),
    ("twin", "no", TypeError, r"twin must be a bool \(True or False\) or None"),
    ("attacks", "nosuch", ValueError, r"attacks must be .*'bias'.*, got str 'nosuch'"),
    ("attacks", ["bias", "nosuch"], ValueError,
     r"attacks\[1\] must be .*'bias'.*, got str 'nosuch'"),
    ("attacks", [], TypeError, "attacks must be None, 'suite', 'none', a packaged attack"),
    ("attacks", 3, TypeError, "attacks must be None"),
    ("attacks", "missing.yaml", ValueError,
     "attacks must be the path of an existing YAML file, got str 'missing.yaml'"),
    ("compromised_links", "garbage", TypeError,
     r"compromised_links must be 'config', None or a list of \(sender, receiver\) pairs"),
    ("compromised_links", [("DG1", "DG2", "DG3")], TypeError, "compromised_links must be"),
    ("compromised_links", [("DG1", 2)], TypeError, "compromised_links must be"),
    ("compromised_links", [("DG1", "DG1")], ValueError, r"compromised_links\[0\] must be a "
     r"\(sender, receiver\) pair of two different DGs, got tuple \('DG1', 'DG1'\)"),
    ("phi_max", 1e300, ValueError, r"phi_max must be a finite number in \[1e-06, 1e\+15\], got "),
    ("phi_max", float("nan"), ValueError, "phi_max must be a finite number"),
    ("phi_max", float("inf"), ValueError, "phi_max must be a finite number"),
    ("phi_max", 0, ValueError, r"phi_max must be a finite number in \[1e-06, 1e\+15\], got int 0"),
    ("phi_max", "1", TypeError, "phi_max must be a finite number"),
    ("sigma_max", -1.0, ValueError, r"sigma_max must be a finite number in \[1e-06, 1e\+06\]"),
    ("lambda_alarm", float("inf"), ValueError, r"lambda_alarm must be a finite number in \[0, "),
    ("energy_cost", -0.1, ValueError, "energy_cost must be a finite number in"),
    ("false_alarm_cost", False, TypeError, "false_alarm_cost must be a finite number"),
    ("freq_scale_hz", 1e-300, ValueError, r"freq_scale_hz must be a finite number in \[1e-06, "),
    ("knowledge", 1, TypeError, "knowledge must be one of 'links' or 'full'"),
    ("knowledge", "all", ValueError, "knowledge must be one of 'links' or 'full'"),
    ("predictor", "oracle", ValueError, "predictor must be one of None, 'hold' or 'lstm'"),
    ("injection_form", "ramp", ValueError, "injection_form must be one of 'direct', 'rate' or"),
]


@pytest.mark.parametrize("name, value, error, message", BAD_OPTIONS,
                         ids=[f"{n}={v!r}" for n, v, _, _ in BAD_OPTIONS])
def test_every_env_option_has_a_strict_type_and_range(name, value, error, message):
    with pytest.raises(error, match=message):
        EnvOptions(**{name: value})


@pytest.mark.parametrize("make", [
    lambda kw: gymnasium.make("RHPC-Islanded-v0", **kw),
    lambda kw: rhpc_env.parallel_env("islanded", **kw),
    lambda kw: gymnasium.make_vec("RHPC-Islanded-Defender-v0", num_envs=2,
                                  vectorization_mode="vector_entry_point", **kw),
], ids=["make", "parallel", "make_vec"])
def test_bad_options_are_refused_at_construction(make):
    for kw, error in (({"episode_steps": 201.5}, TypeError), ({"twin": "no"}, TypeError),
                      ({"attacks": "nosuch"}, ValueError), ({"phi_max": 1e300}, ValueError)):
        with pytest.raises(error, match=next(iter(kw))):
            make(kw)
    with pytest.raises(TypeError, match="episode_steps must be an integer"):
        rhpc_env.parallel_env("islanded", max_cycles=300.5)


def test_scenario_dependent_options_name_the_option():
    with pytest.raises(ConfigError, match=r"compromised_links\[1\] must be a pair of DGs of the "
                                          r"scenario, \['DG1', .*, got tuple \('DG1', 'DG9'\)"):
        RHPCCore("islanded", 1, options=EnvOptions(
            compromised_links=[("DG1", "DG2"), ("DG1", "DG9")]))
    with pytest.raises(ConfigError, match=r"per_node must be an integer in \[0, 1\] \(the "
                                          r"scenario's fdi.f.*, got int 2"):
        RHPCCore("islanded", 1, options=EnvOptions(per_node=2))
    with pytest.raises(TypeError, match="num_envs must be an integer >= 1"):
        RHPCCore("islanded", 2.0)


def test_accepted_options_are_stored_as_python_values():
    opts = EnvOptions(episode_steps=np.int64(300), phi_max=np.float32(0.5), per_node=1,
                      sigma_per_node=np.bool_(True), lambda_alarm=1,
                      compromised_links=[["DG1", "DG2"]], attacks=["bias", "none"])
    assert type(opts.episode_steps) is int and type(opts.phi_max) is float
    assert type(opts.sigma_per_node) is bool and type(opts.lambda_alarm) is float
    assert opts.compromised_links == (("DG1", "DG2"),) and opts.attacks == ("bias", "none")
    assert hash(opts) == hash(EnvOptions(**dataclasses.asdict(opts)))


def test_largest_phi_max_steps_without_overflow():
    env = rhpc_env.parallel_env("islanded", predictor="hold", phi_max=1e15, episode_steps=205)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    while env.agents:  # the attack acts from step 200
        _, rew, *_ = env.step({a: rng.uniform(-1, 1, env.action_space(a).shape)
                               for a in env.agents})
        assert all(np.isfinite(r) for r in rew.values())


BAD_SINGLE_ACTIONS = [
    (np.zeros((10, 1)), ValueError, r"must have shape \(10,\), got shape \(10, 1\)"),
    (np.zeros((2, 5)), ValueError, r"must have shape \(10,\), got shape \(2, 5\)"),
    (np.zeros((1, 10)), ValueError, r"must have shape \(10,\), got shape \(1, 10\)"),
    (np.zeros(11), ValueError, r"must have shape \(10,\), got shape \(11,\)"),
    ("abcdefghij", TypeError, r"must be numbers of shape \(10,\), got str"),
    ({"a": 1}, TypeError, "must be numbers of shape .*got dict"),
    ([[0.0] * 10, [0.0]], TypeError, "must be numbers"),  # ragged
    (None, TypeError, "must be numbers"),
]


@pytest.mark.parametrize("action, error, message", BAD_SINGLE_ACTIONS,
                         ids=[str(i) for i in range(len(BAD_SINGLE_ACTIONS))])
def test_single_env_refuses_actions_of_another_shape_or_not_numbers(action, error, message):
    env = gymnasium.make("RHPC-Islanded-v0", predictor="hold")
    env.reset(seed=0)
    with pytest.raises(error, match=r"the attacker action \(its action space \(10,\)\) " + message):
        env.step(action)
    assert env.unwrapped.core.state.k[0] == 0  # nothing was stepped
    bad = np.full(10, np.nan)  # NaN inside a well-shaped action is still sanitised to 0
    np.testing.assert_array_equal(env.step(bad)[0], _fresh_step(np.zeros(10)))


def _fresh_step(action: np.ndarray) -> np.ndarray:
    env = gymnasium.make("RHPC-Islanded-v0", predictor="hold")
    env.reset(seed=0)
    return env.step(action)[0]


def test_vector_envs_refuse_actions_of_another_shape():
    from rhpc_env.envs.opponent import OpponentVecEnv
    from rhpc_env.envs.vector import RHPCVecEnv

    vec = gymnasium.make_vec("RHPC-Islanded-v0", num_envs=8, predictor="hold",
                             vectorization_mode="vector_entry_point", info="minimal")
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"the attacker action \(8 envs x its action space "
                                         r"\(10,\)\) must have shape \(8, 10\), got shape \(80,\)"):
        vec.step(np.zeros(80))
    with pytest.raises(TypeError, match="must be numbers"):
        vec.step("go")
    sb3 = RHPCVecEnv(3, "islanded", role="defender", predictor="hold", infos="minimal")
    sb3.reset()
    sb3.step(np.zeros((3, 3), np.float32))  # what SB3 passes: fine
    with pytest.raises(ValueError, match=r"defender action .* must have shape \(3, 3\), got "
                                         r"shape \(9,\)"):
        sb3.step(np.zeros(9))
    opp = OpponentVecEnv(2, "islanded", "defender", [lambda obs: np.zeros((2, 10))],
                         EnvOptions(predictor="hold"))
    opp.reset()
    with pytest.raises(ValueError, match=r"must have shape \(2, 3\), got shape \(2, 1, 3\)"):
        opp.step(np.zeros((2, 1, 3)))
    flat = OpponentVecEnv(2, "islanded", "defender", [lambda obs: np.zeros(20)],
                          EnvOptions(predictor="hold"))
    flat.reset()
    with pytest.raises(ValueError, match=r"the attacker actions of opponent 0 \(function, for 2 "
                                         r"envs\) must have shape \(2, 10\), got shape \(20,\)"):
        flat.step(np.zeros((2, 3)))


def test_parallel_env_refuses_unknown_agents_and_checks_both_actions_before_stepping():
    env = rhpc_env.parallel_env("islanded", predictor="hold")
    env.reset(seed=0)
    good = {"attacker": np.ones(10), "defender": np.zeros(3)}
    with pytest.raises(ValueError, match=r"actions for \['spy'\], which are not agents of this "
                                         r"env; its agents are \['attacker', 'defender'\]"):
        env.step({**good, "spy": np.zeros(1)})
    with pytest.raises(ValueError, match=r"the defender action \(its action space \(3,\)\) must "
                                         r"have shape \(3,\), got shape \(3, 1\)"):
        env.step({"attacker": np.ones(10), "defender": np.zeros((3, 1))})
    defender_only = rhpc_env.parallel_env("islanded", predictor="hold", agents=["defender"])
    defender_only.reset(seed=0)
    with pytest.raises(ValueError, match=r"not agents of this env; its agents are \['defender'\]"):
        defender_only.step(good)
    for _ in range(201):  # past fdi.start_s: the attacker's injection acts
        obs = env.step(good)[0]
    fresh = rhpc_env.parallel_env("islanded", predictor="hold")
    fresh.reset(seed=0)
    for _ in range(201):
        expected = fresh.step(good)[0]
    for agent in obs:  # the refused steps changed nothing (the injection kernel is in place)
        np.testing.assert_array_equal(obs[agent], expected[agent])


COMPILE_PROBE = """
from rhpc_env.envs import core, kernels
core.announce_compilation()
core.announce_compilation()  # once per process, however often an env is built
assert kernels._clean(0.5) == 0.5 and kernels._nan_max(1.0, 2.0) == 2.0
"""


def _probe(code: str, cache: Path) -> str:
    import os
    import subprocess

    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    return out.stderr


def test_numba_compilation_is_announced_once_and_only_on_a_cold_cache(tmp_path):
    """Two small kernels in a fresh NUMBA_CACHE_DIR: compiled (one line on stderr), then loaded
    from the cache by a second process (silent)."""
    from rhpc_env.envs.core import COMPILE_NOTICE

    assert _probe(COMPILE_PROBE, tmp_path).count(COMPILE_NOTICE) == 1
    assert COMPILE_NOTICE not in _probe(COMPILE_PROBE, tmp_path)


@pytest.mark.slow
def test_first_gymnasium_make_on_a_cold_cache_says_it_compiles(tmp_path):
    """The whole first make + reset + step after an install (about a minute of compiling)."""
    from rhpc_env.envs.core import COMPILE_NOTICE

    code = ("import gymnasium, rhpc_env\n"
            "env = gymnasium.make('RHPC-Islanded-v0')\n"
            "env.reset(seed=0)\n"
            "env.step(env.action_space.sample())\n")
    assert _probe(code, tmp_path).count(COMPILE_NOTICE) == 1
    assert COMPILE_NOTICE not in _probe(code, tmp_path)
