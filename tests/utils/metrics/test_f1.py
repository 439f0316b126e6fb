"""The F1 line as the ViCoS towel benchmark (CeDiRNet-3DoF) defines it: hand-worked cases.

Peaks above a score threshold (strictly) are assigned one to one to the visible corners by the
Hungarian algorithm; a pair closer than the radius (strictly) is a TP; precision, recall and F1 are
per image, averaged over images; the reported F1 is the best over the thresholds 0.01..0.99.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from utils.metrics.f1 import F1_THRESHOLDS, assign_one_to_one, f1_at, format_f1_line, image_f1
from utils.metrics.report import format_report_line

NAN = [math.nan, math.nan]


def img(peaks, values):
    return (np.array(peaks, float).reshape(-1, 2), np.array(values, float))


def corners(*pts):
    return np.array(pts, float).reshape(-1, 2)


def test_hungarian_beats_greedy_on_the_issue_case():
    # corners (0,0), (0,30); peaks (0,14)@0.9, (0,-6)@0.8. Greedy, best peak first: (0,14) takes the nearer
    # (0,0) (14 px), and (0,-6) is 36 px from (0,30): TP 1. The assignment pairs (0,14)-(0,30) (16 px) and
    # (0,-6)-(0,0) (6 px): TP 2.
    c = corners((0, 0), (0, 30))
    pk = img([[0, 14], [0, -6]], [0.9, 0.8])
    assert sorted(assign_one_to_one(pk[0], c, 20.0)) == [(0, 1), (1, 0)]
    f = f1_at([pk], [c], threshold=0.5)
    assert (f["tp"], f["fp"], f["fn"]) == (2, 0, 0) and f["f1"] == pytest.approx(100.0)
    f = f1_at([pk], [c])  # the sweep: every threshold under 0.8 keeps both; the lowest is named
    assert (f["tp"], f["fp"], f["fn"]) == (2, 0, 0) and f["f1"] == pytest.approx(100.0)
    assert f["threshold"] == pytest.approx(0.01) and f["best_of_sweep"]


def test_radius_is_strict():
    c = corners((10, 10))
    assert assign_one_to_one(np.array([[10.0, 30.0]]), c, 20.0) == []  # exactly 20 px: no match
    assert assign_one_to_one(np.array([[10.0, 29.99]]), c, 20.0) == [(0, 0)]
    assert assign_one_to_one(np.array([[22.0, 26.0]]), c, 20.0) == []  # 12-16-20 triangle: 20 px
    assert assign_one_to_one(np.array([[10.0, 29.99]]), c, 5.0) == []


def test_assignment_weighs_inverse_distances_as_the_benchmark():
    # the benchmark maximises the sum of 1/distance: the 1-px pair (weight 1) beats the two pairs
    # (0,1)-(0,10) and (0,-11)-(0,0) (1/9 + 1/11), so one TP where a most-pairs matching would find two
    c = corners((0, 0), (0, 10))
    assert assign_one_to_one(np.array([[0.0, 1.0], [0.0, -11.0]]), c, 20.0) == [(0, 0)]


def test_invisible_corners_take_no_part():
    c = corners((10, 10), NAN, (100, 100))
    assert sorted(assign_one_to_one(np.array([[100.0, 101.0], [11.0, 10.0]]), c, 20.0)) == [(0, 2), (1, 0)]
    f = f1_at([img([[11, 10]], [0.9])], [c], threshold=0.5)
    assert (f["tp"], f["fp"], f["fn"]) == (1, 0, 1)


def test_per_image_mean_not_pooled_counts():
    # A: one corner found: P 1, R 1, F1 1. B: 1 of 3 corners found and one false peak: P 1/2, R 1/3, F1 0.4.
    a = (img([[10, 10]], [0.9]), corners((10, 10)))
    b = (img([[10, 10], [200, 200]], [0.9, 0.9]), corners((10, 10), (10, 100), (100, 100)))
    f = f1_at([a[0], b[0]], [a[1], b[1]], threshold=0.5)
    assert f["f1"] == pytest.approx(100 * (1.0 + 0.4) / 2)
    assert f["f1_precision"] == pytest.approx(100 * (1.0 + 0.5) / 2)
    assert f["f1_recall"] == pytest.approx(100 * (1.0 + 1 / 3) / 2)
    # the summed counts are reported beside it (their pooled F1 would be 2*2 / (2*2 + 1 + 2) = 57.1%)
    assert (f["tp"], f["fp"], f["fn"]) == (2, 1, 2)


def test_threshold_is_strict_and_the_sweep_names_the_best():
    # one corner; a true peak at 0.6 and a false one at 0.3. t < 0.3: both kept, F1 2/3; 0.3 <= t < 0.6:
    # the true one only, F1 1; t >= 0.6: none, F1 0. A peak counts when its score exceeds t.
    pk, c = img([[10, 10], [100, 100]], [0.6, 0.3]), corners((10, 10))
    f = f1_at([pk], [c])
    assert f["f1"] == pytest.approx(100.0) and f["threshold"] == pytest.approx(0.30)
    assert (f["tp"], f["fp"], f["fn"]) == (1, 0, 0)
    assert f1_at([pk], [c], threshold=0.29)["f1"] == pytest.approx(100 * 2 / 3)
    assert f1_at([pk], [c], threshold=0.6)["f1"] == 0.0  # 0.6 does not exceed 0.6
    g = f1_at([pk], [c], threshold=0.5)
    assert g["threshold"] == 0.5 and not g["best_of_sweep"]
    assert F1_THRESHOLDS[0] == 0.01 and F1_THRESHOLDS[-1] == 0.99 and len(F1_THRESHOLDS) == 99


def test_empty_images_follow_the_benchmark():
    # CeDiRNet-3DoF's evaluation: a ratio with a zero denominator is 0, so an image with no corner and
    # no peak has F1 0 (and so does one with peaks but no corner)
    assert image_f1(0, 0, 0) == (0.0, 0.0, 0.0)
    assert image_f1(0, 2, 0) == (0.0, 0.0, 0.0)
    assert image_f1(0, 0, 3) == (0.0, 0.0, 0.0)
    assert image_f1(1, 2, 1) == pytest.approx((0.5, 1.0, 2 / 3))
    perfect = (img([[10, 10]], [0.9]), corners((10, 10)))
    empty = (img([], []), corners(NAN))
    f = f1_at([perfect[0], empty[0]], [perfect[1], empty[1]], threshold=0.5)
    assert f["f1"] == pytest.approx(50.0) and (f["tp"], f["fp"], f["fn"]) == (1, 0, 0)
    f = f1_at([], [])
    assert math.isnan(f["f1"]) and math.isnan(f["f1_precision"]) and math.isnan(f["f1_recall"])
    with pytest.raises(ValueError):
        f1_at([perfect[0]], [])


def test_lines():
    f = {"f1_precision": 75.0, "f1_recall": 60.0, "f1": 66.6666, "threshold": 0.37, "best_of_sweep": True,
         "tp": 3, "fp": 1, "fn": 2}
    assert format_f1_line(f, 20.0) == (" * F1@20px (ViCoS: per-image mean, best threshold 0.37 of 0.01..0.99): "
                                       "Precision(%): 75.000\tRecall(%): 60.000\tF1(%): 66.667\t(TP 3, FP 1, FN 2)")
    assert format_f1_line({**f, "threshold": 0.5, "best_of_sweep": False}, 5.0).startswith(
        " * F1@5px (ViCoS: per-image mean, threshold 0.5): Precision(%): 75.000")
    summary = {"recall": 62.5, "precision1": 100.0, "precision2": 75.0, "precision3": float("nan"),
               "precision4": 50.0}
    # the report's line is untouched, byte for byte
    assert format_report_line(summary) == " * Recall(%): 62.500\t * Precision(%):  (100.000, 75.000, nan, 50.000)"
