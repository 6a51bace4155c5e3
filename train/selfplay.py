"""Train the attacker and the defender together with RLlib: multi-agent PPO, roles in turn.

    python train/selfplay.py                       # defaults: configs/train/selfplay.yaml
    python train/selfplay.py --phases 6 --iters-per-phase 5 --num-env-runners 4
    python train/selfplay.py --resume              # continue the latest run after its last phase
    python train/selfplay.py --resume --phases 8   # ... and extend it to 8 phases
    python train/selfplay.py --address auto --num-env-runners 32   # on a running Ray cluster
    python train/selfplay.py --measure-scaling     # env steps/s with 1, 2, 4 env runners

Needs ``ray[rllib]``, which pins gymnasium 1.2.2: install it in its own virtual environment
(``pip install torch==2.13.0 && pip install -e ".[rllib]"``). Ray is imported only after the
arguments are checked, so ``--help`` and the argument errors work without it.

RLlib's new API stack: PPO on ``ParallelPettingZooEnv(rhpc_env.parallel_env(<scenario>))``
(registered with ``ray.tune.registry.register_env``; the creator imports ``rhpc_env`` inside
each env runner, so the runners need nothing but the installed package), one RLModule per
role (``attacker``, ``defender``, the agent id being the module id; policy and value function
in separate networks, the defender's returns being in the -100s), observations mean-std
filtered per agent (an env-to-module connector whose statistics are synced between runners and
saved in the checkpoints). Without ``--address`` the script starts a Ray cluster of its own
(``ray.init(address="local")``, a CPU per env runner, at least the machine's cores); with it,
it joins a running one, whose nodes must have this package installed.

Training runs in ``--phases`` phases of ``--iters-per-phase`` iterations; phase 1 trains the
attacker, phase 2 the defender, and so on (RARL, Pinto et al. 2017): ``policies_to_train``
names the phase's role, the other role keeps acting with its (stochastic) policy and its
weights do not change (its observation statistics keep updating: the filter is per agent,
not per trained module).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``; ``<out>/latest.json`` names the newest):
``args.json`` first, after every phase ``phases/phase_<p>/`` (RLlib's ``save_to_path`` into a
hidden temporary folder, renamed when complete, with the phases' statistics in
``selfplay.json``) and ``state.json``, at the end ``report.json`` and ``report.md``. ``--resume``
continues after the newest phase that restores (a damaged one is skipped, and said so), with
the arguments in the run's ``args.json``; of the flags given with it only those in
``MAY_CHANGE`` may differ from the run's (a larger ``--phases`` extends it; ``--address`` and
``--num-env-runners`` may move it to a cluster). A resumed run has the phase's weights,
optimizer states and observation statistics; its random streams are new ones. ``--overwrite``
replaces only a run folder of this script (its ``.rhpc-run.json``), and a running run's folder
(locked: its ``.rhpc-run.lock``) is neither shared, resumed nor overwritten.

The report gives, per phase, the mean episode reward of each role over the episodes that phase
completed, then the final policies (deterministic: the Gaussian's mean) on held-out seeds: the
attacker against the paper's fixed sigma (the RHPC reference) and against the trained defender,
and the trained defender beside the paper's sigma without attack.

``--measure-scaling`` builds the algorithm with each of ``--scaling-runners`` env runners and
times sampling only (``EnvRunner.sample`` on every runner at once, after a warm-up), the env's
own share of each runner's sampling time (the time inside ``RHPCParallelEnv.step`` and
``reset``), a cProfile of one runner and one training iteration (sampling against learning),
and writes ``<scaling-out>/selfplay_scaling.md`` and ``.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.config import ConfigError, load_config  # noqa: E402
from rhpc_env.envs.registration import PETTINGZOO_IDS  # noqa: E402
from rhpc_env.lab.training import (  # noqa: E402
    MAX_NUM_ENVS,
    SCALE,
    SEED,
    THREADS,
    WEIGHT,
    NotWritableError,
    Range,
    Run,
    RunError,
    atomic_write_bytes,
    atomic_write_json,
    begin_run,
    check_layers,
    check_ranges,
    check_seed_span,
    claim_run,
    default_run_name,
    explicit_flags,
    fail,
    load_newest,
    make_env_options,
    note_unreadable,
    open_run,
    parse_args,
)

ROLES = ("attacker", "defender")
"""The agents, each its own RLModule (module id = agent id); phase p trains ROLES[p % 2]."""

INSTALL = ('pip install torch==2.13.0 && pip install -e ".[rllib]" in a separate virtual '
           'environment (ray pins gymnasium 1.2.2)')


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/selfplay.yaml, allowed values in
    :data:`RULES` and :func:`validate`)."""

    env: str = "RHPC-Islanded-v0"
    phases: int = 4
    iters_per_phase: int = 3
    num_env_runners: int = 2
    num_envs_per_env_runner: int = 1
    train_batch_size: int = 4000
    minibatch_size: int = 500
    num_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coeff: float = 0.0
    vf_clip_param: float = 1e4
    net_arch: tuple[int, ...] = (64, 64)
    seed: int = 0
    episode_steps: int = 1000
    predictor: str | None = None
    phi_max: float = 0.02
    injection_form: str = "rate"
    knowledge: str = "full"
    lambda_alarm: float = 0.02
    energy_cost: float = 0.0
    sigma_per_node: bool = False
    sigma_max: float = 10.0
    eval_seeds: int = 4
    eval_seed_start: int = 400_000
    address: str | None = None
    num_cpus: int | None = None
    threads: int = 1
    out: str = "runs/selfplay"
    run_name: str | None = None
    resume: bool = False
    overwrite: bool = False
    measure_scaling: bool = False
    scaling_runners: tuple[int, ...] = (1, 2, 4)
    scaling_steps: int = 3000
    scaling_out: str = "train/results"


RULES = {
    "phases": Range(1),
    "iters_per_phase": Range(1),
    "num_env_runners": Range(0, 1024),
    "num_envs_per_env_runner": Range(1, MAX_NUM_ENVS),
    "train_batch_size": Range(2),
    "minibatch_size": Range(1),
    "num_epochs": Range(1),
    "learning_rate": Range(0, 1, lo_open=True),
    "gamma": Range(0, 1, lo_open=True),
    "gae_lambda": Range(0, 1),
    "entropy_coeff": Range(0),
    "vf_clip_param": Range(0, lo_open=True),
    "seed": SEED,
    "episode_steps": Range(1, 1_000_000),
    "phi_max": SCALE,
    "lambda_alarm": WEIGHT,
    "energy_cost": WEIGHT,
    "sigma_max": SCALE,
    "eval_seeds": (Range(0), Range(hi=MAX_NUM_ENVS)),
    "eval_seed_start": SEED,
    "threads": THREADS,
    "scaling_steps": Range(1),
}
"""Allowed ranges of the numeric arguments (the env options are also EnvOptions' own
rules)."""

MAY_CHANGE = ("phases", "eval_seeds", "eval_seed_start", "threads", "num_env_runners",
              "address", "num_cpus")
"""What ``--resume`` may change: the number of phases, evaluation, where it runs."""

PHASE = re.compile(r"^phase_(\d+)$")


# --------------------------------------------------------------------------------------------
# Arguments


def validate(args: Args) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values."""
    check_ranges(args, RULES)
    if args.eval_seeds:
        check_seed_span("eval_seed_start", "eval_seeds", args)
    check_layers("net_arch", args.net_arch)
    if args.minibatch_size > args.train_batch_size:
        raise ConfigError(f"--minibatch-size must be in [1, --train-batch-size = "
                          f"{args.train_batch_size}], got {args.minibatch_size}")
    if args.num_cpus is not None and args.num_cpus < 1:
        raise ConfigError(f"--num-cpus must be null or >= 1, got {args.num_cpus}")
    if not args.scaling_runners or any(not isinstance(n, int) or n < 1
                                       for n in args.scaling_runners):
        raise ConfigError(f"--scaling-runners must be a non-empty list of integers >= 1, got "
                          f"{list(args.scaling_runners)}")
    mode = scenario(args)
    env_options(args)
    first = first_attack_step(mode)
    if args.episode_steps <= first:
        raise ConfigError(f"--episode-steps must be > {first} (the attacker acts from fdi.start_s, "
                          f"step {first} of {mode}), got {args.episode_steps}")


def scenario(args: Args) -> str:
    if args.env not in PETTINGZOO_IDS:
        raise ConfigError(f"--env must be a PettingZoo id, one of {list(PETTINGZOO_IDS)}; got "
                          f"{args.env!r}")
    return PETTINGZOO_IDS[args.env]


def first_attack_step(mode: str) -> int:
    cfg = load_config(mode)
    return max(0, math.ceil((cfg.fdi.start_s - 1e-9) / cfg.dt_s))


def env_options(args: Args) -> dict[str, Any]:
    """The env's keyword options (checked by EnvOptions, its errors naming the flag)."""
    options = {"predictor": args.predictor, "episode_steps": args.episode_steps,
               "phi_max": args.phi_max, "injection_form": args.injection_form,
               "knowledge": args.knowledge, "lambda_alarm": args.lambda_alarm,
               "energy_cost": args.energy_cost, "sigma_per_node": args.sigma_per_node,
               "sigma_max": args.sigma_max}
    make_env_options(**options)
    return options


def require_ray() -> None:
    """Exit with one line when ray[rllib] is not importable (status 1)."""
    try:
        import ray  # noqa: F401
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except ImportError as err:
        sys.stderr.write(f"{Path(sys.argv[0]).name}: error: ray[rllib] is not installed "
                         f"({err}); {INSTALL}\n")
        raise SystemExit(1) from None


# --------------------------------------------------------------------------------------------
# The env and the algorithm (everything that touches ray is imported inside the functions)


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
    return agent_id


def algo_config(args: Args, num_env_runners: int | None = None) -> Any:
    """The PPOConfig of the run (RLlib's new API stack); phase 1's role trainable."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    runners = args.num_env_runners if num_env_runners is None else num_env_runners
    env_config = {"scenario": scenario(args), "options": env_options(args), "info": "minimal"}
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config)
        .env_runners(num_env_runners=runners,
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


ENV_NAME = "rhpc_selfplay"
"""The name the env creator is registered under (``ray.tune.registry.register_env``)."""


def init_ray(args: Args, runners: int) -> None:
    """Join ``--address`` or start a local cluster with a CPU per env runner (at least the
    machine's cores), then register the env creator."""
    import ray
    import ray.cloudpickle
    from ray.tune.registry import register_env

    module = sys.modules[__name__]
    if __name__ != "__main__":  # imported (not run): ship our functions by value to the runners
        ray.cloudpickle.register_pickle_by_value(module)
    if args.address:
        ray.init(address=args.address, include_dashboard=False)
    else:
        cpus = args.num_cpus or max(os.cpu_count() or 1, runners)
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


# --------------------------------------------------------------------------------------------
# Phases, checkpoints


def iteration_stats(result: dict) -> dict:
    runners = result.get("env_runners", {})
    stats = runners.get("selfplay", {})
    sums = stats.get("return_sum", {})
    return {"episodes": int(stats.get("episodes", 0)),
            "return_sum": {role: float(sums.get(role, 0.0)) for role in ROLES},
            "env_steps": int(runners.get("num_env_steps_sampled", 0)),
            "seconds": float(result.get("time_this_iter_s", 0.0))}


def phase_summary(number: int, role: str, iters: list[dict], algo: Any) -> dict:
    episodes = sum(it["episodes"] for it in iters)
    mean = {r: (sum(it["return_sum"][r] for it in iters) / episodes if episodes else None)
            for r in ROLES}
    return {"phase": number, "trained": role, "iterations": len(iters),
            "training_iteration": int(algo.iteration),
            "env_steps": sum(it["env_steps"] for it in iters), "episodes": episodes,
            "mean_episode_reward": mean, "seconds": sum(it["seconds"] for it in iters),
            "weights": digests(algo)}


def phase_folders(folder: Path) -> list[Path]:
    """The run's complete phase checkpoints, newest first."""
    found = [p for p in (folder / "phases").glob("phase_*") if PHASE.match(p.name) and p.is_dir()]
    return sorted(found, key=lambda p: int(PHASE.match(p.name)[1]), reverse=True)


def remove_stale_phase_folders(folder: Path) -> None:
    """Delete the hidden temporary checkpoint folders a killed run left in ``phases/``."""
    for tmp in (folder / "phases").glob(".phase_*"):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)


def save_phase(algo: Any, folder: Path, number: int, history: list[dict], initial: dict) -> Path:
    """RLlib's checkpoint of the algorithm after phase ``number`` into a hidden temporary
    folder beside ``phases/phase_<number>``, with the statistics so far (``selfplay.json``),
    then renamed into place; then ``state.json``."""
    phases = folder / "phases"
    phases.mkdir(parents=True, exist_ok=True)
    final = phases / f"phase_{number:03d}"
    tmp = Path(tempfile.mkdtemp(dir=phases, prefix=f".{final.name}."))
    try:
        algo.save_to_path(str(tmp))
        atomic_write_json(tmp / "selfplay.json", {"phases_done": number, "history": history,
                                                  "initial_weights": initial})
        if final.exists():  # a phase redone after a resume that found it unreadable
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_json(folder / "state.json", {
        "phases_done": number, "phase": f"phases/{final.name}",
        "trained_next": ROLES[number % 2], "training_iteration": int(algo.iteration)})
    return final


def resume_phase(algo: Any, folder: Path) -> tuple[int, list[dict], dict]:
    """Restore ``algo`` from the newest phase checkpoint that restores; (phases done, their
    statistics, the initial weight digests)."""
    note_unreadable(folder / "state.json")

    def load(path: Path) -> tuple[int, list[dict], dict]:
        saved = json.loads((path / "selfplay.json").read_text())
        algo.restore_from_path(str(path))
        return int(PHASE.match(path.name)[1]), saved["history"], saved["initial_weights"]

    (done, history, initial), _ = load_newest(phase_folders(folder), load,
                                              f"phase checkpoint in {folder / 'phases'}")
    print(f"resuming after phase {done} (training iteration {algo.iteration})")
    return done, history, initial


# --------------------------------------------------------------------------------------------
# Evaluation of the final policies


def obs_filters(algo: Any) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """Each agent's observation filter, as trained (the env-to-module MeanStdFilter's state)."""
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


def deterministic_policy(algo: Any, role: str,
                         filters: dict) -> Callable[[np.ndarray], np.ndarray]:
    """The trained module of ``role`` as obs -> action: filtered observation, the mode of its
    action distribution, clipped to [-1, 1]."""
    import torch

    module = algo.get_module(role)
    dist_cls = module.get_inference_action_dist_cls()

    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(filters[role](obs), np.float32)[None])
        with torch.no_grad():
            out = module.forward_inference({"obs": x})
        action = dist_cls.from_logits(out["action_dist_inputs"]).to_deterministic().sample()
        return np.clip(action[0].cpu().numpy(), -1.0, 1.0)

    return act


def play(args: Args, attacker: Callable | None, defender: Callable | None,
         seeds: list[int]) -> dict:
    """One episode per seed; ``attacker`` None: no attack (the env without a learning
    attacker, attacks "none"); ``defender`` None: the paper's fixed sigma (action 0)."""
    import rhpc_env

    options = env_options(args)
    if attacker is None:
        env = rhpc_env.parallel_env(scenario(args), agents=("defender",), attacks="none",
                                    info="flat", **options)
    else:
        env = rhpc_env.parallel_env(scenario(args), info="flat", **options)
    zero = np.zeros(env.action_space("defender").shape, np.float32)
    rows: dict[str, list[float]] = {k: [] for k in (
        "attacker_reward", "defender_reward", "damage", "own_alarms", "false_alarms",
        "collapsed")}
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total = dict.fromkeys(("attacker", "defender", "damage", "own_alarms", "false_alarms"),
                              0.0)
        steps, converged = 0, True
        while env.agents:
            actions = {"defender": zero if defender is None else defender(obs["defender"])}
            if attacker is not None:
                actions["attacker"] = attacker(obs["attacker"])
            obs, rewards, _, _, infos = env.step(actions)
            info = infos["defender"]
            for role, r in rewards.items():
                total[role] += r
            for term in ("damage", "own_alarms", "false_alarms"):
                total[term] += float(info.get(f"reward_terms.{term}", 0.0))
            converged = bool(info["powerflow_converged"])
            steps += 1
        rows["attacker_reward"].append(total["attacker"] if attacker is not None else math.nan)
        rows["defender_reward"].append(total["defender"])
        rows["damage"].append(total["damage"] / max(steps, 1))
        rows["own_alarms"].append(total["own_alarms"])
        rows["false_alarms"].append(total["false_alarms"])
        rows["collapsed"].append(float(not converged))
    env.close()
    return {k: (float(np.nanmean(v)) if np.isfinite(v).any() else None)
            for k, v in rows.items()}


def evaluate_final(algo: Any, args: Args) -> dict:
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    if not seeds:
        return {"seeds": [], "matchups": []}
    filters = obs_filters(algo)
    att = deterministic_policy(algo, "attacker", filters)
    dfn = deterministic_policy(algo, "defender", filters)
    matchups = []
    for a_name, d_name, a, d in (("trained", "paper sigma", att, None),
                                 ("trained", "trained", att, dfn),
                                 ("none", "paper sigma", None, None),
                                 ("none", "trained", None, dfn)):
        matchups.append({"attacker": a_name, "defender": d_name, **play(args, a, d, seeds)})
    return {"seeds": seeds, "matchups": matchups}


# --------------------------------------------------------------------------------------------
# Report


def fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def report_markdown(rep: dict) -> str:
    args = rep["args"]
    lines = [f"# Self-play (RLlib multi-agent PPO) on {rep['env']}", "",
             f"{rep['phases']} phases of {args['iters_per_phase']} iterations (attacker first), "
             f"{rep['env_steps']} env steps, {args['num_env_runners']} env runners, "
             f"{rep['train_seconds']:.0f} s of training in this process"
             f"{' (resumed)' if rep['resumed'] else ''}.", "",
             "Mean episode reward of each role over the episodes completed in the phase "
             "(the trained role learns, the other acts with its frozen policy):", "",
             "| phase | trained | iterations | env steps | episodes | attacker reward | "
             "defender reward |", "|---|---|---|---|---|---|---|"]
    for ph in rep["history"]:
        m = ph["mean_episode_reward"]
        lines.append(f"| {ph['phase']} | {ph['trained']} | {ph['iterations']} | "
                     f"{ph['env_steps']} | {ph['episodes']} | {fmt(m['attacker'])} | "
                     f"{fmt(m['defender'])} |")
    ev = rep["evaluation"]
    if ev["seeds"]:
        lines += ["", f"Final policies (deterministic) on {len(ev['seeds'])} held-out seeds "
                  f"({ev['seeds'][0]}..{ev['seeds'][-1]}), one episode each, means:", "",
                  "| attacker | defender | attacker reward | defender reward | damage per step | "
                  "alarms on attacked links | false alarms | collapsed |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in ev["matchups"]:
            lines.append(f"| {m['attacker']} | {m['defender']} | {fmt(m['attacker_reward'])} | "
                         f"{fmt(m['defender_reward'])} | {fmt(m['damage'], 4)} | "
                         f"{fmt(m['own_alarms'], 1)} | {fmt(m['false_alarms'], 1)} | "
                         f"{fmt(m['collapsed'])} |")
        lines += ["", "'paper sigma': the RHPC reference defender (action 0, the scenario's "
                  "sigma); 'none': no attack (the env's scripted attack 'none'). Rewards are "
                  "episode sums (see the env docstring); alarms are counts per episode.", ""]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Scaling


def timed_sample(runner: Any, steps: int) -> dict:
    """Sample ``steps`` env steps on ``runner`` and time it, and the env inside it."""
    envs = [e.unwrapped for e in runner.env.envs]
    for e in envs:
        e.env_seconds, e.env_steps = 0.0, 0
    start = time.perf_counter()
    runner.sample(num_timesteps=steps, explore=True)
    wall = time.perf_counter() - start
    return {"pid": os.getpid(), "sample_s": wall,
            "env_s": sum(e.env_seconds for e in envs), "env_steps": sum(e.env_steps for e in envs)}


def profiled_sample(runner: Any, steps: int) -> dict:
    """cProfile of ``runner.sample``: the env's cumulative share and the top functions."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    runner.sample(num_timesteps=steps, explore=True)
    prof.disable()
    stats = pstats.Stats(prof)
    total = stats.total_tt
    env = sum(ct for (file, _, name), (_, _, _, ct, _) in stats.stats.items()
              if file.endswith(os.path.join("envs", "parallel.py")) and name in ("step", "reset"))
    top = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:12]
    return {"total_s": total, "env_s": env,
            "top_tottime": [{"function": f"{Path(f).name}:{line}({name})", "tottime_s": tt,
                             "cumtime_s": ct}
                            for (f, line, name), (_, _, tt, ct, _) in top]}


def measure_scaling(args: Args) -> dict:
    """Sampling throughput and the env's share with each number of env runners, one iteration's
    sampling / learning split, and what they predict for a cluster (module doc)."""
    import ray

    init_ray(args, max(args.scaling_runners))
    warm = min(args.scaling_steps, args.episode_steps)
    rows, profile, split = [], None, None
    train_at = (args.num_env_runners if args.num_env_runners in args.scaling_runners
                else args.scaling_runners[-1])
    for n in args.scaling_runners:
        algo = algo_config(args, num_env_runners=n).build_algo()
        group = algo.env_runner_group
        group.foreach_env_runner(lambda r: timed_sample(r, warm), local_env_runner=False)
        start = time.perf_counter()
        per_runner = group.foreach_env_runner(lambda r: timed_sample(r, args.scaling_steps),
                                              local_env_runner=False)
        wall = time.perf_counter() - start
        steps = sum(r["env_steps"] for r in per_runner)
        env_s = sum(r["env_s"] for r in per_runner)
        sample_s = sum(r["sample_s"] for r in per_runner)
        rows.append({"env_runners": n, "env_steps": steps, "wall_s": wall,
                     "env_steps_per_s": steps / wall,
                     "per_runner_env_steps_per_s": steps / sample_s,
                     "env_share": env_s / sample_s,
                     "env_us_per_step": 1e6 * env_s / steps,
                     "runner_us_per_step": 1e6 * sample_s / steps,
                     "pids": sorted(r["pid"] for r in per_runner)})
        print(f"{n} env runners: {steps / wall:.0f} env steps/s, env share "
              f"{env_s / sample_s:.1%}", flush=True)
        if profile is None:
            profile = group.foreach_env_runner(lambda r: profiled_sample(r, args.scaling_steps),
                                               local_env_runner=False, remote_worker_ids=[1])[0]
        if n == train_at and split is None:
            result = algo.train()  # one training iteration of the run's batch
            timers = result.get("timers", {})
            split = {"env_runners": n, "train_batch_size": args.train_batch_size,
                     "iteration_s": float(result["time_this_iter_s"]),
                     "sampling_s": float(timers.get("env_runner_sampling_timer", math.nan)),
                     "learning_s": float(timers.get("learner_update_timer", math.nan))}
        algo.stop()
    ray.shutdown()
    base = rows[0]["per_runner_env_steps_per_s"] if rows[0]["env_runners"] == 1 else None
    return {"env": args.env, "episode_steps": args.episode_steps,
            "predictor": args.predictor or load_config(scenario(args)).control.predictor,
            "cores": os.cpu_count(), "load_average": list(os.getloadavg()),
            "steps_per_runner": args.scaling_steps, "rows": rows, "profile_one_runner": profile,
            "iteration": split, "per_runner_rate": base, "prediction": predict(base, split)}


def predict(rate: float | None, split: dict | None) -> list[dict]:
    """Iteration throughput on a cluster with one core per env runner: sampling parallel at the
    one-runner rate, the learner's update serial (PPO here is synchronous)."""
    if rate is None or split is None or not math.isfinite(split["learning_s"]):
        return []
    batch, learn = split["train_batch_size"], split["learning_s"]
    return [{"env_runners": n, "sampling_s": batch / (n * rate), "learning_s": learn,
             "env_steps_per_s": batch / (batch / (n * rate) + learn)}
            for n in (1, 2, 4, 8, 16, 32, 64)]


def scaling_markdown(res: dict) -> str:
    lines = ["# Self-play sampling throughput (train/selfplay.py --measure-scaling)", "",
             f"{res['env']}, {res['episode_steps']}-step episodes, predictor "
             f"{res['predictor']}, {res['steps_per_runner']} env steps per runner after a "
             f"warm-up, on a {res['cores']}-core machine (load average at the end "
             f"{', '.join(f'{x:.1f}' for x in res['load_average'])}). An env step is one step "
             "of both agents (two RLModule forward passes).", "",
             "| env runners | env steps/s (all runners) | per runner | env share of a runner's "
             "sampling time | env us/step | runner us/step |", "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['env_runners']} | {r['env_steps_per_s']:.0f} | "
                     f"{r['per_runner_env_steps_per_s']:.0f} | {r['env_share']:.1%} | "
                     f"{r['env_us_per_step']:.0f} | {r['runner_us_per_step']:.0f} |")
    shares = [r["env_share"] for r in res["rows"]]
    verdict = "meets" if max(shares) <= 0.2 else "misses"
    lines += ["", f"The env takes {min(shares):.1%}-{max(shares):.1%} of a runner's sampling time "
              f"({verdict} the target of at most 20 %): the rest is RLlib's per-step work in the "
              "runner (connectors, the two modules' forward passes, episode bookkeeping). Env "
              "runners beyond the machine's cores only share them."]
    prof = res["profile_one_runner"]
    if prof:
        lines += ["", f"cProfile of one runner's sample ({res['steps_per_runner']} steps, "
                  f"{prof['total_s']:.1f} s under the profiler): the env's step and reset "
                  f"{prof['env_s'] / prof['total_s']:.1%} of it (cumulative). Top functions by "
                  "own time:", "", "| function | own s | cumulative s |", "|---|---|---|"]
        for t in prof["top_tottime"]:
            lines.append(f"| `{t['function']}` | {t['tottime_s']:.2f} | {t['cumtime_s']:.2f} |")
    it = res["iteration"]
    if it:
        lines += ["", f"One training iteration ({it['train_batch_size']} env steps, "
                  f"{it['env_runners']} env runners): {it['iteration_s']:.1f} s, of which "
                  f"sampling {it['sampling_s']:.1f} s and the learner's update "
                  f"{it['learning_s']:.1f} s."]
    if res["prediction"]:
        lines += ["", "Predicted for a cluster (one core per env runner at the one-runner rate "
                  f"{res['per_runner_rate']:.0f} env steps/s, the learner's update serial as "
                  "measured):", "", "| env runners | sampling s | learning s | env steps/s |",
                  "|---|---|---|---|"]
        for p in res["prediction"]:
            lines.append(f"| {p['env_runners']} | {p['sampling_s']:.2f} | "
                         f"{p['learning_s']:.2f} | {p['env_steps_per_s']:.0f} |")
        lines += ["", "PPO here is synchronous (sample, then update), so the serial update and "
                  "the per-iteration overheads left out above (weight broadcast, merging the "
                  "runners' observation statistics, network latency) bound the speed-up; a "
                  "larger --train-batch-size amortises them."]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Main


def run_measure_scaling(args: Args) -> int:
    require_ray()
    res = measure_scaling(args)
    out = Path(args.scaling_out)
    atomic_write_json(out / "selfplay_scaling.json", res)
    text = scaling_markdown(res)
    atomic_write_bytes(out / "selfplay_scaling.md", text.encode())
    print(text)
    print(f"wrote {out / 'selfplay_scaling.md'}, {out / 'selfplay_scaling.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, "selfplay", argv, description=__doc__, validate=validate)
    if args.measure_scaling:
        return run_measure_scaling(args)
    start = time.perf_counter()
    try:
        args, folder = open_run(args, explicit_flags(Args, argv),
                                default_run_name(args.env, args.seed), MAY_CHANGE, "selfplay")
        validate(args)
        if args.resume and not phase_folders(folder):
            raise RunError(f"cannot resume: no phase checkpoint in {folder / 'phases'} (the run "
                           f"stopped before its first phase ended); nothing was deleted; start a "
                           f"new run (without --resume) or replace this one with --run-name "
                           f"{folder.name} --overwrite")
    except (RunError, ConfigError) as err:
        fail(err)
    require_ray()
    try:
        run = claim_run(args, folder, "selfplay")
    except (RunError, NotWritableError) as err:
        fail(err)
    with run:
        return train_and_report(run, start)


def train_and_report(run: Run, start: float) -> int:
    """Train the phases (after the last one a resumed run saved), evaluate the final policies
    and write the report, in the run's claimed folder."""
    import ray
    import torch

    args, folder = run.args, run.folder
    torch.set_num_threads(args.threads)
    init_ray(args, args.num_env_runners)
    algo = algo_config(args).build_algo()
    try:
        if args.resume:
            try:
                done, history, initial = resume_phase(algo, folder)
            except RunError as err:
                fail(err)  # the finally below stops the algorithm and ray first
        else:
            done, history, initial = 0, [], digests(algo)
        begin_run(run)
        remove_stale_phase_folders(folder)
        print(f"run folder {folder}; env runner processes {runner_pids(algo)} (driver "
              f"{os.getpid()})", flush=True)
        for p in range(done, args.phases):
            role = ROLES[p % 2]
            train_only(algo, role)
            iters = []
            for i in range(args.iters_per_phase):
                it = iteration_stats(algo.train())
                iters.append(it)
                means = ", ".join(f"{r} {it['return_sum'][r] / it['episodes']:.2f}"
                                  for r in ROLES) if it["episodes"] else "no episode ended"
                print(f"phase {p + 1}/{args.phases} ({role}) iteration {i + 1}/"
                      f"{args.iters_per_phase}: {it['env_steps']} env steps, "
                      f"{it['episodes']} episodes ({means}), {it['seconds']:.1f} s", flush=True)
            history.append(phase_summary(p + 1, role, iters, algo))
            path = save_phase(algo, folder, p + 1, history, initial)
            print(f"saved {path}", flush=True)
        train_s = time.perf_counter() - start
        evaluation = evaluate_final(algo, args)
        pids = runner_pids(algo)
    finally:
        algo.stop()
        ray.shutdown()
    rep = {"env": args.env, "phases": len(history), "resumed": args.resume,
           "env_steps": sum(ph["env_steps"] for ph in history),
           "train_seconds": train_s, "history": history, "initial_weights": initial,
           "evaluation": evaluation, "env_runner_pids": pids, "driver_pid": os.getpid(),
           "final_checkpoint": f"phases/phase_{len(history):03d}",
           "args": dataclasses.asdict(args)}
    atomic_write_json(folder / "report.json", rep)
    text = report_markdown(rep)
    atomic_write_bytes(folder / "report.md", text.encode())
    print(text)
    print(f"wrote {folder / 'report.md'} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
