"""Batched per-link attack detectors: chi-square, CUSUM and the attention weight.

All three watch the links of a batch of B microgrids, arrays (B, N, N) indexed [b, receiver i,
sender j], and are advanced once per step by :func:`detect`. The residual is
r = received - predicted (B, N, N, 2), the packet's value minus the receiver's one-step
predictor estimate of it, normalised per dimension by ``residual_std``: z = r / std.

* chi-square: alarm when ||z||^2 = sum_m z_m^2 > ``chi2_threshold`` (2 degrees of freedom:
  under Gaussian residuals of that std the per-step false-alarm probability is
  exp(-threshold / 2), see :func:`chi2_sf` / :func:`chi2_threshold`).
* CUSUM: g <- max(0, g + ||z||_2 - ``cusum_drift``); alarm when g > ``cusum_threshold``, and g is
  reset to 0 after an alarm (standard practice: a persistent attack then raises an alarm every
  ceil(threshold / (||z|| - drift)) steps or so instead of a run of alarms, and g stays bounded).
  Note that under attack-free Gaussian residuals E||z||_2 = sqrt(pi / 2) ~ 1.25 for two
  dimensions, so a drift below that lets g creep up on noise alone.
* attention: a link whose attention weight stays under ``attention_threshold`` for
  ``attention_steps`` consecutive fresh steps alarms, at that step and every following fresh step
  while the weight stays under. A NaN weight counts as under.

Only links in ``adj`` that received a fresh packet this step are tested: on the other links (no
packet, so no residual) nothing alarms and the state (g, counter) is held, so a loss neither
resets nor advances a run. A non-finite residual (an injection of 1e12 overflows nothing, but inf
or NaN may come in) counts as infinitely large: it alarms in chi-square and CUSUM, and because
CUSUM resets on alarm the state stays finite.

:func:`detect` is one compiled kernel (numba) over the links. The thresholds are the scenario's
``detectors`` section (:class:`rhpc_env.config.DetectorConfig`, whose ranges are declared and
checked there); the helpers' arguments (``dof``, ``p_false_alarm``) are refused in the same
format (:mod:`rhpc_env.config.fields`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from rhpc_env.arrays import readonly
from rhpc_env.config.fields import Float, Int
from rhpc_env.config.schema import DetectorConfig
from rhpc_env.errors import refuse

ALARM_KINDS = ("chi2", "cusum", "attention")


@dataclass(frozen=True)
class DetectorState:
    """Detector state for B microgrids of N DGs.

    ``g``: (B, N, N) float CUSUM statistic (>= 0, finite). ``low_count``: (B, N, N) int, the
    number of consecutive fresh steps the link's attention weight has been under the threshold.
    """

    g: np.ndarray
    low_count: np.ndarray

    @classmethod
    def zeros(cls, batch: int, n: int) -> DetectorState:
        """All-zero state (episode start)."""
        return cls(g=np.zeros((batch, n, n)), low_count=np.zeros((batch, n, n), dtype=np.int64))


@numba.njit(cache=True)
def _detect_kernel(g, low_count, r, fresh, adj, weights, std, chi2_threshold, drift,
                   cusum_threshold, attention_threshold, attention_steps):  # pragma: no cover
    """The detectors on links (R, P, Q): g, low_count, fresh (R, P, Q), r (R, P, Q, 2), adj
    (Ra, P, Q) with Ra = 1 (shared) or R, weights (R, P, Q) or (0, 0, 0) for none. Returns the
    new g and counts and the alarms (4, R, P, Q): chi2, cusum, attention, any."""
    rows, n_p, n_q = g.shape
    shared = adj.shape[0] == 1
    use_weights = weights.size > 0
    g_next = np.empty(g.shape)
    count = np.empty(g.shape, dtype=np.int64)
    alarms = np.zeros((4,) + g.shape, dtype=np.bool_)
    for b in range(rows):
        for i in range(n_p):
            for j in range(n_q):
                live = fresh[b, i, j] and adj[0 if shared else b, i, j]
                z0 = r[b, i, j, 0] / std[0]
                z1 = r[b, i, j, 1] / std[1]
                z2 = z0 * z0 + z1 * z1  # overflow -> inf; inf - inf / NaN -> NaN
                if not abs(z2) < np.inf:
                    z2 = np.inf  # every non-finite statistic is "huge"
                chi2 = live and z2 > chi2_threshold
                gk = g[b, i, j]
                if live:
                    v = gk + math.sqrt(z2) - drift
                    gk = 0.0 if 0.0 >= v else v  # max(0, v), NaN propagates
                cusum = live and gk > cusum_threshold
                g_next[b, i, j] = 0.0 if cusum else gk  # reset after an alarm (also clears inf)
                c = low_count[b, i, j]
                attention = False
                if use_weights:
                    if live:  # NaN counts as low
                        c = c + 1 if not weights[b, i, j] >= attention_threshold else 0
                    attention = live and c >= attention_steps
                count[b, i, j] = c
                alarms[0, b, i, j] = chi2
                alarms[1, b, i, j] = cusum
                alarms[2, b, i, j] = attention
                alarms[3, b, i, j] = chi2 or cusum or attention
    return g_next, count, alarms


_NO_WEIGHTS = np.zeros((0, 0, 0))


def detect(
    state: DetectorState,
    residual: np.ndarray,
    fresh: np.ndarray,
    weights: np.ndarray | None,
    adj: np.ndarray,
    cfg: DetectorConfig,
) -> tuple[DetectorState, dict[str, np.ndarray]]:
    """Advance the detectors one step; returns the new state and the alarms.

    ``residual`` (B, N, N, 2): received - predicted on each link (anything where not fresh).
    ``fresh`` (B, N, N) bool: a packet arrived on the link this step. ``weights`` (B, N, N): the
    attention weights a_ij in use this step (None: no attention detector, its alarms are False;
    links without attention should get weights above the threshold, e.g. uniform 1/deg).
    ``adj`` (N, N) or (B, N, N) bool: adj[i, j] when i receives from j.

    Alarms: a dict of (B, N, N) bool arrays ``chi2``, ``cusum``, ``attention`` and ``any`` (their
    union), all False off ``adj`` and on non-fresh links. The input state is not modified.
    """
    g = state.g
    shape = g.shape
    r = np.asarray(residual, dtype=float)
    if r.shape != shape + (2,):
        raise ValueError(f"residual must be {shape + (2,)}, got {r.shape}")
    if weights is None:
        w = _NO_WEIGHTS
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != shape:
            raise ValueError(f"weights must be {shape}, got {w.shape}")
    fresh = np.asarray(fresh, dtype=bool)
    adj = np.asarray(adj, dtype=bool)
    if len(shape) != 3 or fresh.shape != shape or adj.shape not in (shape, shape[1:]):
        # any other batch shape: flat links, fresh and adj broadcast
        flat = (1, 1, -1)
        state_g, state_count, r = (g.reshape(flat), state.low_count.reshape(flat),
                                   r.reshape(flat + (2,)))
        fresh, adj = (np.broadcast_to(a, shape).reshape(flat) for a in (fresh, adj))
        w = w.reshape(flat) if w.size else w
    else:  # the usual (B, N, N) links with adj (N, N) or (B, N, N)
        state_g, state_count = g, state.low_count
        adj = adj if adj.ndim == 3 else adj[None]
    g_next, count, alarms = _detect_kernel(
        np.ascontiguousarray(state_g), np.ascontiguousarray(state_count, dtype=np.int64),
        np.ascontiguousarray(r), np.ascontiguousarray(fresh), readonly(np.ascontiguousarray(adj)),
        np.ascontiguousarray(w), _std(cfg.residual_std), cfg.chi2_threshold, cfg.cusum_drift,
        cfg.cusum_threshold, cfg.attention_threshold, cfg.attention_steps)
    if g_next.shape != shape:
        g_next, count, alarms = (g_next.reshape(shape), count.reshape(shape),
                                 alarms.reshape((4,) + shape))
    low_count = state.low_count if weights is None else count
    return DetectorState(g=g_next, low_count=low_count), {
        "chi2": alarms[0], "cusum": alarms[1], "attention": alarms[2], "any": alarms[3]}


_STD: dict[tuple[float, ...], np.ndarray] = {}


def _std(residual_std: tuple[float, float]) -> np.ndarray:
    """The (2,) float array of ``residual_std`` (cached per value: configs are immutable)."""
    key = tuple(residual_std)
    if key not in _STD:
        _STD[key] = np.asarray(key, dtype=float)
    return _STD[key]


def chi2_sf(x: float | np.ndarray, dof: int = 2) -> float | np.ndarray:
    """Survival function P(X > x) of a chi-square variable with an even number of dof.

    For 2k dof: exp(-x/2) sum_{i<k} (x/2)^i / i!; with 2 dof simply exp(-x/2).
    """
    _check_dof(dof)
    h = np.maximum(np.asarray(x, dtype=float), 0.0) / 2.0
    term = np.ones_like(h)
    total = np.ones_like(h)
    for i in range(1, dof // 2):
        term = term * h / i
        total = total + term
    out = np.exp(-h) * total
    return float(out) if out.ndim == 0 else out


def chi2_threshold(p_false_alarm: float, dof: int = 2) -> float:
    """The chi-square threshold whose per-step false-alarm probability is ``p_false_alarm``.

    With 2 dof: -2 ln(p) (p = 1e-3 gives 13.82, the default ``chi2_threshold``); other even dof by
    bisection on :func:`chi2_sf`.
    """
    Float(0, 1, low_open=True, high_open=True).check("p_false_alarm", p_false_alarm)
    _check_dof(dof)
    if dof == 2:
        return -2.0 * math.log(p_false_alarm)
    lo, hi = 0.0, 1.0
    while chi2_sf(hi, dof) > p_false_alarm:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > p_false_alarm:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _check_dof(dof: int) -> None:
    """Only an even number of degrees of freedom (>= 2) has the closed form."""
    if Int(2).check("dof", dof) % 2:
        raise refuse("dof", "an even integer >= 2", dof)


def chi2_false_alarm_prob(cfg: DetectorConfig) -> float:
    """Per-link per-step false-alarm probability of the chi-square test under Gaussian residuals
    of std ``residual_std`` (2 dof): exp(-chi2_threshold / 2)."""
    return float(chi2_sf(cfg.chi2_threshold, 2))


def cusum_steps_to_alarm(z_norm: float, cfg: DetectorConfig) -> float:
    """Fresh steps until CUSUM alarms from g = 0 under a constant normalised residual ||z||_2.

    g after n steps is n (z - drift); the alarm needs g > threshold, so n = floor(threshold /
    (z - drift)) + 1. inf when z <= drift (g never grows).
    """
    inc = z_norm - cfg.cusum_drift
    if inc <= 0:
        return math.inf
    return float(math.floor(cfg.cusum_threshold / inc) + 1)


__all__ = [
    "ALARM_KINDS",
    "DetectorState",
    "chi2_false_alarm_prob",
    "chi2_sf",
    "chi2_threshold",
    "cusum_steps_to_alarm",
    "detect",
]
