"""The communication channel: delay, loss and delivery of the freshest packet (the one copy).

``../shared/DESIGN.md`` section 2 and steps 1-3 of the paper's Algorithm 1. Every DG j broadcasts
(x_j(k), its activation flags, the stamp k) into a ring of the last D + 1 broadcasts
(D = tau_max in whole steps, :func:`max_delay_steps`). On each link i <- j step k delivers the
packet sent at k - tau_ij(k) (tau drawn uniform in [0, D], at most k) unless it is lost
(Bernoulli ``comm.loss_prob``); the receiver keeps the freshest packet, so an older one arriving
late is not fresh. False data phi is added on the wire to the fresh packets of targeted links
(eq. fdi_model: the scripted attack's and an external attacker's); where nothing fresh arrived
the predictor's estimate stands in. The PCC measurement is lost with ``comm.pcc_loss_prob``.

Every draw of an episode is made at reset from the member's own generator (:func:`draw`), so a
member's channel does not depend on the rest of the batch. Past the drawn horizon the last
step's draws repeat.

The simulator calls the compiled :func:`deliver` and :func:`receive` (or :func:`transmit`, both
in one call, when no scripted attack needs the delivered values in between), each taking a few
grouped arrays:

* ``ring``: (sent, sent_act), each (D + 1, B, N, 2), indexed by k % (D + 1);
* ``draws``: (delays (B, T, N, N) int, lost (B, T, N, N) bool, pcc_lost (B, T) bool);
* ``inbox``: (stamp (B, N, N) send step of the packet held, -1 the initial x0; held (B, N, N, 2)
  its value, injection included; held_act (B, N, N, 2) its activation flags);
* ``packets``: (value, flags (B, N, N, 2) the true delivered values and flags, fresh (B, N, N),
  sent_at (B, N, N) their send step);
* ``false_data``: (targets (B, N, N) bool, the compromised links of attacked members
  (:func:`rhpc_env.cyber.targets.targets`), scripted, injection (B, N, N, 2) and hold (B, N, N)
  bool; size 0 stands for none; :func:`external` shapes an external attacker's).

:func:`stream` runs the same two kernels over whole streams (one link per stream), for the LSTM
predictor's training data.
"""

from __future__ import annotations

import math

import numba
import numpy as np

NO_VALUES = np.zeros((0, 0, 0, 0))
NO_FLAGS = np.zeros((0, 0, 0), dtype=np.bool_)


def max_delay_steps(tau_max_s: float, dt_s: float) -> int:
    """D = tau_max in whole steps (rounded down, up to float rounding)."""
    return int(math.floor(tau_max_s / dt_s + 1e-9))


def draw(
    rng: np.random.Generator, n_steps: int, n: int, max_delay: int, loss_prob: float,
    pcc_loss_prob: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One member's channel draws, in this order: delays (T, N, N), lost (T, N, N), pcc_lost
    (T,)."""
    delays = rng.integers(0, max_delay + 1, size=(n_steps, n, n))
    lost = rng.random((n_steps, n, n)) < loss_prob
    pcc_lost = rng.random(n_steps) < pcc_loss_prob
    return delays, lost, pcc_lost


def initial(
    x: np.ndarray, act: np.ndarray, adj: np.ndarray, max_delay: int
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(ring, inbox) at k = 0: x(0) (B, N, 2) and its flags in every ring slot, and held by every
    receiver (stamp -1, so the first delivered packet is fresh)."""
    linked = adj[None, :, :, None]
    ring = (np.repeat(x[None], max_delay + 1, axis=0), np.repeat(act[None], max_delay + 1, axis=0))
    inbox = (np.full(x.shape[:2] + (x.shape[1],), -1, dtype=np.int64),
             np.where(linked, x[:, None, :, :], 0.0), np.where(linked, act[:, None, :, :], 0.0))
    return ring, inbox


def external(
    injection: np.ndarray | None, hold: np.ndarray | None, shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """An external attacker's ``injection`` (B, N, N, 2) and ``hold`` (B, N, N) as ``false_data``
    takes them: C-contiguous at full ``shape`` (broadcast), size 0 for none (``hold`` needs an
    injection)."""
    if injection is None:
        injection = NO_VALUES
    else:
        injection = np.ascontiguousarray(injection, dtype=float)
        if injection.shape != shape:
            injection = np.ascontiguousarray(np.broadcast_to(injection, shape))
    if hold is None or injection.size == 0:
        return injection, NO_FLAGS
    return injection, np.ascontiguousarray(np.broadcast_to(np.asarray(hold, dtype=bool),
                                                           shape[:3]))


@numba.njit(cache=True)
def deliver(k, x, act, ring, draws, stamp, adj, pcc_usable):  # pragma: no cover (compiled)
    """Steps 1-2: broadcast x(k) and its flags ``act`` (B, N, 2) into the ring, deliver on each
    link the packet sent at k - tau unless lost. Returns the new ring, the ``packets`` (value,
    flags, fresh: a packet newer than the one held arrived, sent_at) and the PCC flag A_pcc (B,)
    (1 where ``pcc_usable`` and its measurement arrived)."""
    sent, sent_act = ring
    delays, lost, pcc_lost = draws
    d1, b, n = sent.shape[0], sent.shape[1], sent.shape[2]
    n_steps = delays.shape[1]
    new_sent = sent.copy()
    new_act = sent_act.copy()
    value = np.empty((b, n, n, 2))
    flags = np.empty((b, n, n, 2))
    fresh = np.empty((b, n, n), dtype=np.bool_)
    sent_at = np.empty((b, n, n), dtype=np.int64)
    a_pcc = np.empty(b)
    for bb in range(b):
        kb = k[bb]
        t = min(kb, n_steps - 1)
        here = kb % d1
        for j in range(n):
            for m in range(2):
                new_sent[here, bb, j, m] = x[bb, j, m]
                new_act[here, bb, j, m] = act[bb, j, m]
        for i in range(n):
            for j in range(n):
                tau = min(delays[bb, t, i, j], kb)
                at = kb - tau
                slot = here - tau if tau <= here else (here - tau + d1 if tau < d1 else at % d1)
                for m in range(2):
                    value[bb, i, j, m] = new_sent[slot, bb, j, m]
                    flags[bb, i, j, m] = new_act[slot, bb, j, m]
                fresh[bb, i, j] = adj[i, j] and not lost[bb, t, i, j] and at > stamp[bb, i, j]
                sent_at[bb, i, j] = at
        a_pcc[bb] = 1.0 if pcc_usable and not pcc_lost[bb, t] else 0.0
    return (new_sent, new_act), (value, flags, fresh, sent_at), a_pcc


@numba.njit(cache=True)
def receive(packets, inbox, false_data, predicted, adj):  # pragma: no cover (compiled)
    """Steps 2-3: false data phi (the scripted and the external injection on targeted links,
    compromised links of attacked members, on fresh packets only) is added to the delivered
    values; fresh packets replace the held ones; the value used is the received one where fresh,
    else the ``predicted`` estimate (0 off adj); the residual received - predicted where fresh,
    else 0. On targeted links where ``hold`` is set the external injection is added to the value
    held (the last one received) instead of the delivered one: phi = held + injection - delivered.
    Returns phi, the new inbox, the values used and the residual."""
    value, flags, fresh, sent_at = packets
    stamp, held, held_act = inbox
    targets, scripted, injection, hold = false_data
    b, n = fresh.shape[0], fresh.shape[1]
    has_scripted, has_injection = scripted.size > 0, injection.size > 0
    has_hold = hold.size > 0
    phi = np.empty((b, n, n, 2))
    new_held = np.empty((b, n, n, 2))
    new_flags = np.empty((b, n, n, 2))
    new_stamp = np.empty((b, n, n), dtype=np.int64)
    used = np.empty((b, n, n, 2))
    residual = np.empty((b, n, n, 2))
    for bb in range(b):
        for i in range(n):
            for j in range(n):
                f = fresh[bb, i, j]
                target = targets[bb, i, j]
                new_stamp[bb, i, j] = sent_at[bb, i, j] if f else stamp[bb, i, j]
                for m in range(2):
                    p = 0.0
                    if has_scripted:
                        p = p + scripted[bb, i, j, m]
                    if has_injection and target:
                        p = p + injection[bb, i, j, m]
                        if has_hold and hold[bb, i, j]:
                            p = p + held[bb, i, j, m] - value[bb, i, j, m]
                    p = p if f else 0.0
                    received = value[bb, i, j, m] + p
                    estimate = predicted[bb, i, j, m]
                    phi[bb, i, j, m] = p
                    new_held[bb, i, j, m] = received if f else held[bb, i, j, m]
                    new_flags[bb, i, j, m] = flags[bb, i, j, m] if f else held_act[bb, i, j, m]
                    used[bb, i, j, m] = (received if f else estimate) if adj[i, j] else 0.0
                    residual[bb, i, j, m] = received - estimate if f else 0.0
    return phi, (new_stamp, new_held, new_flags), used, residual


@numba.njit(cache=True)
def transmit(k, x, act, ring, draws, inbox, false_data, predicted, adj,
             pcc_usable):  # pragma: no cover (compiled)
    """:func:`deliver` and :func:`receive` in one call (no scripted attack: nothing needs the
    delivered values in between). Returns the new ring, the packets, A_pcc and what
    :func:`receive` returns."""
    ring, packets, a_pcc = deliver(k, x, act, ring, draws, inbox[0], adj, pcc_usable)
    phi, inbox, used, residual = receive(packets, inbox, false_data, predicted, adj)
    return ring, packets, a_pcc, phi, inbox, used, residual


def stream(
    x: np.ndarray, loss_prob: float, max_delay: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The channel applied to streams x (..., T + 1, 2), one link each: (received, fresh).

    Step k delivers the packet sent at k - tau (tau uniform in [0, ``max_delay``], at most k)
    unless it is lost (Bernoulli ``loss_prob``); the receiver keeps the freshest packet, so a
    delivered packet not newer than the held one is not fresh. Step 0 delivers x(0). ``received``
    (..., T + 1, 2) is the value held after step k, ``fresh`` (..., T + 1) whether a newer
    packet arrived at k. Draws: the delays of every step, then the losses (step 0's unused)."""
    shape, n_time = x.shape[:-2], x.shape[-2]
    flat = np.ascontiguousarray(x, dtype=float).reshape(-1, n_time, 1, 2)
    rows = flat.shape[0]
    delays = rng.integers(0, max_delay + 1, size=(rows, n_time, 1, 1))
    lost = rng.random((rows, n_time, 1, 1)) < loss_prob
    lost[:, 0] = False
    draws = (delays, lost, np.zeros((rows, n_time), dtype=np.bool_))
    adj = np.ones((1, 1), dtype=np.bool_)
    flags = np.zeros((rows, 1, 2))
    ring, inbox = initial(flat[:, 0], flags, adj, max_delay)
    false_data = (np.zeros((rows, 1, 1), dtype=np.bool_), NO_VALUES, NO_VALUES, NO_FLAGS)
    no_estimate = np.zeros((rows, 1, 1, 2))
    received = np.empty((rows, n_time, 2))
    fresh = np.empty((rows, n_time), dtype=bool)
    for k in range(n_time):
        ring, packets, _, _, inbox, _, _ = transmit(
            np.full(rows, k, dtype=np.int64), flat[:, k], flags, ring, draws, inbox, false_data,
            no_estimate, adj, False)
        received[:, k] = inbox[1][:, 0, 0]
        fresh[:, k] = packets[2][:, 0, 0]
    return received.reshape(x.shape), fresh.reshape(shape + (n_time,))
