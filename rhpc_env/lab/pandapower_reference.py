"""pandapower as the reference answer for the fast power flow (tests and benchmarks).

The same injections are written into a pandapower net and solved with ``pp.runpp``:

* grid-connected: loads and DG outputs as they are; the PCC ext_grid is the slack and its power
  is compared with our PCC import;
* islanded (DESIGN.md section 2): an ext_grid at the reference GFM's bus, every other injection
  (the other GFMs' outputs with their droop share included) taken from the fast solution; the
  reference GFM's sgen keeps its setpoint, so ext_grid + setpoint is compared with our output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandapower as pp

from rhpc_env.config import ScenarioConfig
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import PowerFlowResult


@dataclass(frozen=True)
class ReferenceAnswer:
    """pandapower's |V| per bus and the slack element's P (MW) and Q (MVAr) for one point."""

    vm_pu: np.ndarray
    slack_p_mw: float
    slack_q_mvar: float


def write_injections(
    net: pp.pandapowerNet,
    cfg: ScenarioConfig,
    p_load: np.ndarray,
    q_load: np.ndarray,
    p_set: np.ndarray,
    q_set: np.ndarray,
    ours: PowerFlowResult,
    row: int = 0,
) -> None:
    """Write one batch row's loads and DG injections into ``net`` (as :func:`make_net` built it)."""
    net.load["p_mw"] = p_load[row, net.load.bus.values]
    net.load["q_mvar"] = q_load[row, net.load.bus.values]
    p_dg = ours.p_dg_mw[row].copy()
    q_dg = ours.q_dg_mvar[row].copy()
    if cfg.islanded:
        ref = cfg.reference_index
        p_dg[ref], q_dg[ref] = p_set[row, ref], q_set[row, ref]
    net.sgen["p_mw"] = p_dg
    net.sgen["q_mvar"] = q_dg


def runpp_reference(
    net: pp.pandapowerNet, cfg: ScenarioConfig, p_set_ref: tuple[float, float],
    warm: bool = False,
) -> ReferenceAnswer:
    """Run ``pp.runpp`` on a net prepared by :func:`write_injections`.

    ``p_set_ref`` is the reference GFM's (P, Q) setpoint (islanded); the slack answer is then that
    GFM's total output, comparable with ``PowerFlowResult.p_dg_mw[:, reference]``. ``warm``
    starts from the net's previous results (``init="results"``) instead of a flat start.
    """
    pp.runpp(net, tolerance_mva=1e-11, max_iteration=30,
             init="results" if warm else "auto")
    p = float(net.res_ext_grid.p_mw.iloc[0])
    q = float(net.res_ext_grid.q_mvar.iloc[0])
    if cfg.islanded:
        p, q = p + p_set_ref[0], q + p_set_ref[1]
    return ReferenceAnswer(vm_pu=net.res_bus.vm_pu.values.copy(), slack_p_mw=p, slack_q_mvar=q)


def compare_with_pandapower(
    cfg: ScenarioConfig,
    p_load: np.ndarray,
    q_load: np.ndarray,
    p_set: np.ndarray,
    q_set: np.ndarray,
    ours: PowerFlowResult,
    net: pp.pandapowerNet | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per row: max |V| error (pu) and slack P error (MW) of ``ours`` against ``pp.runpp``."""
    net = make_net(cfg) if net is None else net
    dv, dp = np.zeros(len(p_load)), np.zeros(len(p_load))
    ref = cfg.reference_index
    for row in range(len(p_load)):
        write_injections(net, cfg, p_load, q_load, p_set, q_set, ours, row)
        answer = runpp_reference(net, cfg, (p_set[row, ref], q_set[row, ref]))
        dv[row] = np.abs(answer.vm_pu - ours.vm_pu[row]).max()
        slack_ours = ours.p_dg_mw[row, ref] if cfg.islanded else ours.p_pcc_mw[row]
        dp[row] = abs(answer.slack_p_mw - slack_ours)
    return dv, dp


def random_operating_points(
    cfg: ScenarioConfig, base_p: np.ndarray, base_q: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` random points: per-bus loads at 50-150 % of forecast, DG setpoints within limits.

    GFM setpoints (unbounded) are drawn around their table value (+-50 %).
    """
    scale = rng.uniform(0.5, 1.5, (n, len(base_p)))
    p_load, q_load = base_p * scale, base_q * scale
    p_set = np.empty((n, cfg.n_dg))
    q_set = np.empty((n, cfg.n_dg))
    for i, dg in enumerate(cfg.dgs):
        (p_lo, p_hi), (q_lo, q_hi) = dg.p_limits, dg.q_limits
        if dg.kind == "gfm":
            p_lo, p_hi = 0.5 * dg.p_mw, 1.5 * dg.p_mw
            q_lo, q_hi = 0.5 * dg.q_mvar, 1.5 * dg.q_mvar
        p_set[:, i] = rng.uniform(min(p_lo, p_hi), max(p_lo, p_hi), n)
        q_set[:, i] = rng.uniform(min(q_lo, q_hi), max(q_lo, q_hi), n)
    return p_load, q_load, p_set, q_set


def trajectory_operating_points(
    cfg: ScenarioConfig, base_p: np.ndarray, base_q: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` consecutive points of an episode-like trajectory, each a small step from the last.

    Per-bus loads follow a bounded random walk around the forecast (steps of 0.5 %, within
    50-150 %), DG setpoints a random walk of 0.5 % of their base within their limits: what the
    env's warm-started solver sees step after step.
    """
    scale = np.clip(1.0 + np.cumsum(rng.normal(0.0, 0.005, (n, len(base_p))), axis=0), 0.5, 1.5)
    base = np.array([[dg.p_mw, dg.q_mvar] for dg in cfg.dgs])
    walk = 1.0 + np.cumsum(rng.normal(0.0, 0.005, (n, cfg.n_dg, 2)), axis=0)
    p_set, q_set = base[:, 0] * walk[..., 0], base[:, 1] * walk[..., 1]
    for i, dg in enumerate(cfg.dgs):
        p_set[:, i] = np.clip(p_set[:, i], *dg.p_limits)
        q_set[:, i] = np.clip(q_set[:, i], *dg.q_limits)
    return base_p * scale, base_q * scale, p_set, q_set
