"""Metrics on recorded trajectories of a batch: batch-first arrays (B, T, ...) -> (B,) results.

Conventions: ``x`` (B, T, N, 2) standardized increments (dim 0 = P, dim 1 = Q); a time ``mask``
is (T,) or (B, T) bool selecting the steps to score (None: all), see :func:`time_mask`; DG masks
such as ``active`` (B, T, N, 2) bool select the units (None: all). A result that has nothing to
score (no masked step, no compromised link, ...) is NaN. Non-finite data propagates (an
unbounded attack that reaches the state gives an infinite band, not a silently finite one).

The paper's figures: the "error band" of the standardized increments (0.09 / 0.37 grid-connected,
0.15 islanded with RHPC), the GFM synchronisation error (< 0.036), the recovery overshoot after
t = 4 s (3.8x larger without activation) and the GFL limits.
"""

from __future__ import annotations

import numpy as np


def time_mask(
    t: np.ndarray, t_start: float | None = None, t_end: float | None = None
) -> np.ndarray:
    """(T,) bool: t_start <= t < t_end (either bound None: open), with 1e-9 s of slack."""
    t = np.asarray(t, dtype=float)
    m = np.ones(t.shape, dtype=bool)
    if t_start is not None:
        m &= t >= t_start - 1e-9
    if t_end is not None:
        m &= t < t_end - 1e-9
    return m


def _mask_bt(mask: np.ndarray | None, b: int, t: int) -> np.ndarray:
    if mask is None:
        return np.ones((b, t), dtype=bool)
    m = np.asarray(mask, dtype=bool)
    return np.broadcast_to(m, (b, t))


def _spread(x: np.ndarray, active: np.ndarray | None, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, T) max - min of x[..., dim] over active DGs, and (B, T) whether any DG is active."""
    x = np.asarray(x, dtype=float)[..., dim]
    act = np.ones(x.shape, dtype=bool) if active is None else np.asarray(active, bool)[..., dim]
    act = np.broadcast_to(act, x.shape)
    # NaN data is kept (np.max / np.min propagate it); inactive DGs are pushed out by -+inf.
    hi = np.where(act, x, -np.inf).max(axis=-1)
    lo = np.where(act, x, np.inf).min(axis=-1)
    with np.errstate(invalid="ignore"):
        out = hi - lo
    any_active = act.any(axis=-1)
    return np.where(any_active, out, np.nan), any_active


def spread(x: np.ndarray, active: np.ndarray | None = None, dim: int = 0) -> np.ndarray:
    """(B, T) max - min of x[..., dim] over the active DGs at each step (NaN with none active)."""
    return _spread(x, active, dim)[0]


def _reduce_steps(values: np.ndarray, valid: np.ndarray, how: str) -> np.ndarray:
    """Reduce (B, T) ``values`` over ``valid`` steps; NaN values on valid steps propagate."""
    n = valid.sum(axis=1)
    if how == "max":
        out = np.where(valid, values, -np.inf).max(axis=1)
    else:
        out = np.where(valid, values, 0.0).sum(axis=1) / np.maximum(n, 1)
    return np.where(n > 0, out, np.nan)


def error_band(
    x: np.ndarray,
    active: np.ndarray | None = None,
    dim: int = 0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(B,) the paper's error band: max over masked steps of (max - min of x[..., dim] over the
    DGs active at that step).

    ``x`` (B, T, N, 2); ``active`` (B, T, N, 2) bool (None: every DG), e.g. the unsaturated DGs;
    ``mask`` (T,) or (B, T) bool. Steps with no active DG are skipped; NaN if none is left.
    """
    s, any_active = _spread(x, active, dim)
    return _reduce_steps(s, _mask_bt(mask, *s.shape) & any_active, "max")


def mean_spread(
    x: np.ndarray,
    active: np.ndarray | None = None,
    dim: int = 0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(B,) mean over masked steps of (max - min of x[..., dim] over the active DGs).

    Same arguments and skipping rule as :func:`error_band`; the average instead of the worst step.
    """
    s, any_active = _spread(x, active, dim)
    return _reduce_steps(s, _mask_bt(mask, *s.shape) & any_active, "mean")


def reference_tracking_error(
    x: np.ndarray,
    ref: np.ndarray,
    active: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    dim: int | None = None,
) -> np.ndarray:
    """(B,) mean of |x - ref| over masked steps, active DGs and the dimension(s).

    ``x`` (B, T, N, 2); ``ref`` (B, T, 2) the reference Delta x^ref; ``active`` (B, T, N, 2) bool
    (None: all); ``dim`` 0 or 1 for one dimension, None for both (each (step, DG, dim) entry
    weighs the same). NaN when nothing is selected.
    """
    x = np.asarray(x, dtype=float)
    ref = np.asarray(ref, dtype=float)
    b, t = x.shape[:2]
    err = np.abs(x - ref[:, :, None, :])
    sel = np.ones(x.shape, dtype=bool) if active is None else np.broadcast_to(
        np.asarray(active, dtype=bool), x.shape
    )
    sel = sel & _mask_bt(mask, b, t)[:, :, None, None]
    if dim is not None:
        err, sel = err[..., dim], sel[..., dim]
    n = sel.reshape(b, -1).sum(axis=1)
    total = np.where(sel, err, 0.0).reshape(b, -1).sum(axis=1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def gfm_sync_error(
    x: np.ndarray, is_gfm: np.ndarray, dim: int = 0, mask: np.ndarray | None = None
) -> np.ndarray:
    """(B,) max over masked steps of the spread (max - min) of x[..., dim] among the GFM units.

    ``is_gfm`` (N,) bool. 0 with a single GFM. The paper reports < 0.036 islanded.
    """
    x = np.asarray(x, dtype=float)
    active = np.broadcast_to(np.asarray(is_gfm, dtype=bool)[:, None], x.shape)
    return error_band(x, active, dim, mask)


def recovery_overshoot(
    p: np.ndarray, t: np.ndarray, t_recover: float = 4.0, settle_s: float = 0.5
) -> np.ndarray:
    """(B,) overshoot of an output ``p`` (B, T) (e.g. the GFM units' total P) in the recovery.

    Definition: p0 = p at the first sample with t >= t_recover; p_ss = the mean of p over the last
    ``settle_s`` seconds (t >= t[-1] - settle_s, at least the last sample). The output travels
    from p0 towards p_ss in the direction d = sign(p_ss - p0); the overshoot is
    max(0, max over t >= t_recover of d (p(t) - p_ss)): how far p goes beyond p_ss in the
    direction of travel, 0 if it never passes p_ss. When p0 == p_ss (no direction) it is
    max |p - p_ss| over t >= t_recover. Same unit as ``p``; NaN if no sample has t >= t_recover.
    """
    p = np.asarray(p, dtype=float)
    t = np.asarray(t, dtype=float)
    after = t >= t_recover - 1e-9
    if not after.any():
        return np.full(p.shape[0], np.nan)
    settle = t >= t[-1] - settle_s - 1e-9
    settle[-1] = True
    p_ss = p[:, settle].mean(axis=1)
    p0 = p[:, np.argmax(after)]
    d = np.sign(p_ss - p0)
    dev = p[:, after] - p_ss[:, None]
    beyond = np.maximum(0.0, (d[:, None] * dev).max(axis=1))
    return np.where(d == 0, np.abs(dev).max(axis=1), beyond)


def frequency_deviation(
    freq: np.ndarray, mask: np.ndarray | None = None, nominal_hz: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(max |df|, RMS of df), each (B,), over masked steps; df = freq - ``nominal_hz``.

    ``freq`` (B, T): the frequency deviation in Hz (nominal 0), or the frequency with
    ``nominal_hz`` = 50 / 60. NaN when no step is masked.
    """
    df = np.asarray(freq, dtype=float) - nominal_hz
    valid = _mask_bt(mask, *df.shape)
    peak = _reduce_steps(np.abs(df), valid, "max")
    rms = np.sqrt(_reduce_steps(df**2, valid, "mean"))
    return peak, rms


def rocof(freq: np.ndarray, dt_s: float, mask: np.ndarray | None = None) -> np.ndarray:
    """(B,) the largest |rate of change of frequency| (Hz/s) over masked steps.

    ``freq`` (B, T) or (B, T, G) in Hz, sampled every ``dt_s``: the rate at step k is
    (f(k) - f(k - 1)) / dt_s (a backward difference, so masked step 0 has none), the largest over
    the last axis' units when there is one. NaN when no step with a rate is masked.
    """
    f = np.asarray(freq, dtype=float)
    rate = np.abs(np.diff(f, axis=1)) / dt_s
    if rate.ndim == 3:
        rate = rate.max(axis=2)
    valid = _mask_bt(mask, f.shape[0], f.shape[1])[:, 1:]
    return _reduce_steps(rate, valid, "max")


def gfl_limit_violations(
    y: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    is_gfl: np.ndarray,
    tol: float = 1e-9,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(B,) int: the number of masked steps at which some GFL unit leaves its box in P or Q.

    ``y`` (B, T, N, 2): a controller state (which winds up under the traditional rule) or a
    physical output (which must never leave the limits); ``lo``/``hi`` (N, 2) in the same unit as
    ``y`` (+-inf where unbounded); ``is_gfl`` (N,) bool. A step counts when y < lo - tol or
    y > hi + tol, or y is not finite, for any GFL unit and dimension (once per step).
    """
    y = np.asarray(y, dtype=float)
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    with np.errstate(invalid="ignore"):
        out = ~((y >= lo - tol) & (y <= hi + tol))  # NaN -> outside
    out &= np.asarray(is_gfl, dtype=bool)[:, None]
    per_step = out.any(axis=(2, 3)) & _mask_bt(mask, *y.shape[:2])
    return per_step.sum(axis=1)


# --------------------------------------------------------------------------------------------
# Detection metrics from alarms (B, T, N, N) bool and the compromised links (B, N, N) bool.


def _start_array(start: int | np.ndarray, b: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(start, dtype=int), (b,))


def _links(adj: np.ndarray | None, shape: tuple[int, int, int]) -> np.ndarray:
    if adj is None:
        n = shape[1]
        return np.broadcast_to(~np.eye(n, dtype=bool), shape)
    return np.broadcast_to(np.asarray(adj, dtype=bool), shape)


def detection_rate(
    alarms: np.ndarray, compromised: np.ndarray, start: int | np.ndarray
) -> np.ndarray:
    """(B,) fraction of compromised links with at least one alarm at a step >= ``start``.

    ``start``: the attack's first step index (int or (B,)). NaN for a member with no compromised
    link.
    """
    alarms = np.asarray(alarms, dtype=bool)
    comp = np.asarray(compromised, dtype=bool)
    b, t = alarms.shape[:2]
    after = np.arange(t)[None, :] >= _start_array(start, b)[:, None]  # (B, T)
    hit = (alarms & after[:, :, None, None]).any(axis=1) & comp
    n = comp.reshape(b, -1).sum(axis=1)
    return np.where(n > 0, hit.reshape(b, -1).sum(axis=1) / np.maximum(n, 1), np.nan)


def false_alarm_rate(
    alarms: np.ndarray,
    compromised: np.ndarray | None = None,
    adj: np.ndarray | None = None,
    start: int | np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(B,) alarms per honest link-step.

    Honest link-steps: the links in ``adj`` ((N, N) or (B, N, N); None: every i != j) that are not
    compromised, at every masked step (``mask`` (T,) or (B, T); None: all). With no attack
    (``compromised`` None or all False) that is every link. If ``start`` is given the compromised
    links also count as honest before it. NaN when there is no honest link-step.
    """
    alarms = np.asarray(alarms, dtype=bool)
    b, t, n = alarms.shape[:3]
    links = _links(adj, (b, n, n))
    comp = np.zeros((b, n, n), bool) if compromised is None else np.asarray(compromised, bool)
    honest = np.broadcast_to((links & ~comp)[:, None], alarms.shape)
    if start is not None:
        before = np.arange(t)[None, :] < _start_array(start, b)[:, None]
        honest = honest | ((links & comp)[:, None] & before[:, :, None, None])
    honest = honest & _mask_bt(mask, b, t)[:, :, None, None]
    count = honest.reshape(b, -1).sum(axis=1)
    fa = (alarms & honest).reshape(b, -1).sum(axis=1)
    return np.where(count > 0, fa / np.maximum(count, 1), np.nan)


def time_to_detect(
    alarms: np.ndarray, compromised: np.ndarray, start: int | np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Seconds from the attack's start to the first alarm at a step >= ``start``, per link.

    Returns (per_link (B, N, N), mean (B,)): per_link = (k_first - start) dt on compromised links
    (0 when the alarm comes at the start step), NaN when a compromised link is never detected and
    on links that are not compromised; mean = the mean over the detected compromised links
    (ignoring NaN; NaN when none is detected).
    """
    alarms = np.asarray(alarms, dtype=bool)
    comp = np.asarray(compromised, dtype=bool)
    b, t = alarms.shape[:2]
    s = _start_array(start, b)
    after = alarms & (np.arange(t)[None, :] >= s[:, None])[:, :, None, None]
    detected = after.any(axis=1) & comp
    first = np.argmax(after, axis=1)  # (B, N, N) first True step (0 if none; masked below)
    per_link = np.where(detected, (first - s[:, None, None]) * float(dt), np.nan)
    n_det = detected.reshape(b, -1).sum(axis=1)
    total = np.where(detected, per_link, 0.0).reshape(b, -1).sum(axis=1)
    mean = np.where(n_det > 0, total / np.maximum(n_det, 1), np.nan)
    return per_link, mean


__all__ = [
    "detection_rate",
    "error_band",
    "false_alarm_rate",
    "frequency_deviation",
    "gfl_limit_violations",
    "gfm_sync_error",
    "mean_spread",
    "recovery_overshoot",
    "reference_tracking_error",
    "rocof",
    "spread",
    "time_mask",
    "time_to_detect",
]
