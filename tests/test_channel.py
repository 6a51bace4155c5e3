"""The communication channel (rhpc_env.cyber.channel): delay, loss, the freshest packet."""

import numpy as np
import pytest

from rhpc_env.cyber import channel
from rhpc_env.cyber.targets import targets


def _reference_stream(x, delays, lost):
    """The meaning, written plainly: step k delivers x(k - min(tau, k)) unless lost; the receiver
    keeps the freshest packet (step 0 delivers x(0))."""
    rows, n_time = x.shape[:2]
    received = np.empty_like(x)
    fresh = np.zeros((rows, n_time), dtype=bool)
    for r in range(rows):
        stamp = -1
        for k in range(n_time):
            at = k - min(delays[r, k], k)
            if (k == 0 or not lost[r, k]) and at > stamp:
                stamp, fresh[r, k] = at, True
            received[r, k] = x[r, stamp]
    return received, fresh


@pytest.mark.parametrize(("loss_prob", "max_delay"), [(0.0, 0), (0.3, 0), (0.2, 3), (0.5, 7)])
def test_stream_delivers_the_freshest_packet(loss_prob, max_delay):
    x = np.random.default_rng(0).normal(size=(5, 40, 2))
    received, fresh = channel.stream(x, loss_prob, max_delay, np.random.default_rng(1))
    rng = np.random.default_rng(1)  # the same draws, in the documented order
    delays = rng.integers(0, max_delay + 1, size=(5, 40, 1, 1))[..., 0, 0]
    lost = (rng.random((5, 40, 1, 1)) < loss_prob)[..., 0, 0]
    want_received, want_fresh = _reference_stream(x, delays, lost)
    np.testing.assert_array_equal(fresh, want_fresh)
    np.testing.assert_array_equal(received, want_received)
    assert fresh[:, 0].all()
    if max_delay == 0 and loss_prob == 0.0:
        np.testing.assert_array_equal(received, x)


def test_stream_keeps_leading_axes():
    x = np.zeros((2, 3, 11, 2))
    received, fresh = channel.stream(x, 0.1, 2, np.random.default_rng(0))
    assert received.shape == x.shape and fresh.shape == (2, 3, 11)


def test_draws_and_initial_state():
    assert channel.max_delay_steps(0.03, 0.01) == 3 and channel.max_delay_steps(0.0, 0.01) == 0
    delays, lost, pcc_lost = channel.draw(np.random.default_rng(0), 6, 3, 2, 0.5, 0.5)
    assert delays.shape == lost.shape == (6, 3, 3) and pcc_lost.shape == (6,)
    assert delays.min() >= 0 and delays.max() <= 2 and lost.dtype == bool
    x = np.arange(12.0).reshape(2, 3, 2)
    adj = ~np.eye(3, dtype=bool)
    (sent, sent_act), (stamp, held, held_act) = channel.initial(x, np.ones_like(x), adj, 2)
    assert sent.shape == (3, 2, 3, 2) and (stamp == -1).all()
    np.testing.assert_array_equal(held[:, 0, 1], x[:, 1])
    assert not held[:, 1, 1].any() and not held_act[:, 2, 2].any()


def test_false_data_on_targeted_fresh_links_only():
    """One step with every packet fresh: phi lands where the link is compromised and the
    member attacked; the residual is received - predicted."""
    b, n = 2, 2
    x = np.array([[[1.0, 2.0], [3.0, 4.0]]] * b)
    adj = ~np.eye(n, dtype=bool)
    ring, inbox = channel.initial(x, np.ones_like(x), adj, 0)
    draws = (np.zeros((b, 1, n, n), dtype=np.int64), np.zeros((b, 1, n, n), dtype=bool),
             np.zeros((b, 1), dtype=bool))
    compromised = np.zeros((b, n, n), dtype=bool)
    compromised[:, 0, 1] = True
    injection = np.full((b, n, n, 2), 0.5)
    false_data = (targets(compromised, np.array([True, False])), channel.NO_VALUES, injection,
                  channel.NO_FLAGS)
    predicted = np.zeros((b, n, n, 2))
    _, packets, a_pcc, phi, inbox, used, residual = channel.transmit(
        np.zeros(b, dtype=np.int64), x, np.ones_like(x), ring, draws, inbox, false_data,
        predicted, adj, True)
    assert packets[2][:, 0, 1].all() and a_pcc.tolist() == [1.0, 1.0]
    np.testing.assert_array_equal(phi[0, 0, 1], [0.5, 0.5])
    assert not phi[1].any() and not phi[0, 1, 0].any()
    np.testing.assert_array_equal(used[0, 0, 1], [3.5, 4.5])
    np.testing.assert_array_equal(residual, used)
