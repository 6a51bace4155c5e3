"""Tune the defender's attention sensitivities with RL, RARL-style, against attackers.

    python train/defender.py                       # defaults: configs/train/defender.yaml
    python train/defender.py --rounds 3 --defender-steps 100000
    python train/defender.py --resume              # continue after the last finished round

Each round has two phases (Pinto et al. 2017, robust adversarial RL): the defender (SB3 PPO over
sigma_1..3, or per node) trains against the scripted attacks of ``configs/attacks`` and, from
the second round on, the learned attacker, each env drawing its opponent per episode; then the
attacker trains against the frozen defender. After every round both models and ``state.json``
are written atomically under ``--out``; ``--resume`` continues after the last finished round.

The report (``report.json``, ``report.md``) sets the tuned defender beside the paper's fixed
sigma on held-out seeds, against no attack, every scripted attack and the final learned
attacker: the defender's episodic reward, the damage and the alarm rate.
"""

from __future__ import annotations

import dataclasses
import json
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
from rhpc_env.cyber.attacks import list_attacks  # noqa: E402
from rhpc_env.envs.core import EnvOptions  # noqa: E402
from rhpc_env.envs.opponent import OpponentVecEnv  # noqa: E402
from rhpc_env.envs.registration import GYM_IDS  # noqa: E402
from rhpc_env.evaluation import Matchup, evaluate, save_options, summarise  # noqa: E402
from rhpc_env.training import (  # noqa: E402
    ProgressBar,
    atomic_save_model,
    atomic_write_bytes,
    atomic_write_json,
    parse_args,
)


@dataclass(frozen=True)
class Args:
    """The run's arguments (defaults in configs/train/defender.yaml)."""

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
    resume: bool = False


def scenario(args: Args) -> str:
    if args.env not in GYM_IDS or GYM_IDS[args.env][1] != "Defender":
        views = [k for k, (_, view) in GYM_IDS.items() if view == "Defender"]
        raise SystemExit(f"--env must be a defender view, one of {views}; got {args.env!r}")
    return GYM_IDS[args.env][0]


def env_options(args: Args) -> EnvOptions:
    return EnvOptions(sigma_per_node=args.sigma_per_node, sigma_max=args.sigma_max)


def new_model(args: Args, env: VecMonitor, out: Path, seed: int) -> PPO:
    return PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
               n_epochs=args.n_epochs, learning_rate=args.learning_rate, gamma=args.gamma,
               seed=seed, device="cpu", policy_kwargs={"net_arch": list(args.net_arch)},
               tensorboard_log=str(out / "tb"), verbose=0)


def phase(args: Args, model: PPO | None, role: str, opponents: list, steps: int, seed: int,
          out: Path, label: str) -> PPO:
    """Train ``role`` for ``steps`` env steps against ``opponents`` (factories core -> policy)."""
    env = OpponentVecEnv(args.num_envs, scenario(args), role, opponents, env_options(args),
                         factories=True)
    env.seed(seed)
    env = VecMonitor(env)
    if model is None:
        model = new_model(args, env, out, seed)
    else:
        model.set_env(env)
    model.learn(total_timesteps=steps, reset_num_timesteps=False, tb_log_name=role,
                callback=ProgressBar(model.num_timesteps + steps, label))
    return model


def frozen(model: PPO) -> object:
    """A factory of a trained model's deterministic policy (it needs no core)."""
    policy = SB3Policy(model)
    return lambda core: policy


def scripted_opponents() -> list:
    """Factories of every scripted attack as a policy over the attacker's action space."""
    return [lambda core, name=name: ScriptedAttackPolicy(core, name) for name in list_attacks()]


def report(args: Args, defender_path: Path, attacker_path: Path | None) -> dict:
    seeds = list(range(args.eval_seed_start, args.eval_seed_start + args.eval_seeds))
    mode = scenario(args)
    attackers = ["none", *list_attacks()] + (["learned"] if attacker_path else [])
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
             f"{args.rounds} RARL rounds ({args.defender_steps} defender + {args.attacker_steps} "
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
    scenario(args)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.json"
    d_path, a_path = out / "defender.zip", out / "attacker.zip"
    start = time.perf_counter()
    done_rounds = 0
    defender = attacker = None
    if args.resume and state_path.is_file():
        done_rounds = json.loads(state_path.read_text())["rounds_done"]
        defender = PPO.load(d_path, device="cpu", tensorboard_log=str(out / "tb"))
        attacker = PPO.load(a_path, device="cpu", tensorboard_log=str(out / "tb"))
        print(f"resuming after round {done_rounds}")
    for r in range(done_rounds, args.rounds):
        seed = args.seed + 1000 * r
        opponents = scripted_opponents()
        if attacker is not None:
            opponents.append(frozen(attacker))
        defender = phase(args, defender, "defender", opponents, args.defender_steps, seed,
                         out, f"round {r + 1} defender")
        attacker = phase(args, attacker, "attacker", [frozen(defender)], args.attacker_steps,
                         seed + 500, out, f"round {r + 1} attacker")
        atomic_save_model(defender, d_path)
        atomic_save_model(attacker, a_path)
        save_options(d_path, env_options(args))
        save_options(a_path, env_options(args))
        atomic_write_json(state_path, {"rounds_done": r + 1,
                                       "defender_steps": int(defender.num_timesteps),
                                       "attacker_steps": int(attacker.num_timesteps)})
    train_s = time.perf_counter() - start
    rep = report(args, d_path, a_path if a_path.is_file() else None)
    rep.update(train_seconds=train_s, args=dataclasses.asdict(args))
    atomic_write_json(out / "report.json", rep)
    text = report_markdown(rep, train_s, args)
    atomic_write_bytes(out / "report.md", text.encode())
    print(text)
    print(f"wrote {d_path}, {a_path}, {out / 'report.md'} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
