"""Benchmarks: ``python -m rhpc_env.lab.bench powerflow|core|env|render [--json]``, side by side.

``powerflow``: two sets of 1,000 operating points per mode, each solved by ``pandapower.runpp``
(the reference, with numba as installed beside it) and by our Z-bus solver:

* ``random``: independent points (loads at 50-150 % per bus, DG setpoints within limits), every
  solver from a flat start: B = 1 one at a time, and in batches of 256; lightsim2grid's
  ``LSGrid`` too (grid-connected only: it has no Q sharing for the islanded GFMs);
* ``trajectory``: consecutive points of an episode-like random walk, every solver warm-started
  from its previous solution (runpp with ``init="results"``), as the env steps it (B = 1).
Prints a table, or with ``--json`` one JSON object with ``speedup_b1``, ``speedup_b256`` (each
the worse of the two modes), ``max_dv_pu`` and ``max_dp_mw`` (accuracy against runpp over all
points, both modes) and the per-mode figures under ``modes``. BLAS runs on one thread.

``core``: microseconds per ``sim.step`` of the simulator core (islanded, the scripted exponential
attack active from step 0, an external injection (B, N, N, 2) and per-member sigma (B, 3) as the
env passes them) at B = 2 (the PettingZoo env and its attack-free twin) and B = 512 (256 vector
envs and their twins), with the hold and the LSTM predictor, on one BLAS thread: the median over
consecutive steps after a warm-up (which also compiles the kernels). ``--json`` prints
``{"hold": {"b2_us": ..., "b512_us": ..., "b512_us_per_row": ...}, "lstm": {...}}``.

``env``: the full islanded env (attention, LSTM predictor, detectors, attack-free twin, power
flow) stepped through the PettingZoo parallel API with both agents acting (random actions),
against the same step with ``pp.runpp`` run on every power flow's injections, as
pandapower-based environments do each step (the fast solution still drives the step, so the
baseline is our step plus runpp: conservative by ~1 %), and the vector env at B = 256
(``gymnasium.make_vec``, the attacker's view); each the best of ``REPEATS`` blocks of steps.
Prints a breakdown of the single step (power flow, protocol, cyber layer, API wrappers;
cProfile shares) and, with ``--json``, ``steps_per_s_single``,
``speedup_vs_pandapower_step``, ``env_steps_per_s_vec256``. ``--physics dynamic`` (the
scenarios' default) runs the RMS model instead of the power flow (the breakdown's "power flow"
is then the dynamics step, and the pandapower baseline runs ``pp.runpp`` once per network solve
of the step, each GFM an internal bus at its E behind j X_c: :func:`_runpp_dynamics`).
``core --physics`` likewise. ``--substeps N`` and ``--scheme heun|rk4`` (env and core)
override the scenario's ``dynamics`` section, to time other integrator settings.

``env`` also times our dynamic model against ANDES's time-domain simulation (``speedup_vs_andes``,
target >= 25) on the 33-bus cross-check case of tests/test_andes.py
(``rhpc_env.lab.andes_case.feeder_case``: the islanded case33bw scenario, GFMs as GENCLS, GFLs
held, a 0.2 MW load step at t = 0.1 s), the same 2 s run on both sides at the same h = 1 ms,
measured side by side in this process (one BLAS thread): ANDES's ``TDS.run`` alone (its TDS
initialisation and fixed-step trapezoid run; not the system build or power flow, a fresh system
per repeat) against our ``dynamics.step`` calls at dt = h (one RK4 step per call, 2000 calls,
after a compiling warm-up), best of ``REPEATS`` each, the garbage collector off (as ``timeit``),
before the env figures; the ratio ANDES / ours.
``speedup_vs_andes_default_step`` is the same with ours at the default dt = 10 ms (200 calls,
one RK4 step each; ANDES still at 1 ms). Both are null where andes is not importable (it is
imported lazily, only for this figure), whatever ``--physics``.

``render``: frames per second of the envs' renderer (one figure, its artists updated) against
a full redraw of the same episode's histories (:func:`bench_render`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import typing
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from rhpc_env import sim
from rhpc_env.config import Physics, ScenarioConfig, load_config
from rhpc_env.grid.dynamics import gfm_source_net, write_gfm_source_row
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import GridResult, build_feeder, solve
from rhpc_env.lab.pandapower_reference import (
    random_operating_points,
    runpp_reference,
    trajectory_operating_points,
    write_injections,
)

BATCH = 256
REPEATS = 3
"""``env``: each figure is the best of this many consecutive blocks (mean time per step within
a block), as ``timeit`` recommends on a shared machine: other tenants only ever add time."""


def _time_runpp(
    cfg: ScenarioConfig, points, ours, warm: bool = False
) -> tuple[np.ndarray, float, float]:
    """Per-point runpp seconds, and the worst |V| and slack-P errors of ``ours`` against it."""
    pl, ql, ps, qs = points
    net = make_net(cfg)
    ref = cfg.reference_index
    seconds = np.empty(len(pl))
    dv = dp = 0.0
    for row in range(len(pl)):
        write_injections(net, cfg, pl, ql, ps, qs, ours, row)
        start = time.perf_counter()
        answer = runpp_reference(net, cfg, (ps[row, ref], qs[row, ref]), warm=warm and row > 0)
        seconds[row] = time.perf_counter() - start
        slack = ours.p_dg_mw[row, ref] if cfg.islanded else ours.p_pcc_mw[row]
        dv = max(dv, float(np.abs(answer.vm_pu - ours.vm_pu[row]).max()))
        dp = max(dp, abs(answer.slack_p_mw - float(slack)))
    return seconds, dv, dp


def _time_single(feeder, points, warm: bool = False) -> tuple[np.ndarray, GridResult]:
    """Per-point seconds of B = 1 solves (warm: from the previous solution) and the results."""
    pl, ql, ps, qs = points
    seconds = np.empty(len(pl))
    results = []
    v = None
    for row in range(len(pl)):
        args = (pl[row:row + 1], ql[row:row + 1], ps[row:row + 1], qs[row:row + 1])
        start = time.perf_counter()
        r = solve(feeder, *args, v_start=v)
        seconds[row] = time.perf_counter() - start
        v = r.v_complex if warm else None
        results.append(r)
    stacked = GridResult(**{
        f: (np.concatenate([getattr(r, f) for r in results]) if f != "iterations"
            else max(r.iterations for r in results))
        for f in GridResult.__dataclass_fields__ if getattr(results[0], f) is not None})
    return seconds, stacked


def _time_batched(feeder, points, repeats: int = 5) -> float:
    """Best-of-``repeats`` seconds per power flow over batches of ``BATCH`` points."""
    pl, ql, ps, qs = points
    n = len(pl) // BATCH * BATCH
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for lo in range(0, n, BATCH):
            sl = slice(lo, lo + BATCH)
            solve(feeder, pl[sl], ql[sl], ps[sl], qs[sl])
        best = min(best, (time.perf_counter() - start) / n)
    return best


def _time_lightsim(cfg: ScenarioConfig, points) -> float | None:
    """Median seconds per lightsim2grid AC power flow (grid-connected), or None if unavailable."""
    if cfg.islanded:
        return None
    try:
        import pandapower as pp
        from lightsim2grid.network import init_from_pandapower
    except ImportError:
        return None
    net = make_net(cfg)
    pp.runpp(net, numba=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        grid = init_from_pandapower(net)
    pl, ql, ps, qs = points
    bus = net.load.bus.values
    every_load = np.ones(len(bus), dtype=bool)
    every_dg = np.ones(cfg.n_dg, dtype=bool)
    v0 = np.ones(len(net.bus), dtype=complex)
    seconds = np.empty(len(pl))
    for row in range(len(pl)):
        start = time.perf_counter()
        grid.update_loads_p(every_load, pl[row, bus].astype(np.float32))
        grid.update_loads_q(every_load, ql[row, bus].astype(np.float32))
        grid.update_sgens_p(every_dg, ps[row].astype(np.float32))
        grid.ac_pf(v0, 30, 1e-10)
        grid.get_gen_res()
        seconds[row] = time.perf_counter() - start
    return float(np.median(seconds))


def bench_powerflow(n_points: int = 1000, seed: int = 0) -> dict:
    """Time runpp and our solver (B = 1, B = 256, lightsim2grid) on the same points, per mode."""
    rows = {}
    for mode in ("grid_connected", "islanded"):
        cfg = load_config(mode)
        feeder = build_feeder(cfg)
        base = (feeder.base_p_load_mw, feeder.base_q_load_mvar)
        points = random_operating_points(cfg, *base, n_points, np.random.default_rng(seed))
        ours_s, ours = _time_single(feeder, points)
        if not ours.converged.all():
            raise RuntimeError(f"{mode}: the fast solver did not converge on every point")
        runpp_s, dv, dp = _time_runpp(cfg, points, ours)
        walk = trajectory_operating_points(cfg, *base, n_points, np.random.default_rng(seed))
        warm_s, warm = _time_single(feeder, walk, warm=True)
        runpp_warm_s, dv_w, dp_w = _time_runpp(cfg, walk, warm, warm=True)
        rows[mode] = {
            "runpp_s": float(np.median(runpp_s)),
            "ours_b1_s": float(np.median(ours_s)),
            "ours_b256_s": _time_batched(feeder, points),
            "lightsim_b1_s": _time_lightsim(cfg, points),
            "runpp_warm_s": float(np.median(runpp_warm_s)),
            "ours_b1_warm_s": float(np.median(warm_s)),
            "max_dv_pu": max(dv, dv_w),
            "max_dp_mw": max(dp, dp_w),
        }
    return rows


def powerflow_summary(rows: dict) -> dict:
    """The headline figures: the worse mode's speedups, the worst accuracy over both modes.

    ``speedup_b1`` is the warm-started trajectory (how the env calls the solver, one step after
    the other); ``speedup_b1_cold`` the independent random points from a flat start.
    """
    def worst(num: str, den: str) -> float:
        return min(r[num] / r[den] for r in rows.values())

    return {
        "speedup_b1": worst("runpp_warm_s", "ours_b1_warm_s"),
        "speedup_b1_cold": worst("runpp_s", "ours_b1_s"),
        "speedup_b256": worst("runpp_s", "ours_b256_s"),
        "max_dv_pu": max(r["max_dv_pu"] for r in rows.values()),
        "max_dp_mw": max(r["max_dp_mw"] for r in rows.values()),
        "modes": rows,
    }


def _print_powerflow(summary: dict, n_points: int) -> None:
    print(f"Power flow on case33bw, {n_points} operating points per set and mode; medians")
    print(f"{'mode':<15}{'set':<12}{'runpp':>11}{'ours B=1':>11}{'ours B=256':>13}"
          f"{'lightsim2grid':>15}{'x B=1':>8}{'x B=256':>9}")
    for mode, r in summary["modes"].items():
        ls = "n/a" if r["lightsim_b1_s"] is None else f"{r['lightsim_b1_s'] * 1e6:.1f} us"
        print(f"{mode:<15}{'random':<12}{r['runpp_s'] * 1e3:>8.2f} ms"
              f"{r['ours_b1_s'] * 1e6:>8.1f} us"
              f"{r['ours_b256_s'] * 1e6:>10.2f} us{ls:>15}"
              f"{r['runpp_s'] / r['ours_b1_s']:>8.0f}{r['runpp_s'] / r['ours_b256_s']:>9.0f}")
        print(f"{mode:<15}{'trajectory':<12}{r['runpp_warm_s'] * 1e3:>8.2f} ms"
              f"{r['ours_b1_warm_s'] * 1e6:>8.1f} us{'-':>13}{'-':>15}"
              f"{r['runpp_warm_s'] / r['ours_b1_warm_s']:>8.0f}{'-':>9}")
    print(f"max |V| error {summary['max_dv_pu']:.1e} pu, max slack P error "
          f"{summary['max_dp_mw']:.1e} MW (both sets, both modes)")
    print(f"speedup_b1 = {summary['speedup_b1']:.0f} (warm trajectory; target >= 300), "
          f"speedup_b1_cold = {summary['speedup_b1_cold']:.0f}, "
          f"speedup_b256 = {summary['speedup_b256']:.0f} (target >= 1000)")


PHYSICS = typing.get_args(Physics)
CORE_BATCHES = {2: 400, 512: 40}  # batch size: timed steps


def _time_core(params: sim.SimParams, batch: int, steps: int, warmup: int = 10) -> float:
    """Median seconds of one ``sim.step`` over ``steps`` consecutive steps of a fresh batch."""
    rng = np.random.default_rng(0)
    n = params.n
    state = sim.reset(params, sim.rngs_from_seeds(range(batch)))
    injection = rng.normal(0.0, 0.01, size=(batch, n, n, 2))
    sigma = np.tile(params.sigma, (batch, 1))
    seconds = np.empty(steps)
    for i in range(-warmup, steps):
        start = time.perf_counter()
        state, _ = sim.step(params, state, injection=injection, sigma=sigma)
        if i >= 0:
            seconds[i] = time.perf_counter() - start
    return float(np.median(seconds))


def _scenario(physics: str, dynamics: dict | None = None) -> ScenarioConfig:
    """The islanded scenario under ``physics``, its ``dynamics`` section updated by
    ``dynamics`` (e.g. ``{"substeps": 1}``; None: as configured)."""
    cfg = load_config("islanded").replace(physics=physics)
    if dynamics:
        cfg = cfg.replace(dynamics=dataclasses.replace(cfg.dynamics, **dynamics))
    return cfg


def bench_core(repeats: int = 3, physics: str = ScenarioConfig.physics,
               dynamics: dict | None = None) -> dict:
    """Core-step microseconds at every batch of ``CORE_BATCHES``, hold and LSTM (best of the
    ``repeats`` medians: the machine may be shared)."""
    cfg = _scenario(physics, dynamics)
    cfg = cfg.replace(
                      fdi=dataclasses.replace(cfg.fdi, attack="exponential", start_s=0.0))
    out = {}
    for pred in ("hold", "lstm"):
        params = sim.make_params(cfg, predictor=pred)
        row = {}
        for batch, steps in CORE_BATCHES.items():
            best = min(_time_core(params, batch, steps) for _ in range(repeats))
            row[f"b{batch}_us"] = best * 1e6
        row["b512_us_per_row"] = row["b512_us"] / 512
        out[pred] = row
    return out


def _print_core(rows: dict) -> None:
    print("sim.step on islanded, scripted exponential attack + external injection + sigma, "
          "1 BLAS thread; median per step")
    print(f"{'predictor':<11}{'B=2':>12}{'B=512':>12}{'per row':>12}")
    for pred, r in rows.items():
        print(f"{pred:<11}{r['b2_us']:>9.1f} us{r['b512_us'] / 1e3:>9.2f} ms"
              f"{r['b512_us_per_row']:>9.2f} us")
    print("targets: B=2 <= ~80 us, B=512 <= ~4 ms (8 us per row)")


ENV_SECTIONS = {
    "power flow": [("rhpc_env/grid/powerflow.py", "solve"), ("rhpc_env/grid/dynamics.py", "step")],
    "protocol": [("rhpc_env/control/attention.py", "update"),
                 ("rhpc_env/control/attention.py", "update_with_weights"),
                 ("rhpc_env/control/attention.py", "attention_weights"),
                 ("rhpc_env/control/protocols.py", "step"),
                 ("rhpc_env/control/protocols.py", "advance"),
                 ("rhpc_env/control/protocols.py", "activation"),
                 ("rhpc_env/control/protocols.py", "reference_update")],
    "cyber layer": [("rhpc_env/cyber/detectors.py", "detect"),
                    ("rhpc_env/control/predictor.py", "update"),
                    ("rhpc_env/envs/suite.py", "inject")],
}


def _parallel_rollout(env, steps: int, rng: np.random.Generator) -> float:
    """Seconds per ``env.step`` over ``steps`` steps of random actions (resets not timed)."""
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    actions = [{a: rng.uniform(-1, 1, s.shape).astype(np.float32) for a, s in spaces.items()}
               for _ in range(64)]
    env.reset(seed=int(rng.integers(1 << 31)))
    total = 0.0
    for k in range(steps):
        start = time.perf_counter()
        _, _, term, trunc, _ = env.step(actions[k % 64])
        total += time.perf_counter() - start
        if any(term.values()) or any(trunc.values()):
            env.reset(seed=int(rng.integers(1 << 31)))
    return total / steps


def _breakdown(env, steps: int, rng: np.random.Generator) -> dict[str, float]:
    """Shares of an env step spent in each part (cProfile cumulative times; channel and the
    sim's own bookkeeping go to the cyber layer, everything outside ``sim.step`` to the API)."""
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    profiler.enable()
    _parallel_rollout(env, steps, rng)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    def cum(file: str, name: str) -> float:
        return sum(v[3] for (f, _, fn), v in stats.items() if f.endswith(file) and fn == name)
    env_step = cum("rhpc_env/envs/parallel.py", "step")
    sim_step = cum("rhpc_env/sim.py", "step")
    parts = {name: sum(cum(f, n) for f, n in ENV_SECTIONS[name])
             for name in ("power flow", "protocol")}
    parts["cyber layer"] = max(sim_step - parts["power flow"] - parts["protocol"], 0.0)
    parts["API wrappers"] = max(env_step - sim_step, 0.0)
    total = sum(parts.values())
    return {k: v / total for k, v in parts.items()}


def andes_speedups(repeats: int = REPEATS) -> tuple[float | None, float | None]:
    """(``speedup_vs_andes``, ``speedup_vs_andes_default_step``): ANDES's ``TDS.run`` time over
    ours at dt = 1 ms and at dt = 10 ms on the 33-bus cross-check case (module docstring), or
    (None, None) if andes cannot be imported."""
    try:
        import andes  # noqa: F401  (optional: rhpc-env[andes])
    except ImportError:
        return None, None
    from rhpc_env.lab import andes_case

    t = andes_case.timing(andes_case.feeder_case(), repeats=repeats)
    return t.andes_s / t.ours_s, t.andes_s / t.ours_default_s


def _runpp_solver(cfg: ScenarioConfig) -> Callable:
    """``powerflow.solve`` that also runs ``pp.runpp`` on every row's injections, as a
    pandapower-based env would each step (the fast solution keeps the semantics)."""
    from rhpc_env.grid import powerflow

    net = make_net(cfg)
    ref = cfg.reference_index
    fast = powerflow.solve

    def solve(model, p_load, q_load, p_set, q_set, v_start=None):
        ours = fast(model, p_load, q_load, p_set, q_set, v_start)
        for row in range(len(p_load)):
            write_injections(net, cfg, p_load, q_load, p_set, q_set, ours, row)
            runpp_reference(net, cfg, (p_set[row, ref], q_set[row, ref]))
        return ours

    return solve


def _runpp_dynamics(cfg: ScenarioConfig, model) -> Callable:
    """``dynamics.step`` that also runs ``pp.runpp`` as many times per row as the step solves
    the network (``substeps`` x stages + 1), as a pandapower-based RMS env would at each stage:
    each GFM an internal bus at its E (an ext_grid) behind an impedance j X_c, the PCC an
    ext_grid grid-connected, loads and GFLs at the step's values, warm-started between stages
    (``init="results"``). The fast step keeps the semantics (tests/test_dynamics.py checks the
    two networks agree to 1e-6)."""
    import pandapower as pp

    from rhpc_env.grid import dynamics

    net, grids = gfm_source_net(cfg, model)
    stages = 4 if cfg.dynamics.scheme == "rk4" else 2
    solves = cfg.dynamics.substeps * stages + 1
    fast = dynamics.step

    def step(m, state, p_load, q_load, p_set, q_set):
        new, out = fast(m, state, p_load, q_load, p_set, q_set)
        for row in range(len(p_load)):
            write_gfm_source_row(net, model, p_load, q_load, out, row)
            net.ext_grid.loc[grids, "vm_pu"] = np.abs(out.e[row])
            net.ext_grid.loc[grids, "va_degree"] = np.degrees(np.angle(out.e[row]))
            for k in range(solves):
                pp.runpp(net, init="auto" if k == 0 else "results", numba=True)
        return new, out

    return step


def bench_env(steps: int = 3000, baseline_steps: int = 60, vec_steps: int = 60,
              seed: int = 0, physics: str = ScenarioConfig.physics,
              dynamics: dict | None = None) -> dict:
    """Single-env steps/s (PettingZoo parallel API, both agents, twin, LSTM, detectors), the
    same step with ``pp.runpp`` per network solve, and env-steps/s of the
    vector env at B = 256."""
    import gymnasium

    import rhpc_env
    from rhpc_env.grid import physics as grid_physics

    vs_andes, vs_andes_default = andes_speedups()  # first: a fresh process, as the tests
    rng = np.random.default_rng(seed)
    scenario = _scenario(physics, dynamics)
    env = rhpc_env.parallel_env(scenario)
    _parallel_rollout(env, 200, rng)  # warm-up: compiled kernels, caches
    single_s = min(_parallel_rollout(env, steps // REPEATS, rng) for _ in range(REPEATS))
    shares = _breakdown(env, min(steps, 1000), rng)
    baseline_s = None
    if physics == "quasi_static":  # what the physics interface calls (grid/physics.py)
        target, name, patched = grid_physics, "solve", _runpp_solver(env.core.cfg)
    else:
        target, name = grid_physics.dynamics, "step"
        patched = _runpp_dynamics(env.core.cfg, env.core.params.dynamics)
    original = getattr(target, name)
    setattr(target, name, patched)
    try:
        baseline_s = min(_parallel_rollout(env, baseline_steps // REPEATS, rng)
                         for _ in range(REPEATS))
    finally:
        setattr(target, name, original)
    vec = gymnasium.make_vec("RHPC-Islanded-v0", num_envs=256,
                             vectorization_mode="vector_entry_point", config=scenario)
    vec.reset(seed=seed)
    acts = rng.uniform(-1, 1, (8,) + vec.action_space.shape).astype(np.float32)
    for k in range(10):
        vec.step(acts[k % 8])
    vec_s = np.inf
    for _ in range(REPEATS):
        start = time.perf_counter()
        for k in range(vec_steps // REPEATS):
            vec.step(acts[k % 8])
        vec_s = min(vec_s, (time.perf_counter() - start) / (vec_steps // REPEATS))
    vec.close()
    return {
        "physics": physics,
        "dynamics": dataclasses.asdict(scenario.dynamics) if physics == "dynamic" else None,
        "steps_per_s_single": 1.0 / single_s,
        "speedup_vs_pandapower_step": None if baseline_s is None else baseline_s / single_s,
        "env_steps_per_s_vec256": 256 / vec_s,
        "single_step_us": single_s * 1e6,
        "pandapower_step_us": None if baseline_s is None else baseline_s * 1e6,
        "breakdown": shares,
        "speedup_vs_andes": vs_andes,
        "speedup_vs_andes_default_step": vs_andes_default,
    }


def _print_env(r: dict) -> None:
    print(f"Islanded env, physics: {r['physics']}, PettingZoo parallel API, both agents acting, "
          "attack-free twin, LSTM, detectors; one BLAS thread")
    print(f"  single env step          {r['single_step_us']:9.1f} us  "
          f"({r['steps_per_s_single']:,.0f} steps/s; target >= 5,000)")
    if r["pandapower_step_us"] is not None:
        print(f"  same step with pp.runpp  {r['pandapower_step_us']:9.1f} us  "
              f"(speedup {r['speedup_vs_pandapower_step']:,.0f}x; target >= 100)")
    print(f"  vector env, B = 256      {r['env_steps_per_s_vec256']:,.0f} env-steps/s "
          "(target >= 50,000)")
    if r["speedup_vs_andes"] is None:
        print("  dynamics vs ANDES TDS    n/a (andes not installed)")
    else:
        print(f"  dynamics vs ANDES TDS    {r['speedup_vs_andes']:,.0f}x at dt = h = 1 ms "
              f"(target >= 25), {r['speedup_vs_andes_default_step']:,.0f}x at dt = 10 ms "
              "(33-bus load step, 2 s)")
    print("  breakdown of a single step: " + ", ".join(
        f"{k} {v:.0%}" for k, v in r["breakdown"].items()))


def _dynamics_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--substeps", type=int, default=None,
                        help="override dynamics.substeps (physics: dynamic)")
    parser.add_argument("--scheme", choices=("heun", "rk4"), default=None,
                        help="override dynamics.scheme (physics: dynamic)")


def bench_render(
    config: Any = "islanded", steps: int | None = None, frames: int = 20, seed: int = 0,
    predictor: str = "hold",
) -> dict[str, Any]:
    """Frames per second of the renderer (artists reused) and of a full redraw, side by side.

    Runs one episode of ``steps`` steps (default the scenario's, 1000) of the two-agent env
    (zero actions: the reference defender, no injection), then renders ``frames`` frames of the
    episode so far at evenly spaced steps (the last at the full episode) both ways on the same
    histories: "update" = :meth:`rhpc_env.envs.render.EpisodeRenderer.render` (one figure,
    artists updated), "redraw" = clear the figure,
    :func:`rhpc_env.envs.render.draw_episode`, draw the canvas (the former renderer). Returns
    ``{"update_fps", "redraw_fps", "speedup", "update_fps_full", "redraw_fps_full",
    "frame_shape", "frames", "steps"}`` (the ``*_full`` rates at the full episode only).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from rhpc_env.envs.parallel import RHPCParallelEnv
    from rhpc_env.envs.render import DPI, FIGSIZE, draw_episode

    env = RHPCParallelEnv(config, render_mode="rgb_array", predictor=predictor, info="minimal",
                          **({} if steps is None else {"episode_steps": int(steps)}))
    env.reset(seed=seed)
    zeros = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    while env.agents:
        env.step(zeros)
    renderer = env._renderer
    history = list(renderer.history)
    points = np.unique(np.linspace(1, len(history), max(1, int(frames))).astype(int))
    names, labels, start_s = list(env.core.names), env.core.link_labels(), env.core.start_s

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    canvas = FigureCanvasAgg(fig)

    def redraw(hist: list[dict[str, Any]]) -> np.ndarray:
        fig.clear()
        draw_episode(fig, hist, names, labels, start_s)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def update(hist: list[dict[str, Any]]) -> np.ndarray:
        renderer.history = hist
        return renderer.render()

    out: dict[str, Any] = {"frames": len(points), "steps": len(history) - 1}
    for name, draw in (("update", update), ("redraw", redraw)):
        draw(history[:1])  # warm-up: figure creation and font caches are not per frame
        elapsed, last = [], None
        for n in points:
            t0 = time.perf_counter()
            last = draw(history[:n])
            elapsed.append(time.perf_counter() - t0)
        out[f"{name}_fps"] = len(points) / sum(elapsed)
        out[f"{name}_fps_full"] = 1.0 / elapsed[-1]
        out[f"{name}_shape"] = last.shape
    out["speedup"] = out["update_fps"] / out["redraw_fps"]
    out["frame_shape"] = out.pop("update_shape")
    out.pop("redraw_shape")
    env.close()
    return out


def _print_render(result: dict[str, Any]) -> None:
    print(f"render over {result['frames']} frames of a {result['steps']}-step episode "
          f"(frame {result['frame_shape']}): update {result['update_fps']:.1f} fps "
          f"(full episode {result['update_fps_full']:.1f}), redraw {result['redraw_fps']:.1f} "
          f"fps (full episode {result['redraw_fps_full']:.1f}), x{result['speedup']:.1f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m rhpc_env.lab.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="which", required=True)
    pf = sub.add_parser("powerflow", help="our power flow against pandapower.runpp")
    pf.add_argument("--points", type=int, default=1000, help="operating points per mode")
    pf.add_argument("--seed", type=int, default=0)
    pf.add_argument("--json", action="store_true", help="print one JSON object")
    core = sub.add_parser("core", help="microseconds per simulator core step (B = 2, 512)")
    core.add_argument("--repeats", type=int, default=3, help="best of this many medians")
    core.add_argument("--json", action="store_true", help="print one JSON object")
    core.add_argument("--physics", choices=PHYSICS, default=ScenarioConfig.physics,
                      help=f"default {ScenarioConfig.physics}, the scenarios'")
    _dynamics_options(core)
    env = sub.add_parser("env", help="the full env step against a pandapower-per-step step")
    env.add_argument("--steps", type=int, default=3000, help="timed single-env steps")
    env.add_argument("--seed", type=int, default=0)
    env.add_argument("--json", action="store_true", help="print one JSON object")
    env.add_argument("--physics", choices=PHYSICS, default=ScenarioConfig.physics,
                     help=f"default {ScenarioConfig.physics}, the scenarios'")
    _dynamics_options(env)
    render = sub.add_parser("render", help="frames per second of the renderer and a redraw")
    render.add_argument("--frames", type=int, default=20, help="frames over the episode")
    render.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.which == "powerflow" and args.points < BATCH:
        parser.error(f"--points must be an integer >= {BATCH} (one batch of the B = {BATCH} "
                     f"timing), got {args.points}")
    overrides = {k: getattr(args, k) for k in ("substeps", "scheme")
                 if getattr(args, k, None) is not None}
    warnings.filterwarnings("ignore", message=".*numba.*")
    threadpool_limits(1)  # one core, as the targets are stated; no BLAS thread contention
    if args.which == "powerflow":
        summary = powerflow_summary(bench_powerflow(args.points, args.seed))
        if args.json:
            print(json.dumps(summary))
        else:
            _print_powerflow(summary, args.points)
    elif args.which == "core":
        rows = bench_core(args.repeats, args.physics, overrides)
        if args.json:
            print(json.dumps(rows))
        else:
            _print_core(rows)
    elif args.which == "render":
        result = bench_render(frames=args.frames)
        if args.json:
            print(json.dumps(result))
        else:
            _print_render(result)
    else:
        result = bench_env(args.steps, seed=args.seed, physics=args.physics, dynamics=overrides)
        if args.json:
            print(json.dumps(result))
        else:
            _print_env(result)


if __name__ == "__main__":
    main()
