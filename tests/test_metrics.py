"""Trajectory metrics on small hand-made arrays with hand-computed expectations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rhpc_env.metrics import (
    detection_rate,
    error_band,
    false_alarm_rate,
    frequency_deviation,
    gfl_limit_violations,
    gfm_sync_error,
    mean_spread,
    recovery_overshoot,
    reference_tracking_error,
    spread,
    time_mask,
    time_to_detect,
)


def _x() -> np.ndarray:
    """(B=2, T=3, N=3, 2). Member 0, P: steps [0, .1, .3], [0, .5, .2], [.1, .1, .1];
    Q = -P. Member 1 = 2 * member 0."""
    p0 = np.array([[0.0, 0.1, 0.3], [0.0, 0.5, 0.2], [0.1, 0.1, 0.1]])
    x0 = np.stack([p0, -p0], axis=-1)
    return np.stack([x0, 2 * x0])


def test_error_band_all_dgs_and_mask():
    x = _x()
    # spreads per step (member 0): 0.3, 0.5, 0.0
    np.testing.assert_allclose(spread(x)[0], [0.3, 0.5, 0.0])
    np.testing.assert_allclose(error_band(x), [0.5, 1.0])
    np.testing.assert_allclose(error_band(x, dim=1), [0.5, 1.0])
    mask = np.array([True, False, True])
    np.testing.assert_allclose(error_band(x, mask=mask), [0.3, 0.6])
    np.testing.assert_allclose(mean_spread(x), [0.8 / 3, 1.6 / 3])
    np.testing.assert_allclose(mean_spread(x, mask=mask), [0.15, 0.3])


def test_error_band_active_subset_and_no_active_step():
    x = _x()
    active = np.ones(x.shape, dtype=bool)
    active[:, :, 1] = False  # drop DG1 everywhere: spreads |x0 - x2| = 0.3, 0.2, 0.0
    np.testing.assert_allclose(error_band(x, active), [0.3, 0.6])
    active[:, 0] = False  # no active DG at step 0: that step is skipped
    np.testing.assert_allclose(error_band(x, active), [0.2, 0.4])
    np.testing.assert_allclose(mean_spread(x, active), [0.1, 0.2])
    # nothing selected at all: NaN
    assert np.all(np.isnan(error_band(x, np.zeros(x.shape, bool))))


def test_error_band_propagates_nonfinite():
    x = _x()
    x[0, 1, 1, 0] = np.inf
    x[1, 2, 0, 0] = np.nan
    band = error_band(x)
    assert band[0] == np.inf
    assert np.isnan(band[1])


def test_reference_tracking_error():
    x = _x()
    ref = np.zeros((2, 3, 2))
    ref[:, :, 0] = 0.1
    # member 0, P: |x - 0.1| = [.1, 0, .2], [.1, .4, .1], [0, 0, 0] -> sum 0.9 over 9 entries
    assert reference_tracking_error(x, ref, dim=0)[0] == pytest.approx(0.1)
    # Q vs 0: |-P| sums to 1.4 over 9
    assert reference_tracking_error(x, ref, dim=1)[0] == pytest.approx(1.4 / 9)
    assert reference_tracking_error(x, ref)[0] == pytest.approx(2.3 / 18)
    active = np.zeros(x.shape, dtype=bool)
    active[:, :, 2] = True  # only DG2: x = 0.3, 0.2, 0.1 for member 0
    mask = np.array([True, True, False])
    assert reference_tracking_error(x, ref, active, mask, dim=0)[0] == pytest.approx(0.15)
    assert np.isnan(reference_tracking_error(x, ref, mask=np.zeros(3, bool))).all()


def test_gfm_sync_error():
    x = _x()
    is_gfm = np.array([True, False, True])  # GFM spreads (member 0): .3, .2, 0
    np.testing.assert_allclose(gfm_sync_error(x, is_gfm), [0.3, 0.6])
    np.testing.assert_allclose(gfm_sync_error(x, np.array([False, True, False])), [0.0, 0.0])


def test_recovery_overshoot():
    t = np.arange(0.0, 6.01, 0.5)  # 13 samples, t_recover = 4.0 at index 8
    p = np.zeros((3, t.size))
    # member 0: falls from 1.0 at t = 4 to a final 0.2, undershooting to -0.1 at t = 4.5
    p[0, :9] = 1.0
    p[0, 9:] = [-0.1, 0.1, 0.2, 0.2]
    # member 1: rises from 0 to 0.5 monotonically: no overshoot
    p[1, 9:] = [0.2, 0.4, 0.5, 0.5]
    # member 2: sits at its final value 0.3, with a +-0.4 excursion (no direction: max |dev|)
    p[2] = 0.3
    p[2, 10] = -0.1
    ov = recovery_overshoot(p, t, t_recover=4.0, settle_s=0.5)  # settle: last 2 samples
    np.testing.assert_allclose(ov, [0.3, 0.0, 0.4])
    assert np.isnan(recovery_overshoot(p, t, t_recover=7.0)).all()


def test_frequency_deviation():
    f = np.array([[0.0, 0.1, -0.2, 0.1], [50.0, 50.0, 50.3, 50.0]])
    peak, rms = frequency_deviation(f[:1])
    assert peak[0] == pytest.approx(0.2)
    assert rms[0] == pytest.approx(math.sqrt((0.01 + 0.04 + 0.01) / 4))
    peak, rms = frequency_deviation(f[1:], nominal_hz=50.0, mask=np.array([1, 1, 0, 1], bool))
    assert peak[0] == pytest.approx(0.0) and rms[0] == pytest.approx(0.0)


def test_gfl_limit_violations():
    b, t, n = 2, 4, 3
    y = np.zeros((b, t, n, 2))
    lo = np.full((n, 2), -0.5)
    hi = np.full((n, 2), 0.5)
    hi[0] = np.inf  # DG0 is a GFM (unbounded; also not GFL)
    is_gfl = np.array([False, True, True])
    y[0, 0, 0, 0] = 9.0  # the GFM: ignored
    y[0, 1, 1, 0] = 0.5 + 1e-12  # within tol
    y[0, 2, 1, 1] = 0.6  # violation at step 2
    y[0, 2, 2, 0] = -0.7  # same step: counted once
    y[0, 3, 2, 1] = np.nan  # non-finite: violation
    y[1, :, 2, 0] = 1.0  # member 1: every step
    np.testing.assert_array_equal(gfl_limit_violations(y, lo, hi, is_gfl), [2, 4])
    mask = np.array([True, True, True, False])
    np.testing.assert_array_equal(gfl_limit_violations(y, lo, hi, is_gfl, mask=mask), [1, 3])


def _alarms():
    """B=2, T=5, N=2: links (i=1, j=0) and (0, 1). Attack starts at step 2."""
    al = np.zeros((2, 5, 2, 2), dtype=bool)
    comp = np.zeros((2, 2, 2), dtype=bool)
    comp[0, 1, 0] = True
    comp[1, 1, 0] = comp[1, 0, 1] = True
    al[0, 1, 1, 0] = True  # before start on a compromised link: not a detection
    al[0, 3, 1, 0] = True  # detected 1 step after start
    al[0, 0, 0, 1] = al[0, 4, 0, 1] = True  # two false alarms on the honest link
    al[1, 2, 0, 1] = True  # member 1: link (0, 1) detected at the start step; (1, 0) never
    return al, comp


def test_detection_rate_and_time_to_detect():
    al, comp = _alarms()
    np.testing.assert_allclose(detection_rate(al, comp, 2), [1.0, 0.5])
    per_link, mean = time_to_detect(al, comp, 2, dt=0.01)
    assert per_link[0, 1, 0] == pytest.approx(0.01)
    assert np.isnan(per_link[0, 0, 1])  # not compromised
    assert per_link[1, 0, 1] == 0.0
    assert np.isnan(per_link[1, 1, 0])  # never detected
    np.testing.assert_allclose(mean, [0.01, 0.0])
    # nothing detected at all -> NaN mean, no warning
    _, mean = time_to_detect(np.zeros_like(al), comp, 2, dt=0.01)
    assert np.isnan(mean).all()
    assert np.isnan(detection_rate(al, np.zeros_like(comp), 2)).all()


def test_false_alarm_rate():
    al, comp = _alarms()
    # member 0: honest link (0, 1) over 5 steps, 2 alarms -> 0.4; member 1: no honest link
    far = false_alarm_rate(al, comp)
    assert far[0] == pytest.approx(0.4) and np.isnan(far[1])
    # with start: link (1, 0) is honest for steps 0, 1 too (1 alarm) -> 3 / 7
    far = false_alarm_rate(al, comp, start=2)
    assert far[0] == pytest.approx(3 / 7)
    assert far[1] == pytest.approx(0.0)  # 4 honest link-steps before start, no alarm
    # no attack: all links (diagonal excluded): member 0 has 4 alarms over 2 links x 5 steps
    np.testing.assert_allclose(false_alarm_rate(al), [0.4, 0.1])
    np.testing.assert_allclose(false_alarm_rate(al, mask=np.array([1, 1, 0, 0, 0], bool)),
                               [0.5, 0.0])


def test_time_mask():
    t = np.arange(6) * 0.5
    np.testing.assert_array_equal(time_mask(t, 1.0, 2.0), [0, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(time_mask(t, 2.0), [0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(time_mask(3 * np.arange(4) * 0.1, 0.3), [0, 1, 1, 1])


def test_rocof_backward_difference_and_units_axis():
    from rhpc_env.metrics import rocof

    f = np.array([[0.0, 0.01, 0.03, 0.03], [0.0, -0.02, 0.0, 0.0]])  # Hz, dt = 10 ms
    np.testing.assert_allclose(rocof(f, 0.01), [2.0, 2.0])
    mask = np.array([True, True, False, False])  # only the step-1 rate is masked in
    np.testing.assert_allclose(rocof(f, 0.01, mask), [1.0, 2.0])
    per_unit = np.stack([f, 3 * f], axis=-1)  # (B, T, G): the largest unit counts
    np.testing.assert_allclose(rocof(per_unit, 0.01), [6.0, 6.0])
    assert np.isnan(rocof(f, 0.01, np.array([True, False, False, False]))).all()
