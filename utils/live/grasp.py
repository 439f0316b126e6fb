"""A grasp pose per corner: the table's normal, the approach as a 3-D vector on the table, a quaternion. Pure.

The pose a robot gets (docs/realtime.md): position the corner's 3-D point; x axis the approach direction (the
outward bisector, in the table plane); z axis the table's normal pointing into the table (away from the
camera); y = z x x. The table is the plane through the frame's table pixels (valid depth, no cloth in the
network's height channel), back-projected with the camera's intrinsics and fitted by least squares; the
approach's 3-D direction is where the image direction, taken a few pixels along from the corner, meets the
plane through the corner parallel to the table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

NORMAL_STEP = 4  # every 4th pixel of the frame fits the table: thousands of points, a fraction of the time
MIN_TABLE_PX = 50  # fewer table pixels than this: no plane
APPROACH_STEP_PX = 10.0  # the image direction is followed this far to read the 3-D one


def table_normal(depth_m: np.ndarray, cloth: np.ndarray, intrinsics: Sequence[float],
                 offset: tuple[int, int] = (0, 0), step: int = NORMAL_STEP) -> np.ndarray | None:
    """Unit normal (camera frame) of the plane through the table pixels (valid, not ``cloth``), pointing away
    from the camera; ``depth_m`` is the cropped frame whose (0, 0) is full-frame pixel ``offset``."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    z = np.asarray(depth_m, dtype=np.float64)[::step, ::step]
    rr, cc = np.mgrid[0:depth_m.shape[0]:step, 0:depth_m.shape[1]:step]
    keep = np.isfinite(z) & (z > 0) & ~np.asarray(cloth, dtype=bool)[::step, ::step]
    if keep.sum() < MIN_TABLE_PX:
        return None
    zk = z[keep]
    pts = np.stack([(cc[keep] + offset[1] - cx) * zk / fx, (rr[keep] + offset[0] - cy) * zk / fy, zk], axis=1)
    centred = pts - pts.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    if s[1] < 1e-9:  # the points lie on a line: no plane
        return None
    n = vt[2]
    return n if n[2] > 0 else -n  # the camera looks at the table: into the table is +z-ish


def approach_vector(approach_deg: float, frame_rc: Sequence[float], xyz: Sequence[float], normal: np.ndarray,
                    intrinsics: Sequence[float], step_px: float = APPROACH_STEP_PX) -> np.ndarray | None:
    """Unit 3-D direction (camera frame, in the table plane) of an image approach direction at a corner."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    t = math.radians(approach_deg)
    row = float(frame_rc[0]) - step_px * math.sin(t)
    col = float(frame_rc[1]) + step_px * math.cos(t)
    ray = np.array([(col - cx) / fx, (row - cy) / fy, 1.0])
    p = np.asarray(xyz, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    denom = float(n @ ray)
    if abs(denom) < 1e-9:
        return None
    q = ray * float(n @ p) / denom  # on the plane through the corner parallel to the table
    d = q - p
    d -= (d @ n) * n  # exactly in the table plane
    norm = float(np.linalg.norm(d))
    return d / norm if norm > 1e-12 else None


def pose_quaternion(x_axis: Sequence[float], z_axis: Sequence[float]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation whose x and z axes are the given (orthonormal) ones, y = z x x."""
    x = np.asarray(x_axis, dtype=np.float64)
    z = np.asarray(z_axis, dtype=np.float64)
    y = np.cross(z, x)
    m = np.stack([x, y, z], axis=1)  # columns: the pose's axes in the camera frame
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    return tuple(float(v) for v in q)  # type: ignore[return-value]


IDENTITY = (0.0, 0.0, 0.0, 1.0)


def grasp_orientation(approach_xyz: Sequence[float] | None, normal: Sequence[float] | None
                      ) -> tuple[float, float, float, float]:
    """The pose's quaternion (x, y, z, w): x along the approach, z along the table normal into the table; the
    camera's own orientation (identity) where either is unknown."""
    if approach_xyz is None or normal is None:
        return IDENTITY
    return pose_quaternion(approach_xyz, normal)
