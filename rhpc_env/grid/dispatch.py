"""Tertiary dispatch: the DGs' base setpoints P_DG, Q_DG and the scheduled PCC exchange.

Two methods (``tertiary.method``):

* ``table``: the paper's table setpoints. A power flow at the forecast load then fixes what the
  table leaves open so that every episode starts balanced at x = 0: grid-connected, the scheduled
  PCC exchange is the slack's import; islanded, the GFM setpoints are their table values plus
  their droop share of the forecast mismatch (what they would supply at the forecast load).
* ``opf``: pandapower's ``runopp`` minimises the DGs' quadratic cost curves (config
  ``cost_c1_per_mwh``, ``cost_c2_per_mw2h``, plus a small ``Q_COST`` on Q^2 so that reactive
  output is spread; the PCC import at ``PCC_COST_PER_MWH``) within the table's limits and the
  feeder's voltage limits. Islanded, the OPF balances load plus losses with no PCC: the
  reference GFM stands in for the slack and carries its own cost and limits. Its reactive
  output is not the OPF's to choose: the OPF holds the reference bus at ``slack_vm_pu``, which
  fixes the reference GFM's Q (0.012 MVAr on the default feeder, against 1.36 MVAr for DG3),
  while in the islanded microgrid the GFMs share reactive power by their Q-V droop. So the
  GFMs' total Q from the OPF is split among them by droop (in proportion to
  1 / ``droop_q_pu_per_mvar``), as the power flow would share it. Without that split the
  reference GFM's base is 100x smaller than the other's, its standardized increment
  x_Q = dQ / Q_DG swings by hundreds and every episode collapses within 0.2 s.

Either way a base |P_DG| or |Q_DG| below ``min_base`` (the standardized increment would blow up)
or an infeasible OPF raises :class:`DispatchError`.

The standardized increments around the dispatch are here too, compiled for the simulator:
x = (output - base) / |base| of the DGs and the PCC (:func:`increments`) and back, the setpoints
of commanded increments s clipped to the DGs' limits (:func:`setpoints`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import pandapower as pp

from rhpc_env.config import ConfigError, ScenarioConfig
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import FeederModel, build_feeder, solve

PCC_COST_PER_MWH = 30.0
Q_COST = 1.0  # small quadratic cost on reactive output, so the OPF spreads Q instead of piling it


class DispatchError(ConfigError, RuntimeError):
    """The tertiary dispatch has no feasible or usable solution for this scenario (a
    :class:`ConfigError`: raised when an env or a simulation is built, never inside a step)."""


@dataclass(frozen=True)
class Dispatch:
    """Base setpoints per DG (n_dg,) and the scheduled PCC exchange (0 when islanded)."""

    p_dg_mw: np.ndarray
    q_dg_mvar: np.ndarray
    p_pcc_mw: float
    q_pcc_mvar: float
    method: str


def dispatch(
    cfg: ScenarioConfig,
    feeder: FeederModel | None = None,
    p_load_mw: np.ndarray | None = None,
    q_load_mvar: np.ndarray | None = None,
) -> Dispatch:
    """Run the tertiary dispatch at a load (per bus, MW/MVAr; default the forecast load)."""
    feeder = feeder or build_feeder(cfg)
    p_load = feeder.base_p_load_mw if p_load_mw is None else p_load_mw
    q_load = feeder.base_q_load_mvar if q_load_mvar is None else q_load_mvar
    if cfg.tertiary.method == "opf":
        p, q = _opf_setpoints(cfg, p_load, q_load)
        if cfg.islanded:
            q = droop_split_q(cfg, q)
    else:
        p = np.array([dg.p_mw for dg in cfg.dgs])
        q = np.array([dg.q_mvar for dg in cfg.dgs])
    result = solve(feeder, p_load[None], q_load[None], p[None], q[None])
    if not result.converged[0]:
        raise DispatchError("power flow at the forecast load does not converge")
    if cfg.islanded:
        p, q = result.p_dg_mw[0], result.q_dg_mvar[0]
    out = Dispatch(p_dg_mw=p, q_dg_mvar=q, p_pcc_mw=float(result.p_pcc_mw[0]),
                   q_pcc_mvar=float(result.q_pcc_mvar[0]), method=cfg.tertiary.method)
    _check_bases(cfg, out)
    return out


def _check_bases(cfg: ScenarioConfig, out: Dispatch) -> None:
    for i, dg in enumerate(cfg.dgs):
        for name, value in (("P_DG", out.p_dg_mw[i]), ("Q_DG", out.q_dg_mvar[i])):
            if abs(value) < cfg.min_base:
                raise DispatchError(
                    f"{out.method} dispatch gives {dg.name} {name} = {value:.4g}, below "
                    f"min_base = {cfg.min_base}; the standardized increment needs a larger base"
                )


def droop_split_q(cfg: ScenarioConfig, q_mvar: np.ndarray) -> np.ndarray:
    """``q_mvar`` (n_dg,) with the GFMs' total split among them by their Q-V droop
    (shares proportional to 1 / ``droop_q_pu_per_mvar``); the GFLs' values unchanged."""
    gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])
    weight = np.array([1.0 / dg.droop_q_pu_per_mvar for dg in cfg.dgs])[gfm]
    out = np.array(q_mvar, dtype=float)
    out[gfm] = out[gfm].sum() * weight / weight.sum()
    return out


def _opf_setpoints(
    cfg: ScenarioConfig, p_load: np.ndarray, q_load: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    net = make_net(cfg)
    net.load["p_mw"] = p_load[net.load.bus.values]
    net.load["q_mvar"] = q_load[net.load.bus.values]
    net.poly_cost.drop(net.poly_cost.index, inplace=True)
    for i, dg in enumerate(cfg.dgs):
        pp.create_poly_cost(net, i, "sgen", cp1_eur_per_mw=dg.cost_c1_per_mwh,
                            cp2_eur_per_mw2=dg.cost_c2_per_mw2h, cq2_eur_per_mvar2=Q_COST)
    if cfg.islanded:
        ref = cfg.reference_index
        # The ext_grid carries only the reference GFM's droop share: none at the dispatch.
        net.ext_grid.loc[0, ["min_p_mw", "max_p_mw", "min_q_mvar", "max_q_mvar"]] = 0.0
        net.sgen.loc[ref, "controllable"] = True
    else:
        pp.create_poly_cost(net, 0, "ext_grid", cp1_eur_per_mw=PCC_COST_PER_MWH)
    try:
        pp.runopp(net, numba=False, verbose=False)
    except pp.optimal_powerflow.OPFNotConverged as err:
        raise DispatchError(
            f"OPF is infeasible for mode {cfg.mode!r} at load {p_load.sum():.3f} MW: the DG "
            "limits cannot cover load plus losses"
        ) from err
    return net.res_sgen.p_mw.values.copy(), net.res_sgen.q_mvar.values.copy()


@numba.njit(cache=True)
def setpoint_row(s_next, bb, limits, p_prev, q_prev, p_cmd, q_cmd):  # pragma: no cover (compiled)
    """Row bb of :func:`setpoints` into p_cmd, q_cmd (B, N)."""
    p_base, q_base, p_lim, q_lim, is_gfm, alpha = limits
    for i in range(p_prev.shape[1]):
        p = p_base[i] + s_next[bb, i, 0] * abs(p_base[i])
        q = q_base[i] + s_next[bb, i, 1] * abs(q_base[i])
        p = min(max(p, p_lim[i, 0]), p_lim[i, 1]) if p == p else p  # np.clip keeps NaN
        q = min(max(q, q_lim[i, 0]), q_lim[i, 1]) if q == q else q
        if alpha >= 0 and not is_gfm[i]:
            p = p_prev[bb, i] + alpha * (p - p_prev[bb, i])
            q = q_prev[bb, i] + alpha * (q - q_prev[bb, i])
        p_cmd[bb, i] = p
        q_cmd[bb, i] = q


@numba.njit(cache=True)
def setpoints(s_next, limits, p_prev, q_prev):  # pragma: no cover (compiled)
    """DG injections (MW, MVAr) from s(k+1): clipped to the ``limits`` (P_DG, Q_DG, P limits,
    Q limits, is_gfm, alpha), GFLs lagged by alpha (-1: no lag) from ``p_prev``, ``q_prev``."""
    b, n = p_prev.shape
    p_cmd = np.empty((b, n))
    q_cmd = np.empty((b, n))
    for bb in range(b):
        setpoint_row(s_next, bb, limits, p_prev, q_prev, p_cmd, q_cmd)
    return p_cmd, q_cmd


@numba.njit(cache=True)
def increment_row(measured, bb, bases, x, x_pcc):  # pragma: no cover (compiled)
    """Row bb of x (B, N, 2) = (output - base) / |base| and of x_pcc (B, 2) from the
    ``measured`` (P, Q, P_pcc, Q_pcc) and the ``bases`` of :attr:`rhpc_env.sim.SimParams.bases`."""
    p_dg, q_dg, p_pcc, q_pcc = measured
    p_base, q_base, plan_p, plan_q, pcc_usable, pcc_base = bases
    for i in range(p_dg.shape[1]):
        x[bb, i, 0] = (p_dg[bb, i] - p_base[i]) / abs(p_base[i])
        x[bb, i, 1] = (q_dg[bb, i] - q_base[i]) / abs(q_base[i])
    dev = (p_pcc[bb] - plan_p, q_pcc[bb] - plan_q)
    for m in range(2):
        x_pcc[bb, m] = dev[m] / max(pcc_base[m], 1e-12) if pcc_usable[m] else 0.0


@numba.njit(cache=True)
def increments(p_dg, q_dg, p_pcc, q_pcc, bases):  # pragma: no cover (compiled)
    """x (B, N, 2) and x_pcc (B, 2) of every row (:func:`increment_row`)."""
    b, n = p_dg.shape
    x = np.empty((b, n, 2))
    x_pcc = np.empty((b, 2))
    measured = (p_dg, q_dg, p_pcc, q_pcc)
    for bb in range(b):
        increment_row(measured, bb, bases, x, x_pcc)
    return x, x_pcc
