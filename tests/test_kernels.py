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
