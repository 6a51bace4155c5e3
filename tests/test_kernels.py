"""The env layer's compiled kernels against the numpy they replace, bit for bit."""

import numpy as np
import pytest

from rhpc_env.envs import kernels
from rhpc_env.envs.core import action_to_sigma


@pytest.mark.parametrize("sizes", [range(0, 140), [255, 256, 257, 1000, 1023, 4097, 100_003]])
def test_np_sum_is_numpy_sum_bit_for_bit(sizes):
    rng = np.random.default_rng(0)
    for n in sizes:
        a = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
        assert kernels.np_sum(a) == np.sum(a), n


def test_defender_sigma_is_action_to_sigma_with_cleaning():
    rng = np.random.default_rng(1)
    ref = np.array([0.5, 2.0, 7.0])
    a = rng.uniform(-1.5, 1.5, (4, 3))
    a[0, 0], a[1, 1], a[2, 2] = np.nan, np.inf, -np.inf
    clean = np.clip(np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    want = action_to_sigma(clean, ref, 10.0)
    got = kernels.defender_sigma(a.ravel(), ref, 10.0, 8)
    np.testing.assert_array_equal(got[:4], want)
    np.testing.assert_array_equal(got[4:], want)  # rows B.. (the twins) repeat rows 0..B-1


def test_attacker_injection_returns_new_arrays_and_leaves_its_inputs():
    """Kernels take small named structs and return their results (nothing written in place)."""
    slots = kernels.Slots(np.array([[1, 2]]), np.array([[0, 1]]), np.array([[True, False]]))
    phi = np.full((1, 2, 2), 0.5)
    action = np.array([1.0, np.nan, 2.0, -np.inf])
    for form, want in ((0, [0.25, 0.0]), (1, [0.75, 0.5]), (2, [0.25, 0.0])):
        new, injection, hold = kernels.attacker_injection(action, np.array([True]), slots, phi,
                                                          form, 0.25, 2, 3)
        np.testing.assert_array_equal(phi, 0.5)  # the input is untouched
        np.testing.assert_array_equal(new[0, 0], want)
        assert injection.shape == (2, 3, 3, 2) and not injection[1].any()  # the twin row: 0
        np.testing.assert_array_equal(injection[0, 1, 0], want)
        assert not injection[0, 2, 1].any()  # an invalid slot carries nothing
        assert hold.sum() == (form == 2) and hold[0, 1, 0] == (form == 2)


def test_update_seen_copies_only_fresh_slots():
    n = 3
    fresh = np.zeros((1, n, n), bool)
    fresh[0, 1, 0] = True
    delivered = np.arange(18.0).reshape(1, n, n, 2)
    flags = np.zeros((1, n, n), bool)
    links = kernels.Links(fresh=fresh, delivered=delivered, used=-delivered,
                          residual=np.zeros((1, n, n, 2)), weights=np.zeros((1, n, n)),
                          chi2=flags, cusum=flags, attention=flags, any=flags,
                          phi=np.zeros((1, n, n, 2)))
    slots = kernels.Slots(np.array([[1, 2]]), np.array([[0, 1]]), np.array([[True, True]]))
    sent, received = np.ones((1, 2, 2)), np.ones((1, 2, 2))
    new_sent, new_received = kernels.update_seen(links, slots, sent, received)
    np.testing.assert_array_equal(new_sent[0, 0], delivered[0, 1, 0])
    np.testing.assert_array_equal(new_received[0, 0], -delivered[0, 1, 0])
    np.testing.assert_array_equal(new_sent[0, 1], 1.0)
    assert np.all(sent == 1.0) and np.all(received == 1.0)
