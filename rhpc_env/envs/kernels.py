"""Compiled kernels of the env layer: the attacker's injection, the rewards and the observations.

Owns the per-step arithmetic of the core over the whole batch in one call each: what
:mod:`rhpc_env.envs.core` specifies (the formulas are in its docstrings and in the ParallelEnv's
spec). Kernels take a few named arrays (the small structs below: :class:`Slots`,
:class:`Memory`, :class:`Links`, :class:`Plant`, :class:`Clock`, :class:`Costs`) and return new
arrays; none writes into its inputs. A struct is passed as a plain tuple of its fields
(``tuple(links)``: numba types a namedtuple argument on its slow path, ~1 us a call) and each
kernel unpacks it by the field names. Arithmetic keeps numpy's floating-point semantics bit
for bit: sums use numpy's pairwise summation
(:func:`np_sum`), maxima and minima propagate NaN as ``np.maximum`` / ``np.minimum`` do, and the
products by reciprocals are taken in the same order. A numpy step cost ~200 us of per-call
overhead at B = 1 here; these kernels cost a few microseconds.

Arrays are indexed [b, ...] with b < B the environments (rows B.. of the sim batch, the twins,
are read only where a kernel says so).
"""

from __future__ import annotations

import functools
import sys
from typing import NamedTuple

import numba
import numpy as np
from numba.core import event

from rhpc_env.envs.spec import PHI_CAP, TERM_CLIP

_PW_BLOCK = 128


@numba.njit(cache=True)
def _block(a, lo, n):  # pragma: no cover (compiled)
    """numpy's pairwise sum of a[lo:lo + n] for n <= 128: 8 accumulators, then the rest."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True)
def _half(n):  # pragma: no cover (compiled)
    h = n // 2
    return h - h % 8


@numba.njit(cache=True)
def _pairwise(a, lo, n):  # pragma: no cover (compiled)
    """numpy's pairwise sum of a[lo:lo + n]: blocks of <= 128, above that the sum of the two
    halves (split at n / 2 rounded down to a multiple of 8). numpy recurses; numba's cache
    cannot hold a recursive function, so the recursion runs on an explicit stack here."""
    if n <= _PW_BLOCK:
        return _block(a, lo, n)
    los = np.empty(64, dtype=np.int64)
    ns = np.empty(64, dtype=np.int64)
    phase = np.zeros(64, dtype=np.int64)
    left = np.empty(64)
    sp, ret = 0, 0.0
    los[0], ns[0] = lo, n
    while sp >= 0:
        if phase[sp] == 0 and ns[sp] <= _PW_BLOCK:
            ret = _block(a, los[sp], ns[sp])
            sp -= 1
        elif phase[sp] == 0:  # descend into the left half
            phase[sp] = 1
            los[sp + 1], ns[sp + 1], phase[sp + 1] = los[sp], _half(ns[sp]), 0
            sp += 1
        elif phase[sp] == 1:  # the left half is in ret: descend into the right half
            left[sp], phase[sp] = ret, 2
            h = _half(ns[sp])
            los[sp + 1], ns[sp + 1], phase[sp + 1] = los[sp] + h, ns[sp] - h, 0
            sp += 1
        else:
            ret = left[sp] + ret
            sp -= 1
    return ret


@numba.njit(cache=True)
def np_sum(a):  # pragma: no cover (compiled)
    """``np.sum`` of a 1-D float64 array, bit for bit (0.0 plus the pairwise sum)."""
    return 0.0 + _pairwise(a, 0, a.shape[0])


@numba.njit(cache=True)
def _nan_max(h, v):  # pragma: no cover (compiled)
    """``np.maximum(h, v)``: NaN if either is NaN."""
    return v if (v > h or v != v) else h


@numba.njit(cache=True)
def _nan_min(h, v):  # pragma: no cover (compiled)
    """``np.minimum(h, v)``: NaN if either is NaN."""
    return v if (v < h or v != v) else h


@numba.njit(cache=True)
def _clean(v):  # pragma: no cover (compiled)
    """An action value: NaN -> 0, clipped to [-1, 1] (+-inf to the edge)."""
    return 0.0 if v != v else min(max(v, -1.0), 1.0)


class Slots(NamedTuple):
    """The attacker's slots, (B, S): receiver i, sender j and whether it is a compromised link."""

    recv: np.ndarray
    send: np.ndarray
    valid: np.ndarray


class Memory(NamedTuple):
    """What the attacker saw per slot, (B, S, 2): the true value of the last packet delivered
    on the slot, what the receiver got, and the current injection phi."""

    sent: np.ndarray
    received: np.ndarray
    phi: np.ndarray


class Links(NamedTuple):
    """The per-link arrays of the last step (or reset) that observations and info read,
    (B, N, N) or (B, N, N, 2)."""

    fresh: np.ndarray  # bool: a packet arrived
    delivered: np.ndarray  # the true value it carried (where fresh)
    used: np.ndarray  # the value each receiver used
    residual: np.ndarray
    weights: np.ndarray  # attention weights
    chi2: np.ndarray  # bool alarms of each detector, then of any
    cusum: np.ndarray
    attention: np.ndarray
    any: np.ndarray
    phi: np.ndarray  # the injection applied


class Plant(NamedTuple):
    """The DGs after the step, rows of the sim batch: x, activation (R, N, 2), reference
    (R, 2), frequency deviation and alive (R,)."""

    x: np.ndarray
    act: np.ndarray
    ref: np.ndarray
    freq_dev: np.ndarray
    alive: np.ndarray


class Clock(NamedTuple):
    """Each env's step k (B,), 1 / T, and whether injections act at the next step (B,)."""

    k: np.ndarray
    inv_horizon: float
    active: np.ndarray


class Costs(NamedTuple):
    """The rewards' scales: 1 / freq_scale_hz, 1 / phi_max^2 and the three penalties."""

    inv_freq_scale: float
    inv_phi_max2: float
    lambda_alarm: float
    energy_cost: float
    false_alarm_cost: float


@numba.njit(cache=True)
def attacker_injection(action, active, slots, phi, form, phi_max, rows,
                       n):  # pragma: no cover (compiled)
    """The learned attacker's injection of this step: (phi, injection, hold), new arrays.

    action (B * S * 2,) raw values (cleaned here: NaN -> 0, clipped to [-1, 1]); active (B,);
    form: 0 direct, 1 rate, 2 hold. phi (B, S, 2) the current injection, updated on an active
    valid slot: phi_max a (direct, hold) or clip(phi + phi_max a, +-PHI_CAP) (rate); elsewhere
    0 (direct, hold) or unchanged (rate). injection (rows, N, N, 2) gets phi on the valid
    slots' links (rows >= B: the twins' rows stay 0); hold (rows, N, N) is set, in hold form,
    on the active valid slots' links (the injection then moves the receiver's held value, see
    :func:`rhpc_env.sim.step`).
    """
    recv, send, valid = slots
    phi = phi.copy()
    b, s = phi.shape[0], phi.shape[1]
    injection = np.zeros((rows, n, n, 2))
    hold = np.zeros((rows, n, n), dtype=np.bool_)
    for bb in range(b):
        for k in range(s):
            on = active[bb] and valid[bb, k]
            for m in range(2):
                a = _clean(action[(bb * s + k) * 2 + m])
                if form == 1:
                    if on:
                        phi[bb, k, m] = min(max(phi[bb, k, m] + phi_max * a, -PHI_CAP), PHI_CAP)
                else:
                    phi[bb, k, m] = phi_max * a if on else 0.0
            if valid[bb, k]:
                for m in range(2):
                    injection[bb, recv[bb, k], send[bb, k], m] = phi[bb, k, m]
                if form == 2 and on:
                    hold[bb, recv[bb, k], send[bb, k]] = True
    return phi, injection, hold


@numba.njit(cache=True)
def defender_sigma(action, sigma_ref, sigma_max, rows):  # pragma: no cover (compiled)
    """Attention sensitivities (rows, C) from defender actions (B * C,) (cleaned here), by
    :func:`rhpc_env.envs.spec.action_to_sigma` (sigma_ref (C,): the reference per value); row
    r >= B repeats row r - B (the twins get their env's sigma)."""
    c = sigma_ref.shape[0]
    b = action.shape[0] // c
    out = np.empty((rows, c))
    for r in range(rows):
        bb = r % b
        for i in range(c):
            a = _clean(action[bb * c + i])
            ref = sigma_ref[i]
            out[r, i] = ref * (1.0 + a) if a <= 0.0 else ref + a * (sigma_max - ref)
    return out


@numba.njit(cache=True)
def update_seen(links, slots, sent, received):  # pragma: no cover (compiled)
    """(sent, received) (B, S, 2), new: on slots whose link delivered a packet this step, the
    true value it carried and the value used (received); elsewhere the old ones."""
    recv, send, _ = slots
    fresh, delivered, used, _, _, _, _, _, _, _ = links
    sent, received = sent.copy(), received.copy()
    for bb in range(sent.shape[0]):
        for k in range(sent.shape[1]):
            i, j = recv[bb, k], send[bb, k]
            if fresh[bb, i, j]:
                for m in range(2):
                    sent[bb, k, m] = delivered[bb, i, j, m]
                    received[bb, k, m] = used[bb, i, j, m]
    return sent, received


@numba.njit(cache=True)
def rewards(plant, compromised, alarms, attack_on, learns, phi, n_valid,
            costs):  # pragma: no cover (compiled)
    """Reward terms (7, B) and rewards (2, B) of the step just taken (see ``core.rewards``).

    Rows of the terms: band, tracking, freq, false_alarms, damage, own_alarms, energy (the last
    three 0 unless ``learns``, the attacker learning, when rows B..2B-1 of the plant are the
    twins); rewards: defender, attacker. compromised, alarms (B, N, N); attack_on (B,) the
    attack acts this step; phi (B, S, 2) the learned attacker's injection; n_valid (B,) its
    valid slot counts.
    """
    x, act, ref, freq_dev, alive = plant
    inv_freq_scale, inv_phi_max2, lambda_alarm, energy_cost, false_alarm_cost = costs
    b, n = alarms.shape[0], x.shape[1]
    terms = np.zeros((7, b))
    out = np.zeros((2, b))
    diff = np.empty(2 * n)
    energy = np.empty(2 * phi.shape[1])
    for bb in range(b):
        band = 0.0
        count = 0
        for m in range(2):
            hi, lo = -np.inf, np.inf
            for i in range(n):
                on = act[bb, i, m] > 0.5
                hi = _nan_max(hi, x[bb, i, m] if on else -np.inf)
                lo = _nan_min(lo, x[bb, i, m] if on else np.inf)
            d = hi - lo
            band += d if (d > 0.0 or d != d) else 0.0
        for i in range(n):
            for m in range(2):
                on = act[bb, i, m] > 0.5
                count += on
                diff[2 * i + m] = abs(x[bb, i, m] - ref[bb, m]) * (1.0 if on else 0.0)
        parts = np.empty(5)
        parts[0] = (0.0 + band) * 0.5
        parts[1] = np_sum(diff) / max(count, 1)
        parts[2] = abs(freq_dev[bb]) * inv_freq_scale
        parts[3] = 0.0
        parts[4] = 0.0
        if learns:
            for i in range(n):
                for m in range(2):
                    diff[2 * i + m] = abs(x[bb, i, m] - x[b + bb, i, m])
            parts[3] = np_sum(diff) * (0.5 / n)
            for k in range(phi.shape[1]):
                for m in range(2):
                    energy[2 * k + m] = phi[bb, k, m] * phi[bb, k, m]
            parts[4] = np_sum(energy) * inv_phi_max2 / n_valid[bb]
        for p in range(5):
            v = parts[p]
            parts[p] = TERM_CLIP if v != v else min(max(v, 0.0), TERM_CLIP)
        if not alive[bb]:  # a failed power flow: the worst value of every physical term
            for p in range(4 if learns else 3):
                parts[p] = TERM_CLIP
        false_alarms, own = 0, 0
        for i in range(n):
            for j in range(n):
                if alarms[bb, i, j]:
                    if compromised[bb, i, j] and attack_on[bb]:
                        own += 1
                    else:
                        false_alarms += 1
        terms[0, bb], terms[1, bb], terms[2, bb] = parts[0], parts[1], parts[2]
        terms[3, bb] = false_alarms
        out[0, bb] = -(parts[0] + parts[1] + parts[2]) - false_alarm_cost * false_alarms
        if learns:
            terms[4, bb], terms[5, bb], terms[6, bb] = parts[3], own, parts[4]
            out[1, bb] = parts[3] - lambda_alarm * own - energy_cost * parts[4]
    return terms, out


@numba.njit(cache=True)
def _link_features(buf, at, bb, i, j, links, inv_std, g):  # pragma: no cover (compiled)
    """The LINK_FIELDS of link (i, j) of env bb into buf[at: at + 7] (g: the CUSUM statistics)."""
    fresh, _, _, residual, weights, chi2, cusum, attention, _, _ = links
    buf[at] = 1.0 if fresh[bb, i, j] else 0.0
    z0 = residual[bb, i, j, 0] * inv_std[0]
    z1 = residual[bb, i, j, 1] * inv_std[1]
    buf[at + 1] = z0 * z0 + z1 * z1
    buf[at + 2] = g[bb, i, j]
    buf[at + 3] = weights[bb, i, j]
    buf[at + 4] = 1.0 if chi2[bb, i, j] else 0.0
    buf[at + 5] = 1.0 if cusum[bb, i, j] else 0.0
    buf[at + 6] = 1.0 if attention[bb, i, j] else 0.0


@numba.njit(cache=True)
def _bounded(buf, low, high, out, bb):  # pragma: no cover (compiled)
    """out[bb] = float32 of buf clipped to [low, high] per index, NaN -> 0."""
    for f in range(buf.shape[0]):
        v = buf[f]
        out[bb, f] = 0.0 if v != v else min(max(v, low[f]), high[f])


@numba.njit(cache=True)
def _time_features(buf, at, clock, bb):  # pragma: no cover (compiled)
    """k / T and the injection-active flag of env bb into buf[at], buf[at + 1]."""
    k, inv_horizon, active = clock
    buf[at] = k[bb] * inv_horizon
    buf[at + 1] = 1.0 if active[bb] else 0.0


@numba.njit(cache=True)
def observe_attacker(memory, inv_phi_max, slots, links, g, inv_std, clock, plant, global_at,
                     full, low, high):  # pragma: no cover (compiled)
    """(B, dim) float32 attacker observations: per slot sent, received, phi / phi_max, the
    LINK_FIELDS, valid; time and active at ``global_at``; with ``full`` knowledge x and the
    activation of every DG, then the reference. Clipped to [low, high], NaN -> 0."""
    sent, received, phi = memory
    recv, send, valid = slots
    x, act, ref, _, _ = plant
    b, s, n = sent.shape[0], sent.shape[1], x.shape[1]
    dim = low.shape[0]
    out = np.empty((b, dim), dtype=np.float32)
    buf = np.empty(dim)
    for bb in range(b):
        for q in range(s):
            at = 14 * q
            for m in range(2):
                buf[at + m] = sent[bb, q, m]
                buf[at + 2 + m] = received[bb, q, m]
                buf[at + 4 + m] = phi[bb, q, m] * inv_phi_max
            _link_features(buf, at + 6, bb, recv[bb, q], send[bb, q], links, inv_std, g)
            buf[at + 13] = 1.0 if valid[bb, q] else 0.0
        _time_features(buf, global_at, clock, bb)
        if full:
            at = global_at + 2
            for i in range(n):
                for m in range(2):
                    buf[at + 4 * i + m] = x[bb, i, m]
                    buf[at + 4 * i + 2 + m] = act[bb, i, m]
            for m in range(2):
                buf[at + 4 * n + m] = ref[bb, m]
        _bounded(buf, low, high, out, bb)
    return out


@numba.njit(cache=True)
def observe_defender(plant, inv_freq_scale, adj, link_recv, link_send, links, g, inv_std, clock,
                     low, high):  # pragma: no cover (compiled)
    """(B, dim) float32 defender observations: per DG x, the spread max - min over x_i and the
    values it used for its neighbours, the activation; the reference and freq_dev /
    freq_scale; the LINK_FIELDS of every link; time and active. Clipped, NaN -> 0."""
    x, act, ref, freq_dev, _ = plant
    used = links[2]
    b, n, e = clock[0].shape[0], x.shape[1], link_recv.shape[0]
    dim = low.shape[0]
    out = np.empty((b, dim), dtype=np.float32)
    buf = np.empty(dim)
    at_global = 6 * n
    at_link = at_global + 3
    at_time = at_link + 7 * e
    for bb in range(b):
        for i in range(n):
            for m in range(2):
                hi, lo = -np.inf, np.inf
                for j in range(n):
                    hi = _nan_max(hi, used[bb, i, j, m] if adj[i, j] else -np.inf)
                    lo = _nan_min(lo, used[bb, i, j, m] if adj[i, j] else np.inf)
                xi = x[bb, i, m]
                buf[6 * i + m] = xi
                buf[6 * i + 2 + m] = _nan_max(hi, xi) - _nan_min(lo, xi)
                buf[6 * i + 4 + m] = act[bb, i, m]
        for m in range(2):
            buf[at_global + m] = ref[bb, m]
        buf[at_global + 2] = freq_dev[bb] * inv_freq_scale
        for q in range(e):
            _link_features(buf, at_link + 7 * q, bb, link_recv[q], link_send[q], links, inv_std,
                           g)
        _time_features(buf, at_time, clock, bb)
        _bounded(buf, low, high, out, bb)
    return out


COMPILE_NOTICE = ("rhpc_env: numba is compiling the simulator's kernels (the first run after an "
                  "install or a change of the code: about a minute; cached for later runs)")
"""The line :func:`announce_compilation` prints (to stderr) when the kernels compile."""


class _CompileNotice(event.Listener):
    """Prints :data:`COMPILE_NOTICE` once, when numba starts compiling a function of rhpc_env:
    numba raises "numba:compile" only for a real compilation, never for a load from its cache."""

    def __init__(self) -> None:
        self.said = False

    def on_start(self, ev: event.Event) -> None:
        module = getattr(ev.data["dispatcher"].py_func, "__module__", "") or ""
        if not self.said and module.startswith("rhpc_env"):
            self.said = True
            print(COMPILE_NOTICE, file=sys.stderr, flush=True)

    def on_end(self, ev: event.Event) -> None:
        """Nothing to say at the end."""


@functools.cache
def announce_compilation() -> None:
    """From now on, say once on stderr when numba compiles a kernel of rhpc_env (a cold cache:
    the first env after an install, or after an edit of a kernel's module); silent when every
    kernel loads from numba's cache. Called by every env's constructor; once per process."""
    event.register("numba:compile", _CompileNotice())
