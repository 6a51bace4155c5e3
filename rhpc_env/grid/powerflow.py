"""Batched AC power flow of the microgrid: a Z-bus fixed point in numpy, checked against pandapower.

The network model (admittance matrix, bus order, per-unit base) is taken from pandapower itself
(``pp.runpp`` once, its internal Ybus), so both solve the same equations. Per step we solve, for a
batch of B microgrids at once,

    V_L = Z_LL conj(S_L / V_L) + V_nl,      Z_LL = Y_LL^-1,  V_nl = -Z_LL Y_Ls V_s,

the implicit Z-bus (Gauss) iteration with one slack bus s, warm-started from the previous step's
voltages. It converges linearly (about 8 to 12 iterations to 1e-10 pu on this feeder from a flat
start, 3 to 6 warm); each iteration is one batched complex matmul.

Who supplies the mismatch (``../shared/DESIGN.md`` section 2):

* GFL units inject their (already clipped) setpoints.
* Grid-connected: GFMs inject their setpoints and the PCC (slack at bus 0) takes the rest.
* Islanded: the reference GFM's bus is the slack (fixed |V|, angle 0). Every GFM i supplies its
  setpoint plus the share w_i of the total mismatch m = load + losses - sum of setpoints, with
  w_i proportional to 1/m_p,i for P and 1/n_q,i for Q. m is updated inside the same fixed point
  from the losses at the current voltages, so the reference GFM's slack output converges to its
  own setpoint plus its share. The frequency deviation is Delta f = -m_P / sum_i (1/m_p,i).

Non-convergence (iteration cap, NaN) is reported per row in ``converged``; nothing raises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandapower as pp

from rhpc_env.config import ScenarioConfig
from rhpc_env.grid.network import make_net


@dataclass(frozen=True)
class FeederModel:
    """Constant parameters of the power flow for one scenario (shared by every batch member)."""

    islanded: bool
    sn_mva: float
    n_bus: int
    slack_bus: int
    pq_buses: np.ndarray  # (n_bus - 1,) the non-slack buses, in order
    ybus: np.ndarray  # (n_bus, n_bus) complex, pu, pandapower's bus order = bus index
    zt_ll: np.ndarray  # (n_pq, n_pq) complex, transpose of Y_LL^-1
    v_nl: np.ndarray  # (n_pq,) complex, no-load voltages of the PQ buses
    v_slack: complex
    dg_bus: np.ndarray  # (n_dg,) int
    is_gfm: np.ndarray  # (n_dg,) bool
    reference: int  # index of the reference GFM (islanded slack), -1 when grid-connected
    share_p: np.ndarray  # (n_dg,) droop weight of each DG in the P mismatch (0 for GFL)
    share_q: np.ndarray  # (n_dg,) likewise for Q
    share_incidence: np.ndarray  # (n_dg, n_pq) where each DG's droop share is injected
    inv_droop_sum_mw_per_hz: float  # sum_i 1/m_p,i over the GFMs
    base_p_load_mw: np.ndarray  # (n_bus,) forecast load per bus (scaled)
    base_q_load_mvar: np.ndarray  # (n_bus,)
    tol_pu: float
    max_iter: int

    @property
    def n_dg(self) -> int:
        return len(self.dg_bus)


@dataclass
class PowerFlowResult:
    """One power-flow step of B microgrids (every array has a leading batch axis B).

    Attributes:
        vm_pu, va_degree: (B, n_bus) bus voltage magnitude and angle.
        p_dg_mw, q_dg_mvar: (B, n_dg) actual output of every DG (GFM droop share included).
        p_pcc_mw, q_pcc_mvar: (B,) import at the PCC (0 when islanded).
        p_load_mw, q_load_mvar: (B, n_bus) load per bus.
        p_loss_mw, q_loss_mvar: (B,) network losses.
        mismatch_p_mw, mismatch_q_mvar: (B,) load + losses - sum of DG setpoints (islanded: what
            the GFMs' droop covers; grid-connected: 0, the PCC covers it).
        freq_dev_hz: (B,) islanded frequency deviation -m_P / sum(1/m_p); 0 grid-connected.
        converged: (B,) bool; False rows hold the last iterate and must not be trusted.
        iterations: fixed-point iterations used by the batch.
        v_complex: (B, n_bus) complex voltages, the warm start of the next solve.
    """

    vm_pu: np.ndarray
    va_degree: np.ndarray
    p_dg_mw: np.ndarray
    q_dg_mvar: np.ndarray
    p_pcc_mw: np.ndarray
    q_pcc_mvar: np.ndarray
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    p_loss_mw: np.ndarray
    q_loss_mvar: np.ndarray
    mismatch_p_mw: np.ndarray
    mismatch_q_mvar: np.ndarray
    freq_dev_hz: np.ndarray
    converged: np.ndarray
    iterations: int
    v_complex: np.ndarray


def build_feeder(cfg: ScenarioConfig) -> FeederModel:
    """The power-flow parameters of a scenario, with pandapower's own admittance matrix."""
    net = make_net(cfg)
    pp.runpp(net, numba=False)
    ppc = net._ppc["internal"]
    lookup = net._pd2ppc_lookups["bus"]
    n_bus = len(net.bus)
    order = lookup[net.bus.index.values]
    ybus = np.asarray(ppc["Ybus"].toarray())[np.ix_(order, order)]
    slack = int(net.ext_grid.bus.iloc[0])
    pq = np.array([b for b in range(n_bus) if b != slack])
    z_ll = np.linalg.inv(ybus[np.ix_(pq, pq)])
    v_slack = complex(cfg.network.slack_vm_pu)
    v_nl = -z_ll @ ybus[pq, slack] * v_slack
    is_gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])
    inv_mp = np.where(is_gfm, [1.0 / dg.droop_p_hz_per_mw for dg in cfg.dgs], 0.0)
    inv_nq = np.where(is_gfm, [1.0 / dg.droop_q_pu_per_mvar for dg in cfg.dgs], 0.0)
    base_p = np.zeros(n_bus)
    base_q = np.zeros(n_bus)
    np.add.at(base_p, net.load.bus.values, net.load.p_mw.values)
    np.add.at(base_q, net.load.bus.values, net.load.q_mvar.values)
    islanded = cfg.islanded
    return FeederModel(
        islanded=islanded, sn_mva=float(net.sn_mva), n_bus=n_bus, slack_bus=slack, pq_buses=pq,
        ybus=ybus, zt_ll=np.ascontiguousarray(z_ll.T), v_nl=v_nl, v_slack=v_slack,
        dg_bus=np.array([dg.bus for dg in cfg.dgs]), is_gfm=is_gfm,
        reference=cfg.reference_index if islanded else -1,
        share_p=inv_mp / inv_mp.sum() if islanded else np.zeros(len(cfg.dgs)),
        share_q=inv_nq / inv_nq.sum() if islanded else np.zeros(len(cfg.dgs)),
        share_incidence=_pq_incidence(np.array([dg.bus for dg in cfg.dgs]), pq),
        inv_droop_sum_mw_per_hz=float(inv_mp.sum()),
        base_p_load_mw=base_p, base_q_load_mvar=base_q,
        tol_pu=cfg.powerflow.tol_pu, max_iter=cfg.powerflow.max_iter,
    )


def flat_start(model: FeederModel, batch: int) -> np.ndarray:
    """(B, n_bus) complex flat-start voltages (slack voltage everywhere)."""
    return np.full((batch, model.n_bus), model.v_slack, dtype=complex)


def solve(
    model: FeederModel,
    p_load_mw: np.ndarray,
    q_load_mvar: np.ndarray,
    p_set_mw: np.ndarray,
    q_set_mvar: np.ndarray,
    v_start: np.ndarray | None = None,
) -> PowerFlowResult:
    """Solve B power flows: loads (B, n_bus) and DG setpoints (B, n_dg) to a :class:`PowerFlowResult`.

    ``p_set_mw``/``q_set_mvar`` are the DGs' commanded injections (GFL setpoints already clipped to
    their limits); in islanded mode the GFMs add their droop share of the mismatch on top.
    """
    batch = p_load_mw.shape[0]
    base = model.sn_mva
    pq = model.pq_buses
    v = flat_start(model, batch) if v_start is None else v_start.copy()
    v[:, model.slack_bus] = model.v_slack
    s_set = p_set_mw + 1j * q_set_mvar
    s_fixed = -(p_load_mw + 1j * q_load_mvar) / base
    np.add.at(s_fixed, (slice(None), model.dg_bus), s_set / base)
    s_fixed_pq = s_fixed[:, pq]
    demand = (p_load_mw.sum(-1) + 1j * q_load_mvar.sum(-1)) - s_set.sum(-1)  # (B,)
    mismatch = np.zeros(batch, dtype=complex)
    v_pq = v[:, pq]
    tol = model.tol_pu
    converged = np.zeros(batch, dtype=bool)
    iterations = 0
    with np.errstate(all="ignore"):
        for iterations in range(1, model.max_iter + 1):
            s_pq = s_fixed_pq
            if model.islanded:
                s_pq = s_fixed_pq + _split(mismatch, model) @ model.share_incidence / base
            v_new = np.conj(s_pq / v_pq) @ model.zt_ll + model.v_nl
            step = np.abs(v_new - v_pq).max(-1)
            v_pq = v_new
            if model.islanded:
                v[:, pq] = v_pq
                losses = (v * np.conj(v @ model.ybus.T)).sum(-1) * base
                new_mismatch = demand + losses
                step = np.maximum(step, np.abs(new_mismatch - mismatch) / base)
                mismatch = new_mismatch
            converged = step < tol
            if converged.all():
                break
    v[:, pq] = v_pq
    return _result(model, v, p_load_mw, q_load_mvar, s_set, mismatch, converged, iterations)


def _pq_incidence(dg_bus: np.ndarray, pq_buses: np.ndarray) -> np.ndarray:
    """(n_dg, n_pq) 0/1 matrix placing each DG's injection on its PQ bus (none on the slack)."""
    inc = np.zeros((len(dg_bus), len(pq_buses)))
    for i, bus in enumerate(dg_bus):
        inc[i, pq_buses == bus] = 1.0
    return inc


def _split(mismatch: np.ndarray, model: FeederModel) -> np.ndarray:
    """(B, n_dg) complex droop shares of a complex mismatch m_P + j m_Q."""
    return mismatch.real[:, None] * model.share_p + 1j * mismatch.imag[:, None] * model.share_q


def _result(
    model: FeederModel,
    v: np.ndarray,
    p_load: np.ndarray,
    q_load: np.ndarray,
    s_set: np.ndarray,
    mismatch: np.ndarray,
    converged: np.ndarray,
    iterations: int,
) -> PowerFlowResult:
    base = model.sn_mva
    finite = np.isfinite(v).all(-1)
    converged = converged & finite
    with np.errstate(all="ignore"):
        s_inj = v * np.conj(v @ model.ybus.T) * base  # (B, n_bus) net injection, MW + j MVAr
    s_dg = s_set.copy()
    slack_load = p_load[:, model.slack_bus] + 1j * q_load[:, model.slack_bus]
    s_slack = s_inj[:, model.slack_bus] + slack_load  # what the slack element supplies
    losses = s_inj.sum(-1)
    if model.islanded:
        s_dg = s_dg + _split(mismatch, model)
        s_dg[:, model.reference] = s_slack  # the slack bus is the reference GFM's
        s_pcc = np.zeros(v.shape[0], dtype=complex)
        freq = -mismatch.real / model.inv_droop_sum_mw_per_hz
    else:
        s_pcc = s_slack
        mismatch = np.zeros_like(mismatch)
        freq = np.zeros(v.shape[0])
    return PowerFlowResult(
        vm_pu=np.abs(v), va_degree=np.degrees(np.angle(v)),
        p_dg_mw=s_dg.real, q_dg_mvar=s_dg.imag, p_pcc_mw=s_pcc.real, q_pcc_mvar=s_pcc.imag,
        p_load_mw=p_load, q_load_mvar=q_load, p_loss_mw=losses.real, q_loss_mvar=losses.imag,
        mismatch_p_mw=mismatch.real, mismatch_q_mvar=mismatch.imag, freq_dev_hz=freq,
        converged=converged, iterations=iterations, v_complex=v,
    )
