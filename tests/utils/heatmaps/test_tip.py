"""Tape-centroid insets, millimetres to pixels and moves along approach directions, on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utils.heatmaps.tip import (
    LABEL_TAPE_MM,
    centroid_inset_mm,
    checkpoint_tape_mm,
    mm_to_px,
    move_outward,
    offsets_along,
    tape_shift_mm,
    unit_rc,
)


def test_a_square_tapes_centroid_lies_side_over_root_two_inside_the_tip():
    # a 20 mm tape on a right-angled corner at the origin, sides along +x and +y: centroid (10, 10)
    assert centroid_inset_mm(20.0) == pytest.approx(math.hypot(10.0, 10.0))
    assert centroid_inset_mm(0.0) == 0.0


def test_the_shift_between_two_tape_conventions():
    # trained on 25 mm tapes, labelled with 10 mm ones: peaks move (25 - 10) / sqrt(2) mm outward
    assert tape_shift_mm(25.0, 10.0) == pytest.approx(15.0 / math.sqrt(2))
    assert tape_shift_mm(25.0, 40.0) == pytest.approx(-15.0 / math.sqrt(2))
    assert tape_shift_mm(25.0, 25.0) == 0.0


def test_millimetres_to_pixels():
    # 10 mm at 1 m with fx 500 px: 5 px; no depth, no answer
    assert mm_to_px(10.0, 1.0, 500.0) == pytest.approx(5.0)
    assert mm_to_px(10.0, 2.0, 500.0) == pytest.approx(2.5)
    assert math.isnan(mm_to_px(10.0, float("nan"), 500.0)) and math.isnan(mm_to_px(10.0, 0.0, 500.0))


def test_directions_follow_the_angle_convention():
    # 0 deg: +column; 90 deg: up the image (-row); 180: -column
    np.testing.assert_allclose(unit_rc([0.0, 90.0, 180.0, -90.0]), [[0, 1], [-1, 0], [0, -1], [1, 0]], atol=1e-12)


def test_move_outward_moves_along_each_direction_and_keeps_the_undirected():
    pts = np.array([[100.0, 100.0], [50.0, 60.0], [10.0, 10.0]])
    out = move_outward(pts, [0.0, 90.0, float("nan")], 4.0)
    np.testing.assert_allclose(out, [[100.0, 104.0], [46.0, 60.0], [10.0, 10.0]])
    np.testing.assert_allclose(move_outward(pts, [45.0, 0.0, 0.0], -math.sqrt(2))[0], [101.0, 99.0])
    np.testing.assert_array_equal(pts[0], [100.0, 100.0])  # the input is not changed


def test_offsets_along_are_signed_outward():
    labels = np.array([[100.0, 100.0], [100.0, 100.0]])
    # a peak 3 px inside a label whose approach points along +column, and one 2 px outside one pointing up
    pts = np.array([[100.0, 97.0], [98.0, 100.5]])
    np.testing.assert_allclose(offsets_along(pts, labels, [0.0, 90.0]), [-3.0, 2.0])


def test_a_checkpoint_without_a_tape_learned_the_generators():
    assert checkpoint_tape_mm({}) == checkpoint_tape_mm({"target": "label"}) == LABEL_TAPE_MM == 25.0
    assert checkpoint_tape_mm({"target": "tip"}) == 0.0  # a model of the tips


def test_the_label_tape_is_the_centre_of_the_generators_tapes():
    from data.synthetic.generate import GenParams
    from data.synthetic.wide import WideParams

    for rng in (GenParams().tape_range, WideParams().tape_range):
        assert 500.0 * (rng[0] + rng[1]) == pytest.approx(LABEL_TAPE_MM)
