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
  exactly or about 0, never NaN. Entries where adj is False never enter (np.where masking).
* ``cfg.enabled`` False: all link scores are 0 (uniform weights, plain averaging); the features
  are still tracked.
* Initial state. :func:`init_attention` represents step k = 0 with the received values equal to
  the true ones: by default x(0) is recorded as the first past sample of every stream, the EMA
  starts at x(0) and every link's score is 0 (uniform). The first :func:`update` is then step
  k = 1.

Shapes: B batch, N nodes, W window; sigma broadcasts to (B, N, 3): a global (3,), a per-batch
(B, 3) or a per-node (B, N, 3) array (a learned defender sets it), sigma of node i applies to all
of its incoming links.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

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


def sanitize(values: np.ndarray) -> np.ndarray:
    """Finite copy of ``values``: +-inf and |v| > VALUE_CLIP to +-VALUE_CLIP, NaN to +VALUE_CLIP."""
    v = np.nan_to_num(np.asarray(values, dtype=float), nan=VALUE_CLIP, posinf=VALUE_CLIP,
                      neginf=-VALUE_CLIP)
    return np.clip(v, -VALUE_CLIP, VALUE_CLIP)


def link_values(recv: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N, 2) sanitised received values on links, 0 where adj is False."""
    return np.where(np.asarray(adj, dtype=bool)[None, :, :, None], sanitize(recv), 0.0)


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


def broadcast_sigma(sigma: np.ndarray | tuple[float, ...], b: int, n: int) -> np.ndarray:
    """(B, N, 3) sensitivities from a (3,), per-batch (B, 3) or per-node (B, N, 3) array.

    A 2-D sigma is always read as per-batch (B, 3). Sigma must be finite and >= 0.
    """
    sig = np.asarray(sigma, dtype=float)
    if sig.ndim == 2:
        sig = sig[:, None, :]
    try:
        sig = np.broadcast_to(sig, (b, n, 3))
    except ValueError as err:
        raise ValueError(
            f"sigma of shape {np.shape(sigma)} does not broadcast to (B, N, 3) = {(b, n, 3)}"
        ) from err
    if not np.all(np.isfinite(sig)) or np.any(sig < 0):
        raise ValueError("sigma must be finite and >= 0")
    return sig


def _moving_average(hist: np.ndarray, count: int, current: np.ndarray) -> np.ndarray:
    return hist[:count].mean(axis=0) if count > 0 else current


def link_distances(
    state: AttentionState, recv: np.ndarray, own_x: np.ndarray, adj: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-scale distances (B, N, N, 3) ||r^(s)_ij - r^(s)_i||, and the new EMAs (link, own).

    ``recv`` values are sanitised and zeroed off the links first; off-link distances are 0.
    """
    adj = np.asarray(adj, dtype=bool)
    v = link_values(recv, adj)
    own = sanitize(own_x)
    ema = (1.0 - gamma) * state.recv_ema + gamma * v
    own_ema = (1.0 - gamma) * state.own_ema + gamma * own
    link_feats = (v, _moving_average(state.recv_hist, state.count, v), ema)
    own_feats = (own, _moving_average(state.own_hist, state.count, own), own_ema)
    pairs = zip(link_feats, own_feats, strict=True)
    dist = np.stack([_norm2(rl - ro[:, :, None, :]) for rl, ro in pairs], axis=-1)
    dist = np.where(adj[None, :, :, None], dist, 0.0)
    return dist, ema, own_ema


def _norm2(d: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (P, Q) without overflow."""
    return np.hypot(d[..., 0], d[..., 1])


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
    adj = np.asarray(adj, dtype=bool)
    if cfg.window != state.window:
        raise ValueError(f"cfg.window = {cfg.window} but the state was built with {state.window}")
    b, n = state.own_ema.shape[:2]
    dist, ema, own_ema = link_distances(state, recv, own_x, adj, cfg.gamma)
    if cfg.enabled:
        sig = broadcast_sigma(sigma, b, n)
        with np.errstate(over="ignore", invalid="ignore"):
            total = np.einsum("bijs,bis->bij", np.minimum(dist, SCORE_CLIP), sig)
        new_scores = -np.minimum(np.nan_to_num(total, nan=SCORE_CLIP), SCORE_CLIP)
    else:
        new_scores = np.zeros((b, n, n))
    held = np.where(np.asarray(fresh, dtype=bool), new_scores, state.scores)
    scores = np.where(adj[None], held, -np.inf)

    w = state.window
    recv_hist = state.recv_hist.copy()
    own_hist = state.own_hist.copy()
    recv_hist[state.pos] = link_values(recv, adj)
    own_hist[state.pos] = sanitize(own_x)
    new_state = replace(
        state,
        recv_hist=recv_hist,
        own_hist=own_hist,
        count=min(state.count + 1, w),
        pos=(state.pos + 1) % w,
        recv_ema=ema,
        own_ema=own_ema,
        scores=scores,
    )
    return new_state, scores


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
    mask = np.broadcast_to(np.asarray(mask, dtype=bool), scores.shape)
    s = np.nan_to_num(scores, nan=-SCORE_CLIP, posinf=SCORE_CLIP, neginf=-SCORE_CLIP)
    s = np.where(mask, np.clip(s, -SCORE_CLIP, SCORE_CLIP), -np.inf)
    has_any = mask.any(axis=axis)
    row_max = np.where(has_any, s.max(axis=axis), 0.0)
    e = np.where(mask, np.exp(s - np.expand_dims(row_max, axis)), 0.0)
    denom = e.sum(axis=axis, keepdims=True)
    weights = np.where(mask, e / np.where(denom > 0, denom, 1.0), 0.0)
    return weights, has_any


def attention_weights(scores: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """(B, N, N) weights a_ij: the softmax of the scores over each node's neighbours."""
    return masked_softmax(scores, np.asarray(adj, dtype=bool)[None])[0]
