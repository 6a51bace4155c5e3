"""Bad input gets a clear error early, and every config the validator accepts runs (issue 9).

Each test here failed on the code before it: a silently dropped ``fdi.attack``, unknown names and
options accepted, unbounded lengths and buffers, pandapower's traceback for a feeder that does
not solve, islanded OPF episodes that collapsed, CSV columns read by position, the LSTM's shared
scratch across threads, and numpy broadcast errors for a model of another size.
"""

import sys
import threading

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
    with pytest.raises(ConfigError, match=r"fdi.attack: unknown attack 'nope'.*'exponential'"):
        load_config(scenario_yaml(tmp_path, fdi={"attack": "nope"}))


def test_fixed_links_respect_the_f_local_bound(tmp_path):
    links = [["DG2", "DG3"], ["DG4", "DG3"], ["DG5", "DG3"]]
    with pytest.raises(ConfigError, match=r"fdi.links: DG3 receives 3 compromised links .*"
                                          r"more than f = 1"):
        load_config(scenario_yaml(tmp_path, fdi={"links": links}))
    with pytest.raises(ConfigError, match="DG3 receives 2 compromised links"):
        RHPCCore("islanded", 1, options=EnvOptions(
            compromised_links=[("DG2", "DG3"), ("DG4", "DG3")]))
    ok = load_config(scenario_yaml(tmp_path, fdi={"links": links, "f": 3, "per_node": 1}))
    assert len(ok.fdi.links) == 3


def test_fdi_attack_yaml_path_is_resolved_beside_the_config(tmp_path):
    (tmp_path / "mine.yaml").write_text("kind: bias\na: 0.05\n")
    cfg = load_config(scenario_yaml(tmp_path, fdi={"attack": "mine.yaml"}))
    assert cfg.fdi.attack == str(tmp_path / "mine.yaml")
    with pytest.raises(ConfigError, match="fdi.attack: file"):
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
    with pytest.raises(ConfigError, match=f"episode_steps: allowed range is \\[1, "
                                          f"{MAX_EPISODE_STEPS}\\]"):
        load_config(scenario_yaml(tmp_path, episode_steps=10**7))
    with pytest.raises(ValueError, match="episode_steps must be None or in"):
        EnvOptions(episode_steps=10**7)


def test_batch_that_would_not_fit_in_memory_is_refused():
    with pytest.raises(ValueError, match=r"num_envs = 4096 x episode_steps = 1000000 needs"):
        RHPCCore("islanded", 4096, learners=("attacker",),
                 options=EnvOptions(episode_steps=MAX_EPISODE_STEPS))


def test_replay_record_window_has_an_upper_bound():
    with pytest.raises(ConfigError, match=r"record_s: allowed range is \(0, 60.0\] s"):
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
    from rhpc_env.evaluation import save_options

    opts = EnvOptions(knowledge="full")
    venv = RHPCVecEnv(1, "islanded", role="attacker", infos="minimal", knowledge="full")
    path = tmp_path_factory.mktemp("model") / "attacker.zip"
    PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu").save(path)
    save_options(path, opts, role="attacker")
    return path


def test_model_of_another_observation_size_names_both_sizes(full_knowledge_attacker):
    from agents import load_sb3_policy
    from rhpc_env.evaluation import Matchup, check_model_fits, evaluate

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
    from rhpc_env.evaluation import Matchup, evaluate

    with pytest.raises(ValueError, match="is a trained attacker model; it cannot play the "
                                         "defender"):
        evaluate(Matchup("islanded", "rhpc-tuned", "none",
                         defender_model=str(full_knowledge_attacker)), [0], episode_steps=5)


def test_dispatch_error_is_a_config_error():
    from rhpc_env.grid.dispatch import DispatchError

    assert issubclass(DispatchError, ConfigError)
