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
    pq_buses: np.ndarray  # (n_pq,) the non-slack buses, in order
    ybus: np.ndarray  # (n_bus, n_bus) complex, pu, pandapower's bus order = bus index
    z_ext: np.ndarray  # (n_pq, n_pq + 1): [Z_LL^T | Z_LL^T y_s V_s], last column: V_s (Y_s . V)
    v_nl_ext: np.ndarray  # (n_pq + 1,): no-load PQ voltages, and that column's constant
    v_slack: complex
    dg_bus: np.ndarray  # (n_dg,) int
    is_gfm: np.ndarray  # (n_dg,) bool
    reference: int  # index of the reference GFM (islanded slack), -1 when grid-connected
    share_p: np.ndarray  # (n_dg,) droop weight of each DG in the P mismatch (0 for GFL)
    share_q: np.ndarray  # (n_dg,) likewise for Q
    dg_to_pq: np.ndarray  # (n_dg, n_pq) 1/sn_mva where a DG injects at a PQ bus (none on slack)
    load_to_pq: np.ndarray  # (n_bus, n_pq) 1/sn_mva selecting the PQ buses' loads
    share_conj: np.ndarray  # (2, n_pq) conj-space injection (pu) per pu of (m_P, m_Q)
    share_pq_total: np.ndarray  # (2,) the droop shares' total injected at PQ buses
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
    base = float(net.sn_mva)
    slack = int(net.ext_grid.bus.iloc[0])
    pq = np.array([b for b in range(n_bus) if b != slack])
    zt = np.linalg.inv(ybus[np.ix_(pq, pq)]).T
    v_slack = complex(cfg.network.slack_vm_pu)
    y_s = ybus[slack, pq]
    v_nl = -(ybus[pq, slack] * v_slack) @ zt
    is_gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])
    inv_mp = np.where(is_gfm, [1.0 / dg.droop_p_hz_per_mw for dg in cfg.dgs], 0.0)
    inv_nq = np.where(is_gfm, [1.0 / dg.droop_q_pu_per_mvar for dg in cfg.dgs], 0.0)
    base_p = np.zeros(n_bus)
    base_q = np.zeros(n_bus)
    np.add.at(base_p, net.load.bus.values, net.load.p_mw.values)
    np.add.at(base_q, net.load.bus.values, net.load.q_mvar.values)
    islanded = cfg.islanded
    share_p = inv_mp / inv_mp.sum() if islanded else np.zeros(len(cfg.dgs))
    share_q = inv_nq / inv_nq.sum() if islanded else np.zeros(len(cfg.dgs))
    dg_bus = np.array([dg.bus for dg in cfg.dgs])
    on_pq = (dg_bus[:, None] == pq[None, :]).astype(float)  # (n_dg, n_pq)
    return FeederModel(
        islanded=islanded, sn_mva=base, n_bus=n_bus, slack_bus=slack, pq_buses=pq, ybus=ybus,
        z_ext=np.ascontiguousarray(np.column_stack([zt, zt @ y_s * v_slack])),
        v_nl_ext=np.append(v_nl, (v_nl @ y_s + ybus[slack, slack] * v_slack) * v_slack),
        v_slack=v_slack, dg_bus=dg_bus, is_gfm=is_gfm,
        reference=cfg.reference_index if islanded else -1, share_p=share_p, share_q=share_q,
        dg_to_pq=on_pq / base,
        load_to_pq=(np.arange(n_bus)[:, None] == pq[None, :]).astype(float) / base,
        share_conj=np.stack([share_p @ on_pq, -1j * (share_q @ on_pq)]),
        share_pq_total=np.array([(share_p @ on_pq).sum(), (share_q @ on_pq).sum()]),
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
    """Solve B power flows from loads (B, n_bus) and DG setpoints (B, n_dg).

    ``p_set_mw``/``q_set_mvar`` are the DGs' commanded injections (GFL setpoints already clipped to
    their limits); in islanded mode the GFMs add their droop share of the mismatch on top.
    ``v_start`` (B, n_bus) complex warm-starts the iteration (default: flat start).
    """
    batch = p_load_mw.shape[0]
    s_set = p_set_mw + 1j * q_set_mvar
    s_load = p_load_mw + 1j * q_load_mvar
    # Conjugate PQ injections in pu: the iteration reads conj(S / V) = conj(S) / conj(V).
    cs_fixed = np.conj(s_set @ model.dg_to_pq - s_load @ model.load_to_pq)
    cs = cs_fixed
    n_pq = len(model.pq_buses)
    out = np.empty((batch, n_pq + 1), dtype=complex)  # PQ voltages, then V_s times slack current
    if v_start is None:
        out[:, :n_pq] = model.v_slack
    else:
        out[:, :n_pq] = v_start[:, model.pq_buses]
        out[:, n_pq] = v_start @ model.ybus[model.slack_bus] * model.v_slack
    mismatch = np.zeros((batch, 2))  # (m_P, m_Q) in pu
    if model.islanded:
        # load + losses - setpoints = slack injection + (its bus's load - reference setpoint)
        #                             + the droop shares injected at the PQ buses.
        offset = (s_load[:, model.slack_bus] - s_set[:, model.reference]) / model.sn_mva
        if v_start is not None:  # start from the mismatch at the warm-start voltages
            mismatch = _islanded_mismatch(model, out, mismatch, offset) / (
                1.0 - model.share_pq_total)
            cs = cs_fixed + mismatch @ model.share_conj
    tol = model.tol_pu
    iterations = 0
    prev = out
    with np.errstate(all="ignore"):
        for iterations in range(1, model.max_iter + 1):  # noqa: B007 (the count is reported)
            prev = out
            out = (cs / np.conj(out[:, :n_pq])) @ model.z_ext
            out += model.v_nl_ext
            if model.islanded:
                mismatch = _islanded_mismatch(model, out, mismatch, offset)
                cs = cs_fixed + mismatch @ model.share_conj
            if np.abs(out - prev).max() < tol:
                break
        converged = np.abs(out - prev).max(-1) < tol  # NaN rows compare False
    return _result(model, out, s_load, s_set, mismatch * model.sn_mva, converged, iterations)


def _islanded_mismatch(
    model: FeederModel, out: np.ndarray, mismatch: np.ndarray, offset: np.ndarray
) -> np.ndarray:
    """(B, 2) next mismatch estimate (pu) at the voltages of ``out`` (last column: V_s Y_s . V).

    Its gain is only the losses' sensitivity: the shares injected at the PQ buses are counted
    with the current estimate and cancel what the slack no longer supplies.
    """
    s_slack = np.conj(out[:, -1]) + offset
    return s_slack.view(np.float64).reshape(-1, 2) + mismatch * model.share_pq_total


def _result(
    model: FeederModel,
    out: np.ndarray,
    s_load: np.ndarray,
    s_set: np.ndarray,
    mismatch: np.ndarray,
    converged: np.ndarray,
    iterations: int,
) -> PowerFlowResult:
    batch = out.shape[0]
    v = np.empty((batch, model.n_bus), dtype=complex)
    v[:, model.pq_buses] = out[:, :-1]
    v[:, model.slack_bus] = model.v_slack
    # What the slack element supplies: its bus injection plus the load on its bus.
    s_slack = np.conj(out[:, -1]) * model.sn_mva + s_load[:, model.slack_bus]
    if model.islanded:
        s_dg = s_set + mismatch[:, :1] * model.share_p + 1j * mismatch[:, 1:] * model.share_q
        s_dg[:, model.reference] = s_slack  # the slack bus is the reference GFM's
        s_pcc = np.zeros(batch, dtype=complex)
        freq = -mismatch[:, 0] / model.inv_droop_sum_mw_per_hz
    else:
        s_dg = s_set
        s_pcc = s_slack
        freq = np.zeros(batch)
    losses = s_dg.sum(-1) + s_pcc - s_load.sum(-1)
    return PowerFlowResult(
        vm_pu=np.abs(v), va_degree=np.angle(v, deg=True),
        p_dg_mw=s_dg.real, q_dg_mvar=s_dg.imag, p_pcc_mw=s_pcc.real, q_pcc_mvar=s_pcc.imag,
        p_load_mw=s_load.real, q_load_mvar=s_load.imag,
        p_loss_mw=losses.real, q_loss_mvar=losses.imag,
        mismatch_p_mw=mismatch[:, 0], mismatch_q_mvar=mismatch[:, 1], freq_dev_hz=freq,
        converged=converged, iterations=iterations, v_complex=v,
    )
