"""The approach direction from the cloth around a peak, on hand-made height maps."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from data.samples.angles import angle_difference_deg
from utils.heatmaps.approach import approach_angles

RANGE = 0.08  # the height channel's metres per unit (data.samples.preprocess.HEIGHT_RANGE_M)
MIN = 0.003 / RANGE


def towel(deg: float, shape=(300, 300), side=160.0, layer_m=0.005):
    """Height map of a square towel turned by ``deg`` about the image centre; its corners (row, col)."""
    c = np.array([shape[0] / 2, shape[1] / 2])
    t = math.radians(deg)
    corners = []
    for lx, ly in ((-1, -1), (1, -1), (1, 1), (-1, 1)):  # x = col, y = up
        x = side / 2 * (lx * math.cos(t) - ly * math.sin(t))
        y = side / 2 * (lx * math.sin(t) + ly * math.cos(t))
        corners.append((c[0] - y, c[1] + x))
    h = np.zeros(shape, np.float32)
    pts = np.array([[cc, rr] for rr, cc in corners], np.float32)
    cv2.fillPoly(h, [np.round(pts * 16).astype(np.int32)], layer_m / RANGE, lineType=cv2.LINE_8, shift=4)
    return h, np.array(corners), c


def outward(corner, centre) -> float:
    return math.degrees(math.atan2(-(corner[0] - centre[0]), corner[1] - centre[1]))


@pytest.mark.parametrize("deg", [0.0, 20.0, -65.0, 135.0])
def test_square_towel_corners_at_known_rotations(deg):
    h, corners, centre = towel(deg)
    inward = (centre - corners) / np.linalg.norm(centre - corners, axis=1, keepdims=True)
    peaks = corners + 7.0 * inward  # where tape-centroid labels put them
    got = approach_angles(h, peaks, 24.0, MIN)
    for g, c in zip(got, corners):
        assert angle_difference_deg(g, outward(c, centre)) < 3.0


def test_noise_and_a_non_square_wedge():
    rng = np.random.default_rng(0)
    h, corners, centre = towel(10.0)
    h = h + rng.normal(0, 0.001 / RANGE, h.shape).astype(np.float32)  # 1 mm of sensor noise
    got = approach_angles(h, corners, 24.0, MIN)
    assert max(angle_difference_deg(g, outward(c, centre)) for g, c in zip(got, corners)) < 5.0
    # a 60-degree wedge: the bisector still
    w = np.zeros((200, 200), np.float32)
    tip = np.array([100.0, 40.0])
    a1, a2 = math.radians(30), math.radians(-30)
    pts = [tip] + [tip + 150 * np.array([-math.sin(a), math.cos(a)]) for a in (a1, a2)]
    cv2.fillPoly(w, [np.array([[p[1], p[0]] for p in pts], np.int32)], 0.1)
    assert angle_difference_deg(approach_angles(w, tip[None] + (0, 5), 24.0, MIN)[0], 180.0) < 3.0


def test_no_direction_inside_the_towel_or_on_the_bare_table():
    h, corners, centre = towel(0.0)
    got = approach_angles(h, np.array([centre, [10.0, 10.0], [np.nan, 3.0]]), 24.0, MIN)
    assert np.isnan(got).all()
