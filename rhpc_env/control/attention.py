"""Multi-scale attention of the RHPC protocol (paper eq. attention_weight), batched over B.

For every link (i, j), adj[i, j] = True when node i receives from node j, three features of the
stream x~_ij that node i uses for neighbour j are kept, together with the same three features of
node i's own state x_i:

* s = 1, instantaneous: r^(1)_ij(k) = x~_ij(k);
* s = 2, moving average over the W *past* samples: r^(2)_ij(k) = mean_{m=1..W} x~_ij(k - m)
  (the paper's m = 1..W: the current sample is excluded). Before W past samples exist the mean
  runs over those that exist; with none at all (``include_initial=False`` at the first update) it
  is the current value;
* s = 3, exponential average: r^(3)_ij(k) = (1 - gamma) r^(3)_ij(k - 1) + gamma x~_ij(k).

The score of a link is score_ij = -sum_s sigma_s ||r^(s)_ij - r^(s)_i||_2 (norm over P, Q), and
the attention weight a_ij = softmax_j(score_ij) over node i's neighbours (:func:`masked_softmax`,
log-sum-exp stable).

Choices (see also the README's "Modelling choices"):

* Lost packets. The paper's Algorithm 1 keeps "a_ij(k) = a_ij(k-1)" for a link whose packet was
  lost. Here the link's *score* is held (``fresh`` False), and the softmax is recomputed over the
  row, so the row still sums to one when the other links' scores change. The features of a lost
  link are still updated with the value the controller uses for it (the predictor's estimate,
  already in ``recv``): the feature streams stay aligned with what enters the consensus.
* Unbounded injections. Values entering the features are sanitised: +-inf and values beyond
  +-``VALUE_CLIP`` are clipped to +-``VALUE_CLIP`` (1e15) and NaN is mapped to +``VALUE_CLIP``
  (maximally suspicious); the summed distance is clipped at ``SCORE_CLIP`` (1e30). An injection of
  1e12 (or inf) thus gives a hugely negative, finite score and, after the softmax, a weight of
  exactly or about 0, never NaN. Entries where adj is False never enter (they are skipped).
* ``cfg.enabled`` False: all link scores are 0 (uniform weights, plain averaging); the features
  are still tracked.
* Initial state. :func:`init_attention` represents step k = 0 with the received values equal to
  the true ones: by default x(0) is recorded as the first past sample of every stream, the EMA
  starts at x(0) and every link's score is 0 (uniform). The first :func:`update` is then step
  k = 1.

Implementation: :func:`update` is one compiled kernel (numba) over (batch, receiver, sender),
one streaming pass over the ring buffers (the moving averages, summed in slot order, and the
copy of the rings into the new state); the scalar rules (:func:`clean_value`,
:func:`softmax_row`) are shared with :mod:`rhpc_env.control.protocols`.

Shapes: B batch, N nodes, W window; sigma broadcasts to (B, N, 3): a global (3,), a per-batch
(B, 3) or a per-node (B, N, 3) array (a learned defender sets it), sigma of node i applies to all
of its incoming links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba
import numpy as np

from rhpc_env.arrays import readonly
from rhpc_env.config import AttentionConfig

VALUE_CLIP = 1e15
SCORE_CLIP = 1e30


@dataclass(frozen=True)
class AttentionState:
    """Batched attention memory.

    ``recv_hist`` (W, B, N, N, 2) and ``own_hist`` (W, B, N, 2) are ring buffers of past values;
    slots 0..count-1 are filled, ``pos`` is the next slot to write. ``recv_ema`` (B, N, N, 2) and
    ``own_ema`` (B, N, 2) are r^(3) at the last step; ``scores`` (B, N, N) the last scores
    (-inf where adj is False). Arrays are never modified in place: :func:`update` returns a new
    state.
    """

    recv_hist: np.ndarray
    own_hist: np.ndarray
    count: int
    pos: int
    recv_ema: np.ndarray
    own_ema: np.ndarray
    scores: np.ndarray

    @property
    def window(self) -> int:
        return self.recv_hist.shape[0]


# Compiled kernels (numba). The scalar helpers below are the one implementation of each rule;
# the array functions of this module and of :mod:`rhpc_env.control.protocols` call them.


@numba.njit(cache=True)
def clean_value(v: float) -> float:  # pragma: no cover (compiled)
    """One value as :func:`sanitize` maps it: NaN -> +VALUE_CLIP, else clipped to +-VALUE_CLIP."""
    if v != v:
        return VALUE_CLIP
    if v > VALUE_CLIP:
        return VALUE_CLIP
    if v < -VALUE_CLIP:
        return -VALUE_CLIP
    return v


@numba.njit(cache=True)
def _sanitize_flat(values):  # pragma: no cover (compiled)
    out = np.empty_like(values)
    for k in range(values.size):
        out[k] = clean_value(values[k])
    return out


def sanitize(values: np.ndarray) -> np.ndarray:
    """Finite copy of ``values``: +-inf and |v| > VALUE_CLIP to +-VALUE_CLIP, NaN to +VALUE_CLIP."""
    v = np.asarray(values, dtype=float)
    return _sanitize_flat(np.ascontiguousarray(v).reshape(-1)).reshape(v.shape)


def neighbour_values(x: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N, 2) true values x_j on every link (i, j), 0 where adj is False (no attack)."""
    x = np.asarray(x, dtype=float)
    return np.where(np.asarray(adj, dtype=bool)[None, :, :, None], x[:, None, :, :], 0.0)


def init_attention(
    x0: np.ndarray,
    adj: np.ndarray,
    cfg: AttentionConfig,
    include_initial: bool = True,
    fill: bool = False,
) -> AttentionState:
    """Attention memory at k = 0 from the initial increments x0 (B, N, 2), received = true values.

    With ``include_initial`` x0 is the first past sample of the moving average (the first
    :func:`update` is step k = 1); without, the buffers start empty and the first update's moving
    average is its current value. With ``fill`` every one of the W past samples is x0 (the streams
    are taken to have rested at x0 before the episode): rows of such states can be reset one by
    one (:func:`reset_rows`), as a vector env needs. The EMA starts at x0; link scores at 0.
    """
    own = sanitize(x0)
    if own.ndim != 3 or own.shape[2] != 2:
        raise ValueError(f"x0 must have shape (B, N, 2), got {own.shape}")
    adj = np.asarray(adj, dtype=bool)
    b, n, _ = own.shape
    w = int(cfg.window)
    recv0 = neighbour_values(own, adj)
    recv_hist = np.zeros((w, b, n, n, 2))
    own_hist = np.zeros((w, b, n, 2))
    count = 0
    if fill:
        recv_hist[:] = recv0
        own_hist[:] = own
        count = w
    elif include_initial:
        recv_hist[0] = recv0
        own_hist[0] = own
        count = 1
    scores = np.where(adj[None], 0.0, -np.inf) * np.ones((b, 1, 1))
    return AttentionState(recv_hist, own_hist, count, count % w, recv0, own.copy(), scores)


def reset_rows(state: AttentionState, mask: np.ndarray, fresh: AttentionState) -> AttentionState:
    """``state`` with the batch rows where ``mask`` (B,) taken from ``fresh`` (both built with
    ``fill=True``, so their ring buffers are full and share count and position)."""
    if state.count != state.window or fresh.count != fresh.window:
        raise ValueError("reset_rows needs states built with fill=True")
    m = np.asarray(mask, dtype=bool)
    recv_hist = state.recv_hist.copy()
    own_hist = state.own_hist.copy()
    recv_hist[:, m] = fresh.recv_hist[:, m]
    own_hist[:, m] = fresh.own_hist[:, m]

    def rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)

    return replace(
        state, recv_hist=recv_hist, own_hist=own_hist,
        recv_ema=rows(state.recv_ema, fresh.recv_ema), own_ema=rows(state.own_ema, fresh.own_ema),
        scores=rows(state.scores, fresh.scores),
    )


def _sigma_rows(sigma: np.ndarray | tuple[float, ...], b: int, n: int) -> np.ndarray:
    """sigma as a C-contiguous (Bs, Ns, 3) array, Bs in {1, B} and Ns in {1, N}, that broadcasts
    to (B, N, 3) as :func:`broadcast_sigma` reads it (shape checked, values not)."""
    sig = np.ascontiguousarray(sigma, dtype=float)
    if sig.shape == (3,):  # the common cases: global, per batch
        return sig[None, None]
    if sig.shape == (b, 3):
        return sig[:, None]
    if sig.ndim == 2:
        sig = sig[:, None, :]
    shape = (1,) * (3 - sig.ndim) + sig.shape
    if sig.ndim > 3 or any(d not in (1, t) for d, t in zip(shape, (b, n, 3), strict=True)):
        raise ValueError(
            f"sigma of shape {np.shape(sigma)} does not broadcast to (B, N, 3) = {(b, n, 3)}")
    sig = sig.reshape(shape)
    if shape[2] != 3:
        sig = np.broadcast_to(sig, shape[:2] + (3,))
    return np.ascontiguousarray(sig)


@numba.njit(cache=True)
def _sigma_ok(sig) -> bool:  # pragma: no cover (compiled)
    for v in sig.flat:
        if not (0.0 <= v < np.inf):
            return False
    return True


def broadcast_sigma(sigma: np.ndarray | tuple[float, ...], b: int, n: int) -> np.ndarray:
    """(B, N, 3) sensitivities from a (3,), per-batch (B, 3) or per-node (B, N, 3) array.

    A 2-D sigma is always read as per-batch (B, 3). Sigma must be finite and >= 0.
    """
    sig = _sigma_rows(sigma, b, n)
    if not _sigma_ok(sig):
        raise ValueError("sigma must be finite and >= 0")
    return np.broadcast_to(sig, (b, n, 3))


@numba.njit(cache=True)
def _ring_means(hist, count, copy):  # pragma: no cover (compiled)
    """The moving average of the ``count`` filled slots of a ring buffer hist (W, ...), summed in
    slot order (flat, (size,); garbage when count = 0), copying the ring into ``copy`` on the
    way: one streaming pass over the slots."""
    w = hist.shape[0]
    h2 = hist.reshape(w, -1)
    size = h2.shape[1]
    c2 = copy.reshape(w, -1)
    mean = h2[0].copy()
    for h in range(w):
        c2[h] = h2[h]
        if 0 < h < count:
            for q in range(size):
                mean[q] += h2[h, q]
    if count > 0:
        for q in range(size):
            mean[q] /= count
    return mean


@numba.njit(cache=True)
def _features(values, mean, ema, count, gamma, out):  # pragma: no cover (compiled)
    """The three features (rows s = 1, 2, 3; columns P, Q) of one stream into ``out`` from its
    sanitised values (2,): the value, the moving average of the past samples (the value itself
    when there are none) and the new EMA (1 - gamma) r3 + gamma value."""
    for m in range(2):
        v = values[m]
        out[0, m] = v
        out[1, m] = mean[m] if count > 0 else v
        out[2, m] = (1.0 - gamma) * ema[m] + gamma * v


@numba.njit(cache=True)
def _distance(link, own, s) -> float:  # pragma: no cover (compiled)
    """||r^(s)_ij - r^(s)_i||_2 over (P, Q). The features are sanitised (|.| <= VALUE_CLIP =
    1e15), so the squares cannot overflow (<= 8e30) and the plain formula serves (within an ulp
    of hypot, and several times faster)."""
    dp, dq = link[s, 0] - own[s, 0], link[s, 1] - own[s, 1]
    return math.sqrt(dp * dp + dq * dq)


@numba.njit(cache=True)
def _attention_kernel(recv, own_x, fresh, adj, recv_hist, own_hist, count, pos, recv_ema,
                      own_ema, old_scores, sig, enabled, gamma, weights):  # pragma: no cover
    """One attention step for every link; see :func:`update`. Returns ok (sigma valid), the new
    ring buffers, EMAs and the scores; writes the attention weights (:func:`attention_weights`
    of the scores) into ``weights`` (B, N, N) unless it is empty."""
    b, n = own_x.shape[0], own_x.shape[1]
    ok = _sigma_ok(sig) if enabled else True
    new_recv_hist = np.empty_like(recv_hist)
    new_own_hist = np.empty_like(own_hist)
    ema = np.empty_like(recv_ema)
    new_own_ema = np.empty_like(own_ema)
    scores = np.empty((b, n, n))
    if not ok:
        return ok, new_recv_hist, new_own_hist, ema, new_own_ema, scores
    link_mean = _ring_means(recv_hist, count, new_recv_hist).reshape(b, n, n, 2)
    own_mean = _ring_means(own_hist, count, new_own_hist).reshape(b, n, 2)
    link = np.empty((3, 2))
    own = np.empty((3, 2))
    v = np.empty(2)
    per_batch, per_node = sig.shape[0] > 1, sig.shape[1] > 1
    for bb in range(b):
        for i in range(n):
            for m in range(2):
                v[m] = clean_value(own_x[bb, i, m])
            _features(v, own_mean[bb, i], own_ema[bb, i], count, gamma, own)
            for m in range(2):
                new_own_ema[bb, i, m] = own[2, m]
                new_own_hist[pos, bb, i, m] = own[0, m]
            sig_i = sig[bb if per_batch else 0, i if per_node else 0]
            for j in range(n):
                on = adj[i, j]
                for m in range(2):
                    v[m] = clean_value(recv[bb, i, j, m]) if on else 0.0
                _features(v, link_mean[bb, i, j], recv_ema[bb, i, j], count, gamma, link)
                for m in range(2):
                    ema[bb, i, j, m] = link[2, m]
                    new_recv_hist[pos, bb, i, j, m] = link[0, m]
                if not on:
                    scores[bb, i, j] = -np.inf
                    continue
                if not fresh[bb, i, j]:
                    scores[bb, i, j] = old_scores[bb, i, j]  # lost packet: the score is held
                elif enabled:
                    total = 0.0
                    for s in range(3):
                        total += min(_distance(link, own, s), SCORE_CLIP) * sig_i[s]
                    scores[bb, i, j] = -(total if total < SCORE_CLIP else SCORE_CLIP)  # NaN too
                else:
                    scores[bb, i, j] = 0.0
            if weights.size > 0:
                softmax_row(scores[bb, i], adj[i], weights[bb, i])
    return ok, new_recv_hist, new_own_hist, ema, new_own_ema, scores


def _check_update_args(state: AttentionState, recv, own_x, fresh, adj):
    recv = np.ascontiguousarray(recv, dtype=float)
    own_x = np.ascontiguousarray(own_x, dtype=float)
    fresh = np.ascontiguousarray(fresh, dtype=bool)
    adj = readonly(np.ascontiguousarray(adj, dtype=bool))
    links = state.scores.shape
    if recv.shape != links + (2,) or own_x.shape != links[:2] + (2,) or adj.shape != links[1:]:
        raise ValueError(f"expected recv {links + (2,)}, own_x {links[:2] + (2,)} and adj "
                         f"{links[1:]}, got {recv.shape}, {own_x.shape} and {adj.shape}")
    if fresh.shape != links:
        fresh = np.ascontiguousarray(np.broadcast_to(fresh, links))
    return recv, own_x, fresh, adj


_NO_SIGMA = np.zeros((1, 1, 3))
_NO_WEIGHTS = np.zeros((0, 0, 0))


def _rings(state: AttentionState) -> tuple:
    return (np.ascontiguousarray(state.recv_hist), np.ascontiguousarray(state.own_hist),
            state.count, state.pos)


def update(
    state: AttentionState,
    recv: np.ndarray,
    own_x: np.ndarray,
    fresh: np.ndarray,
    adj: np.ndarray,
    cfg: AttentionConfig,
    sigma: np.ndarray | tuple[float, ...],
) -> tuple[AttentionState, np.ndarray]:
    """One attention step (eq. attention_weight): the new state and the scores (B, N, N).

    recv (B, N, N, 2): the value node i uses for neighbour j (received, injected or predicted);
    own_x (B, N, 2): node i's own state; fresh (B, N, N) bool: a new packet arrived (else the
    link's previous score is held); sigma: see :func:`broadcast_sigma`. Scores are
    -sum_s sigma_s ||r^(s)_ij - r^(s)_i||, finite (>= -SCORE_CLIP) on links, -inf off them.
    """
    return _update(state, recv, own_x, fresh, adj, cfg, sigma, _NO_WEIGHTS)


def update_with_weights(
    state: AttentionState,
    recv: np.ndarray,
    own_x: np.ndarray,
    fresh: np.ndarray,
    adj: np.ndarray,
    cfg: AttentionConfig,
    sigma: np.ndarray | tuple[float, ...],
) -> tuple[AttentionState, np.ndarray, np.ndarray]:
    """:func:`update` and :func:`attention_weights` of its scores in one pass: the new state,
    the scores and the weights (B, N, N)."""
    weights = np.empty(state.scores.shape)
    new_state, scores = _update(state, recv, own_x, fresh, adj, cfg, sigma, weights)
    return new_state, scores, weights


def _update(state, recv, own_x, fresh, adj, cfg, sigma, weights):
    if cfg.window != state.window:
        raise ValueError(f"cfg.window = {cfg.window} but the state was built with {state.window}")
    recv, own_x, fresh, adj = _check_update_args(state, recv, own_x, fresh, adj)
    b, n = own_x.shape[:2]
    sig = _sigma_rows(sigma, b, n) if cfg.enabled else _NO_SIGMA
    ok, recv_hist, own_hist, ema, own_ema, scores = _attention_kernel(
        recv, own_x, fresh, adj, *_rings(state), state.recv_ema, state.own_ema, state.scores,
        sig, bool(cfg.enabled), float(cfg.gamma), weights)
    if not ok:
        raise ValueError("sigma must be finite and >= 0")
    new_state = AttentionState(
        recv_hist=recv_hist, own_hist=own_hist, count=min(state.count + 1, state.window),
        pos=(state.pos + 1) % state.window, recv_ema=ema, own_ema=own_ema, scores=scores)
    return new_state, scores


@numba.njit(cache=True)
def softmax_row(scores, mask, out) -> bool:  # pragma: no cover (compiled)
    """Masked softmax of one row (n,) into ``out`` (n,); returns whether the mask has an entry.

    Scores on the mask: NaN -> -SCORE_CLIP, +-inf -> +-SCORE_CLIP, clipped to +-SCORE_CLIP; the
    row maximum is subtracted before the exponential; entries off the mask get 0.
    """
    n = out.shape[0]
    has_any = False
    row_max = -np.inf
    for j in range(n):
        if mask[j]:
            s = scores[j]
            s = -SCORE_CLIP if s != s else min(max(s, -SCORE_CLIP), SCORE_CLIP)
            out[j] = s
            has_any = True
            row_max = max(row_max, s)
    if not has_any:
        row_max = 0.0
    denom = 0.0
    for j in range(n):
        e = math.exp(out[j] - row_max) if mask[j] else 0.0
        out[j] = e
        denom += e
    if not denom > 0:
        denom = 1.0
    for j in range(n):
        out[j] = out[j] / denom if mask[j] else 0.0
    return has_any


@numba.njit(cache=True)
def _softmax_rows(scores, mask):  # pragma: no cover (compiled)
    """Row-wise :func:`softmax_row` of scores (R, n); mask (Rm, n) with R % Rm == 0 serves row
    r with its row r % Rm."""
    rows, rm = scores.shape[0], mask.shape[0]
    weights = np.empty(scores.shape)
    has_any = np.empty(rows, dtype=np.bool_)
    for r0 in range(0, rows, rm):
        for q in range(rm):
            has_any[r0 + q] = softmax_row(scores[r0 + q], mask[q], weights[r0 + q])
    return weights, has_any


def masked_softmax(
    scores: np.ndarray, mask: np.ndarray, axis: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Softmax of ``scores`` over the neighbour axis restricted to ``mask`` (log-sum-exp stable).

    scores (B, N, N) or (B, N, N, 2) and a mask of the same (or broadcastable) shape. Returns the
    weights (same shape; 0 off the mask, rows summing to 1 where the row has a True entry, all 0
    otherwise) and ``has_any`` (B, N) or (B, N, 2). Scores that are NaN or +-inf on the mask are
    treated as -SCORE_CLIP / +-SCORE_CLIP, so no NaN can come out.
    """
    scores = np.asarray(scores, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    axis = axis % scores.ndim
    shape = scores.shape
    n = shape[axis] if scores.ndim else 1
    trailing = mask.shape[next((k for k, d in enumerate(mask.shape) if d != 1), mask.ndim):]
    if axis == scores.ndim - 1 and trailing == shape[len(shape) - len(trailing):] and (
            len(trailing) > 0 and mask.ndim <= scores.ndim):
        # the common case: softmax over the last axis, the mask repeating over leading axes
        s2 = np.ascontiguousarray(scores).reshape(-1, n)
        m2 = readonly(np.ascontiguousarray(mask).reshape(-1, n))
        weights, has_any = _softmax_rows(s2, m2)
        return weights.reshape(shape), has_any.reshape(shape[:-1])
    mask = np.broadcast_to(mask, shape)
    s2 = np.ascontiguousarray(np.moveaxis(scores, axis, -1))
    moved = s2.shape
    m2 = readonly(np.ascontiguousarray(np.moveaxis(mask, axis, -1)).reshape(-1, n))
    weights, has_any = _softmax_rows(s2.reshape(-1, n), m2)
    return np.moveaxis(weights.reshape(moved), -1, axis), has_any.reshape(moved[:-1])


def attention_weights(scores: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N) weights a_ij: the softmax of the scores over each node's neighbours."""
    return masked_softmax(scores, adj)[0]
