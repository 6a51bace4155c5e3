"""Detectors: chi-square, CUSUM and attention alarms, non-fresh links, non-finite residuals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rhpc_env.config import DetectorConfig
from rhpc_env.cyber.detectors import (
    DetectorState,
    chi2_false_alarm_prob,
    chi2_sf,
    chi2_threshold,
    cusum_steps_to_alarm,
    detect,
)

B, N = 2, 3
ADJ = ~np.eye(N, dtype=bool)
FRESH = np.ones((B, N, N), dtype=bool)
# std a power of two so that r / std is exact in binary floating point
CFG = DetectorConfig(residual_std=(0.25, 0.25), chi2_threshold=13.8, cusum_drift=1.0,
                     cusum_threshold=20.0, attention_threshold=0.02, attention_steps=20)


def _residual(z_p: float = 0.0, z_q: float = 0.0, link=(0, 1, 0)) -> np.ndarray:
    """A residual of z_p, z_q standard deviations on one link, 0 elsewhere."""
    r = np.zeros((B, N, N, 2))
    r[link] = (z_p * CFG.residual_std[0], z_q * CFG.residual_std[1])
    return r


def test_chi2_alarms_on_big_residual_not_on_small():
    state = DetectorState.zeros(B, N)
    _, alarms = detect(state, _residual(3.0, 3.0), FRESH, None, ADJ, CFG)  # 18 > 13.8
    assert alarms["chi2"][0, 1, 0] and alarms["any"][0, 1, 0]
    assert alarms["chi2"].sum() == 1
    _, alarms = detect(state, _residual(2.0, 2.0), FRESH, None, ADJ, CFG)  # 8 < 13.8
    assert not alarms["chi2"].any()
    assert not alarms["cusum"].any()  # one step: g = 2 sqrt(2) - 1 < 20


def test_cusum_accumulates_small_bias_and_alarms_after_expected_steps():
    # A persistent residual of 1.5 std in P: ||z|| = 1.5, chi2 = 2.25 never alarms. Each fresh
    # step g grows by ||z|| - drift = 0.5, so g(n) = 0.5 n and the alarm (g > 20) first comes at
    # n = floor(20 / 0.5) + 1 = 41; g is then reset to 0, so the next one is at n = 82.
    assert cusum_steps_to_alarm(1.5, CFG) == 41
    state = DetectorState.zeros(B, N)
    alarm_steps = []
    for n in range(1, 100):
        state, alarms = detect(state, _residual(1.5), FRESH, None, ADJ, CFG)
        assert not alarms["chi2"].any()
        if alarms["cusum"][0, 1, 0]:
            alarm_steps.append(n)
            assert state.g[0, 1, 0] == 0.0
        assert alarms["cusum"].sum() <= 1
    assert alarm_steps == [41, 82]
    assert state.g[0, 1, 0] == pytest.approx(0.5 * (99 - 82))
    assert np.all(state.g[1] == 0.0)


def test_cusum_does_not_grow_below_drift():
    state = DetectorState.zeros(B, N)
    for _ in range(500):
        state, alarms = detect(state, _residual(0.6, 0.6), FRESH, None, ADJ, CFG)  # 0.85 < 1
        assert not alarms["any"].any()
    assert np.all(state.g == 0.0)
    assert cusum_steps_to_alarm(0.9, CFG) == math.inf


def test_attention_flags_after_k_steps_loss_holds_run_recovery_resets():
    state = DetectorState.zeros(B, N)
    w = np.full((B, N, N), 0.5)
    w[0, 1, 0] = 0.01  # under the 0.02 threshold
    zero = np.zeros((B, N, N, 2))
    fired = []
    for n in range(1, 26):
        fresh = FRESH.copy()
        if n == 10:  # a lost packet in the run: no alarm, counter held (not reset, not advanced)
            fresh[0, 1, 0] = False
        state, alarms = detect(state, zero, fresh, w, ADJ, CFG)
        if alarms["attention"][0, 1, 0]:
            fired.append(n)
        assert alarms["attention"].sum() <= 1
    # 20 consecutive fresh low steps are reached at n = 21 (step 10 was lost)
    assert fired == list(range(21, 26))
    assert state.low_count[0, 1, 0] == 24
    w[0, 1, 0] = 0.3
    state, alarms = detect(state, zero, FRESH, w, ADJ, CFG)
    assert not alarms["attention"].any() and state.low_count[0, 1, 0] == 0


@pytest.mark.parametrize("value", [1e12, np.inf, -np.inf, np.nan, 1e300])
def test_huge_and_nonfinite_residuals_alarm_with_finite_state(value):
    state = DetectorState.zeros(B, N)
    r = np.zeros((B, N, N, 2))
    r[1, 2, 0, 0] = value
    with np.errstate(all="raise"):  # no floating-point warnings either
        for _ in range(3):
            state, alarms = detect(state, r, FRESH, np.full((B, N, N), 0.5), ADJ, CFG)
            assert alarms["chi2"][1, 2, 0] and alarms["cusum"][1, 2, 0] and alarms["any"][1, 2, 0]
            assert alarms["any"].sum() == 1
            assert np.all(np.isfinite(state.g))
            assert np.all(state.g >= 0)


def test_non_fresh_and_non_adjacent_links_neither_alarm_nor_update():
    state = DetectorState.zeros(B, N)
    state, _ = detect(state, _residual(1.5), FRESH, None, ADJ, CFG)
    g_before = state.g.copy()
    assert g_before[0, 1, 0] == 0.5
    big = np.full((B, N, N, 2), np.inf)
    low_w = np.zeros((B, N, N))
    not_fresh = np.zeros((B, N, N), dtype=bool)
    for _ in range(30):
        state, alarms = detect(state, big, not_fresh, low_w, ADJ, CFG)
        for kind in ("chi2", "cusum", "attention", "any"):
            assert not alarms[kind].any()
    np.testing.assert_array_equal(state.g, g_before)
    assert np.all(state.low_count == 0)
    # the diagonal (no self link in adj) never alarms even when "fresh"
    _, alarms = detect(state, big, FRESH, low_w, ADJ, CFG)
    assert not alarms["any"][:, np.arange(N), np.arange(N)].any()
    assert alarms["chi2"][:, ADJ].all()


def test_input_state_not_modified():
    state = DetectorState.zeros(B, N)
    detect(state, _residual(1.5), FRESH, np.zeros((B, N, N)), ADJ, CFG)
    assert np.all(state.g == 0) and np.all(state.low_count == 0)


def test_chi2_threshold_and_sf():
    assert chi2_threshold(1e-3) == pytest.approx(-2 * math.log(1e-3))
    assert chi2_threshold(1e-3) == pytest.approx(13.8155, abs=1e-4)
    assert chi2_sf(chi2_threshold(0.05)) == pytest.approx(0.05)
    # 4 dof: sf(x) = e^(-x/2) (1 + x/2); the 5 % critical value is 9.4877
    assert chi2_threshold(0.05, dof=4) == pytest.approx(9.4877, abs=1e-3)
    assert chi2_sf(9.4877, dof=4) == pytest.approx(math.exp(-9.4877 / 2) * (1 + 9.4877 / 2))
    assert chi2_false_alarm_prob(CFG) == pytest.approx(math.exp(-6.9))
    with pytest.raises(ValueError):
        chi2_threshold(0.0)
    with pytest.raises(ValueError):
        chi2_sf(1.0, dof=3)


def test_chi2_empirical_false_alarm_rate_matches():
    p = 0.01
    cfg = DetectorConfig(residual_std=(0.01, 0.02), chi2_threshold=chi2_threshold(p))
    rng = np.random.default_rng(0)
    b, n = 1000, 10
    r = rng.standard_normal((b, n, n, 2)) * np.array(cfg.residual_std)
    _, alarms = detect(DetectorState.zeros(b, n), r, np.ones((b, n, n), bool), None,
                       np.ones((n, n), bool), cfg)
    assert alarms["chi2"].mean() == pytest.approx(p, abs=0.002)  # 100k samples, sd 3e-4
