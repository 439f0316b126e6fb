"""F1 at a pixel radius beside the report's metrics: hand-built cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utils.metrics import f1_at, f1_counts, f1_summary, format_f1_line, format_report_line

NAN = [math.nan, math.nan]
CORNERS = np.array([[10.0, 10.0], [10.0, 100.0], [100.0, 100.0], NAN])  # the last one is invisible


def counts(peaks, values, corners=CORNERS, threshold=0.5, radius=20.0):
    return f1_counts(np.array(peaks, float).reshape(-1, 2), np.array(values, float), corners, threshold, radius)


def test_perfect_and_empty():
    assert counts([[10, 10], [10, 100], [100, 100]], [0.9, 0.8, 0.7]) == (3, 0, 0)
    assert counts([], []) == (0, 0, 3)
    assert counts([[50, 50]], [1.0], corners=np.array([NAN])) == (0, 1, 0)


def test_threshold_is_absolute_and_inclusive():
    assert counts([[10, 10], [10, 100]], [0.5, 0.49]) == (1, 0, 2)
    assert counts([[10, 10], [10, 100]], [0.3, 0.2], threshold=0.25) == (1, 0, 2)


def test_radius_inclusive_and_invisible_corner_is_no_target():
    assert counts([[10, 30]], [1.0]) == (1, 0, 2)  # exactly 20 px away
    assert counts([[10, 30.01]], [1.0]) == (0, 1, 3)
    assert counts([[10, 30]], [1.0], radius=5) == (0, 1, 3)


def test_one_to_one_best_peak_first():
    # two peaks near one corner: the stronger one takes it, the other is a false positive
    assert counts([[12, 12], [10, 10]], [0.6, 0.9]) == (1, 1, 2)
    # the best peak takes its nearest corner, leaving the second one the farther corner
    c = np.array([[0.0, 0.0], [0.0, 30.0]])
    assert counts([[0, 12], [0, 18]], [0.9, 0.8], corners=c) == (2, 0, 0)
    assert counts([[0, 16], [0, 40]], [0.9, 0.8], corners=c) == (1, 1, 1)  # (0,16) takes (0,30): 14 < 16


def test_dataset_sums_then_ratios():
    peaks = [(np.array([[10, 10], [50, 50]]), np.array([0.9, 0.8])), (np.zeros((0, 2)), np.zeros(0))]
    corners = [CORNERS, np.array([[5.0, 5.0]])]
    f = f1_at(peaks, corners)
    assert (f["tp"], f["fp"], f["fn"]) == (1, 1, 3)
    assert f["f1_precision"] == pytest.approx(50.0)
    assert f["f1_recall"] == pytest.approx(25.0)
    assert f["f1"] == pytest.approx(100 * 2 / (2 + 1 + 3))
    with pytest.raises(ValueError):
        f1_at(peaks, corners[:1])


def test_zero_denominators_are_nan():
    f = f1_summary(0, 0, 0)
    assert math.isnan(f["f1_precision"]) and math.isnan(f["f1_recall"]) and math.isnan(f["f1"])
    f = f1_summary(0, 0, 4)
    assert math.isnan(f["f1_precision"]) and f["f1_recall"] == 0 and f["f1"] == 0


def test_lines():
    f = f1_summary(3, 1, 2)
    assert format_f1_line(f, 20.0, 0.5) == (" * F1@20px (peaks >= 0.5): Precision(%): 75.000\tRecall(%): 60.000"
                                            "\tF1(%): 66.667\t(TP 3, FP 1, FN 2)")
    summary = {"recall": 62.5, "precision1": 100.0, "precision2": 75.0, "precision3": float("nan"),
               "precision4": 50.0}
    # the report's line is untouched, byte for byte
    assert format_report_line(summary) == " * Recall(%): 62.500\t * Precision(%):  (100.000, 75.000, nan, 50.000)"
