"""Primary dynamics: an RMS (phasor) model of droop/VSM grid-forming and lagged grid-following DGs.

``../shared/DESIGN.md`` section 2b. B microgrids are integrated at once, ``substeps`` sub-steps of
h = dt / substeps per secondary step (default 1: h = dt = 10 ms), with the network algebraic at
every stage of every sub-step. The simulator calls it under ``physics: dynamic`` through
:class:`rhpc_env.grid.physics.Dynamic`; its parameters are the config's ``dynamics`` section
(:class:`rhpc_env.config.DynamicsParams`, re-exported here). :func:`initialise`, :func:`step`
and :func:`solve_network` return the one :class:`~rhpc_env.grid.powerflow.GridResult` (its GFM
fields set); :func:`gfm_source_net` is the model's network for pandapower (cross-checks).

Units: powers in MW / MVAr (network solve in pu on the feeder's ``sn_mva`` = 10 MVA), voltages in
pu of 12.66 kV, angles in rad, frequency deviations in Hz (nominal f_0 = 60 Hz for case33bw; only
deviations enter the equations), times in s. ``m_p`` is ``DGConfig.droop_p_hz_per_mw`` (Hz of
frequency per MW of power; 0.5 Hz/MW is 0.83 % droop on a 1 MVA unit at 60 Hz) and ``n_q`` is
``DGConfig.droop_q_pu_per_mvar`` (pu of voltage per MVAr; 0.05 pu/MVAr is 5 % on 1 MVA).

Grid-forming DG i (droop with a low-pass power filter, i.e. a virtual synchronous machine with
inertia M = tau_f / m_p and damping D = 1 / m_p; D'Arco and Suul 2014, Schiffer et al. 2014)::

    tau_f dP_m/dt = P_e - P_m,            tau_f dQ_m/dt = Q_e - Q_m,
    Delta f_i = m_p (P_set - P_m),        omega_i = omega_0 + 2 pi Delta f_i,
    d delta/dt = omega_i - omega_frame,   |E| = V_0 + n_q (Q_set - Q_m),  E = |E| exp(j delta),

E behind the coupling reactance X_c (``x_c_pu`` on the DG's rating, |P_DG + j Q_DG| of its table
setpoints): I = (E - V) / (j X_c), S_e = P_e + j Q_e = V conj(I) measured at the DG's bus. With
``current_limit_pu`` set, |I| is capped at that multiple of rated current (rating / 1 pu): the
source keeps its current's angle and the cap is reported per GFM (``current_limited``). V_0 is the
Q-V droop's no-load voltage, held per row and set by :func:`initialise` so that the start is an
equilibrium.

Grid-following DG i: a current source behind a first-order inner loop, tau_gfl dP/dt =
clip(P_cmd) - P (same for Q) into its P and Q limits; a PQ injection at its bus. PLL not modelled.

Network (algebraic, every stage): loads and GFLs are constant-power injections, each GFM a Norton
equivalent (current E / (j X_c) into its bus, 1 / (j X_c) added to its Ybus diagonal, pandapower's
Ybus otherwise). Grid-connected, bus 0 (PCC) is an infinite bus (|V| = ``network.slack_vm_pu``,
angle 0, omega_frame = omega_0); islanded there is no slack: every bus voltage is unknown, the
frame rotates with the reference GFM (omega_frame = omega_ref, so delta_ref = 0; bus angles are
reported in that frame). The voltages of the unknown buses solve the Z-bus fixed point

    V = Z (I_E + I_PCC + conj(S / V)),   Z = Y_aug^-1,   I_E = E / (j X_c) at the GFM buses,

with I_PCC = -Y_aug[:, PCC] V_PCC (0 islanded) and S the constant-power injections, to
``powerflow.tol_pu`` on the voltage update at the end of each step (the solves that only
feed a derivative, the intermediate Runge-Kutta stages and the step's first solve at the new
loads, to ``STAGE_TOL_FACTOR`` = 100 times it: their error enters the state through h b_i f;
the floor this puts on the trajectory, 8e-9 islanded / 9.5e-9 grid-connected on the 2 s load
step and 1.4e-8 over 30 vector-env steps of changing loads, each against every solve to
1e-13, is 100x-270x below the integration error at the default h), warm-started from the
stages before it, extrapolated linearly in time (``_rk_table``). Z is
applied through the LDL^T factors of Y_aug in a minimum-degree order, which on the radial
feeder eliminates leaves first and has no fill-in: O(n) per iteration instead of a dense O(n^2)
product (on a tree one entry per column, its parent's: the loops skip the column pointers).
A capped GFM adds the correction current I (cap / |I| - 1) inside the same iteration, which
then converges more slowly (about 20 iterations instead of 1-4). A row whose fixed point fails
(iteration cap, NaN) stops there and is flagged (``converged``); nothing raises. On the
vector env's rows (bench, 512 rows) a step takes 8.0 iterations per row: 2.05 at the first
solve (3.8 with it to the full tolerance), 2.0, 1, 1 at the stages, 1.95 at the end, about
0.25 us each; two rows are solved in lockstep (:func:`_advance`), each row's arithmetic its
own (a row's trajectory does not depend on its batch or its position in it).
Frequency reported: islanded the GFMs' centre of inertia, sum_i M_i Delta f_i / sum_i M_i =
sum_i (P_set - P_m) / sum_i (1 / m_p); grid-connected 0 (the PCC's).

Scheme (``dynamics.scheme``): the classical fourth-order Runge-Kutta method (``rk4``, default)
or Heun's (``heun``, explicit trapezoid, order 2) on the differential states, the network
re-solved at every stage; inputs (loads, setpoints, GFL commands) are held over the secondary
step. The end of one sub-step is the first stage of the next, so a secondary step costs
4 substeps + 1 network solves with rk4 (2 substeps + 1 with Heun). The Jacobian's eigenvalues
on the default feeder: the Q-V loop -37 /s, the GFM swing -9.7 +- 31 j /s (4.9 Hz), the filters
-1 / tau_f = -20 /s, the GFL lags -10 /s; at the default h = dt = 10 ms (``substeps`` 1),
|lambda h| <= 0.37, 7.5x inside RK4's stability region. On a first-order lag each stage and
the update are convex combinations of output and command for h <= tau, so a GFL output stays
within its limits. Error of the 2 s load-step trajectory (``tests/test_dynamics.py``: GFM P,
Q, |V|, delta, frequency; max abs over MW, MVAr, pu, rad, Hz, and the worst quantity's share
of its peak deviation) against RK4 at h = 0.1 ms, islanded / grid-connected:

    ======  ========  =====  ===================  ===================  ======
    scheme  substeps  h ms   islanded             grid-connected       solves
    ======  ========  =====  ===================  ===================  ======
    heun    10        1      1.6e-6 (1.7e-4)      4.6e-6 (2.1e-4)      21
    heun    5         2      6.5e-6 (6.7e-4)      1.9e-5 (8.6e-4)      11
    heun    2         5      4.1e-5 (4.2e-3)      1.2e-4 (5.4e-3)      5
    heun    1         10     1.6e-4 (1.7e-2)      4.7e-4 (2.2e-2)      3
    rk4     1         10     9.2e-7 (9.7e-5)      2.6e-6 (1.2e-4)      5
    rk4     2         5      5.4e-8 (5.7e-6)      1.6e-7 (7.3e-6)      9
    ======  ========  =====  ===================  ===================  ======

(a 3-stage RK3 at 10 ms, 4 solves, gave 1.4e-5 / 3.9e-5, 1.5e-3 / 1.8e-3 of the peak: out).
The tolerance chosen is 1e-3 of the peak deviation (and 1e-5 absolute): the default rk4 at
10 ms meets it 8x over at a quarter of the solves of Heun at 1 ms, the former default.
Halving h changes that trajectory by 8.7e-7 / 2.4e-6 (rk4 at 10 ms; Heun at 1 ms 1.2e-6 /
3.5e-6), each further halving 16x less (4x for Heun): the orders; scipy's DOP853 on the same
equations agrees to 1.5e-8 (1 s, states); the islanded relative swing of the two GFMs is
4.9 Hz with damping ratio 0.30.

Omitted: electromagnetic transients (inner voltage/current loops, LCL filter, PWM), line and load
dynamics (loads are constant power), the GFL's PLL and any frequency/voltage dependence of
loads, and a frequency-dependent network (the phasors use f_0 reactances).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
import pandapower as pp

from rhpc_env.config import DynamicsParams, ScenarioConfig
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import FeederModel, GridResult, build_feeder, solve

TWO_PI = 2.0 * math.pi
STAGE_TOL_FACTOR = 100.0
"""The network tolerance of the solves that only feed a derivative (a step's first solve,
the intermediate stages) is this multiple of ``powerflow.tol_pu``."""

SCHEMES = {  # explicit Runge-Kutta tableaux (a, b, c)
    "heun": ([[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5], [0.0, 1.0]),
    "rk4": ([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0],
             [0.0, 0.0, 1.0, 0.0]], [1 / 6, 1 / 3, 1 / 3, 1 / 6], [0.0, 0.5, 0.5, 1.0]),
}


def _rk_table(scheme: str) -> np.ndarray:
    """(S + 1, S + 3): row i (1 .. S - 1) the stage's a_ij, row S the weights b_j, each followed
    by its warm start (j1, j2, w): V of stage j1 + w (V_j1 - V_j2), extrapolated in time from
    two earlier solves (j2 = -1: the previous sub-step's start, at c = -1; -2: none)."""
    a, b, c = SCHEMES[scheme]
    n = len(b)
    table = np.zeros((n + 1, n + 3))
    table[:n, :n] = a
    table[n, :n] = b
    times = [*c, 1.0]
    for i in range(1, n + 1):
        j1 = i - 1
        j2, w = -2, 0.0
        if times[i] != times[j1]:
            j2 = next((j for j in range(j1 - 1, -1, -1) if times[j] != times[j1]), -1)
            w = (times[i] - times[j1]) / (times[j1] - (times[j2] if j2 >= 0 else -1.0))
        table[i, n:] = j1, j2, w
    return table


@dataclass(frozen=True)
class DynamicModel:
    """Constants of the dynamic model for one scenario (shared by every batch member).

    The unknown buses are ``solve_bus`` (all but the PCC grid-connected, all islanded), in the
    elimination order of ``Y_aug`` = Ybus + diag(1 / (j X_c) at the GFM buses) restricted to
    them, whose unit lower-triangular factor L is stored by columns (``col_ptr``, ``row_idx``,
    ``l_val``) beside 1 / D (``d_inv``): Y_aug = L D L^T. ``i_slack`` is the infinite bus's
    current into the unknown buses, -Y_aug[:, PCC] V_PCC (0 islanded). GFM and GFL arrays are
    in DG order; positions (``gfm_pos``, ``gfl_pos``) index ``solve_bus``.
    """

    feeder: FeederModel
    params: DynamicsParams
    dt_s: float
    h_s: float
    islanded: bool
    sn_mva: float
    solve_bus: np.ndarray  # (n_s,) int
    col_ptr: np.ndarray  # (n_s + 1,) int
    row_idx: np.ndarray  # (nnz,) int
    l_val: np.ndarray  # (nnz,) complex
    d_inv: np.ndarray  # (n_s,) complex
    i_slack: np.ndarray  # (n_s,) complex
    slack: int  # the PCC bus grid-connected, -1 islanded
    y_slack: np.ndarray  # (n_bus,) complex: the PCC's Ybus row (PCC power), zeros islanded
    gfm_dg: np.ndarray  # (n_gfm,) DG index of each GFM
    gfm_pos: np.ndarray  # (n_gfm,)
    gfl_dg: np.ndarray  # (n_gfl,)
    gfl_pos: np.ndarray  # (n_gfl,)
    x_c: np.ndarray  # (n_gfm,) X_c in pu on sn_mva
    i_max: np.ndarray  # (n_gfm,) current cap in pu on sn_mva (inf: none)
    m_p: np.ndarray  # (n_gfm,) Hz / MW
    n_q: np.ndarray  # (n_gfm,) pu / MVAr
    p_lim: np.ndarray  # (n_gfl, 2) MW
    q_lim: np.ndarray  # (n_gfl, 2) MVAr
    reference: int  # position of the frame's GFM among the GFMs (islanded), -1 grid-connected

    @property
    def n_gfm(self) -> int:
        return len(self.gfm_dg)

    @cached_property
    def packed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The constants as :func:`_advance` reads them, four arrays (few arguments: numba's
        dispatch costs per argument): integers, floats, complex and the scheme's table."""
        prm, n_gfl = self.params, len(self.gfl_dg)
        count = np.diff(self.col_ptr)
        first = np.minimum(self.col_ptr[:-1], max(len(self.row_idx) - 1, 0))
        tree = bool(np.all(count <= 1)) and len(self.row_idx) > 0
        parent = np.where(count == 1, self.row_idx[first], -1) if tree else np.full(
            len(count), -2)
        l_par = np.where(count == 1, self.l_val[first], 0.0) if tree else np.zeros(len(count))
        ints = np.concatenate([
            [len(self.solve_bus), len(self.row_idx), self.n_gfm, n_gfl, self.slack,
             self.reference, self.feeder.max_iter, self.feeder.n_bus], self.solve_bus,
            self.col_ptr, self.row_idx, self.gfm_dg, self.gfm_pos, self.gfl_dg, self.gfl_pos,
            parent]).astype(np.int64)
        tol = self.feeder.tol_pu
        floats = np.concatenate([
            [prm.tau_f_s, prm.tau_gfl_s, self.sn_mva, tol, tol * STAGE_TOL_FACTOR],
            self.i_max, self.m_p, self.n_q, self.p_lim[:, 0], self.p_lim[:, 1],
            self.q_lim[:, 0], self.q_lim[:, 1]]).astype(float)
        cplx = np.concatenate([self.l_val, self.d_inv, self.i_slack, self.y_slack,
                               1.0 / (1j * self.x_c), l_par]).astype(complex)
        return ints, floats, cplx, _rk_table(getattr(prm, "scheme", "heun"))

    @cached_property
    def output_width(self) -> int:
        return 2 * self.feeder.n_bus + 2 * self.feeder.n_dg + 7 + self.n_gfm

    @cached_property
    def output_columns(self) -> tuple[slice | int, ...]:
        """Columns of the packed float outputs of :func:`_advance`: vm, va, p_dg, q_dg (slices),
        p_pcc, q_pcc, p_loss, q_loss, f_coi (one column each, an index), f_gfm (a slice) and
        the mismatch P, Q (a column each)."""
        n_bus, n_dg = self.feeder.n_bus, self.feeder.n_dg
        ends = np.cumsum([0, n_bus, n_bus, n_dg, n_dg, 1, 1, 1, 1, 1, self.n_gfm, 1, 1])
        return tuple(slice(int(a), int(b)) if k in (0, 1, 2, 3, 9) else int(a)
                     for k, (a, b) in enumerate(zip(ends[:-1], ends[1:], strict=True)))


@dataclass
class DynamicsState:
    """Dynamic state of B microgrids (leading axis B; GFM and GFL columns in DG order).

    Attributes:
        p_m_mw, q_m_mvar: (B, n_gfm) the GFMs' filtered measured power P_m, Q_m.
        delta_rad: (B, n_gfm) internal-voltage angles in the frame (islanded: reference's = 0).
        p_gfl_mw, q_gfl_mvar: (B, n_gfl) the GFLs' outputs.
        v_0_pu: (B, n_gfm) Q-V droop no-load voltage V_0, held (set by :func:`initialise`).
        v: (B, n_bus) complex bus voltages of the last network solution (the next warm start).
    """

    p_m_mw: np.ndarray
    q_m_mvar: np.ndarray
    delta_rad: np.ndarray
    p_gfl_mw: np.ndarray
    q_gfl_mvar: np.ndarray
    v_0_pu: np.ndarray
    v: np.ndarray


DynamicsOutput = GridResult
"""The old name of the dynamic model's result, now the one :class:`GridResult` (its GFM fields
``freq_gfm_hz``, ``e`` and ``current_limited`` set)."""


def build_dynamics(
    cfg: ScenarioConfig, params: DynamicsParams | None = None, feeder: FeederModel | None = None
) -> DynamicModel:
    """The dynamic model of a scenario (``params``: default the scenario's ``dynamics``
    section; ``feeder``: its power-flow model, built if not given)."""
    params = params or cfg.dynamics
    feeder = feeder or build_feeder(cfg)
    gfm = np.flatnonzero(feeder.is_gfm)
    gfl = np.flatnonzero(~feeder.is_gfm)
    rating = np.array([math.hypot(dg.p_mw, dg.q_mvar) for dg in cfg.dgs])
    x_c = params.x_c_pu * feeder.sn_mva / rating[gfm]
    limit = params.current_limit_pu
    i_max = np.full(len(gfm), np.inf) if limit is None else limit * rating[gfm] / feeder.sn_mva
    y_aug = feeder.ybus.copy()
    y_aug[feeder.dg_bus[gfm], feeder.dg_bus[gfm]] += 1.0 / (1j * x_c)
    n_bus = feeder.n_bus
    slack = -1 if cfg.islanded else feeder.slack_bus
    unknown = np.array([b for b in range(n_bus) if b != slack])
    order = _min_degree_order(y_aug[np.ix_(unknown, unknown)] != 0)
    solve_bus = unknown[order]
    col_ptr, row_idx, l_val, d_inv = _ldl_columns(y_aug[np.ix_(solve_bus, solve_bus)])
    i_slack = np.zeros(len(solve_bus), dtype=complex)
    y_slack = np.zeros(n_bus, dtype=complex)
    if slack >= 0:
        i_slack = -y_aug[solve_bus, slack] * feeder.v_slack
        y_slack = feeder.ybus[slack].copy()
    pos = {int(b): k for k, b in enumerate(solve_bus)}
    lim = np.array([[*dg.p_limits, *dg.q_limits] for dg in cfg.dgs])[gfl]
    params.check_step(cfg.dt_s)
    h_s = cfg.dt_s / params.substeps
    return DynamicModel(
        feeder=feeder, params=params, dt_s=cfg.dt_s, h_s=h_s, islanded=cfg.islanded,
        sn_mva=feeder.sn_mva, solve_bus=solve_bus, col_ptr=col_ptr, row_idx=row_idx,
        l_val=l_val, d_inv=d_inv, i_slack=i_slack, slack=slack, y_slack=y_slack, gfm_dg=gfm,
        gfm_pos=np.array([pos[int(b)] for b in feeder.dg_bus[gfm]], dtype=np.int64), gfl_dg=gfl,
        gfl_pos=np.array([pos[int(b)] for b in feeder.dg_bus[gfl]], dtype=np.int64), x_c=x_c,
        i_max=i_max,
        m_p=np.array([cfg.dgs[i].droop_p_hz_per_mw for i in gfm]),
        n_q=np.array([cfg.dgs[i].droop_q_pu_per_mvar for i in gfm]),
        p_lim=np.ascontiguousarray(lim[:, :2]), q_lim=np.ascontiguousarray(lim[:, 2:]),
        reference=int(np.flatnonzero(gfm == cfg.reference_index)[0]) if cfg.islanded else -1,
    )


def _min_degree_order(pattern: np.ndarray) -> np.ndarray:
    """Greedy minimum-degree elimination order of a symmetric sparsity ``pattern`` (leaves
    first on a tree, so its factor has no fill-in)."""
    adj = [set(np.flatnonzero(row)) - {i} for i, row in enumerate(pattern)]
    left, order = set(range(len(adj))), []
    while left:
        k = min(left, key=lambda i: (len(adj[i]), i))
        for i in adj[k]:
            adj[i] |= adj[k] - {i}
            adj[i].discard(k)
        left.remove(k)
        order.append(k)
    return np.array(order)


def _ldl_columns(y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Y = L D L^T of a complex symmetric ``y`` without pivoting (stable here: j Y has a
    positive definite real part), L's strictly lower part by columns (col_ptr, row_idx, l_val)
    and 1 / D. Exact zeros of L (no fill) are dropped."""
    lower, d = _ldl_dense(np.ascontiguousarray(y, dtype=complex))
    n = len(d)
    col_ptr, rows, vals = [0], [], []
    for k in range(n):
        nz = k + 1 + np.flatnonzero(lower[k + 1:, k])
        rows.extend(nz)
        vals.extend(lower[nz, k])
        col_ptr.append(len(rows))
    return (np.array(col_ptr), np.array(rows, dtype=np.int64), np.array(vals, dtype=complex),
            _reciprocal(d))


@numba.njit(cache=True)
def _ldl_dense(a):  # pragma: no cover (compiled)
    """The elimination of :func:`_ldl_columns`, compiled so that its complex arithmetic is the
    same on every CPU (numpy's complex multiply rounds differently with and without FMA):
    L's strictly lower part (in a copy of ``a``'s lower triangle; the rest is scratch) and D."""
    a = a.copy()
    n = a.shape[0]
    d = np.empty(n, dtype=np.complex128)
    for k in range(n):
        d[k] = a[k, k]
        for i in range(k + 1, n):
            a[i, k] = a[i, k] / d[k]
        for i in range(k + 1, n):
            lik = a[i, k]
            for j in range(k + 1, n):
                a[i, j] -= lik * a[k, j]
    return a, d


@numba.njit(cache=True)
def _reciprocal(d):  # pragma: no cover (compiled)
    """1 / d elementwise, compiled (see :func:`_ldl_dense`)."""
    out = np.empty_like(d)
    for k in range(d.shape[0]):
        out[k] = 1.0 / d[k]
    return out


@numba.njit(cache=True)
def _times(a, b):  # pragma: no cover (compiled)
    """a * b for complex (B, n) a and (B, 1) or (B, n) b, compiled (see :func:`_ldl_dense`)."""
    out = np.empty_like(a)
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[r, j] = a[r, j] * b[r, j if b.shape[1] > 1 else 0]
    return out


@numba.njit(cache=True)
def _magnitude(a):  # pragma: no cover (compiled)
    """|a| elementwise for complex (B, n) a, compiled (numpy's complex abs is SIMD code that
    rounds differently on AVX2 and older CPUs)."""
    out = np.empty(a.shape)
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[r, j] = abs(a[r, j])
    return out


def initialise(
    model: DynamicModel, p_load_mw: np.ndarray, q_load_mvar: np.ndarray, p_set_mw: np.ndarray,
    q_set_mvar: np.ndarray,
) -> tuple[DynamicsState, GridResult]:
    """The equilibrium at loads (B, n_bus) and setpoints (B, n_dg) (all derivatives zero).

    The quasi-static power flow (``powerflow.solve``) at the setpoints (GFL commands clipped)
    gives V and each GFM's S_e; then E = V + j X_c conj(S_e / V), delta = arg E (islanded,
    every phasor rotated so that delta_ref = 0), P_m = P_e, Q_m = Q_e and V_0 = |E| - n_q
    (Q_set - Q_m). The GFMs' frequencies agree because the quasi-static flow shares P by droop.
    """
    gfm, gfl = model.gfm_dg, model.gfl_dg
    p_cmd, q_cmd = _clip_commands(model, p_set_mw, q_set_mvar)
    flow = solve(model.feeder, p_load_mw, q_load_mvar, p_cmd, q_cmd)
    v = flow.v_complex
    v_gfm = v[:, model.feeder.dg_bus[gfm]]
    s_e = (flow.p_dg_mw[:, gfm] + 1j * flow.q_dg_mvar[:, gfm]) / model.sn_mva
    e = v_gfm + 1j * model.x_c * np.conj(s_e / v_gfm)
    if model.islanded:
        turn = np.exp(-1j * np.angle(e[:, model.reference]))[:, None]
        v, e = _times(v, turn), _times(e, turn)
    delta = np.angle(e)
    if model.islanded:
        delta[:, model.reference] = 0.0
    q_m = flow.q_dg_mvar[:, gfm]
    state = DynamicsState(
        p_m_mw=flow.p_dg_mw[:, gfm], q_m_mvar=q_m, delta_rad=delta,
        p_gfl_mw=p_cmd[:, gfl], q_gfl_mvar=q_cmd[:, gfl],
        v_0_pu=_magnitude(e) - model.n_q * (q_set_mvar[:, gfm] - q_m), v=v)
    state, out = _run(model, state, p_load_mw, q_load_mvar, p_set_mw, q_set_mvar, 0)
    out.converged &= flow.converged
    return state, out


def step(
    model: DynamicModel, state: DynamicsState, p_load_mw: np.ndarray, q_load_mvar: np.ndarray,
    p_set_mw: np.ndarray, q_set_mvar: np.ndarray,
) -> tuple[DynamicsState, GridResult]:
    """One secondary step (``substeps`` sub-steps of the scheme) at loads (B, n_bus) and setpoints
    (B, n_dg; GFM: P_set, Q_set, GFL: the commands, clipped here), all held over the step."""
    return _run(model, state, p_load_mw, q_load_mvar, p_set_mw, q_set_mvar,
                model.params.substeps)


def solve_network(
    model: DynamicModel, state: DynamicsState, p_load_mw: np.ndarray, q_load_mvar: np.ndarray,
    p_set_mw: np.ndarray, q_set_mvar: np.ndarray,
) -> GridResult:
    """The network alone at ``state`` (no time advance), warm-started from ``state.v``."""
    return _run(model, state, p_load_mw, q_load_mvar, p_set_mw, q_set_mvar, 0)[1]


def _clip_commands(
    model: DynamicModel, p_set: np.ndarray, q_set: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Setpoints with the GFL columns clipped to their limits."""
    p, q = p_set.astype(float), q_set.astype(float)
    gfl = model.gfl_dg
    p[:, gfl] = np.clip(p[:, gfl], model.p_lim[:, 0], model.p_lim[:, 1])
    q[:, gfl] = np.clip(q[:, gfl], model.q_lim[:, 0], model.q_lim[:, 1])
    return p, q


def _run(
    model: DynamicModel, state: DynamicsState, p_load: np.ndarray, q_load: np.ndarray,
    p_set: np.ndarray, q_set: np.ndarray, n_sub: int,
) -> tuple[DynamicsState, GridResult]:
    """``n_sub`` sub-steps in one compiled call, and the network at the end state. The outputs
    are allocated here (one compiled call returns nothing but the iteration count: boxing
    arrays out of numba costs more than allocating them), the packed ones sliced into views.
    The mismatch is taken against the setpoints as passed (the simulator passes the GFL
    commands clipped)."""
    batch, n_gfm, n_gfl = p_load.shape[0], model.n_gfm, len(model.gfl_dg)
    new = DynamicsState(np.empty((batch, n_gfm)), np.empty((batch, n_gfm)),
                        np.empty((batch, n_gfm)), np.empty((batch, n_gfl)),
                        np.empty((batch, n_gfl)), state.v_0_pu,
                        np.empty((batch, model.feeder.n_bus), dtype=complex))
    packed = np.empty((batch, model.output_width))
    e = np.empty((batch, n_gfm), dtype=complex)
    flags = np.empty((batch, n_gfm + 1), dtype=np.bool_)
    real, c = float, np.ascontiguousarray  # (tuples written out: a generator costs per step)
    start = (c(state.p_m_mw, real), c(state.q_m_mvar, real), c(state.delta_rad, real),
             c(state.p_gfl_mw, real), c(state.q_gfl_mvar, real), c(state.v_0_pu, real),
             c(state.v, complex))
    inputs = (c(p_load, real), c(q_load, real), c(p_set, real), c(q_set, real))
    outputs = (new.p_m_mw, new.q_m_mvar, new.delta_rad, new.p_gfl_mw, new.q_gfl_mvar, new.v, e,
               packed, flags)
    its = _advance(start, inputs, n_sub, model.h_s, model.packed, outputs)
    vm, va, p_dg, q_dg, p_pcc, q_pcc, p_loss, q_loss, f_coi, f_gfm, m_p, m_q = [
        packed[:, c] for c in model.output_columns]
    return new, GridResult(
        vm_pu=vm, va_degree=va, p_dg_mw=p_dg, q_dg_mvar=q_dg, p_pcc_mw=p_pcc, q_pcc_mvar=q_pcc,
        p_loss_mw=p_loss, q_loss_mvar=q_loss, mismatch_p_mw=m_p, mismatch_q_mvar=m_q,
        freq_dev_hz=f_coi, v_complex=new.v, p_load_mw=p_load, q_load_mvar=q_load,
        converged=flags[:, n_gfm], iterations=its, freq_gfm_hz=f_gfm, e=e,
        current_limited=flags[:, :n_gfm])


@numba.njit(cache=True)
def _advance(start, inputs, n_sub, h, packed, outputs):  # pragma: no cover (compiled)
    """``n_sub`` sub-steps of the explicit Runge-Kutta scheme ``rk`` on every row from the
    ``start`` state (p_m, q_m, delta, p_gfl, q_gfl, v_0, v) at the ``inputs`` (p_load, q_load,
    p_set, q_set), then the outputs at the end state (module docstring) into ``outputs``: the
    ``o_*`` state arrays, E (``o_e``), the packed float outputs ``out`` [vm | va | p_dg | q_dg |
    p_pcc, q_pcc, p_loss, q_loss, f_coi | f_gfm | mismatch P, Q] and ``flags``
    [current_limited | converged]. Constants ``packed`` by :attr:`DynamicModel.packed` (ci, cf,
    cc, rk). Returns the most iterations of one solve.

    A row's solves run in one loop (solve 0 at the start state, then stage i of sub-step s),
    each: the stage's state x = ``xx[xi]`` (5, .) = [P_m, Q_m, delta, P, Q] (0: the sub-step's
    start, 1: an intermediate stage's), its warm start V = ``vv[i]`` (row S: the state's V),
    E, the network, each GFM's S_e (pu) and the derivatives into ``kk[i]``. Everything is
    written out in this one function, every view made before the row loop and arrays only
    indexed inside it: a view or tuple bound inside the loop (helpers taking grouped or sliced
    arguments) costs atomic reference-count updates, which took a third of the step.

    Rows go in pairs, slots 0 and 1 of the work arrays (a lone last row pairs with a ghost copy
    of itself, never written out): each solve's fixed point iterates both slots in one loop,
    two independent dependency chains along the feeder that the core overlaps (the sweeps are
    latency-bound; 13 % faster per row than one row at a time). A slot that has converged
    (or failed at an earlier solve) is frozen, its stores skipped, so each row does exactly
    the iterations and the arithmetic it would do alone.

    The network: the Z-bus fixed point V = Z (i_fix + conj(S / V) + limiter corrections) from
    the warm start, ``cs`` = conj(S) of the constant-power injections (pu), ``i_fix`` the Norton
    currents y_c E plus the infinite bus's. A GFM whose |I| exceeds its cap gets the correction
    I (cap / |I| - 1), so it injects the capped current. Z is applied as forward substitution
    with L (into ``y``), then 1 / D and the backward substitution with L^T fused with the
    update: the backward pass writes the new V straight into ``vv[i]`` (a bus's L^T row reads
    only buses after it in the order, already new) and measures the step on the way. Where
    every column of L has at most one entry (a tree), ``parent`` / ``l_par`` hold it (-1:
    none) and the loops skip the column pointers; ``parent[0] == -2`` otherwise. A solve that
    reaches the iteration cap or a NaN fails the row (its = -1)."""
    p_m, q_m, delta, p_gfl, q_gfl, v_0, v = start
    p_load, q_load, p_set, q_set = inputs
    ci, cf, cc, rk = packed
    o_pm, o_qm, o_dl, o_pl, o_ql, o_v, o_e, out, flags = outputs
    n, nnz, n_gfm, n_gfl, slack, ref, max_iter, n_bus = (ci[0], ci[1], ci[2], ci[3], ci[4],
                                                           ci[5], ci[6], ci[7])
    o = 8
    solve_bus = ci[o:o + n]
    col_ptr = ci[o + n:o + 2 * n + 1]
    o += 2 * n + 1
    row_idx = ci[o:o + nnz]
    o += nnz
    gfm_dg, gfm_pos = ci[o:o + n_gfm], ci[o + n_gfm:o + 2 * n_gfm]
    o += 2 * n_gfm
    gfl_dg, gfl_pos = ci[o:o + n_gfl], ci[o + n_gfl:o + 2 * n_gfl]
    parent = ci[o + 2 * n_gfl:o + 2 * n_gfl + n]
    tau_f, tau_gfl, sn, tol, tol_stage = cf[0], cf[1], cf[2], cf[3], cf[4]
    inv_sn, inv_tf, inv_tg = 1.0 / sn, 1.0 / tau_f, 1.0 / tau_gfl
    o = 5
    i_max, m_p, n_q = cf[o:o + n_gfm], cf[o + n_gfm:o + 2 * n_gfm], cf[o + 2 * n_gfm:o + 3 * n_gfm]
    o += 3 * n_gfm
    p_lo, p_hi = cf[o:o + n_gfl], cf[o + n_gfl:o + 2 * n_gfl]
    q_lo, q_hi = cf[o + 2 * n_gfl:o + 3 * n_gfl], cf[o + 3 * n_gfl:o + 4 * n_gfl]
    l_val, d_inv = cc[:nnz], cc[nnz:nnz + n]
    i_slack, y_slack = cc[nnz + n:nnz + 2 * n], cc[nnz + 2 * n:nnz + 2 * n + n_bus]
    y_c = cc[nnz + 2 * n + n_bus:nnz + 2 * n + n_bus + n_gfm]
    l_par = cc[nnz + 2 * n + n_bus + n_gfm:nnz + 3 * n + n_bus + n_gfm]
    n_stage = rk.shape[0] - 1
    batch, n_dg = p_load.shape[0], p_set.shape[1]
    general = parent[0] == -2
    capped = False
    for g in range(n_gfm):
        capped |= i_max[g] < np.inf

    vv = np.ones((2, n_stage + 1, n), dtype=np.complex128)  # [slot, stage]; stage S: state's
    cs_load = np.zeros((2, n), dtype=np.complex128)
    v_prev = np.zeros((2, n), dtype=np.complex128)
    cs, y = np.zeros((2, n), dtype=np.complex128), np.zeros((2, n), dtype=np.complex128)
    e, s_e = np.zeros((2, n_gfm), dtype=np.complex128), np.zeros((2, n_gfm), dtype=np.complex128)
    width = max(n_gfm, n_gfl)
    kk = np.zeros((2, n_stage + 1, 5, width))
    xx = np.zeros((2, 2, 5, width))
    pc, qc = np.zeros((2, n_gfl)), np.zeros((2, n_gfl))
    pset, qset = np.zeros((2, n_gfm)), np.zeros((2, n_gfm))
    lim = np.zeros((2, n_gfm), dtype=np.bool_)
    itr = np.zeros(2, dtype=np.int64)
    n_solve = 1 + n_sub * n_stage
    most = 0
    for b0 in range(0, batch, 2):
        for r in range(2):  # slot 1 of a lone last row: a ghost copy of it, never written out
            b = min(b0 + r, batch - 1)
            for j in range(n):
                bus = solve_bus[j]
                cs_load[r, j] = complex(-p_load[b, bus] * inv_sn, q_load[b, bus] * inv_sn)
                vv[r, n_stage, j] = v[b, bus]
            for g in range(n_gfl):
                pc[r, g] = min(max(p_set[b, gfl_dg[g]], p_lo[g]), p_hi[g])
                qc[r, g] = min(max(q_set[b, gfl_dg[g]], q_lo[g]), q_hi[g])
                xx[r, 0, 3, g], xx[r, 0, 4, g] = p_gfl[b, g], q_gfl[b, g]
            for g in range(n_gfm):
                pset[r, g], qset[r, g] = p_set[b, gfm_dg[g]], q_set[b, gfm_dg[g]]
                xx[r, 0, 0, g], xx[r, 0, 1, g], xx[r, 0, 2, g] = p_m[b, g], q_m[b, g], delta[b, g]
                lim[r, g] = False
            itr[r] = 0
        for t in range(n_solve):
            # solve 0: the start state into vv[S], a stage like the others when a step follows
            i, xi, ki, tl, sub = n_stage, 0, 0, tol_stage if n_sub > 0 else tol, 0
            if t > 0:
                sub, i = (t - 1) // n_stage, (t - 1) % n_stage + 1
                xi, ki, tl = (0, 0, tol) if i == n_stage else (1, i, tol_stage)
            for r in range(2):
                if itr[r] < 0:
                    continue  # failed at an earlier solve: frozen there
                if t > 0:
                    if i == 1:
                        for j in range(n):
                            vv[r, 0, j] = vv[r, n_stage, j]
                    for q in range(5):
                        for g in range(n_gfm if q < 3 else n_gfl):
                            acc = 0.0
                            for m in range(i):
                                acc += rk[i, m] * kk[r, m, q, g]
                            xx[r, 1, q, g] = xx[r, 0, q, g] + h * acc
                    # warm start: from V of stage j1, extrapolated in time along j1 - j2
                    j1, j2, w = int(rk[i, n_stage]), int(rk[i, n_stage + 1]), rk[i, n_stage + 2]
                    if j2 == -1 and sub == 0:
                        j2 = -2  # no earlier sub-step at these inputs
                    for j in range(n):
                        base = vv[r, j1, j]
                        if j2 == -2:
                            vv[r, i, j] = base
                        else:
                            vv[r, i, j] = base + w * (
                                base - (v_prev[r, j] if j2 == -1 else vv[r, j2, j]))
                    if i == n_stage:
                        for j in range(n):
                            v_prev[r, j] = vv[r, 0, j]
                        for q in range(5):
                            for g in range(n_gfm if q < 3 else n_gfl):
                                xx[r, 0, q, g] = xx[r, 1, q, g]
                # the stage's injections: conj(S) of loads and GFLs, E of the GFMs
                for j in range(n):
                    cs[r, j] = cs_load[r, j]
                for g in range(n_gfl):
                    cs[r, gfl_pos[g]] += complex(xx[r, xi, 3, g] * inv_sn,
                                                 -xx[r, xi, 4, g] * inv_sn)
                for g in range(n_gfm):
                    mag = v_0[min(b0 + r, batch - 1), g] + n_q[g] * (qset[r, g]
                                                                     - xx[r, xi, 1, g])
                    e[r, g] = complex(mag * math.cos(xx[r, xi, 2, g]),
                                      mag * math.sin(xx[r, xi, 2, g]))
            # the network of both slots in lockstep (independent chains: instruction-level
            # parallelism); a converged or failed slot is frozen (its stores skipped)
            tol_sq = tl * tl
            done0, done1 = itr[0] < 0, itr[1] < 0
            its0 = its1 = -1
            for it in range(max_iter):
                if done0 and done1:
                    break
                for j in range(n):
                    va, vb = vv[0, i, j], vv[1, i, j]
                    y[0, j] = i_slack[j] + cs[0, j] * va * (1.0 / (va.real * va.real
                                                                    + va.imag * va.imag))
                    y[1, j] = i_slack[j] + cs[1, j] * vb * (1.0 / (vb.real * vb.real
                                                                    + vb.imag * vb.imag))
                for g in range(n_gfm):
                    k = gfm_pos[g]
                    for r in range(2):
                        i_e = y_c[g] * e[r, g]
                        y[r, k] += i_e
                        if capped and i_max[g] < np.inf:
                            i_g = i_e - y_c[g] * vv[r, i, k]
                            mag = abs(i_g)
                            if mag > i_max[g]:
                                y[r, k] += i_g * (i_max[g] / mag - 1.0)
                if general:
                    for j in range(n):
                        ya, yb = y[0, j], y[1, j]
                        for p in range(col_ptr[j], col_ptr[j + 1]):
                            y[0, row_idx[p]] -= l_val[p] * ya
                            y[1, row_idx[p]] -= l_val[p] * yb
                else:
                    for j in range(n):
                        pj = parent[j]
                        if pj >= 0:
                            y[0, pj] -= l_par[j] * y[0, j]
                            y[1, pj] -= l_par[j] * y[1, j]
                sq0 = sq1 = 0.0
                for j in range(n - 1, -1, -1):
                    xa, xb = y[0, j] * d_inv[j], y[1, j] * d_inv[j]
                    if general:
                        for p in range(col_ptr[j], col_ptr[j + 1]):
                            xa -= l_val[p] * vv[0, i, row_idx[p]]
                            xb -= l_val[p] * vv[1, i, row_idx[p]]
                    elif parent[j] >= 0:
                        xa -= l_par[j] * vv[0, i, parent[j]]
                        xb -= l_par[j] * vv[1, i, parent[j]]
                    da, db = xa - vv[0, i, j], xb - vv[1, i, j]
                    sa = da.real * da.real + da.imag * da.imag
                    sb = db.real * db.real + db.imag * db.imag
                    if not sa <= sq0:  # a NaN is kept
                        sq0 = sa
                    if not sb <= sq1:
                        sq1 = sb
                    if not done0:
                        vv[0, i, j] = xa
                    if not done1:
                        vv[1, i, j] = xb
                if not done0 and sq0 < tol_sq:
                    done0, its0 = True, it + 1
                if not done1 and sq1 < tol_sq:
                    done1, its1 = True, it + 1
            for r in range(2):
                if itr[r] < 0:
                    continue
                itr[r] = its0 if r == 0 else its1
                frame = m_p[ref] * (pset[r, ref] - xx[r, xi, 0, ref]) if ref >= 0 else 0.0
                for g in range(n_gfm):
                    vg = vv[r, i, gfm_pos[g]]
                    i_g = y_c[g] * (e[r, g] - vg)
                    if capped:
                        mag = abs(i_g)
                        if mag > i_max[g]:
                            i_g *= i_max[g] / mag
                            lim[r, g] = True
                    s_e[r, g] = vg * np.conj(i_g)
                    kk[r, ki, 0, g] = (s_e[r, g].real * sn - xx[r, xi, 0, g]) * inv_tf
                    kk[r, ki, 1, g] = (s_e[r, g].imag * sn - xx[r, xi, 1, g]) * inv_tf
                    kk[r, ki, 2, g] = TWO_PI * (m_p[g] * (pset[r, g] - xx[r, xi, 0, g]) - frame)
                for g in range(n_gfl):
                    kk[r, ki, 3, g] = (pc[r, g] - xx[r, xi, 3, g]) * inv_tg
                    kk[r, ki, 4, g] = (qc[r, g] - xx[r, xi, 4, g]) * inv_tg
                if r + b0 < batch:
                    most = max(most, itr[r])
            if itr[0] < 0 and itr[1] < 0:
                break
        for r in range(min(2, batch - b0)):
            b = b0 + r
            flags[b, n_gfm] = itr[r] >= 0
            for j in range(n):
                o_v[b, solve_bus[j]] = vv[r, n_stage, j]
            if slack >= 0:
                o_v[b, slack] = v[b, slack]
            for g in range(n_gfm):
                flags[b, g] = lim[r, g]
                o_e[b, g] = e[r, g]
                o_pm[b, g], o_qm[b, g], o_dl[b, g] = xx[r, 0, 0, g], xx[r, 0, 1, g], xx[
                    r, 0, 2, g]
            for g in range(n_gfl):
                o_pl[b, g], o_ql[b, g] = xx[r, 0, 3, g], xx[r, 0, 4, g]
            _row_outputs(out, b, o_v, slack, y_slack, p_load, q_load, p_set, q_set, gfm_dg,
                         gfl_dg, s_e, r, o_pl, o_ql, m_p, pset, o_pm, ref, sn, n_dg)
    return most


@numba.njit(cache=True, inline="always")
def _row_outputs(out, b, v, slack, y_slack, p_load, q_load, p_set, q_set, gfm_dg, gfl_dg, s_e,
                 r, pl, ql, m_p, pset, pm, ref, sn, n_dg):  # pragma: no cover (compiled)
    """Row ``b``'s packed outputs (layout in :func:`_advance`) from its solved network."""
    n_bus, n_gfm = v.shape[1], gfm_dg.shape[0]
    base = 2 * n_bus + 2 * n_dg
    for j in range(n_bus):
        vj = v[b, j]
        out[b, j] = abs(vj)
        out[b, n_bus + j] = math.degrees(math.atan2(vj.imag, vj.real))
    out[b, base] = out[b, base + 1] = out[b, base + 4] = 0.0
    if slack >= 0:
        i_s = 0j
        for j in range(n_bus):
            i_s += y_slack[j] * v[b, j]
        s_s = v[b, slack] * np.conj(i_s) * sn
        out[b, base] = s_s.real + p_load[b, slack]
        out[b, base + 1] = s_s.imag + q_load[b, slack]
    for g in range(n_gfm):
        out[b, 2 * n_bus + gfm_dg[g]] = s_e[r, g].real * sn
        out[b, 2 * n_bus + n_dg + gfm_dg[g]] = s_e[r, g].imag * sn
    for g in range(gfl_dg.shape[0]):
        out[b, 2 * n_bus + gfl_dg[g]] = pl[b, g]
        out[b, 2 * n_bus + n_dg + gfl_dg[g]] = ql[b, g]
    loss_p, loss_q = out[b, base], out[b, base + 1]
    for i in range(n_dg):
        loss_p += out[b, 2 * n_bus + i]
        loss_q += out[b, 2 * n_bus + n_dg + i]
    for j in range(n_bus):
        loss_p -= p_load[b, j]
        loss_q -= q_load[b, j]
    out[b, base + 2], out[b, base + 3] = loss_p, loss_q
    inv_mp_sum = 0.0
    for g in range(n_gfm):
        inv_mp_sum += 1.0 / m_p[g]
    for g in range(n_gfm):
        out[b, base + 5 + g] = m_p[g] * (pset[r, g] - pm[b, g])
        if ref >= 0:
            out[b, base + 4] += (pset[r, g] - pm[b, g]) / inv_mp_sum
    mismatch_p = mismatch_q = 0.0
    for i in range(n_dg):
        mismatch_p += out[b, 2 * n_bus + i] - p_set[b, i]
        mismatch_q += out[b, 2 * n_bus + n_dg + i] - q_set[b, i]
    out[b, base + 5 + n_gfm], out[b, base + 6 + n_gfm] = mismatch_p, mismatch_q


# The dynamic model's network as pandapower sees it (the cross-checks and the bench).


def gfm_source_net(
    cfg: ScenarioConfig, model: DynamicModel, behind_x_c: bool = True
) -> tuple[pp.pandapowerNet, list[int]]:
    """:func:`make_net`'s feeder as the dynamic model's network for pandapower: its slack
    removed, the GFM sgens at 0, the PCC an ext_grid at ``network.slack_vm_pu`` (grid-connected)
    and one ext_grid per GFM (their indices returned, to be set per state): with
    ``behind_x_c`` at an internal bus behind an impedance j X_c (set it to E), else at the
    GFM's own bus (set it to the bus voltage)."""
    net = make_net(cfg)
    net.ext_grid.drop(net.ext_grid.index, inplace=True)
    net.sgen.loc[model.gfm_dg, ["p_mw", "q_mvar"]] = 0.0
    if not model.islanded:
        pp.create_ext_grid(net, model.slack, vm_pu=cfg.network.slack_vm_pu, va_degree=0.0)
    grids = []
    for g, i in enumerate(model.gfm_dg):
        bus = cfg.dgs[i].bus
        if behind_x_c:
            inner = pp.create_bus(net, vn_kv=net.bus.vn_kv.iloc[0])
            pp.create_impedance(net, inner, bus, rft_pu=0.0, xft_pu=model.x_c[g],
                                sn_mva=net.sn_mva)
            bus = inner
        grids.append(pp.create_ext_grid(net, bus))
    return net, grids


def write_gfm_source_row(
    net: pp.pandapowerNet, model: DynamicModel, p_load: np.ndarray, q_load: np.ndarray,
    out: GridResult, row: int,
) -> None:
    """Row ``row``'s loads (B, n_bus) and GFL injections (from ``out``) into a
    :func:`gfm_source_net`."""
    net.load["p_mw"] = p_load[row, net.load.bus.values]
    net.load["q_mvar"] = q_load[row, net.load.bus.values]
    net.sgen.loc[model.gfl_dg, "p_mw"] = out.p_dg_mw[row, model.gfl_dg]
    net.sgen.loc[model.gfl_dg, "q_mvar"] = out.q_dg_mvar[row, model.gfl_dg]
