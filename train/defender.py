"""Tune the defender's attention sensitivities with RL, RARL-style, against attackers.

    python train/defender.py                       # defaults: configs/train/defender.yaml
    python train/defender.py --rounds 3 --defender-steps 100000
    python train/defender.py --resume              # continue the latest run after its last round
    python train/defender.py --resume --rounds 4   # ... and extend it to 4 rounds

Each round has two phases (Pinto et al. 2017, robust adversarial RL): the defender (SB3 PPO over
sigma_1..3, or per node) trains against the scripted attacks of ``configs/attacks`` and, from
the second round on, the learned attacker, each env drawing its opponent per episode; then the
attacker trains against the frozen defender.

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``; ``<out>/latest.json`` names the newest):
``args.json`` first, after every round ``rounds/round_<r>/`` (both models, atomically) and
``state.json``, at the end ``defender.zip``, ``attacker.zip`` and the report. ``--resume``
continues after the newest round whose two models load (a torn one is skipped, and said so),
with the arguments in the run's ``args.json``; of the flags given with it only those in
``MAY_CHANGE`` may differ from the run's (a larger ``--rounds`` extends it).

The report (``report.json``, ``report.md``) sets the tuned defender beside the paper's fixed
sigma on held-out seeds, against no attack, every scripted attack and the final learned
attacker: the defender's episodic reward, the damage and the alarm rate.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from agents import SB3Policy, ScriptedAttackPolicy  # noqa: E402
from rhpc_env.config import ConfigError  # noqa: E402
from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.opponent import OpponentVecEnv  # noqa: E402
from rhpc_env.evaluation import Matchup, evaluate, save_options, summarise  # noqa: E402
from rhpc_env.training import (  # noqa: E402
    MAX_NUM_ENVS,
    SEED,
    ProgressBar,
    Range,
    RunError,
    announce_compile,
    atomic_save_model,
    atomic_write_bytes,
    atomic_write_json,
    begin_run,
    check_layers,
    check_ranges,
    check_rollout,
    default_run_name,
    env_mode,
    explicit_flags,
    fail,
    load_newest,
    make_env_options,
    note_unreadable,
    open_run,
    parse_args,
)


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/defender.yaml, allowed values in
    :data:`RULES` and :func:`validate`)."""

    env: str = "RHPC-Islanded-Defender-v0"
    rounds: int = 2
    defender_steps: int = 150_000
    attacker_steps: int = 50_000
    num_envs: int = 16
    n_steps: int = 128
    batch_size: int = 1024
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.99
    net_arch: tuple[int, ...] = (64, 64)
    seed: int = 0
    sigma_per_node: bool = False
    sigma_max: float = 10.0
    eval_seeds: int = 8
    eval_seed_start: int = 300_000
    threads: int = 2
    out: str = "runs/defender"
    run_name: str | None = None
    resume: bool = False
    overwrite: bool = False


RULES = {
    "rounds": Range(1),
    "defender_steps": Range(1),
    "attacker_steps": Range(1),
    "num_envs": Range(1, MAX_NUM_ENVS),
    "n_steps": Range(1),
    "n_epochs": Range(1),
    "learning_rate": Range(0, 1, lo_open=True),
    "gamma": Range(0, 1, lo_open=True),
    "seed": SEED,
    "eval_seeds": Range(1),
    "eval_seed_start": SEED,
    "threads": Range(1),
}
"""Allowed ranges of the numeric arguments (sigma_max is EnvOptions' own rule)."""

MAY_CHANGE = ("rounds", "eval_seeds", "eval_seed_start", "threads")
"""What ``--resume`` may change: the number of rounds, evaluation, threads."""

ROUND = re.compile(r"^round_(\d+)$")


def validate(args: Args) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values."""
    check_ranges(args, RULES)
    check_layers("net_arch", args.net_arch)
    check_rollout(args.n_steps, args.num_envs, args.batch_size)
    env_mode(args.env, "Defender")
    env_options(args)


def scenario(args: Args) -> str:
    return env_mode(args.env, "Defender")


def env_options(args: Args) -> EnvOptions:
    return make_env_options(sigma_per_node=args.sigma_per_node, sigma_max=args.sigma_max)


def new_model(args: Args, env: VecMonitor, folder: Path, seed: int) -> PPO:
    return PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
               n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
               seed=seed, device="cpu", policy_kwargs={"net_arch": list(args.net_arch)},
               tensorboard_log=str(folder / "tb"), verbose=0)


def phase(args: Args, model: PPO | None, role: str, opponents: list, steps: int, seed: int,
          folder: Path, label: str) -> PPO:
    """Train ``role`` for ``steps`` env steps against ``opponents`` (factories core -> policy)."""
    env = OpponentVecEnv(args.num_envs, scenario(args), role, opponents, env_options(args),
                         factories=True)
    env.seed(seed)
    env = VecMonitor(env)
    if model is None:
        model = new_model(args, env, folder, seed)
    else:
        model.set_env(env)
    model.learn(total_timesteps=steps, reset_num_timesteps=False, tb_log_name=role,
                callback=ProgressBar(label))
    return model


def rounds(folder: Path) -> list[Path]:
    """The run's round folders, newest first."""
    found = [p for p in (folder / "rounds").glob("round_*") if ROUND.match(p.name)]
    return sorted(found, key=lambda p: int(ROUND.match(p.name)[1]), reverse=True)


def save_round(args: Args, folder: Path, r: int, defender: PPO, attacker: PPO) -> None:
    """Both models of round ``r`` (1-based) under ``rounds/round_<r>/``, then ``state.json``."""
    path = folder / "rounds" / f"round_{r:03d}"
    save_models(args, path, defender, attacker)
    atomic_write_json(folder / "state.json", {
        "rounds_done": r, "round": f"rounds/{path.name}",
        "defender_steps": int(defender.num_timesteps),
        "attacker_steps": int(attacker.num_timesteps)})


def save_models(args: Args, folder: Path, defender: PPO, attacker: PPO) -> None:
    """``defender.zip`` and ``attacker.zip`` with their env options, atomically."""
    for name, model in (("defender", defender), ("attacker", attacker)):
        atomic_save_model(model, folder / f"{name}.zip")
        save_options(folder / f"{name}.zip", env_options(args), role=name)


def resumed_models(folder: Path) -> tuple[int, PPO, PPO]:
    """(rounds done, defender, attacker) of the newest round whose two models load."""
    note_unreadable(folder / "state.json")

    def load(path: Path) -> tuple[int, PPO, PPO]:
        models = [PPO.load(path / f"{name}.zip", device="cpu", tensorboard_log=str(folder / "tb"))
                  for name in ("defender", "attacker")]
        return int(ROUND.match(path.name)[1]), *models

    (done, defender, attacker), _ = load_newest(rounds(folder), load,
                                                f"finished round in {folder / 'rounds'}")
    print(f"resuming after round {done}")
    return done, defender, attacker


def frozen(model: PPO) -> object:
    """A factory of a trained model's deterministic policy (it needs no core)."""
    policy = SB3Policy(model)
    return lambda core: policy


def scripted_opponents() -> list:
    """Factories of every scripted attack as a policy over the attacker's action space."""
    return [lambda core, name=name: ScriptedAttackPolicy(core, name) for name in list_attacks()]


def report(args: Args, defender_path: Path, attacker_path: Path) -> dict:
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    mode = scenario(args)
    attackers = ["none", *list_attacks(), "learned"]
    rows: dict[str, dict[str, dict]] = {"paper sigma": {}, "RL-tuned": {}}
    opts = env_options(args)
    for attacker in attackers:
        a_model = str(attacker_path) if attacker == "learned" else None
        for label, defender, d_model in (("paper sigma", "rhpc", None),
                                         ("RL-tuned", "rhpc-tuned", str(defender_path))):
            m = Matchup(mode, defender, attacker, defender_model=d_model, attacker_model=a_model)
            rows[label][attacker] = summarise(evaluate(m, seeds, opts))
    return {"env": args.env, "seeds": seeds, "defenders": rows}


def report_markdown(rep: dict, seconds: float, args: Args) -> str:
    attackers = list(rep["defenders"]["paper sigma"])
    lines = [f"# RL-tuned defender on {rep['env']}", "",
             f"{rep['rounds']} RARL rounds ({args.defender_steps} defender + {args.attacker_steps} "
             f"attacker env steps each), {seconds:.0f} s. Evaluation: {len(rep['seeds'])} "
             f"held-out seeds ({rep['seeds'][0]}..{rep['seeds'][-1]}).", "",
             "| attacker | paper sigma: reward | RL-tuned: reward | paper: damage | tuned: damage "
             "| paper: alarm rate | tuned: alarm rate |", "|---|---|---|---|---|---|---|"]
    for a in attackers:
        p, t = rep["defenders"]["paper sigma"][a], rep["defenders"]["RL-tuned"][a]
        lines.append(
            f"| {a} | {p['defender_return_mean']:.2f} +- {p['defender_return_std']:.2f} | "
            f"{t['defender_return_mean']:.2f} +- {t['defender_return_std']:.2f} | "
            f"{p['damage_mean']:.4f} | {t['damage_mean']:.4f} | {p['alarm_rate_mean']:.4f} | "
            f"{t['alarm_rate_mean']:.4f} |")
    lines += ["", "Reward: the defender's episodic reward (higher is better; see the env "
              "docstring). 'learned': the attacker of the last round, trained against the tuned "
              "defender.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, "defender", argv, description=__doc__)
    start = time.perf_counter()
    try:
        args, folder = open_run(args, explicit_flags(Args, argv),
                                default_run_name(args.env, args.seed), MAY_CHANGE)
        validate(args)
        done, defender, attacker = resumed_models(folder) if args.resume else (0, None, None)
    except (RunError, ConfigError) as err:
        fail(err)
    torch.set_num_threads(args.threads)
    begin_run(args, folder)
    print(f"run folder {folder}")
    announce_compile()
    for r in range(done, args.rounds):
        seed = args.seed + 1000 * r
        opponents = scripted_opponents()
        if attacker is not None:
            opponents.append(frozen(attacker))
        defender = phase(args, defender, "defender", opponents, args.defender_steps, seed,
                         folder, f"round {r + 1} defender")
        attacker = phase(args, attacker, "attacker", [frozen(defender)], args.attacker_steps,
                         seed + 500, folder, f"round {r + 1} attacker")
        save_round(args, folder, r + 1, defender, attacker)
    train_s = time.perf_counter() - start
    save_models(args, folder, defender, attacker)
    d_path, a_path = folder / "defender.zip", folder / "attacker.zip"
    rep = report(args, d_path, a_path)
    rep.update(rounds=max(done, args.rounds), train_seconds=train_s, args=dataclasses.asdict(args))
    atomic_write_json(folder / "report.json", rep)
    text = report_markdown(rep, train_s, args)
    atomic_write_bytes(folder / "report.md", text.encode())
    print(text)
    print(f"wrote {d_path}, {a_path}, {folder / 'report.md'} "
          f"({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
