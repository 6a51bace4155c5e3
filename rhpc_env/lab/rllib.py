"""The RLlib plumbing of self-play: env creator, module mapping, filters, algorithm, Ray init.

RLlib's new API stack: PPO on ``ParallelPettingZooEnv(rhpc_env.parallel_env(<scenario>))``
(registered under :data:`ENV_NAME` with ``ray.tune.registry.register_env``; the creator,
:func:`make_selfplay_env`, imports ``rhpc_env`` inside each env runner, so the runners need
nothing but the installed package), one RLModule per role of :data:`ROLES` (the agent id being
the module id, :func:`map_agent_to_module`; policy and value function in separate networks, the
defender's returns being in the -100s), observations mean-std filtered per agent
(:func:`per_agent_mean_std_filter`, an env-to-module connector whose statistics are synced
between runners and saved in the checkpoints). :func:`init_ray` starts a Ray cluster of this
process (``ray.init(address="local")``, a CPU per env runner, at least the machine's cores) or
joins a running one, whose nodes must have this package installed.

After training: :func:`train_only` makes one role the trainable one, :func:`digests` hashes each
role's weights (the frozen role's must not change), :func:`deterministic_policy` turns a trained
module into an observation -> action function over a batch (the policy callables of
:func:`rhpc_env.lab.evaluation.evaluate`).

Ray is imported inside the functions only: without ``ray[rllib]`` this module imports, and
:func:`require_ray` says in one line how to install it.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROLES = ("attacker", "defender")
"""The agents, each its own RLModule (module id = agent id); phase p trains ROLES[p % 2]."""

ENV_NAME = "rhpc_selfplay"
"""The name the env creator is registered under (``ray.tune.registry.register_env``)."""

INSTALL = ('pip install torch==2.13.0 && pip install -e ".[rllib]" in a separate virtual '
           'environment (ray pins gymnasium 1.2.2)')

Policy = Callable[[np.ndarray], np.ndarray]


def require_ray() -> None:
    """Exit with one line when ray[rllib] is not importable (status 1)."""
    try:
        import ray  # noqa: F401
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except ImportError as err:
        sys.stderr.write(f"{Path(sys.argv[0]).name}: error: ray[rllib] is not installed "
                         f"({err}); {INSTALL}\n")
        raise SystemExit(1) from None


def make_selfplay_env(env_config: dict) -> Any:
    """RLlib's env creator: ``ParallelPettingZooEnv`` of ``rhpc_env.parallel_env`` that also
    counts the time spent inside the env (``env_seconds``, ``env_steps``). It runs in each env
    runner and imports ``rhpc_env`` there."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import rhpc_env

    class TimedParallelPettingZooEnv(ParallelPettingZooEnv):
        env_seconds = 0.0
        env_steps = 0

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
            start = time.perf_counter()
            obs, info = self.par_env.reset(seed=seed, options=options)
            self.env_seconds += time.perf_counter() - start
            return obs, info or {}

        def step(self, action_dict: dict) -> Any:
            start = time.perf_counter()
            obs, rew, terms, truncs, infos = self.par_env.step(action_dict)
            self.env_seconds += time.perf_counter() - start
            self.env_steps += 1
            terms["__all__"] = all(terms.values())
            truncs["__all__"] = all(truncs.values())
            return obs, rew, terms, truncs, infos

    env = rhpc_env.parallel_env(env_config["scenario"], info=env_config.get("info", "minimal"),
                                **env_config["options"])
    return TimedParallelPettingZooEnv(env)


def per_agent_mean_std_filter(*_: Any) -> Any:
    """RLlib's ``MeanStdFilter`` for agents of different observation sizes (env-to-module
    connector factory). RLlib 2.61's ``merge_states`` asserts every agent's filter has the
    first agent's shape (72 attacker values against 161 defender ones fail it); this one
    merges each agent's statistics into its own filter."""
    import tree
    from ray.rllib.connectors.env_to_module.mean_std_filter import MeanStdFilter
    from ray.rllib.utils.filter import MeanStdFilter as Filter
    from ray.rllib.utils.filter import RunningStat

    class PerAgentMeanStdFilter(MeanStdFilter):
        def merge_states(self, states: list[dict]) -> dict:
            if self._filters is None:
                self._init_new_filters()
            for state in states:
                for agent_id, st in state.items():
                    other = Filter(st["shape"], demean=st["de_mean_to_zero"],
                                   destd=st["de_std_to_one"], clip=st["clip_by_value"])
                    other.buffer = tree.unflatten_as(
                        st["shape"], [RunningStat.from_state(s) for s in st["running_stats"]])
                    self._filters[agent_id].apply_changes(other, with_buffer=False)
            return self._get_state_from_filters(self._filters)

    return PerAgentMeanStdFilter(multi_agent=True)


def episode_stats_callbacks() -> type:
    """An RLlib callbacks class that sums, per iteration, each agent's episode return over the
    episodes that ended (``selfplay/return_sum/<agent>``) and counts them
    (``selfplay/episodes``): the phase's mean reward per role is their ratio."""
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class EpisodeStats(RLlibCallback):
        def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **_: Any) -> None:
            for agent_id, sa_episode in episode.agent_episodes.items():
                metrics_logger.log_value(("selfplay", "return_sum", str(agent_id)),
                                         float(sa_episode.get_return()), reduce="sum")
            metrics_logger.log_value(("selfplay", "episodes"), 1, reduce="sum")

    return EpisodeStats


def map_agent_to_module(agent_id: str, *_: Any, **__: Any) -> str:
    """Each agent is played by the module of its own name."""
    return agent_id


def algo_config(args: Any, env_config: dict, num_env_runners: int) -> Any:
    """The PPOConfig of a self-play run (RLlib's new API stack; ``args``: the run's
    :class:`rhpc_env.lab.selfplay.SelfPlayArgs`); ``ROLES[0]`` trainable."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config)
        .env_runners(num_env_runners=num_env_runners,
                     num_envs_per_env_runner=args.num_envs_per_env_runner,
                     rollout_fragment_length="auto",
                     env_to_module_connector=per_agent_mean_std_filter)
        .multi_agent(policies=list(ROLES), policy_mapping_fn=map_agent_to_module,
                     policies_to_train=[ROLES[0]])
        .rl_module(rl_module_spec=MultiRLModuleSpec(
                       rl_module_specs={role: RLModuleSpec() for role in ROLES}),
                   model_config=DefaultModelConfig(fcnet_hiddens=list(args.net_arch),
                                                   fcnet_activation="tanh",
                                                   vf_share_layers=False))
        .training(train_batch_size_per_learner=args.train_batch_size,
                  minibatch_size=args.minibatch_size, num_epochs=args.num_epochs,
                  lr=args.learning_rate, gamma=args.gamma, lambda_=args.gae_lambda,
                  entropy_coeff=args.entropy_coeff, vf_clip_param=args.vf_clip_param)
        .callbacks(episode_stats_callbacks())
        .debugging(seed=args.seed)
    )


def init_ray(address: str | None, num_cpus: int | None, runners: int) -> None:
    """Join ``address`` or start a local cluster with ``num_cpus`` CPUs (default a CPU per env
    runner, at least the machine's cores), then register the env creator."""
    import ray
    from ray.tune.registry import register_env

    if address:
        ray.init(address=address, include_dashboard=False)
    else:
        cpus = num_cpus or max(os.cpu_count() or 1, runners)
        # "local": always a new cluster of this process, never one ray.init would find running
        ray.init(address="local", num_cpus=cpus, include_dashboard=False)
    register_env(ENV_NAME, make_selfplay_env)


def train_only(algo: Any, role: str) -> None:
    """Make ``role`` the only trainable module: on the learners (what decides), the env
    runners and the algorithm's own config (what checkpoints record)."""
    roles = [role]
    algo.learner_group.foreach_learner(
        lambda learner: learner.config.multi_agent(policies_to_train=roles))
    algo.env_runner_group.foreach_env_runner(
        lambda runner: runner.config.multi_agent(policies_to_train=roles), local_env_runner=True)
    algo.config._is_frozen = False  # as Algorithm.add_module does
    algo.config.multi_agent(policies_to_train=roles)
    algo.config.freeze()


def weight_digest(state: dict) -> str:
    """A short hash of an RLModule's weights (a state dict of arrays or tensors)."""
    digest = hashlib.sha256()
    for key, value in sorted(state.items()):
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        digest.update(key.encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    return digest.hexdigest()[:16]


def digests(algo: Any) -> dict[str, str]:
    """Each role's weights as the learner holds them (policy and value function): the frozen
    role's must not change during a phase. (The env runners' copies are inference-only: the
    value head there is never synced, so they are not the record.)"""
    weights = algo.learner_group.get_weights(module_ids=list(ROLES))
    return {role: weight_digest(weights[role]) for role in ROLES}


def runner_pids(algo: Any) -> list[int]:
    """The process ids of the remote env runners."""
    return sorted(algo.env_runner_group.foreach_env_runner(
        lambda runner: os.getpid(), local_env_runner=False))


def obs_filters(algo: Any) -> dict[str, Policy]:
    """Each agent's observation filter, as trained (the env-to-module MeanStdFilter's state),
    over one observation or a batch of them."""
    import tree
    from ray.rllib.utils.filter import MeanStdFilter, RunningStat

    if algo.env_runner is not None:
        pipeline = algo.env_runner.get_state()["env_to_module_connector"]
    else:
        pipeline = algo.env_to_module_connector.get_state()
    state = next(v for k, v in pipeline.items() if "MeanStdFilter" in k)
    filters = {}
    for agent_id, st in state.items():
        f = MeanStdFilter(st["shape"], demean=st["de_mean_to_zero"], destd=st["de_std_to_one"],
                          clip=st["clip_by_value"])
        f.running_stats = tree.unflatten_as(
            st["shape"], [RunningStat.from_state(s) for s in st["running_stats"]])
        filters[agent_id] = lambda obs, f=f: f(obs, update=False)
    return filters


def deterministic_policy(algo: Any, role: str, filters: dict[str, Policy]) -> Policy:
    """The trained module of ``role`` as (B, obs) -> (B, action): filtered observations, the
    mode of its action distribution, clipped to [-1, 1]."""
    import torch

    module = algo.get_module(role)
    dist_cls = module.get_inference_action_dist_cls()

    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(filters[role](obs), np.float32))
        with torch.no_grad():
            out = module.forward_inference({"obs": x})
        action = dist_cls.from_logits(out["action_dist_inputs"]).to_deterministic().sample()
        return np.clip(action.cpu().numpy(), -1.0, 1.0)

    return act
