"""The paired bootstrap of a median-recall change, on hand-made rows whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from utils.metrics.bootstrap import median_change

NAN = float("nan")


def test_median_over_rows_by_hand_and_images_without_corners_left_out():
    a = [[0.0, 20.0], [20.0, 20.0], [30.0, NAN, 30.0]]  # row means 10, 20, 30: median 20
    b = [[0.0, 20.0], [50.0, 50.0], [30.0, NAN, 30.0]]  # 10, 50, 30: median 30
    got = median_change(a, b, draws=200)
    assert got["change"] == pytest.approx(10.0) and got["draws"] == 200
    assert got["low"] <= got["change"] + 1e-9  # every draw's median change lies in 0..30
    assert 0.0 <= got["low"] <= got["high"] <= 30.0


def test_identical_columns_and_a_constant_shift_have_no_spread():
    rng = np.random.default_rng(4)
    a = [rng.choice([0.0, 25.0, 50.0, 75.0], 40) for _ in range(9)]
    same = median_change(a, [r.copy() for r in a])
    assert (same["change"], same["low"], same["high"]) == (0.0, 0.0, 0.0)
    # b is a + 10 on every image: paired draws all differ by exactly 10 (unpaired ones would scatter)
    shifted = median_change(a, [r + 10.0 for r in a])
    assert shifted["change"] == pytest.approx(10.0)
    assert shifted["low"] == pytest.approx(10.0) and shifted["high"] == pytest.approx(10.0)


def test_noisy_change_gets_an_interval_around_it_and_the_seed_fixes_it():
    rng = np.random.default_rng(5)
    a = [rng.choice([0.0, 50.0, 100.0], 60) for _ in range(17)]
    b = [np.where(rng.random(60) < 0.7, r, rng.choice([0.0, 50.0, 100.0], 60)) for r in a]
    got = median_change(a, b)
    assert got["low"] < got["high"] and got["low"] <= got["change"] <= got["high"]
    assert median_change(a, b) == got  # the same seed, the same interval
    wider = median_change(a, b, level=0.99)
    assert wider["low"] <= got["low"] and wider["high"] >= got["high"]


def test_rows_must_pair():
    with pytest.raises(ValueError, match="2 rows against 1"):
        median_change([[1.0], [2.0]], [[1.0]])
    with pytest.raises(ValueError, match="row 0: 2 images against 3"):
        median_change([[1.0, 2.0]], [[1.0, 2.0, 3.0]])
    empty = median_change([[NAN, NAN]], [[NAN, NAN]])
    assert np.isnan(empty["change"]) and np.isnan(empty["low"]) and np.isnan(empty["high"])
