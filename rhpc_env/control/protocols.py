"""Secondary-control protocols (the defender), batched over B microgrids: one interface for all.

Kinds (``control.protocol``):

* ``rhpc``: the paper's protocol. GFL (eq. ctrl_gfl):
  s_i(k+1) = Proj_{X_i}[(1 - c) x_i + c sum_j a_ij x~_ij], a = attention softmax over all of
  i's neighbours. GFM (eq. ctrl_gfm):
  s_i(k+1) = (1 - c) x_i + c sum_j A^ac_j a_ij x~_ij + c b_i (ref - x_i). With
  ``renormalise`` (DESIGN section 3) the softmax of dimension m runs over the neighbours active in
  m (A^ac_j,m = 1, eq. activation), so the weights sum to one; without, the literal paper form:
  softmax over all neighbours, then times A^ac (the weights then sum to less than one).
  Either way, with no active neighbour in dimension m the consensus term is x_i itself.
* ``traditional``: the paper's "without activation function". A GFL integrates the consensus
  error on its own setpoint, s_i(k+1) = s_i(k) + c (sum_j a_ij x~_ij - x_i), with no projection
  (it winds up past its limit while the simulator clips the physical output); a GFM is the RHPC
  GFM law with every neighbour active.
* ``wmsr`` (LeBlanc et al. 2013) and ``median``: RHPC's structure, projection and activation, with
  the neighbour term sum_j a_ij x~_ij replaced, per dimension, by the W-MSR trimmed mean (drop the
  F largest values strictly above x_i and the F smallest strictly below, fewer if fewer exist,
  average the rest uniformly) or the median of the candidate neighbours (GFL: all neighbours;
  GFM: the active ones). With no candidate left the term is x_i.

Conventions: adj (N, N) bool, adj[i, j] when i receives from j; x, s (B, N, 2) standardized
increments (dim 0 = P, dim 1 = Q) measured / commanded; recv (B, N, N, 2) the value i uses for j;
entries off adj are ignored whatever they hold. Received values are sanitised like the attention
features (+-inf and |v| > 1e15 clipped to +-1e15, NaN to +1e15; see
:mod:`rhpc_env.control.attention`), and excluded entries are skipped, never multiplied by 0,
so every output is finite even under an injection of 1e12 or inf.

The SCADA reference (eq. ref_update, :func:`reference_update`) and the activation flags
(eq. activation, :func:`activation`) are here too; :func:`advance` gives the step, both and
the weights in one compiled call, as the simulator needs them.

Implementation: one compiled kernel (numba) per call loops over (batch, receiver, dimension,
sender); the per-row rules (softmax, W-MSR, median, the weighted sum) are shared helpers, also
behind the array functions of the same names.

X_i is the box of eq. (constraints) in x-units from the base setpoints passed in (the tertiary
dispatch may differ from the table); GFM units have X_i = R^2 (the paper's assumption), whatever
limits the config gives them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numba
import numpy as np

from rhpc_env.arrays import readonly
from rhpc_env.config import ScenarioConfig
from rhpc_env.control.attention import clean_value, softmax_row

ProtocolKind = Literal["rhpc", "traditional", "wmsr", "median"]
KINDS: tuple[str, ...] = ("rhpc", "traditional", "wmsr", "median")
RHPC, TRADITIONAL, WMSR, MEDIAN = range(4)  # the kinds' codes in the compiled step


@dataclass(frozen=True, eq=False)
class ProtocolParams:
    """Everything a protocol step needs, fixed for an episode (arrays are read-only).

    b (N,) pinning gains (``control.pinning_gain`` on pinned GFMs, else 0); is_gfm, pinned (N,)
    bool; lo, hi (N, 2) the box X_i in x-units (-inf/+inf for GFMs); adj (N, N) bool.
    """

    kind: ProtocolKind
    c: float
    b: np.ndarray
    is_gfm: np.ndarray
    pinned: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    boundary_tol: float
    renormalise: bool
    wmsr_f: int
    adj: np.ndarray

    @property
    def n(self) -> int:
        return self.adj.shape[0]

    @cached_property
    def packed(self) -> tuple:
        """The constants as the compiled step reads them, built once: (kind code, renormalise,
        c, wmsr_f, b, is_gfm, lo, hi, adj, pinned, boundary_tol, whether there is an
        activation). Raises ValueError for an unknown kind."""
        if self.kind not in KINDS:
            raise ValueError(f"unknown protocol {self.kind!r}; kinds are {list(KINDS)}")
        return (KINDS.index(self.kind), self.renormalise, self.c, self.wmsr_f, self.b,
                self.is_gfm, self.lo, self.hi, self.adj, self.pinned, self.boundary_tol,
                self.kind != "traditional")


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def pinned_mask(cfg: ScenarioConfig) -> np.ndarray:
    """(N,) bool: the pinned set N0, ``control.pinned`` names or (default) every GFM."""
    names = cfg.control.pinned
    if names is None:
        return np.array([dg.kind == "gfm" for dg in cfg.dgs])
    return np.array([dg.name in names for dg in cfg.dgs])


def box_limits(
    cfg: ScenarioConfig, p_base: np.ndarray, q_base: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (N, 2): eq. (constraints) in x-units, ((lim - base) / |base|), GFMs +-inf."""
    base = np.stack([np.asarray(p_base, dtype=float), np.asarray(q_base, dtype=float)], axis=-1)
    n = cfg.n_dg
    if base.shape != (n, 2):
        raise ValueError(f"p_base and q_base must have shape ({n},), got {base.shape[:-1]}")
    if np.any(~np.isfinite(base)) or np.any(np.abs(base) < cfg.min_base):
        raise ValueError(f"|P_DG| and |Q_DG| must be finite and >= min_base, got {base.tolist()}")
    lim_lo = np.array([[dg.p_limits[0], dg.q_limits[0]] for dg in cfg.dgs])
    lim_hi = np.array([[dg.p_limits[1], dg.q_limits[1]] for dg in cfg.dgs])
    is_gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])[:, None]
    lo = np.where(is_gfm, -np.inf, (lim_lo - base) / np.abs(base))
    hi = np.where(is_gfm, np.inf, (lim_hi - base) / np.abs(base))
    return lo, hi


def protocol_params(
    cfg: ScenarioConfig, adj: np.ndarray, p_base: np.ndarray, q_base: np.ndarray
) -> ProtocolParams:
    """Build the protocol's parameters from the scenario, the graph and the base setpoints (N,)."""
    n = cfg.n_dg
    adj = np.asarray(adj, dtype=bool)
    if adj.shape != (n, n):
        raise ValueError(f"adj must have shape ({n}, {n}), got {adj.shape}")
    if np.any(np.diag(adj)):
        raise ValueError("adj must have no self loops")
    ctl = cfg.control
    is_gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])
    pinned = pinned_mask(cfg) & is_gfm
    lo, hi = box_limits(cfg, p_base, q_base)
    return ProtocolParams(
        kind=ctl.protocol,
        c=float(ctl.c),
        b=_frozen(np.where(pinned, float(ctl.pinning_gain), 0.0)),
        is_gfm=_frozen(is_gfm),
        pinned=_frozen(pinned),
        lo=_frozen(lo),
        hi=_frozen(hi),
        boundary_tol=float(ctl.boundary_tol),
        renormalise=bool(ctl.attention.renormalise),
        wmsr_f=int(ctl.wmsr_f),
        adj=_frozen(adj),
    )


@numba.njit(cache=True)
def activation_row(state, r, lo, hi, tol, is_gfm, out):  # pragma: no cover (compiled)
    """Row r of :func:`activation` (state, out (R, N, 2)) for the kinds with an activation."""
    for i in range(state.shape[1]):
        for m in range(2):
            v = state[r, i, m]
            on_boundary = v <= lo[i, m] + tol or v >= hi[i, m] - tol
            out[r, i, m] = 1.0 if is_gfm[i] or not on_boundary else 0.0


@numba.njit(cache=True)
def _activation_kernel(state, lo, hi, tol, is_gfm):  # pragma: no cover (compiled)
    out = np.empty(state.shape)
    for r in range(state.shape[0]):
        activation_row(state, r, lo, hi, tol, is_gfm, out)
    return out


def activation(state: np.ndarray, params: ProtocolParams) -> np.ndarray:
    """(B, N, 2) float 0/1, eq. activation: a^ac_{j,m} = 0 while GFL j's state lies within
    ``boundary_tol`` of the boundary of X_j in dimension m, else 1; always 1 for GFMs, and all
    ones for the ``traditional`` protocol (no activation)."""
    state = np.asarray(state, dtype=float)
    if params.kind == "traditional":
        return np.ones_like(state)
    flat = np.ascontiguousarray(state).reshape(-1, params.n, 2)
    return _activation_kernel(flat, params.lo, params.hi, params.boundary_tol,
                              params.is_gfm).reshape(state.shape)


def neighbour_activation(act: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N, 2): the flags a^ac_j as i receives them over a fault-free link, 0 off adj."""
    act = np.asarray(act, dtype=float)
    return np.where(np.asarray(adj, dtype=bool)[None, :, :, None], act[:, None, :, :], 0.0)


# The neighbour terms, one receiver and one dimension at a time (rows over the senders j).


@numba.njit(cache=True)
def _sorts_before(a: float, ia: int, b: float, ib: int) -> bool:  # pragma: no cover (compiled)
    """Whether (a, index ia) precedes (b, ib) in a stable ascending sort (NaN last, as numpy)."""
    if a < b or (a == a and b != b):
        return True
    if b < a or (b == b and a != a):
        return False
    return ia < ib


@numba.njit(cache=True)
def _rank(keys, j: int) -> int:  # pragma: no cover (compiled)
    """Position of entry j when ``keys`` are sorted stably (ties by index)."""
    r = 0
    for k in range(keys.shape[0]):
        if k != j and _sorts_before(keys[k], k, keys[j], j):
            r += 1
    return r


@numba.njit(cache=True)
def _wmsr_row(values, xi, cand, f, keys, out) -> bool:  # pragma: no cover (compiled)
    """W-MSR weights of one row into ``out``; returns whether a candidate survived.

    Drops the min(F, #above) largest candidates strictly above xi and the min(F, #below)
    smallest strictly below (ties by index), uniform weights over the rest. ``keys``: scratch.
    """
    n = values.shape[0]
    for j in range(n):  # descending among those above: sort -value
        keys[j] = -values[j] if cand[j] and values[j] > xi else np.inf
    for j in range(n):
        out[j] = 1.0 if cand[j] and not (values[j] > xi and _rank(keys, j) < f) else 0.0
    for j in range(n):
        keys[j] = values[j] if cand[j] and values[j] < xi else np.inf
    count = 0
    for j in range(n):
        if out[j] > 0 and values[j] < xi and _rank(keys, j) < f:
            out[j] = 0.0
        if out[j] > 0:
            count += 1
    for j in range(n):
        if out[j] > 0:
            out[j] = 1.0 / max(count, 1)
    return count > 0


@numba.njit(cache=True)
def _median_row(values, cand, keys, out) -> bool:  # pragma: no cover (compiled)
    """Median weights of one row into ``out``: 1 on the middle candidate (odd count), 1/2 on
    the two middle ones (even count), ties by index; returns whether there is a candidate."""
    n = values.shape[0]
    count = 0
    for j in range(n):
        keys[j] = values[j] if cand[j] else np.inf
        count += 1 if cand[j] else 0
    lo, hi = max((count - 1) // 2, 0), count // 2
    for j in range(n):
        r = _rank(keys, j)
        out[j] = 0.5 * ((1.0 if r == lo else 0.0) + (1.0 if r == hi else 0.0)) if count else 0.0
    return count > 0


@numba.njit(cache=True)
def _weighted_row(weights, values) -> float:  # pragma: no cover (compiled)
    """sum_j w_j x~_j over the entries of positive weight (the others excluded, not multiplied)."""
    acc = 0.0
    for j in range(weights.shape[0]):
        if weights[j] > 0:
            acc += weights[j] * values[j]
    return acc


@numba.njit(cache=True)
def _step_row(consts, x, s, recv, scores, nbr_active, ref, bb, scratch, s_next,
              weights):  # pragma: no cover (compiled)
    """Row bb of the protocol step (s_next (B, N, 2), weights (B, N, N, 2)) for every receiver
    and dimension; ``consts``: :attr:`ProtocolParams.packed`; see :func:`step`."""
    kind, renormalise, c, f, gain, is_gfm, lo, hi, adj = consts[:9]
    values, cand, active, w, w_all, keys = scratch
    n = x.shape[1]
    for i in range(n):
        gfm = is_gfm[i]
        if kind == RHPC or kind == TRADITIONAL:  # the softmax over all of i's links
            softmax_row(scores[bb, i], adj[i], w_all)
        for m in range(2):
            every_link = True  # whether the candidates are all of i's links
            for j in range(n):
                values[j] = clean_value(recv[bb, i, j, m]) if adj[i, j] else 0.0
                active[j] = adj[i, j] and nbr_active[bb, i, j, m] > 0.5  # NaN: inactive
                cand[j] = active[j] if gfm and kind != TRADITIONAL else adj[i, j]
                every_link = every_link and cand[j] == adj[i, j]
            xi = x[bb, i, m]
            if kind == WMSR:
                has_any = _wmsr_row(values, xi, cand, f, keys, w)
            elif kind == MEDIAN:
                has_any = _median_row(values, cand, keys, w)
            elif kind == RHPC and not renormalise:  # the literal form: times A^ac for GFMs
                has_any = False
                for j in range(n):
                    w[j] = 0.0 if gfm and not active[j] else w_all[j]
                    has_any = has_any or cand[j]
            elif every_link:  # the softmax over the candidates is the one over all links
                has_any = False
                for j in range(n):
                    w[j] = w_all[j]
                    has_any = has_any or cand[j]
            else:
                has_any = softmax_row(scores[bb, i], cand, w)
            consensus = _weighted_row(w, values) if has_any else xi
            if gfm:
                track = gain[i] * (clean_value(ref[bb, m]) - xi) if gain[i] > 0 else 0.0
                out = (1.0 - c) * xi + c * consensus + c * track
            elif kind == TRADITIONAL:
                out = s[bb, i, m] + c * (consensus - xi)
            else:  # the projection on X_i (NaN stays NaN, as np.clip)
                out = (1.0 - c) * xi + c * consensus
                if out < lo[i, m]:
                    out = lo[i, m]
                if out > hi[i, m]:
                    out = hi[i, m]
            s_next[bb, i, m] = out
            for j in range(n):
                weights[bb, i, j, m] = w[j]


@numba.njit(cache=True)
def _scratch(n):  # pragma: no cover (compiled)
    """The per-row work arrays of :func:`_step_row`: values, cand, active, w, w_all, keys."""
    return (np.empty(n), np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_), np.empty(n),
            np.empty(n), np.empty(n))


@numba.njit(cache=True)
def _step_kernel(consts, x, s, recv, scores, nbr_active, ref):  # pragma: no cover (compiled)
    """The protocol step of every row; see :func:`step`."""
    b, n = x.shape[0], x.shape[1]
    s_next = np.empty((b, n, 2))
    weights = np.empty((b, n, n, 2))
    scratch = _scratch(n)
    for bb in range(b):
        _step_row(consts, x, s, recv, scores, nbr_active, ref, bb, scratch, s_next, weights)
    return s_next, weights


@numba.njit(cache=True)
def _advance_kernel(consts, x, s, recv, scores, nbr_active, ref, x_pcc,
                    a_pcc):  # pragma: no cover (compiled)
    """Per row: the protocol step, ref(k+1) from x(k) and the activation flags of s(k+1) (all
    ones without an activation); also |N0|. See :func:`advance`."""
    pinned, tol, activate = consts[9:]
    is_gfm, lo, hi = consts[5], consts[6], consts[7]
    b, n = x.shape[0], x.shape[1]
    s_next = np.empty((b, n, 2))
    weights = np.empty((b, n, n, 2))
    ref_next = np.empty((b, 2))
    act = np.ones((b, n, 2))
    scratch = _scratch(n)
    for bb in range(b):
        _step_row(consts, x, s, recv, scores, nbr_active, ref, bb, scratch, s_next, weights)
        reference_row(x, x_pcc, a_pcc, pinned, bb, ref_next)
        if activate:
            activation_row(s_next, bb, lo, hi, tol, is_gfm, act)
    return s_next, weights, ref_next, act, pinned_count(pinned)


_NO_SCORES = np.zeros((1, 1, 1))


def step(
    params: ProtocolParams,
    x: np.ndarray,
    s: np.ndarray,
    recv: np.ndarray,
    scores: np.ndarray,
    nbr_active: np.ndarray,
    ref: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One secondary step: next commanded setpoint increments s(k+1) (B, N, 2) and the weights
    (B, N, N, 2) actually applied to the neighbour values (for logging).

    x (B, N, 2) measured increments; s (B, N, 2) currently commanded ones (used by
    ``traditional`` GFLs only); recv (B, N, N, 2); scores (B, N, N) attention scores (ignored by
    ``wmsr`` and ``median``); nbr_active (B, N, N, 2) j's activation flags as received by i;
    ref (B, 2) the SCADA reference Delta x^ref(k) (eq. ref_update). GFL: eq. ctrl_gfl; GFM: eq.
    ctrl_gfm; see the module docstring for each kind.
    """
    consts = params.packed
    kind = consts[0]
    x = np.ascontiguousarray(x, dtype=float)
    b, n = x.shape[0], params.n
    if x.shape != (b, n, 2):
        raise ValueError(f"x must have shape (B, {n}, 2), got {x.shape}")
    s = _full(s, (b, n, 2), float) if kind == TRADITIONAL else x
    scores = _full(scores, (b, n, n), float) if kind in (RHPC, TRADITIONAL) else _NO_SCORES
    return _step_kernel(consts, x, s, _full(recv, (b, n, n, 2), float), scores,
                        _full(nbr_active, (b, n, n, 2), float), _full(ref, (b, 2), float))


def _full(a, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """``a`` as a C-contiguous array of ``shape`` (broadcast, copied only if needed)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return a if a.shape == shape else np.ascontiguousarray(np.broadcast_to(a, shape))


@numba.njit(cache=True)
def pinned_count(pinned) -> int:  # pragma: no cover (compiled)
    """|N0|."""
    n0 = 0
    for i in range(pinned.shape[0]):
        n0 += 1 if pinned[i] else 0
    return n0


@numba.njit(cache=True)
def reference_row(x, x_pcc, a_pcc, pinned, bb, out):  # pragma: no cover (compiled)
    """Row bb of :func:`reference_update` into out (B, 2)."""
    n0 = pinned_count(pinned)
    on = a_pcc[bb] > 0.5
    for m in range(2):
        total = 0.0
        for i in range(x.shape[1]):
            if pinned[i]:
                total += x[bb, i, m]
        total += clean_value(x_pcc[bb, m]) if on else 0.0
        out[bb, m] = total / (n0 + (1.0 if on else 0.0))


@numba.njit(cache=True)
def _reference_kernel(x, x_pcc, a_pcc, pinned):  # pragma: no cover (compiled)
    out = np.empty((x.shape[0], 2))
    for bb in range(x.shape[0]):
        reference_row(x, x_pcc, a_pcc, pinned, bb, out)
    return out, pinned_count(pinned)


def reference_update(
    x: np.ndarray, x_pcc: np.ndarray, a_pcc: np.ndarray, pinned: np.ndarray
) -> np.ndarray:
    """SCADA reference, eq. ref_update: ref(k+1) (B, 2) =
    (sum_{i in N0} x_i(k) + A_pcc x_pcc(k)) / (|N0| + A_pcc).

    Departs from the paper's denominator |N0| + 1 (DESIGN section 3): with A_pcc = 0 (islanded,
    PCC measurement lost, or |P_pcc,sched| < min_base) the paper's form would bias the reference
    towards zero; dividing by |N0| + A_pcc keeps the fixed point. x (B, N, 2), x_pcc (B, 2) (its
    value is ignored, NaN included, where A_pcc = 0), a_pcc (B,) 0/1, pinned (N,) bool (N0).
    """
    x = np.ascontiguousarray(x, dtype=float)
    b = x.shape[0]
    a_pcc = _full(np.asarray(a_pcc, dtype=float).reshape(-1), (b,), float)
    ref, n0 = _reference_kernel(x, _full(x_pcc, (b, 2), float), a_pcc,
                                readonly(np.ascontiguousarray(pinned, dtype=bool)))
    return _defined(ref, n0)


def _defined(ref: np.ndarray, n0: int) -> np.ndarray:
    """``ref``, if the pinned set N0 (of size ``n0``) defines it."""
    if n0 == 0:
        raise ValueError("the pinned set N0 is empty: the reference is undefined")
    return ref


def advance(
    params: ProtocolParams, x: np.ndarray, s: np.ndarray, recv: np.ndarray,
    scores: np.ndarray, nbr_active: np.ndarray, ref: np.ndarray, x_pcc: np.ndarray,
    a_pcc: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The whole protocol stage of a step in one compiled call: s(k+1) and the weights
    (:func:`step`), the next SCADA reference (B, 2) from x(k) (:func:`reference_update`, x_pcc
    (B, 2), a_pcc (B,) float 0/1) and the activation flags (B, N, 2) of s(k+1)
    (:func:`activation`). The inputs are taken as the simulator holds them, float arrays at
    full shape, not broadcast or checked (:func:`step` is the checked form)."""
    s_next, weights, ref_next, act, n0 = _advance_kernel(params.packed, x, s, recv, scores,
                                                         nbr_active, ref, x_pcc, a_pcc)
    return s_next, weights, _defined(ref_next, n0), act
