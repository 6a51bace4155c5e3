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
:mod:`rhpc_env.control.attention`), and excluded entries are removed by np.where, never by
multiplying with 0, so every output is finite even under an injection of 1e12 or inf.

X_i is the box of eq. (constraints) in x-units from the base setpoints passed in (the tertiary
dispatch may differ from the table); GFM units have X_i = R^2 (the paper's assumption), whatever
limits the config gives them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.control.attention import link_values, masked_softmax, sanitize

ProtocolKind = Literal["rhpc", "traditional", "wmsr", "median"]
KINDS: tuple[str, ...] = ("rhpc", "traditional", "wmsr", "median")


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


def activation(state: np.ndarray, params: ProtocolParams) -> np.ndarray:
    """(B, N, 2) float 0/1, eq. activation: a^ac_{j,m} = 0 while GFL j's state lies within
    ``boundary_tol`` of the boundary of X_j in dimension m, else 1; always 1 for GFMs, and all
    ones for the ``traditional`` protocol (no activation)."""
    state = np.asarray(state, dtype=float)
    if params.kind == "traditional":
        return np.ones_like(state)
    tol = params.boundary_tol
    on_boundary = (state <= params.lo + tol) | (state >= params.hi - tol)
    return np.where(params.is_gfm[None, :, None] | ~on_boundary, 1.0, 0.0)


def neighbour_activation(act: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N, 2): the flags a^ac_j as i receives them over a fault-free link, 0 off adj."""
    act = np.asarray(act, dtype=float)
    return np.where(np.asarray(adj, dtype=bool)[None, :, :, None], act[:, None, :, :], 0.0)


def wmsr_weights(
    values: np.ndarray, x: np.ndarray, cand: np.ndarray, f: int
) -> tuple[np.ndarray, np.ndarray]:
    """W-MSR (LeBlanc et al. 2013) as weights: uniform over the candidates that survive trimming.

    values (B, N, N, 2) finite, x (B, N, 2) own states, cand (B, N, N, 2) bool candidates. Drops
    the min(F, #above) largest values strictly above x_i and the min(F, #below) smallest strictly
    below it. Returns weights (B, N, N, 2) and has_any (B, N, 2) (some candidate survived).
    """
    xi = x[:, :, None, :]
    above = cand & (values > xi)
    below = cand & (values < xi)
    rank_above = _ranks(np.where(above, -values, np.inf))
    rank_below = _ranks(np.where(below, values, np.inf))
    keep = cand & ~((above & (rank_above < f)) | (below & (rank_below < f)))
    count = keep.sum(axis=2, keepdims=True)
    weights = np.where(keep, 1.0 / np.maximum(count, 1), 0.0)
    return weights, count[:, :, 0, :] > 0


def _ranks(key: np.ndarray) -> np.ndarray:
    """Ascending rank of each entry along the neighbour axis (ties by index)."""
    order = np.argsort(key, axis=2, kind="stable")
    ranks = np.empty_like(order)
    np.put_along_axis(ranks, order, np.arange(key.shape[2])[None, None, :, None], axis=2)
    return ranks


def median_weights(values: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The median of the candidates as weights: 1 on the middle value (odd count), 1/2 on each
    of the two middle values (even count). Returns weights (B, N, N, 2) and has_any (B, N, 2)."""
    order = np.argsort(np.where(cand, values, np.inf), axis=2, kind="stable")
    count = cand.sum(axis=2, keepdims=True)
    lo_idx = np.take_along_axis(order, np.maximum((count - 1) // 2, 0), axis=2)
    hi_idx = np.take_along_axis(order, count // 2, axis=2)
    j = np.arange(values.shape[2])[None, None, :, None]
    weights = 0.5 * ((j == lo_idx).astype(float) + (j == hi_idx).astype(float))
    has_any = count[:, :, 0, :] > 0
    return np.where(has_any[:, :, None, :], weights, 0.0), has_any


def weighted_sum(weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(B, N, 2) sum_j w_ij x~_ij with entries of zero weight excluded by masking."""
    return np.where(weights > 0, weights * values, 0.0).sum(axis=2)


def _consensus_weights(
    params: ProtocolParams,
    values: np.ndarray,
    x: np.ndarray,
    scores: np.ndarray,
    nbr_active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Weights (B, N, N, 2) of the neighbour term and has_any (B, N, 2) for every node."""
    link = np.broadcast_to(params.adj[None, :, :, None], values.shape)
    active = link & (np.nan_to_num(np.asarray(nbr_active, dtype=float)) > 0.5)
    gfm = params.is_gfm[None, :, None, None]
    gfm_cand = link if params.kind == "traditional" else active
    cand = np.where(gfm, gfm_cand, link)
    if params.kind == "wmsr":
        return wmsr_weights(values, x, cand, params.wmsr_f)
    if params.kind == "median":
        return median_weights(values, cand)
    scores4 = np.broadcast_to(np.asarray(scores, dtype=float)[..., None], values.shape)
    if params.kind == "rhpc" and not params.renormalise:
        w_all, _ = masked_softmax(scores4, link)
        weights = np.where(gfm & ~active, 0.0, w_all)
        return weights, cand.any(axis=2)
    return masked_softmax(scores4, cand)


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
    if params.kind not in KINDS:
        raise ValueError(f"unknown protocol {params.kind!r}; kinds are {list(KINDS)}")
    x = np.asarray(x, dtype=float)
    values = link_values(recv, params.adj)
    weights, has_any = _consensus_weights(params, values, x, scores, nbr_active)
    consensus = np.where(has_any, weighted_sum(weights, values), x)
    c = params.c
    b = params.b[None, :, None]
    tracking = np.where(b > 0, b * (sanitize(np.asarray(ref, dtype=float))[:, None, :] - x), 0.0)
    gfm_next = (1.0 - c) * x + c * consensus + c * tracking
    if params.kind == "traditional":
        gfl_next = np.asarray(s, dtype=float) + c * (consensus - x)
    else:
        gfl_next = np.clip((1.0 - c) * x + c * consensus, params.lo, params.hi)
    s_next = np.where(params.is_gfm[None, :, None], gfm_next, gfl_next)
    return s_next, weights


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
    x = np.asarray(x, dtype=float)
    pinned = np.asarray(pinned, dtype=bool)
    n0 = int(pinned.sum())
    if n0 == 0:
        raise ValueError("the pinned set N0 is empty: the reference is undefined")
    on = np.asarray(a_pcc, dtype=float).reshape(-1) > 0.5
    pcc = np.where(on[:, None], sanitize(np.asarray(x_pcc, dtype=float)), 0.0)
    total = x[:, pinned, :].sum(axis=1) + pcc
    return total / (n0 + on.astype(float))[:, None]
