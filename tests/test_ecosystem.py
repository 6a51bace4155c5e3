"""The envs in the libraries people use: registration without ``import rhpc_env``, PettingZoo's
``max_cycles``, the flat info, the horizon warning through ``gymnasium.make``, the vector
classes' bases (skrl's wrapper detection), the renderer's reused figure, and (when installed)
TorchRL, skrl and Tianshou on the flat info without a user wrapper."""

import dataclasses
import functools
import subprocess
import sys
import textwrap
import types
import warnings

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.vector import VectorEnv
from pettingzoo.test import max_cycles_test, parallel_api_test

import rhpc_env
from rhpc_env.config import load_config
from rhpc_env.envs.core import INFO_MODES, TERM_NAMES
from rhpc_env.envs.registration import GYM_IDS, register_gymnasium_envs
from rhpc_env.envs.vector import AttackerVectorEnv, DefenderVectorEnv, RHPCVecEnv

PRED = "hold"  # the ecosystem checks do not need the LSTM predictor
STEPS = 12


def short_cfg(mode: str = "islanded", steps: int = STEPS, start_s: float = 0.02):
    """Short episodes whose injections act from step 2."""
    cfg = load_config(mode)
    return cfg.replace(episode_steps=steps, fdi=dataclasses.replace(cfg.fdi, start_s=start_s))


def zeros(space) -> np.ndarray:
    return np.zeros(space.shape, np.float32)


def assert_flat(info: dict, batch: int | None = None) -> None:
    """One level, only numeric numpy arrays (the batch axis first when ``batch``) and numeric
    numpy scalars (one env)."""
    assert info, "the flat info is empty"
    for key, value in info.items():
        assert isinstance(key, str) and key, key
        assert isinstance(value, (np.ndarray, np.generic)), (key, type(value))
        assert value.dtype.kind in "biuf", (key, value.dtype)
        if batch is not None:
            assert isinstance(value, np.ndarray) and value.shape[:1] == (batch,), (key,
                                                                                 value.shape)


# ------------------------------------------------------------------------------------------
# Registration without import


def test_fresh_process_makes_every_id_without_import_rhpc_env(tmp_path):
    """Gymnasium 1.x has no plugin loader; its module prefix ("rhpc_env:<id>") imports the
    package inside ``make`` / ``make_vec``: what RLlib's env runners and AsyncVectorEnv workers
    do with the string."""
    code = textwrap.dedent(f"""
        import sys
        import gymnasium as gym
        assert "rhpc_env" not in sys.modules
        for env_id in {list(GYM_IDS)!r}:
            env = gym.make("rhpc_env:" + env_id, predictor={PRED!r})
            assert env.spec.id == env_id and env.spec.max_episode_steps == 1000
            obs, info = env.reset(seed=0)
            obs, *_ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
        venv = gym.make_vec("rhpc_env:RHPC-Islanded-Defender-v0", num_envs=2,
                            vectorization_mode="vector_entry_point", predictor={PRED!r})
        assert venv.reset(seed=0)[0].shape == (2, 161)
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


def test_gymnasium_registration_is_idempotent():
    before = {env_id: gym.spec(env_id) for env_id in GYM_IDS}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "overriding environment" warning
        register_gymnasium_envs()
    assert all(gym.spec(env_id) is spec for env_id, spec in before.items())


# ------------------------------------------------------------------------------------------
# PettingZoo: max_cycles, the API test on the flat info


def test_pettingzoo_max_cycles_test():
    cfg = short_cfg()
    mod = types.SimpleNamespace(
        parallel_env=functools.partial(rhpc_env.parallel_env, cfg, predictor=PRED),
        env=functools.partial(rhpc_env.env, cfg, predictor=PRED))
    max_cycles_test(mod)


def test_max_cycles_is_episode_steps():
    env = rhpc_env.parallel_env(short_cfg(steps=40), predictor=PRED, max_cycles=7)
    assert env.core.T == 7
    env.reset(seed=0)
    for k in range(7):
        _, _, _, truncs, _ = env.step({a: zeros(env.action_space(a)) for a in env.agents})
        assert all(truncs.values()) == (k == 6)
    assert not env.agents
    same = rhpc_env.parallel_env(short_cfg(), predictor=PRED, max_cycles=9, episode_steps=9)
    assert same.core.T == 9
    with pytest.raises(ValueError, match="max_cycles = 9 and episode_steps = 8"):
        rhpc_env.parallel_env(short_cfg(), predictor=PRED, max_cycles=9, episode_steps=8)
    made = pettingzoo.make("parallel", "RHPC-Islanded-v0", config=short_cfg(steps=40),
                           predictor=PRED, max_cycles=5)
    assert made.core.T == 5


def test_parallel_api_test_with_flat_info():
    env = rhpc_env.parallel_env(short_cfg(), predictor=PRED, info="flat")
    parallel_api_test(env, num_cycles=STEPS + 3)


# ------------------------------------------------------------------------------------------
# The flat info


def test_flat_info_is_one_level_of_numbers_and_arrays_with_stable_keys():
    full = rhpc_env.parallel_env(short_cfg(), predictor=PRED)
    flat = rhpc_env.parallel_env(short_cfg(), predictor=PRED, info="flat")
    _, info_full = full.reset(seed=3)
    _, info_flat = flat.reset(seed=3)
    keys = list(info_flat["attacker"])
    assert "grid.vm_pu" in keys and "reward_terms.damage" in keys and "x" in keys
    steps = [(info_full, info_flat)]
    for _ in range(3):
        acts = {a: np.full(full.action_space(a).shape, 0.3, np.float32) for a in full.agents}
        steps.append((full.step(acts)[-1], flat.step(acts)[-1]))
    for nested_by_agent, flat_by_agent in steps:
        for agent in ("attacker", "defender"):
            nested, info = nested_by_agent[agent], flat_by_agent[agent]
            assert list(info) == keys  # the same keys, in the same order, at every step
            assert_flat(info)
            np.testing.assert_array_equal(info["grid.vm_pu"], nested["grid"]["vm_pu"])
            assert info["grid.converged"] == nested["grid"]["converged"]
            np.testing.assert_array_equal(info["phi"], nested["phi"])
            terms = [k.split(".", 1)[1] for k in keys if k.startswith("reward_terms.")]
            assert terms == [t for t in TERM_NAMES if t in nested["reward_terms"]]
            for t in terms:
                assert info[f"reward_terms.{t}"] == nested["reward_terms"][t]


def test_flat_and_minimal_info_of_the_gymnasium_views_and_vector_envs():
    cfg = short_cfg()
    env = gym.make("RHPC-Islanded-Defender-v0", config=cfg, predictor=PRED, info="flat",
                   max_episode_steps=STEPS)
    _, info = env.reset(seed=0, options={"attack": "ramp"})
    assert_flat(info)
    core = env.unwrapped.core
    assert core.suite.names[info["attack_id"]] == "ramp" and "attack" not in info
    _, _, _, _, step_info = env.step(zeros(env.action_space))
    assert list(step_info) == list(info)

    venv = gym.make_vec("RHPC-Islanded-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        config=cfg, predictor=PRED, info="flat", max_episode_steps=STEPS)
    _, info = venv.reset(seed=0)
    assert_flat(info, batch=2)
    assert info["grid.vm_pu"].shape == (2, 33)
    _, _, _, _, info = venv.step(np.zeros((2, venv.single_action_space.shape[0]), np.float32))
    assert_flat(info, batch=2)
    dvec = DefenderVectorEnv(2, cfg, predictor=PRED, info="flat")
    assert dvec.reset(seed=0)[1]["attack_id"].dtype.kind == "i"

    sb3 = RHPCVecEnv(2, cfg, role="defender", infos="flat", predictor=PRED)
    sb3.reset()
    _, _, _, infos = sb3.step(np.zeros((2, 3), np.float32))
    for i in infos:
        assert_flat(i)

    minimal = gym.make("RHPC-Islanded-v0", config=cfg, predictor=PRED, info="minimal")
    assert minimal.reset(seed=0)[1] == {}
    par = rhpc_env.parallel_env(cfg, predictor=PRED, info="minimal")
    assert par.reset(seed=0)[1] == {"attacker": {}, "defender": {}}
    for bad in ("nested", None):
        with pytest.raises(ValueError, match="info must be one of"):
            rhpc_env.parallel_env(cfg, predictor=PRED, info=bad)
    assert INFO_MODES == ("full", "flat", "minimal")


def test_unknown_option_uses_pythons_wording():
    """TorchRL's GymEnv probes ``frameskip`` and drops it on "unexpected keyword argument"."""
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gym.make("RHPC-Islanded-v0", predictor=PRED, frameskip=1)


# ------------------------------------------------------------------------------------------
# Horizon warning through gymnasium.make


def test_horizon_warning_through_gym_make():
    steps = 6
    env = gym.make("RHPC-Islanded-v0", config=short_cfg(steps=steps), predictor=PRED,
                   max_episode_steps=steps + 3)
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(steps):
            env.step(zeros(env.action_space))
    assert not [w for w in caught if "episode_steps" in str(w.message)]
    with pytest.warns(UserWarning, match=rf"step {steps + 1} is past the scenario's "
                                         rf"episode_steps = {steps}"):
        env.step(zeros(env.action_space))
    with warnings.catch_warnings(record=True) as caught:  # once per env
        warnings.simplefilter("always")
        _, _, _, truncated, _ = env.step(zeros(env.action_space))
        _, _, _, truncated, _ = env.step(zeros(env.action_space))
    assert truncated and not [w for w in caught if "episode_steps" in str(w.message)]

    matching = gym.make("RHPC-Islanded-v0", config=short_cfg(steps=steps), predictor=PRED,
                        max_episode_steps=steps)
    matching.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(steps):
            *_, truncated, _ = matching.step(zeros(matching.action_space))
    assert truncated and not [w for w in caught if "episode_steps" in str(w.message)]


# ------------------------------------------------------------------------------------------
# Vector classes: VectorEnv a direct base (skrl's wrap_env reads __bases__)


@pytest.mark.parametrize("cls", [AttackerVectorEnv, DefenderVectorEnv])
def test_vector_classes_derive_straight_from_vector_env(cls):
    assert VectorEnv in cls.__bases__
    between = cls.__mro__[1:cls.__mro__.index(VectorEnv)]
    assert not [c for c in between if issubclass(c, VectorEnv)]  # no VectorEnv in between
    # skrl's detection: the direct bases' "<module>.<name>" strings must match "gymnasium.*"
    names = [str(b).replace("<class '", "").replace("'>", "") for b in cls.__bases__]
    assert "gymnasium.vector.vector_env.VectorEnv" in names
    venv = gym.make_vec("RHPC-Islanded-v0", num_envs=1, vectorization_mode="vector_entry_point",
                        config=short_cfg(), predictor=PRED, max_episode_steps=STEPS)
    assert VectorEnv in type(venv.unwrapped).__bases__


# ------------------------------------------------------------------------------------------
# Rendering: one figure, updated


def test_render_reuses_the_figure_and_keeps_the_frame_shape():
    env = rhpc_env.parallel_env(short_cfg(), predictor=PRED, render_mode="rgb_array")
    env.reset(seed=0)
    act = {a: zeros(env.action_space(a)) for a in env.agents}
    env.step(act)
    first = env.render()
    fig = env._renderer._fig
    for _ in range(4):
        env.step(act)
    second = env.render()
    assert env._renderer._fig is fig
    assert first.shape == second.shape and first.dtype == second.dtype == np.uint8
    assert first.ndim == 3 and first.shape[2] == 3 and not np.array_equal(first, second)
    env.reset(seed=1)  # a new episode: the same figure
    env.step(act)
    assert env.render().shape == first.shape and env._renderer._fig is fig
    env.close()


def test_benchmark_render_runs_both_ways():
    from rhpc_env.lab.bench import bench_render

    out = bench_render(short_cfg(steps=8), frames=2)
    assert out["update_fps"] > 0 and out["redraw_fps"] > 0 and out["steps"] == 8
    assert out["frame_shape"][2] == 3


# ------------------------------------------------------------------------------------------
# Optional libraries, on the flat info without a user wrapper


def test_torchrl_pettingzoo_wrapper_and_gymenv():
    pytest.importorskip("torchrl", reason="TorchRL is optional (pip install torchrl)")
    from torchrl.envs import GymEnv, PettingZooWrapper

    par = PettingZooWrapper(env=rhpc_env.parallel_env(short_cfg(), predictor=PRED, info="flat"))
    td = par.rollout(3)
    assert ("attacker", "info", "grid.vm_pu") in td.keys(True, True)
    env = GymEnv("RHPC-Islanded-v0", config=short_cfg(), predictor=PRED, info="flat")
    env.auto_register_info_dict()  # infers the info specs from a rollout: needs the flat info
    td = env.rollout(3)
    assert td["next", "grid.vm_pu"].shape == (3, 33)


def test_skrl_wrap_env_detects_vector_and_parallel_envs():
    pytest.importorskip("skrl", reason="skrl is optional (pip install skrl)")
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    venv = gym.make_vec("RHPC-Islanded-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        config=short_cfg(), predictor=PRED, info="flat", max_episode_steps=STEPS)
    wrapped = wrap_env(venv, verbose=False)
    assert type(wrapped).__name__ == "GymnasiumWrapper" and wrapped.num_envs == 2
    obs, _ = wrapped.reset()
    obs, reward, *_ = wrapped.step(torch.zeros(2, wrapped.action_space.shape[0]))
    assert obs.shape == (2, 72) and reward.shape == (2, 1)
    par = wrap_env(rhpc_env.parallel_env(short_cfg(), predictor=PRED, info="flat"),
                   verbose=False)
    assert type(par).__name__ == "PettingZooWrapper"


def test_tianshou_vector_env_on_flat_info():
    pytest.importorskip("tianshou", reason="Tianshou is optional (pip install tianshou)")
    from tianshou.env import DummyVectorEnv

    venv = DummyVectorEnv([functools.partial(gym.make, "RHPC-Islanded-v0", config=short_cfg(),
                                             predictor=PRED, info="flat")] * 2)
    obs, info = venv.reset(seed=0)
    obs, reward, terminated, truncated, info = venv.step(np.zeros((2, 10), np.float32))
    assert obs.shape == (2, 72) and reward.shape == (2,)
    assert_flat({k: v for k, v in info[0].items() if k != "env_id"})  # env_id: Tianshou's


def test_torchrl_check_env_specs_and_100_step_rollouts():
    """TorchRL's own checker on the flat-info PettingZoo env and on the vector id, then 100
    steps of each (episodes of 12 steps: the resets happen inside the rollouts)."""
    pytest.importorskip("torchrl", reason="TorchRL is optional (pip install torchrl)")
    from torchrl.envs import GymEnv, PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    par = PettingZooWrapper(env=rhpc_env.parallel_env(short_cfg(), predictor=PRED, info="flat"))
    check_env_specs(par)
    td = par.rollout(100, break_when_any_done=False)
    assert td.batch_size == (100,)
    vec = GymEnv("RHPC-Islanded-v0", num_envs=4, config=short_cfg(), predictor=PRED,
                 info="flat")
    check_env_specs(vec)
    td = vec.rollout(100, break_when_any_done=False)
    assert td.batch_size == (4, 100)
    assert np.isfinite(td["next", "reward"].numpy()).all()


def test_skrl_ppo_trains_1000_steps_on_the_detected_vector_env():
    """skrl's PPO on ``wrap_env`` of the registered vector env (automatic detection), 1,000
    env steps over 4 envs, skrl's own models and trainer."""
    pytest.importorskip("skrl", reason="skrl is optional (pip install skrl)")
    import torch
    from skrl.agents.torch.ppo import PPO, PPO_CFG
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
    from skrl.trainers.torch import SequentialTrainer

    class Policy(GaussianMixin, Model):
        def __init__(self, obs, act, device):
            Model.__init__(self, observation_space=obs, action_space=act, device=device)
            GaussianMixin.__init__(self, clip_actions=True)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 32),
                                           torch.nn.Tanh(),
                                           torch.nn.Linear(32, self.num_actions))
            self.log_std = torch.nn.Parameter(torch.zeros(self.num_actions))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {"log_std": self.log_std}

    class Value(DeterministicMixin, Model):
        def __init__(self, obs, act, device):
            Model.__init__(self, observation_space=obs, action_space=act, device=device)
            DeterministicMixin.__init__(self)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 32),
                                           torch.nn.Tanh(), torch.nn.Linear(32, 1))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {}

    torch.manual_seed(0)
    venv = gym.make_vec("RHPC-Islanded-v0", num_envs=4, vectorization_mode="vector_entry_point",
                        config=short_cfg(steps=50), predictor=PRED, info="flat",
                        max_episode_steps=50)
    env = wrap_env(venv, verbose=False)
    assert type(env).__name__ == "GymnasiumWrapper"
    models = {"policy": Policy(env.observation_space, env.action_space, env.device),
              "value": Value(env.observation_space, env.action_space, env.device)}
    cfg = PPO_CFG(rollouts=50, learning_epochs=2, mini_batches=2)
    cfg.experiment.write_interval = 0
    cfg.experiment.checkpoint_interval = 0
    agent = PPO(models=models, memory=RandomMemory(memory_size=50, num_envs=4, device=env.device),
                cfg=cfg, observation_space=env.observation_space,
                action_space=env.action_space, device=env.device)
    before = [p.detach().clone() for p in models["policy"].parameters()]
    SequentialTrainer(cfg={"timesteps": 250, "headless": True, "disable_progressbar": True},
                      env=env, agents=agent).train()  # 250 steps x 4 envs
    after = list(models["policy"].parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))


def test_cleanrl_style_ppo_over_gymnasium_vector_2000_steps():
    """A CleanRL-style PPO loop (one file, torch, ``gymnasium.make_vec``, next-step autoreset
    handled as CleanRL does) for 2,000 env steps: 4 envs x 5 rollouts of 100 steps."""
    import torch

    torch.manual_seed(0)
    envs = gym.make_vec("RHPC-Islanded-v0", num_envs=4, vectorization_mode="vector_entry_point",
                        config=short_cfg(steps=60), predictor=PRED, info="minimal",
                        max_episode_steps=60)
    n_obs, n_act = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    actor = torch.nn.Sequential(torch.nn.Linear(n_obs, 32), torch.nn.Tanh(),
                                torch.nn.Linear(32, n_act))
    critic = torch.nn.Sequential(torch.nn.Linear(n_obs, 32), torch.nn.Tanh(),
                                 torch.nn.Linear(32, 1))
    log_std = torch.nn.Parameter(torch.zeros(n_act))
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters(), log_std], lr=3e-4)
    obs, _ = envs.reset(seed=0)
    steps, t_roll, gamma, lam = 0, 100, 0.99, 0.95
    while steps < 2000:
        buf = {k: [] for k in ("obs", "act", "logp", "rew", "done", "val")}
        for _ in range(t_roll):
            o = torch.as_tensor(obs, dtype=torch.float32)
            with torch.no_grad():
                dist = torch.distributions.Normal(actor(o), log_std.exp())
                act = dist.sample()
                buf["logp"].append(dist.log_prob(act).sum(-1))
                buf["val"].append(critic(o).squeeze(-1))
            obs, rew, term, trunc, _ = envs.step(act.numpy())
            buf["obs"].append(o)
            buf["act"].append(act)
            buf["rew"].append(torch.as_tensor(rew, dtype=torch.float32))
            buf["done"].append(torch.as_tensor(term | trunc, dtype=torch.float32))
            steps += envs.num_envs
        with torch.no_grad():
            nxt = critic(torch.as_tensor(obs, dtype=torch.float32)).squeeze(-1)
        adv, last = torch.zeros(t_roll, envs.num_envs), torch.zeros(envs.num_envs)
        for t in reversed(range(t_roll)):
            v_next = nxt if t == t_roll - 1 else buf["val"][t + 1]
            live = 1.0 - buf["done"][t]
            delta = buf["rew"][t] + gamma * v_next * live - buf["val"][t]
            last = delta + gamma * lam * live * last
            adv[t] = last
        o, a = torch.stack(buf["obs"]).flatten(0, 1), torch.stack(buf["act"]).flatten(0, 1)
        logp_old = torch.stack(buf["logp"]).flatten()
        ret = (adv + torch.stack(buf["val"])).flatten()
        adv = adv.flatten()
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        for _ in range(2):
            dist = torch.distributions.Normal(actor(o), log_std.exp())
            ratio = (dist.log_prob(a).sum(-1) - logp_old).exp()
            pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
            loss = pg + 0.5 * (critic(o).squeeze(-1) - ret).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            assert torch.isfinite(loss)
    assert steps == 2000
