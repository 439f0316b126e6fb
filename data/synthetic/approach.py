"""Where a gripper comes from: each corner's outward bisector, on the table and in the image. Pure functions.

A pinch grasp approaches a towel's corner along the outward bisector of the two cloth edges that meet there
(CeDiRNet-3DoF predicts this angle per grasp point). The edges are read off the mesh: from the corner vertex
``EDGE_CELLS`` cells along each of the two grid borders that meet at it, so a corner folded over gives the
fold's directions, not the flat towel's. The direction is projected onto the table plane (world ``z = 0``,
``z`` up) and normalised; in the image it is the direction from the corner's projection to the projection of
a point ``STEP_M`` further along it (same height), as an angle (data/samples/angles.py).
"""

from __future__ import annotations

import math

import numpy as np

from data.samples.angles import image_angle_deg

EDGE_CELLS = 3  # grid cells along each edge (1-2 cm at the generators' spacings): past the tape, before wrinkles
STEP_M = 0.02  # the second point of the image direction


def outward_bisector(corner: np.ndarray, along_a: np.ndarray, along_b: np.ndarray) -> np.ndarray | None:
    """Unit (x, y, 0) outward bisector on the table of the edges from ``corner`` to ``along_a`` and ``along_b``
    (world points); None where the edges have no extent on the table or point opposite ways."""
    c = np.asarray(corner, dtype=np.float64)
    units = []
    for p in (along_a, along_b):
        e = (np.asarray(p, dtype=np.float64) - c)[:2]
        n = math.hypot(e[0], e[1])
        if n < 1e-9:
            return None
        units.append(e / n)
    inward = units[0] + units[1]
    n = math.hypot(inward[0], inward[1])
    if n < 1e-6:  # a straight edge: no corner to bisect
        return None
    return np.array([-inward[0] / n, -inward[1] / n, 0.0])


def edge_neighbours(ny: int, nx: int, k: int, cells: int = EDGE_CELLS) -> tuple[tuple[int, int], tuple[int, int]]:
    """Grid indices ``cells`` along the two borders from corner ``k`` (tape order: (0, 0), (0, nx-1),
    (ny-1, nx-1), (ny-1, 0)); fewer on a grid too small for them."""
    cr, cc = min(cells, ny - 1), min(cells, nx - 1)
    r, c = [(0, 0), (0, nx - 1), (ny - 1, nx - 1), (ny - 1, 0)][k]
    dr, dc = (1 if r == 0 else -1), (1 if c == 0 else -1)
    return (r, c + dc * cc), (r + dr * cr, c)


def corner_approaches(verts: np.ndarray, cam, crop_offset: tuple[int, int]) -> list[dict]:
    """Per corner (tape order): ``tip`` (row, col) in the crop frame, ``approach_deg`` in the image,
    ``approach_xyz`` the table-plane direction in the camera frame; None where it cannot be told."""
    ny, nx = verts.shape[:2]
    out = []
    for k in range(4):
        r, c = [(0, 0), (0, nx - 1), (ny - 1, nx - 1), (ny - 1, 0)][k]
        a, b = edge_neighbours(ny, nx, k)
        tip = verts[r, c]
        world = outward_bisector(tip, verts[a], verts[b])
        pr = cam.project(tip[None])[0]
        rec = {"tip": [round(float(pr[0] - crop_offset[0]), 3), round(float(pr[1] - crop_offset[1]), 3)],
               "approach_deg": None, "approach_xyz": None}
        if world is not None:
            q = cam.project((tip + STEP_M * world)[None])[0]
            rec["approach_deg"] = round(image_angle_deg(q[0] - pr[0], q[1] - pr[1]), 3)
            r_ = np.asarray(cam.rot, dtype=np.float64)
            v = [float(r_[i, 0] * world[0] + r_[i, 1] * world[1] + r_[i, 2] * world[2]) for i in range(3)]
            rec["approach_xyz"] = [round(x, 6) for x in v]
        out.append(rec)
    return out
