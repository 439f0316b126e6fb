"""Peaks and the report's metrics on hand-built heatmaps, against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from data.samples.targets import gaussian_heatmap
from utils.heatmaps.peaks import find_peaks, find_peaks_torch
from utils.metrics.report import ImageScore, format_report_line, match_peaks, score_image, summarize

NAN = [np.nan, np.nan]


def _heat(points, values, shape=(100, 100), sigma=3.0):
    h = np.zeros(shape, np.float32)
    for p, v in zip(points, values):
        h = np.maximum(h, v * gaussian_heatmap(np.array([p]), shape, sigma))
    return h


def test_peaks_ranked_by_value():
    h = _heat([(20, 20), (50, 70), (80, 30)], [0.5, 0.9, 0.7])
    pk, val = find_peaks(h)
    np.testing.assert_array_equal(pk, [[50, 70], [80, 30], [20, 20]])
    np.testing.assert_allclose(val, [0.9, 0.7, 0.5], rtol=1e-6)


def test_peaks_min_distance_and_relative_threshold():
    h = _heat([(20, 20), (20, 30), (80, 80)], [1.0, 0.8, 0.05])
    pk, _ = find_peaks(h, min_distance=19, rel_threshold=0.1)
    # (20, 30) is 10 px from a stronger peak; (80, 80) is below 0.1 x max
    np.testing.assert_array_equal(pk, [[20, 20]])
    pk, _ = find_peaks(h, min_distance=5, rel_threshold=0.01)
    assert len(pk) == 3


def test_plateau_tie_gives_one_peak():
    h = np.zeros((50, 50), np.float32)
    h[10:12, 10:13] = 1.0  # a flat top of 6 equal pixels
    pk, _ = find_peaks(h)
    np.testing.assert_array_equal(pk, [[10, 10]])  # first in raster order


def test_no_peaks_in_empty_or_negative_heatmap():
    assert len(find_peaks(np.zeros((20, 20)))[0]) == 0
    assert len(find_peaks(-np.ones((20, 20)))[0]) == 0


def test_torch_peaks_equal_reference_on_random_and_built_maps(device):
    rng = np.random.default_rng(0)
    maps = [rng.random((64, 80)).astype(np.float32) for _ in range(3)]
    maps.append(_heat([(10, 10), (40, 60), (41, 61)], [1, 0.5, 0.5], (64, 80)))
    maps.append(np.zeros((64, 80), np.float32))
    batch = torch.from_numpy(np.stack(maps))[:, None].to(device)
    for md in (5, 19):
        got = find_peaks_torch(batch, md, 0.1)
        for m, (pk, val) in zip(maps, got):
            ref_pk, ref_val = find_peaks(m, md, 0.1)
            np.testing.assert_array_equal(pk, ref_pk)
            np.testing.assert_array_equal(val, ref_val)


def test_match_each_corner_once():
    corners = np.array([[10, 10], [50, 50], NAN, NAN])
    peaks = np.array([[11, 10], [10, 12], [50, 57], [90, 90]])
    # second peak is near the first corner, already taken; third is 7 px from the second corner
    np.testing.assert_array_equal(match_peaks(peaks, corners, 8), [True, False, True, False])
    np.testing.assert_array_equal(match_peaks(peaks, corners, 5), [True, False, False, False])


def test_hand_computed_recall_and_precision():
    # image A: 3 visible corners, peaks ranked T, F, T, T, F
    a = ImageScore(n_visible=3, tp=np.array([True, False, True, True, False]))
    # image B: 2 visible, 1 peak, a hit
    b = ImageScore(n_visible=2, tp=np.array([True]))
    # image C: 1 visible, no peaks
    c = ImageScore(n_visible=1, tp=np.zeros(0, bool))
    # image D: nothing visible, 2 false peaks
    d = ImageScore(n_visible=0, tp=np.array([False, False]))
    s = summarize([a, b, c, d])
    # recall over A, B, C: top min(4, P) peaks: A 3/3, B 1/2, C 0/1
    assert s["recall"] == pytest.approx(100 * (1 + 0.5 + 0) / 3)
    # 1-precision over images with >= 1 peak: A 1, B 1, D 0
    assert s["precision1"] == pytest.approx(100 * 2 / 3)
    # 2-precision over A (1/2) and D (0)
    assert s["precision2"] == pytest.approx(100 * 0.25)
    # 3-precision: A 2/3; 4-precision: A 3/4
    assert s["precision3"] == pytest.approx(100 * 2 / 3)
    assert s["precision4"] == pytest.approx(75.0)
    assert s["images_with_4_peaks"] == 1


def test_recall_counts_only_the_top_min_4_p_peaks():
    # 4 visible corners, 6 peaks ranked F, T, T, T, T, F: the top 4 hold 3 hits (all 6 hold 4)
    six = ImageScore(n_visible=4, tp=np.array([False, True, True, True, True, False]))
    assert six.recall == 0.75
    # 3 peaks (P < 4): all of them count, T, F, T -> 2 of 4
    three = ImageScore(n_visible=4, tp=np.array([True, False, True]))
    assert three.recall == 0.5
    # 2 visible corners, 5 peaks F, F, F, F, T: the hit at rank 5 does not count
    late = ImageScore(n_visible=2, tp=np.array([False, False, False, False, True]))
    assert late.recall == 0.0
    assert summarize([six, three, late])["recall"] == pytest.approx(100 * (0.75 + 0.5 + 0.0) / 3)
    # and through score_image: 5 ranked peaks on 4 corners, the first a miss
    corners = np.array([[10, 10], [10, 90], [90, 90], [90, 10]], float)
    peaks = np.array([[50, 50], [10, 11], [11, 90], [90, 89], [89, 10]])
    assert score_image(peaks, corners, 8).recall == 0.75


def test_duplicate_peaks_on_one_corner_count_once():
    corners = np.array([[30, 30], NAN, NAN, NAN])
    sc = score_image(np.array([[30, 31], [31, 30]]), corners, 8)
    assert sc.recall == 1.0 and sc.precision(2) == 0.5


def test_no_visible_corners_and_no_images():
    s = summarize([ImageScore(0, np.zeros(0, bool))])
    assert math.isnan(s["recall"]) and math.isnan(s["precision1"])
    assert math.isnan(summarize([])["recall"])


def test_report_line_format_is_the_originals():
    s = {"recall": 54.83, "precision1": 97.727, "precision2": 79.804, "precision3": 41.202, "precision4": 14.815}
    assert format_report_line(s) == " * Recall(%): 54.830\t * Precision(%):  (97.727, 79.804, 41.202, 14.815)"


def test_round_trip_target_to_peaks_to_corners():
    corners = np.array([[20.0, 30.0], [70.0, 75.0], NAN, [40.0, 90.0]])
    h = gaussian_heatmap(corners, (100, 120), sigma=7)
    pk, _ = find_peaks(h)
    sc = score_image(pk, corners, 8)
    assert sc.recall == 1.0 and sc.precision(3) == 1.0 and sc.n_peaks == 3
