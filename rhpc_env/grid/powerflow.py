"""Batched AC power flow of the microgrid: a Z-bus fixed point in numpy, checked against pandapower.

The network model (admittance matrix, bus order, per-unit base) is taken from pandapower itself
(``pp.runpp`` once, its internal Ybus), so both solve the same equations. Per step we solve, for a
batch of B microgrids at once,

    V_L = Z_LL conj(S_L / V_L) + V_nl,      Z_LL = Y_LL^-1,  V_nl = -Z_LL Y_Ls V_s,

the implicit Z-bus (Gauss) iteration with one slack bus s, warm-started from the previous step's
voltages. It converges linearly (about 7 to 9 iterations to 1e-9 pu on this feeder from a flat
start, fewer warm). One compiled loop (numba) solves the batch row by row, each row to its own
convergence; ``rhpc_env.lab.bench powerflow`` measures it against pandapower. Nothing on this path
calls BLAS or numpy's SIMD complex arithmetic, and the compiled code is not ``fastmath``: Z_LL
itself is built by :func:`_z_bus` (Gauss-Jordan with partial pivoting), so a solution is the
same bits alone or in any batch, under every BLAS kernel and CPU (numpy's complex multiply and
OpenBLAS's zgetri/zgemm round differently on AVX2, AVX-512 and older CPUs).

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

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
import pandapower as pp

from rhpc_env.config import ConfigError, ScenarioConfig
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

    @cached_property
    def packed(self) -> tuple:
        """The constants as the compiled solve reads them, built once (numba's dispatch costs
        per argument): (network, sharing, iteration), with network = (pq_buses, slack_bus,
        ybus, sn_mva, v_slack, z_ext, v_nl_ext, dg_to_pq), sharing = (islanded, reference,
        share_p, share_q, share_conj, share_pq_total, inv_droop_sum_mw_per_hz) and iteration =
        (tol_pu, max_iter)."""
        network = (self.pq_buses, self.slack_bus, self.ybus, self.sn_mva, self.v_slack,
                   self.z_ext, self.v_nl_ext, self.dg_to_pq)
        sharing = (self.islanded, self.reference, self.share_p, self.share_q, self.share_conj,
                   self.share_pq_total, self.inv_droop_sum_mw_per_hz)
        return network, sharing, (self.tol_pu, self.max_iter)


@dataclass
class GridResult:
    """The network of B microgrids after a step, from either physics model (every array has a
    leading batch axis B): the one result type of :mod:`rhpc_env.grid.physics`.

    Attributes:
        vm_pu, va_degree: (B, n_bus) bus voltage magnitude and angle (dynamic, islanded: in the
            reference GFM's E frame).
        p_dg_mw, q_dg_mvar: (B, n_dg) actual output of every DG at its bus (GFM droop share
            included; dynamic: GFM P_e, Q_e).
        p_pcc_mw, q_pcc_mvar: (B,) import at the PCC (0 when islanded).
        p_load_mw, q_load_mvar: (B, n_bus) load per bus.
        p_loss_mw, q_loss_mvar: (B,) network losses (supplied minus load).
        mismatch_p_mw, mismatch_q_mvar: (B,) what the DGs supply beyond their setpoints,
            sum_i (P_i - P_set,i): islanded the GFMs' droop share (load + losses - setpoints),
            grid-connected 0 (the PCC covers it; dynamic: once settled).
        freq_dev_hz: (B,) islanded frequency deviation (quasi-static -m_P / sum(1/m_p); dynamic
            the GFMs' centre of inertia); 0 grid-connected.
        converged: (B,) bool; False rows hold the last iterate (dynamic: are frozen at the
            failing stage) and must not be trusted.
        iterations: the most fixed-point iterations of one solve.
        v_complex: (B, n_bus) complex voltages, the warm start of the next solve.
        freq_gfm_hz, e, current_limited: (B, n_gfm) the dynamic model's GFMs: each one's
            frequency deviation m_p (P_set - P_m), internal voltage E (complex pu) and whether
            its current cap acted during the step; None under the quasi-static model.
    """

    vm_pu: np.ndarray
    va_degree: np.ndarray
    p_dg_mw: np.ndarray
    q_dg_mvar: np.ndarray
    p_pcc_mw: np.ndarray
    q_pcc_mvar: np.ndarray
    p_loss_mw: np.ndarray
    q_loss_mvar: np.ndarray
    mismatch_p_mw: np.ndarray
    mismatch_q_mvar: np.ndarray
    freq_dev_hz: np.ndarray
    v_complex: np.ndarray
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    converged: np.ndarray
    iterations: int
    freq_gfm_hz: np.ndarray | None = None
    e: np.ndarray | None = None
    current_limited: np.ndarray | None = None


PowerFlowResult = GridResult
"""The old name of :class:`GridResult` (kept as an import path)."""


def build_feeder(cfg: ScenarioConfig) -> FeederModel:
    """The power-flow parameters of a scenario, with pandapower's own admittance matrix."""
    net = make_net(cfg)
    try:
        pp.runpp(net, numba=False)
    except pp.LoadflowNotConverged as err:
        raise ConfigError(
            f"network: pandapower's power flow of the feeder at the forecast load does not "
            f"converge (network.load_scale = {cfg.network.load_scale}, total load "
            f"{net.load.p_mw.sum():.3g} MW / {net.load.q_mvar.sum():.3g} MVAr); lower "
            "network.load_scale") from err
    ppc = net._ppc["internal"]
    lookup = net._pd2ppc_lookups["bus"]
    n_bus = len(net.bus)
    order = lookup[net.bus.index.values]
    ybus = np.asarray(ppc["Ybus"].toarray())[np.ix_(order, order)]
    base = float(net.sn_mva)
    slack = int(net.ext_grid.bus.iloc[0])
    pq = np.array([b for b in range(n_bus) if b != slack])
    v_slack = complex(cfg.network.slack_vm_pu)
    z_ext, v_nl_ext = _z_bus(ybus, pq, slack, v_slack)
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
        z_ext=z_ext, v_nl_ext=v_nl_ext,
        v_slack=v_slack, dg_bus=dg_bus, is_gfm=is_gfm,
        reference=cfg.reference_index if islanded else -1, share_p=share_p, share_q=share_q,
        dg_to_pq=on_pq / base,
        share_conj=np.stack([share_p @ on_pq, -1j * (share_q @ on_pq)]),
        share_pq_total=np.array([(share_p @ on_pq).sum(), (share_q @ on_pq).sum()]),
        inv_droop_sum_mw_per_hz=float(inv_mp.sum()),
        base_p_load_mw=base_p, base_q_load_mvar=base_q,
        tol_pu=cfg.powerflow.tol_pu, max_iter=cfg.powerflow.max_iter,
    )


@numba.njit(cache=True)
def _inverse(a):  # pragma: no cover (compiled)
    """The inverse of a complex square matrix by Gauss-Jordan elimination with partial pivoting,
    in a fixed order of operations (LAPACK's result depends on the BLAS kernel)."""
    n = a.shape[0]
    work = a.copy()
    inv = np.eye(n, dtype=np.complex128)
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(work[r, col]) > abs(work[pivot, col]):
                pivot = r
        if pivot != col:
            for j in range(n):
                work[col, j], work[pivot, j] = work[pivot, j], work[col, j]
                inv[col, j], inv[pivot, j] = inv[pivot, j], inv[col, j]
        scale = 1.0 / work[col, col]
        for j in range(n):
            work[col, j] *= scale
            inv[col, j] *= scale
        for r in range(n):
            f = work[r, col]
            if r == col or f == 0:
                continue
            for j in range(n):
                work[r, j] -= f * work[col, j]
                inv[r, j] -= f * inv[col, j]
    return inv


@numba.njit(cache=True)
def _z_bus(ybus, pq, slack, v_slack):  # pragma: no cover (compiled)
    """z_ext = [Z_LL^T | Z_LL^T y_s V_s] and v_nl_ext = [V_nl, (V_nl . y_s + Y_ss V_s) V_s] of
    :class:`FeederModel`, with Z_LL = Y_LL^-1 (:func:`_inverse`), y_s = Y[s, L] and
    V_nl = -Z_LL Y[L, s] V_s; every sum in index order."""
    n = pq.shape[0]
    y_ll = np.empty((n, n), dtype=np.complex128)
    for i in range(n):
        for j in range(n):
            y_ll[i, j] = ybus[pq[i], pq[j]]
    z = _inverse(y_ll)
    z_ext = np.empty((n, n + 1), dtype=np.complex128)
    v_nl_ext = np.empty(n + 1, dtype=np.complex128)
    for k in range(n):  # z_ext[k, j] = Z[j, k]: row k of Z^T
        col = 0j
        for j in range(n):
            z_ext[k, j] = z[j, k]
            col += z[j, k] * ybus[slack, pq[j]]
        z_ext[k, n] = col * v_slack
    last = 0j
    for j in range(n):
        v = 0j
        for k in range(n):
            v += -(ybus[pq[k], slack] * v_slack) * z[j, k]
        v_nl_ext[j] = v
        last += v * ybus[slack, pq[j]]
    v_nl_ext[n] = (last + ybus[slack, slack] * v_slack) * v_slack
    return z_ext, v_nl_ext


def solve(
    model: FeederModel,
    p_load_mw: np.ndarray,
    q_load_mvar: np.ndarray,
    p_set_mw: np.ndarray,
    q_set_mvar: np.ndarray,
    v_start: np.ndarray | None = None,
) -> GridResult:
    """Solve B power flows from loads (B, n_bus) and DG setpoints (B, n_dg).

    ``p_set_mw``/``q_set_mvar`` are the DGs' commanded injections (GFL setpoints already clipped to
    their limits); in islanded mode the GFMs add their droop share of the mismatch on top.
    ``v_start`` (B, n_bus) complex warm-starts the iteration (default: flat start).

    Each row iterates to its own convergence in one compiled loop, so that a row's result does
    not depend on the batch it is solved in (bit for bit), nor on the machine's BLAS (none is
    called).
    """
    warm = v_start is not None
    v0 = v_start if warm else np.empty((0, model.n_bus), dtype=complex)
    *arrays, converged, iterations = _solve_loop(
        (p_load_mw, q_load_mvar, p_set_mw, q_set_mvar), v0, warm, model.packed)
    return GridResult(*arrays, p_load_mw=p_load_mw, q_load_mvar=q_load_mvar,
                           converged=converged, iterations=iterations)


@numba.njit(cache=True)
def _step_below(d_re, d_im, d_p, d_q, islanded, tol) -> bool:  # pragma: no cover (compiled)
    """Whether a row has converged: max(max_j |d_j|, |d_p|, |d_q|) < tol for the voltage
    updates d_j = d_re + i d_im and (islanded) the mismatch updates, NaN as the running maximum
    below treats it. Where every update is finite, |d_j| is compared through |d_j|^2 when that
    is far (relative 1e-9) from tol^2, so that hypot runs only on the ambiguous ones."""
    n = d_re.shape[0]
    finite = abs(d_p) < np.inf and abs(d_q) < np.inf
    for j in range(n):
        finite = finite and abs(d_re[j]) < np.inf and abs(d_im[j]) < np.inf
    if finite and 1e-150 < tol < 1e150:  # tol^2 neither under- nor overflows
        lo, hi = tol * tol * (1.0 - 1e-9), tol * tol * (1.0 + 1e-9)
        for j in range(n):
            sq = d_re[j] * d_re[j] + d_im[j] * d_im[j]
            if sq > hi or (sq >= lo and not math.hypot(d_re[j], d_im[j]) < tol):
                return False
        return not islanded or (d_p < tol and d_q < tol)
    step = 0.0  # the running maximum, as written (a NaN is kept only if nothing follows it)
    for j in range(n):
        d = math.hypot(d_re[j], d_im[j])
        if not d <= step:
            step = d
    if islanded:
        step = max(step, d_p, d_q)
    return step < tol


@numba.njit(cache=True)
def _zbus_loop(inputs, v_start, warm, packed):  # pragma: no cover (compiled)
    """The same fixed point, row by row, compiled: each row iterates to its own convergence.
    ``inputs``: (p_load, q_load, p_set, q_set); ``packed``: :attr:`FeederModel.packed`."""
    p_load, q_load, p_set, q_set = inputs
    (pq, slack, ybus, base, v_slack, z_ext, v_nl_ext, dg_to_pq), sharing, (tol, max_iter) = packed
    islanded, ref, _, _, share_conj, share_total, _ = sharing
    ref = max(ref, 0)  # grid-connected (-1): unused
    batch, n_dg = p_set.shape
    n_pq = len(pq)
    out = np.empty((batch, n_pq + 1), dtype=np.complex128)
    mismatch = np.zeros((batch, 2))
    converged = np.zeros(batch, dtype=np.bool_)
    iterations = np.zeros(batch, dtype=np.int64)
    cs_fixed = np.empty(n_pq, dtype=np.complex128)
    cs = np.empty(n_pq, dtype=np.complex128)
    cur = np.empty(n_pq, dtype=np.complex128)
    z_re, z_im = np.ascontiguousarray(z_ext.real), np.ascontiguousarray(z_ext.imag)
    new_re, new_im = np.empty(n_pq + 1), np.empty(n_pq + 1)
    d_re, d_im = np.empty(n_pq + 1), np.empty(n_pq + 1)
    for b in range(batch):
        for k in range(n_pq):
            s = -(p_load[b, pq[k]] + 1j * q_load[b, pq[k]]) / base
            for g in range(n_dg):
                s += (p_set[b, g] + 1j * q_set[b, g]) * dg_to_pq[g, k]
            cs_fixed[k] = np.conj(s)
        offset = (p_load[b, slack] + 1j * q_load[b, slack]
                  - (p_set[b, ref] + 1j * q_set[b, ref])) / base
        m_p = 0.0
        m_q = 0.0
        if warm:
            i_slack = 0j
            for j in range(ybus.shape[0]):
                i_slack += ybus[slack, j] * v_start[b, j]
            for k in range(n_pq):
                out[b, k] = v_start[b, pq[k]]
            out[b, n_pq] = i_slack * v_slack
            if islanded:
                s = np.conj(out[b, n_pq]) + offset
                m_p = s.real / (1.0 - share_total[0])
                m_q = s.imag / (1.0 - share_total[1])
        else:
            for k in range(n_pq):
                out[b, k] = v_slack
            out[b, n_pq] = 0.0
        for k in range(n_pq):
            cs[k] = cs_fixed[k] + m_p * share_conj[0, k] + m_q * share_conj[1, k]
        for it in range(max_iter):
            for k in range(n_pq):
                cur[k] = cs[k] / np.conj(out[b, k])
            # new = v_nl_ext + sum_k cur_k z_ext[k] in real arithmetic (the same products and
            # sums as the complex ones, in the same order; the compiler vectorises them)
            for j in range(n_pq + 1):
                new_re[j] = v_nl_ext[j].real
                new_im[j] = v_nl_ext[j].imag
            for k in range(n_pq):
                cr, ci = cur[k].real, cur[k].imag
                for j in range(n_pq + 1):
                    new_re[j] += cr * z_re[k, j] - ci * z_im[k, j]
                    new_im[j] += cr * z_im[k, j] + ci * z_re[k, j]
            for j in range(n_pq + 1):
                d_re[j] = new_re[j] - out[b, j].real
                d_im[j] = new_im[j] - out[b, j].imag
                out[b, j] = complex(new_re[j], new_im[j])
            d_p = d_q = 0.0
            if islanded:
                s = np.conj(out[b, n_pq]) + offset
                new_p = s.real + m_p * share_total[0]
                new_q = s.imag + m_q * share_total[1]
                d_p, d_q = abs(new_p - m_p), abs(new_q - m_q)
                m_p, m_q = new_p, new_q
                for k in range(n_pq):
                    cs[k] = cs_fixed[k] + m_p * share_conj[0, k] + m_q * share_conj[1, k]
            done = _step_below(d_re, d_im, d_p, d_q, islanded, tol)
            iterations[b] = it + 1
            if done:
                converged[b] = True
                break
        mismatch[b, 0] = m_p
        mismatch[b, 1] = m_q
    return out, mismatch, converged, iterations


@numba.njit(cache=True)
def _solve_loop(inputs, v_start, warm, packed):  # pragma: no cover (compiled)
    """:func:`_zbus_loop` and :func:`_result_arrays` in one call: the result arrays, converged
    and the most iterations of a row."""
    out, mismatch, converged, iterations = _zbus_loop(inputs, v_start, warm, packed)
    arrays = _result_arrays(out, mismatch, inputs, packed)
    return arrays + (converged, iterations.max())


@numba.njit(cache=True)
def _result_arrays(out, mismatch, inputs, packed):  # pragma: no cover (compiled)
    """The fields of a :class:`GridResult` from the solved ``out`` and mismatch (pu)."""
    p_load, q_load, p_set, q_set = inputs
    (pq, slack, _, base, v_slack, _, _, _), sharing, _ = packed
    islanded, ref, share_p, share_q, _, _, inv_droop_sum = sharing
    batch, n_bus = p_load.shape
    n_dg = p_set.shape[1]
    v = np.empty((batch, n_bus), dtype=np.complex128)
    vm = np.empty((batch, n_bus))
    va = np.empty((batch, n_bus))
    p_dg = np.empty((batch, n_dg))
    q_dg = np.empty((batch, n_dg))
    p_pcc = np.zeros(batch)
    q_pcc = np.zeros(batch)
    p_loss = np.empty(batch)
    q_loss = np.empty(batch)
    m_p = mismatch[:, 0] * base
    m_q = mismatch[:, 1] * base
    freq = np.zeros(batch)
    to_deg = 180.0 / np.pi
    for b in range(batch):
        for k in range(len(pq)):
            v[b, pq[k]] = out[b, k]
        v[b, slack] = v_slack
        for j in range(n_bus):
            vm[b, j] = abs(v[b, j])
            va[b, j] = np.arctan2(v[b, j].imag, v[b, j].real) * to_deg
        # What the slack element supplies: its bus injection plus the load on its bus.
        s_slack = np.conj(out[b, len(pq)]) * base + (p_load[b, slack] + 1j * q_load[b, slack])
        supplied_p = 0.0
        supplied_q = 0.0
        for g in range(n_dg):
            p_dg[b, g] = p_set[b, g] + (m_p[b] * share_p[g] if islanded else 0.0)
            q_dg[b, g] = q_set[b, g] + (m_q[b] * share_q[g] if islanded else 0.0)
        if islanded:
            p_dg[b, ref] = s_slack.real  # the slack bus is the reference GFM's
            q_dg[b, ref] = s_slack.imag
            freq[b] = -m_p[b] / inv_droop_sum
        else:
            p_pcc[b] = s_slack.real
            q_pcc[b] = s_slack.imag
            m_p[b] = 0.0
            m_q[b] = 0.0
        for g in range(n_dg):
            supplied_p += p_dg[b, g]
            supplied_q += q_dg[b, g]
        load_p = 0.0
        load_q = 0.0
        for j in range(n_bus):
            load_p += p_load[b, j]
            load_q += q_load[b, j]
        p_loss[b] = supplied_p + p_pcc[b] - load_p
        q_loss[b] = supplied_q + q_pcc[b] - load_q
    return vm, va, p_dg, q_dg, p_pcc, q_pcc, p_loss, q_loss, m_p, m_q, freq, v
