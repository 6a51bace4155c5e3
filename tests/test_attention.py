"""Multi-scale attention: features, held scores, per-node sigma, stability under huge injections."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rhpc_env.config import AttentionConfig
from rhpc_env.control.attention import (
    attention_weights,
    init_attention,
    masked_softmax,
    neighbour_values,
    update,
)

ADJ3 = ~np.eye(3, dtype=bool)


def cfg(**kw):
    return AttentionConfig(**kw)


def test_masked_softmax_rows_sum_to_one_and_empty_rows_zero():
    rng = np.random.default_rng(1)
    scores = rng.normal(0, 50, (4, 5, 5))
    mask = rng.random((4, 5, 5)) < 0.5
    mask[0, 2] = False
    scores[~mask] = np.nan  # entries off the mask never leak
    w, has_any = masked_softmax(scores, mask)
    assert np.all(np.isfinite(w))
    assert not has_any[0, 2] and np.all(w[0, 2] == 0.0)
    np.testing.assert_allclose(w.sum(axis=2)[has_any], 1.0)
    assert np.all(w[~mask] == 0.0)
    # 4-D form (B, N, N, 2): per-dimension rows
    w4, has4 = masked_softmax(np.stack([scores, scores], -1), np.stack([mask, mask & False], -1))
    assert has4.shape == (4, 5, 2) and not has4[..., 1].any()
    np.testing.assert_allclose(w4[..., 0], w)
    assert np.all(w4[..., 1] == 0.0)


def test_masked_softmax_stable_for_huge_scores():
    scores = np.array([[[0.0, -1e30, -2.0, -np.inf, np.nan]]])
    mask = np.array([[[True, True, True, True, True]]])
    w, _ = masked_softmax(scores, mask)
    assert np.all(np.isfinite(w)) and w.sum() == pytest.approx(1.0)
    assert w[0, 0, 1] == 0.0 and w[0, 0, 3] == 0.0 and w[0, 0, 4] == 0.0
    assert w[0, 0, 0] == pytest.approx(1 / (1 + math.exp(-2.0)))


def test_weights_sum_to_one_after_update():
    rng = np.random.default_rng(2)
    x = rng.normal(0, 0.1, (3, 4, 2))
    adj = ~np.eye(4, dtype=bool)
    adj[0, 3] = False
    c = cfg()
    st_ = init_attention(x, adj, c)
    recv = neighbour_values(x, adj) + rng.normal(0, 0.05, (3, 4, 4, 2))
    st_, scores = update(st_, recv, x, np.ones((3, 4, 4), bool), adj, c, c.sigma)
    assert np.all(np.isneginf(scores[:, ~adj]))
    w = attention_weights(scores, adj)
    np.testing.assert_allclose(w.sum(axis=2), 1.0)
    assert np.all(w[:, 0, 3] == 0.0)


@pytest.mark.parametrize("inj", [1e12, -1e12, np.inf, -np.inf, np.nan])
def test_huge_injection_gets_zero_weight(inj):
    x = np.array([[[0.1, 0.0], [0.12, 0.01], [0.09, -0.01]]])
    c = cfg()
    st_ = init_attention(x, ADJ3, c)
    recv = neighbour_values(x, ADJ3)
    recv[0, 0, 1, 0] = inj  # link DG2 -> DG1 attacked in P
    recv[0, 1, 1] = np.nan  # off adj (diagonal): ignored
    fresh = np.ones((1, 3, 3), bool)
    for _ in range(3):
        st_, scores = update(st_, recv, x, fresh, ADJ3, c, c.sigma)
        assert not np.any(np.isnan(scores))
        assert np.all(np.isfinite(scores[0][ADJ3]))
        w = attention_weights(scores, ADJ3)
        assert np.all(np.isfinite(w))
        assert w[0, 0, 1] < 1e-12
        assert w[0, 0, 2] == pytest.approx(1.0)
    for arr in (st_.recv_hist, st_.recv_ema, st_.own_ema):
        assert np.all(np.isfinite(arr))


def test_held_score_on_lost_packet():
    x = np.zeros((1, 3, 2))
    c = cfg(sigma=(1.0, 0.0, 0.0))
    st_ = init_attention(x, ADJ3, c)
    recv = neighbour_values(x, ADJ3)
    recv[0, 0, 1] = [0.3, 0.4]  # instantaneous distance 0.5
    st_, s1 = update(st_, recv, x, np.ones((1, 3, 3), bool), ADJ3, c, c.sigma)
    assert s1[0, 0, 1] == pytest.approx(-0.5)
    recv2 = recv.copy()
    recv2[0, 0, 1] = [3.0, 4.0]  # the estimate differs, but the packet was lost
    recv2[0, 0, 2] = [0.0, 1.0]  # fresh: its score changes to -1
    fresh = np.ones((1, 3, 3), bool)
    fresh[0, 0, 1] = False
    st_, s2 = update(st_, recv2, x, fresh, ADJ3, c, c.sigma)
    assert s2[0, 0, 1] == pytest.approx(-0.5)
    assert s2[0, 0, 2] == pytest.approx(-1.0)
    # the estimate still entered the link's features (the EMA moved towards it)
    assert st_.recv_ema[0, 0, 1, 0] > 0.3


def _feed(sequence, include_initial, sigma, window=3, gamma=0.5):
    """Own state 0, one link carrying P = sequence[k]; returns the link's score per step."""
    x = np.zeros((1, 2, 2))
    adj = ~np.eye(2, dtype=bool)
    c = cfg(window=window, gamma=gamma, sigma=sigma)
    st_ = init_attention(x, adj, c, include_initial=include_initial)
    out = []
    for v in sequence:
        recv = np.zeros((1, 2, 2, 2))
        recv[0, 0, 1, 0] = v
        st_, scores = update(st_, recv, x, np.ones((1, 2, 2), bool), adj, c, c.sigma)
        out.append(-scores[0, 0, 1])
    return np.array(out)


def test_moving_average_excludes_current_sample():
    # W = 3, x(0) = 0 recorded at init, then 1, 2, 3, 4:
    # k=1: mean(0) = 0; k=2: mean(0, 1) = 0.5; k=3: mean(0, 1, 2) = 1; k=4: mean(1, 2, 3) = 2
    np.testing.assert_allclose(_feed([1, 2, 3, 4], True, (0, 1, 0)), [0.0, 0.5, 1.0, 2.0])
    # without the initial sample, the first step uses the current value: 1, then mean(1) = 1,
    # mean(1, 2) = 1.5, mean(1, 2, 3) = 2
    np.testing.assert_allclose(_feed([1, 2, 3, 4], False, (0, 1, 0)), [1.0, 1.0, 1.5, 2.0])


def test_exponential_average():
    # gamma = 0.5 from r3 = 0: 0.5, 0.5*0.5 + 0.5*2 = 1.25, 0.625 + 1.5 = 2.125
    np.testing.assert_allclose(_feed([1, 2, 3], True, (0, 0, 1)), [0.5, 1.25, 2.125])


def test_sigma_shapes_global_per_batch_per_node():
    rng = np.random.default_rng(3)
    b, n = 2, 3
    x = rng.normal(0, 0.1, (b, n, 2))
    c = cfg(sigma=(1.0, 1.0, 1.0))
    st0 = init_attention(x, ADJ3, c)
    recv = neighbour_values(x, ADJ3) + rng.normal(0, 0.1, (b, n, n, 2))
    fresh = np.ones((b, n, n), bool)
    base = [update(st0, recv, x, fresh, ADJ3, c, np.eye(3)[s])[1] for s in range(3)]
    sig = rng.uniform(0, 10, (b, n, 3))
    _, scores = update(st0, recv, x, fresh, ADJ3, c, sig)
    expect = sum(sig[:, :, s, None] * base[s] for s in range(3))
    np.testing.assert_allclose(scores[:, ADJ3], expect[:, ADJ3])
    sig_b = rng.uniform(0, 10, (b, 3))
    _, scores_b = update(st0, recv, x, fresh, ADJ3, c, sig_b)
    expect_b = sum(sig_b[:, None, s, None] * base[s] for s in range(3))
    np.testing.assert_allclose(scores_b[:, ADJ3], expect_b[:, ADJ3])
    with pytest.raises(ValueError):
        update(st0, recv, x, fresh, ADJ3, c, np.ones((4,)))
    with pytest.raises(ValueError):
        update(st0, recv, x, fresh, ADJ3, c, (-1.0, 1.0, 1.0))


def test_disabled_attention_gives_uniform_weights():
    x = np.array([[[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]]])
    c = cfg(enabled=False)
    st_ = init_attention(x, ADJ3, c)
    _, scores = update(st_, neighbour_values(x, ADJ3), x, np.ones((1, 3, 3), bool), ADJ3, c,
                       c.sigma)
    np.testing.assert_allclose(attention_weights(scores, ADJ3)[0], (ADJ3 * 0.5))


@settings(max_examples=30, deadline=None)
@given(st.floats(min_value=-1e300, max_value=1e300, allow_nan=False),
       st.floats(min_value=0.0, max_value=1e6))
def test_any_injection_and_sigma_gives_finite_weights(inj, sigma):
    x = np.zeros((1, 3, 2))
    c = cfg()
    st_ = init_attention(x, ADJ3, c)
    recv = neighbour_values(x, ADJ3)
    recv[0, 2, 0] = inj
    _, scores = update(st_, recv, x, np.ones((1, 3, 3), bool), ADJ3, c, (sigma, sigma, sigma))
    w = attention_weights(scores, ADJ3)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(axis=2), 1.0)
