"""Calibrated peak probabilities: the logistic fit, the features and the calibration error, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utils.metrics import calibration as cal


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_fit_recovers_the_group_frequencies():
    # one binary feature: the maximum-likelihood fit puts each group at its own frequency, so
    # intercept = logit(2/8) and weight = logit(8/10) - logit(2/8)
    x = np.array([[0.0]] * 8 + [[1.0]] * 10)
    y = np.array([1, 1] + [0] * 6 + [1] * 8 + [0] * 2)
    w, b = cal.fit_logistic(x, y, l2=0.0)
    assert b == pytest.approx(logit(0.25), abs=1e-8)
    assert w[0] == pytest.approx(logit(0.8) - logit(0.25), abs=1e-8)


def test_fit_stays_finite_on_separable_peaks():
    x = np.array([[0.1], [0.2], [0.8], [0.9]])
    w, b = cal.fit_logistic(x, np.array([0, 0, 1, 1]))
    assert np.isfinite(w).all() and math.isfinite(b) and w[0] > 0


def test_features_of_ranked_peaks():
    f = cal.peak_features([0.8, 0.4, 0.2])
    np.testing.assert_allclose(f, [[0.8, 0.0, 1.0], [0.4, 1 / 8, 0.5], [0.2, 2 / 8, 0.25]])
    assert cal.peak_features([]).shape == (0, 3)
    assert cal.peak_features([0.5] * 12)[-1, 1] == 1.0  # ranks beyond MAX_RANK share its weight


def test_near_corner_is_any_visible_corner_in_reach():
    corners = np.array([[10.0, 10.0], [np.nan, np.nan], [100.0, 100.0]])
    peaks = np.array([[10.0, 17.9], [12.0, 12.0], [100.0, 108.5], [np.nan, np.nan]])
    np.testing.assert_array_equal(cal.near_corner(peaks, corners), [True, True, False, False])
    assert not cal.near_corner(peaks, np.full((4, 2), np.nan)).any()


def test_expected_calibration_error_by_hand():
    # bins: [0, .1): p .05 y 0 -> .05 x 1/4; [.1, .2): p .15 y .5 -> .35 x 2/4; [.9, 1]: p .95 y 1 -> .05 x 1/4
    p = np.array([0.05, 0.15, 0.15, 0.95])
    y = np.array([0, 1, 0, 1])
    assert cal.expected_calibration_error(p, y) == pytest.approx(0.0125 + 0.175 + 0.0125)
    assert cal.reliability(p, y) == [(0.0, 0.05, 0.0, 1), (0.1, 0.15, 0.5, 2), (0.9, 0.95, 1.0, 1)]
    assert cal.expected_calibration_error(np.array([1.0]), np.array([1])) == 0.0  # p = 1 falls in the last bin
    assert math.isnan(cal.expected_calibration_error(np.array([]), np.array([])))


def test_a_fitted_record_predicts_what_it_was_fitted_on():
    rng = np.random.default_rng(0)
    values, labels = [], []
    for _ in range(400):  # images of 4 ranked peaks; truth: the higher the value, the likelier a corner
        v = np.sort(rng.uniform(0.05, 1.0, 4))[::-1]
        values.append(v)
        labels.append(rng.uniform(size=4) < v)
    x = np.vstack([cal.peak_features(v) for v in values])
    y = np.concatenate(labels)
    w, b = cal.fit_logistic(x, y)
    rec = cal.calibration_record(w, b, "test", len(y))
    p = np.concatenate([cal.probability(rec, v) for v in values])
    assert cal.expected_calibration_error(p, y) < 0.05
    assert cal.expected_calibration_error(np.concatenate(values), y) < 0.05  # here the value is already calibrated
    assert cal.expected_calibration_error(np.full(len(y), 0.9), y) > 0.3  # an uncalibrated constant is not
    with pytest.raises(ValueError):
        cal.probability({**rec, "features": ["value"]}, [0.5])


def test_ece_floor_is_the_error_of_labels_drawn_from_p():
    # p in {0, 1}: the drawn labels equal p, nothing to err on; one peak at 0.5: its label is 0 or 1, an error of 0.5
    assert cal.ece_floor(np.array([0.0, 1.0, 1.0])) == 0.0
    assert cal.ece_floor(np.array([0.5])) == pytest.approx(0.5)
    # two peaks at 0.5 share a bin: the frequency is 0, 0.5 or 1 with chances 1/4, 1/2, 1/4 -> expected error 1/4
    assert cal.ece_floor(np.array([0.5, 0.5]), draws=4000) == pytest.approx(0.25, abs=0.02)
    # the floor falls with the number of peaks
    assert cal.ece_floor(np.full(1000, 0.3)) < cal.ece_floor(np.full(10, 0.3)) / 5
    assert math.isnan(cal.ece_floor(np.array([])))
