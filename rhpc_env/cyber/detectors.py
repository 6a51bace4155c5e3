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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rhpc_env.config import DetectorConfig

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
    batch_shape = g.shape
    r = np.asarray(residual, dtype=float)
    if r.shape != batch_shape + (2,):
        raise ValueError(f"residual must be {batch_shape + (2,)}, got {r.shape}")
    live = np.asarray(fresh, dtype=bool) & np.broadcast_to(np.asarray(adj, dtype=bool), batch_shape)
    std = np.asarray(cfg.residual_std, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        z2 = np.sum((r / std) ** 2, axis=-1)  # overflow -> inf; inf - inf / NaN -> NaN
    z2 = np.where(np.isfinite(z2), z2, np.inf)  # every non-finite statistic is "huge"
    chi2 = live & (z2 > cfg.chi2_threshold)

    norm = np.sqrt(z2)
    with np.errstate(invalid="ignore"):
        g_next = np.where(live, np.maximum(0.0, g + norm - cfg.cusum_drift), g)
    cusum = live & (g_next > cfg.cusum_threshold)
    g_next = np.where(cusum, 0.0, g_next)  # reset after an alarm (also clears inf)

    if weights is None:
        low_count = state.low_count
        attention = np.zeros(batch_shape, dtype=bool)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != batch_shape:
            raise ValueError(f"weights must be {batch_shape}, got {w.shape}")
        low = ~(w >= cfg.attention_threshold)  # NaN counts as low
        low_count = np.where(live, np.where(low, state.low_count + 1, 0), state.low_count)
        attention = live & (low_count >= cfg.attention_steps)

    alarms = {
        "chi2": chi2,
        "cusum": cusum,
        "attention": attention,
        "any": chi2 | cusum | attention,
    }
    return DetectorState(g=g_next, low_count=low_count), alarms


def chi2_sf(x: float | np.ndarray, dof: int = 2) -> float | np.ndarray:
    """Survival function P(X > x) of a chi-square variable with an even number of dof.

    For 2k dof: exp(-x/2) sum_{i<k} (x/2)^i / i!; with 2 dof simply exp(-x/2).
    """
    if dof <= 0 or dof % 2:
        raise ValueError(f"only even dof >= 2 are supported, got {dof}")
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
    if not 0 < p_false_alarm < 1:
        raise ValueError(f"p_false_alarm must lie in (0, 1), got {p_false_alarm}")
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
