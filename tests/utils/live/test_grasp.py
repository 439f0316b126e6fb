"""Grasp poses: the table's normal, the approach on the table, the quaternion; by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utils.live.grasp import IDENTITY, approach_vector, grasp_orientation, pose_quaternion, table_normal

INTR = (500.0, 500.0, 320.0, 240.0)


def plane_depth(normal, d, shape=(480, 640)) -> np.ndarray:
    """Depth of the plane n . X = d seen by the camera INTR."""
    fx, fy, cx, cy = INTR
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    denom = n[0] * (cc - cx) / fx + n[1] * (rr - cy) / fy + n[2]
    return (d / denom).astype(np.float32)


def rotate(q, v):
    x, y, z, w = q
    u = np.array([x, y, z])
    v = np.asarray(v, float)
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_table_normal_of_a_tilted_table_ignores_the_cloth():
    n = np.array([0.0, -math.sin(math.radians(25)), math.cos(math.radians(25))])
    depth = plane_depth(n, 1.2)
    cloth = np.zeros(depth.shape, bool)
    cloth[100:300, 200:400] = True
    depth[cloth] -= 0.05  # a towel 5 cm up: not table
    got = table_normal(depth, cloth, INTR)
    np.testing.assert_allclose(got, n, atol=1e-6)
    assert table_normal(np.zeros((10, 10)), np.zeros((10, 10), bool), INTR) is None
    crop = depth[88:392, 72:568]  # a cropped frame with its offset: the same plane
    np.testing.assert_allclose(table_normal(crop, cloth[88:392, 72:568], INTR, (88, 72)), n, atol=1e-6)


def test_approach_vector_of_a_nadir_camera_is_the_image_direction():
    n = np.array([0.0, 0.0, 1.0])
    p = np.array([0.1, -0.05, 1.0])
    frame_rc = (p[1] * 500 / 1.0 + 240, p[0] * 500 / 1.0 + 320)
    for deg, want in ((0.0, (1, 0, 0)), (90.0, (0, -1, 0)), (-135.0, (-1 / math.sqrt(2), 1 / math.sqrt(2), 0))):
        np.testing.assert_allclose(approach_vector(deg, frame_rc, p, n, INTR), want, atol=1e-9)


def test_approach_vector_lies_in_a_tilted_table():
    n = np.array([0.0, -math.sin(math.radians(30)), math.cos(math.radians(30))])
    fx, fy, cx, cy = INTR
    frame_rc = (200.0, 400.0)
    ray = np.array([(frame_rc[1] - cx) / fx, (frame_rc[0] - cy) / fy, 1.0])
    p = ray * 1.1 / (n @ ray)  # the corner on the table n . X = 1.1
    v = approach_vector(30.0, frame_rc, p, n, INTR)
    assert abs(v @ n) < 1e-12 and np.linalg.norm(v) == pytest.approx(1.0)
    q = p + 0.05 * v  # back in the image, the point along v lies on the 30-degree line
    r, c = q[1] * fy / q[2] + cy, q[0] * fx / q[2] + cx
    assert math.degrees(math.atan2(-(r - frame_rc[0]), c - frame_rc[1])) == pytest.approx(30.0, abs=1e-6)


def test_the_quaternion_turns_the_axes_onto_approach_and_normal():
    n = np.array([0.0, -math.sin(math.radians(20)), math.cos(math.radians(20))])
    for deg in (0.0, 60.0, 135.0, -100.0, 180.0):
        # an approach in the table plane: any unit vector orthogonal to n
        a = math.radians(deg)
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.cross(n, e1)
        x = math.cos(a) * e1 + math.sin(a) * e2
        q = pose_quaternion(x, n)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(rotate(q, [1, 0, 0]), x, atol=1e-9)
        np.testing.assert_allclose(rotate(q, [0, 0, 1]), n, atol=1e-9)
        np.testing.assert_allclose(rotate(q, [0, 1, 0]), np.cross(n, x), atol=1e-9)
    assert grasp_orientation(None, n) == IDENTITY and grasp_orientation([1, 0, 0], None) == IDENTITY
