"""Benchmarks measured side by side in one run: ``python -m rhpc_env.bench powerflow [--json]``.

``powerflow``: the same random operating points (loads at 50-150 % per bus, DG setpoints within
limits) solved by ``pandapower.runpp`` (the reference, default install without numba), by our
Z-bus solver one at a time (B = 1, flat start, as a fresh point needs) and in batches of 256, and
by lightsim2grid's ``LSGrid`` (grid-connected only: it has no Q sharing for the islanded GFMs).
Prints a table, or with ``--json`` one JSON object with ``speedup_b1``, ``speedup_b256`` (each
the worse of the two modes), ``max_dv_pu`` and ``max_dp_mw`` (accuracy against runpp over all
points, both modes) and the per-mode figures under ``modes``. BLAS runs on one thread.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
from threadpoolctl import threadpool_limits

from rhpc_env.config import ScenarioConfig, load_config
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import build_feeder, solve
from rhpc_env.grid.reference import random_operating_points, runpp_reference, write_injections

BATCH = 256


def _time_runpp(cfg: ScenarioConfig, points, ours) -> tuple[np.ndarray, float, float]:
    """Per-point runpp seconds, and the worst |V| and slack-P errors of ``ours`` against it."""
    pl, ql, ps, qs = points
    net = make_net(cfg)
    ref = cfg.reference_index
    seconds = np.empty(len(pl))
    dv = dp = 0.0
    for row in range(len(pl)):
        write_injections(net, cfg, pl, ql, ps, qs, ours, row)
        start = time.perf_counter()
        answer = runpp_reference(net, cfg, (ps[row, ref], qs[row, ref]))
        seconds[row] = time.perf_counter() - start
        slack = ours.p_dg_mw[row, ref] if cfg.islanded else ours.p_pcc_mw[row]
        dv = max(dv, float(np.abs(answer.vm_pu - ours.vm_pu[row]).max()))
        dp = max(dp, abs(answer.slack_p_mw - float(slack)))
    return seconds, dv, dp


def _time_single(feeder, points) -> np.ndarray:
    pl, ql, ps, qs = points
    seconds = np.empty(len(pl))
    for row in range(len(pl)):
        args = (pl[row:row + 1], ql[row:row + 1], ps[row:row + 1], qs[row:row + 1])
        start = time.perf_counter()
        solve(feeder, *args)
        seconds[row] = time.perf_counter() - start
    return seconds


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
    """Time runpp, our solver at B = 1 and B = 256 (and lightsim2grid) on the same points."""
    rows = {}
    for mode in ("grid_connected", "islanded"):
        cfg = load_config(mode)
        feeder = build_feeder(cfg)
        rng = np.random.default_rng(seed)
        points = random_operating_points(
            cfg, feeder.base_p_load_mw, feeder.base_q_load_mvar, n_points, rng
        )
        ours = solve(feeder, *points)
        if not ours.converged.all():
            raise RuntimeError(f"{mode}: the fast solver did not converge on every point")
        runpp_s, dv, dp = _time_runpp(cfg, points, ours)
        rows[mode] = {
            "runpp_s": float(np.median(runpp_s)),
            "ours_b1_s": float(np.median(_time_single(feeder, points))),
            "ours_b256_s": _time_batched(feeder, points),
            "lightsim_b1_s": _time_lightsim(cfg, points),
            "max_dv_pu": dv,
            "max_dp_mw": dp,
        }
    return rows


def powerflow_summary(rows: dict) -> dict:
    """The headline figures: worst mode's speedups, worst accuracy over both modes."""
    return {
        "speedup_b1": min(r["runpp_s"] / r["ours_b1_s"] for r in rows.values()),
        "speedup_b256": min(r["runpp_s"] / r["ours_b256_s"] for r in rows.values()),
        "max_dv_pu": max(r["max_dv_pu"] for r in rows.values()),
        "max_dp_mw": max(r["max_dp_mw"] for r in rows.values()),
        "modes": rows,
    }


def _print_powerflow(summary: dict, n_points: int) -> None:
    print(f"Power flow on case33bw, {n_points} random operating points per mode")
    print(f"{'mode':<15}{'runpp':>11}{'ours B=1':>11}{'ours B=256':>13}{'lightsim2grid':>15}"
          f"{'x B=1':>8}{'x B=256':>9}{'max dV pu':>11}{'max dP MW':>11}")
    for mode, r in summary["modes"].items():
        ls = "n/a" if r["lightsim_b1_s"] is None else f"{r['lightsim_b1_s'] * 1e6:.1f} us"
        print(f"{mode:<15}{r['runpp_s'] * 1e3:>8.2f} ms{r['ours_b1_s'] * 1e6:>8.1f} us"
              f"{r['ours_b256_s'] * 1e6:>10.2f} us{ls:>15}"
              f"{r['runpp_s'] / r['ours_b1_s']:>8.0f}{r['runpp_s'] / r['ours_b256_s']:>9.0f}"
              f"{r['max_dv_pu']:>11.1e}{r['max_dp_mw']:>11.1e}")
    print(f"speedup_b1 = {summary['speedup_b1']:.0f} (target >= 300), "
          f"speedup_b256 = {summary['speedup_b256']:.0f} (target >= 1000)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m rhpc_env.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="which", required=True)
    pf = sub.add_parser("powerflow", help="our power flow against pandapower.runpp")
    pf.add_argument("--points", type=int, default=1000, help="operating points per mode")
    pf.add_argument("--seed", type=int, default=0)
    pf.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*numba.*")
    threadpool_limits(1)  # one core, as the targets are stated; no BLAS thread contention
    if args.which == "powerflow":
        summary = powerflow_summary(bench_powerflow(args.points, args.seed))
        if args.json:
            print(json.dumps(summary))
        else:
            _print_powerflow(summary, args.points)


if __name__ == "__main__":
    main()
