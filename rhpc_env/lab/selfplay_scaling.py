"""Self-play's sampling throughput: env steps/s with 1, 2, 4 ... env runners
(``train/selfplay.py --measure-scaling``).

:func:`measure_scaling` builds the algorithm with each number of env runners and times sampling
only (``EnvRunner.sample`` on every runner at once, after a warm-up, :func:`timed_sample`), the
env's own share of each runner's sampling time (the time inside ``RHPCParallelEnv.step`` and
``reset``), a cProfile of one runner (:func:`profiled_sample`) and one training iteration
(sampling against learning); :func:`predict` extrapolates to a cluster, :func:`scaling_markdown`
writes it up and :func:`write_scaling` writes ``selfplay_scaling.md`` and ``.json``.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

from rhpc_env.atomic import atomic_write_bytes, atomic_write_json
from rhpc_env.config import load_config
from rhpc_env.lab.selfplay import SelfPlayArgs, ppo_config, scenario, start_ray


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


def measure_scaling(args: SelfPlayArgs) -> dict:
    """Sampling throughput and the env's share with each number of env runners, one iteration's
    sampling / learning split, and what they predict for a cluster (module doc)."""
    import ray

    start_ray(args, max(args.scaling_runners))
    warm = min(args.scaling_steps, args.episode_steps)
    rows, profile, split = [], None, None
    train_at = (args.num_env_runners if args.num_env_runners in args.scaling_runners
                else args.scaling_runners[-1])
    for n in args.scaling_runners:
        algo = ppo_config(args, n).build_algo()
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
    """The measurement as the markdown of ``selfplay_scaling.md``."""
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


def write_scaling(args: SelfPlayArgs) -> None:
    """Measure (:func:`measure_scaling`) and write ``selfplay_scaling.json`` and ``.md`` under
    ``--scaling-out``; print the markdown."""
    res = measure_scaling(args)
    out = Path(args.scaling_out)
    atomic_write_json(out / "selfplay_scaling.json", res)
    text = scaling_markdown(res)
    atomic_write_bytes(out / "selfplay_scaling.md", text.encode())
    print(text)
    print(f"wrote {out / 'selfplay_scaling.md'}, {out / 'selfplay_scaling.json'}")
