"""Which point of a corner a peak marks: tape-centroid labels, the cloth's tip and grasp insets. Pure functions.

A label made the report's way is the centroid of a square tape laid on the corner with its sides along the two
edges; on a right-angled corner that centroid lies ``side / sqrt(2)`` inside the tip, along the inward bisector
(the default dataset: a median 0.70 times the tape's side, measured in the image). A network trained on such
labels learns that inset: its peaks sit ``inset(training tape)`` inside the tip, and read as misses against
labels made with another tape. Moving each peak along its approach direction (utils/heatmaps/approach.py) by the
difference of the two insets puts it where the other convention's label is; by the whole inset, on the tip.

Image directions follow data/samples/angles.py (degrees counter-clockwise from +column, rows down).
"""

from __future__ import annotations

import math

import numpy as np

CENTROID_INSET = 1.0 / math.sqrt(2.0)  # a square tape's centroid from the tip, in tape sides, on a right angle
# The labels every shipped model learned, and the report's: 20-30 mm square tapes (data/synthetic generate.py and
# wide.py ``tape_range``); also what a dataset whose tapes nothing records is taken to have.
LABEL_TAPE_MM = 25.0


def checkpoint_tape_mm(data_config: dict) -> float:
    """The tape side (mm) of the labels a checkpoint was trained on: 0 for the cloth's tip itself (``--target
    tip``), else the generators' tapes."""
    return 0.0 if (data_config or {}).get("target") == "tip" else LABEL_TAPE_MM


def tape_shift_mm(model_tape_mm: float, data_tape_mm: float) -> float:
    """How far (mm, positive outward) a peak of a model trained on ``model_tape_mm`` labels moves to land where a
    ``data_tape_mm`` label lies."""
    return centroid_inset_mm(model_tape_mm) - centroid_inset_mm(data_tape_mm)


def centroid_inset_mm(tape_mm: float) -> float:
    """How far inside the tip (mm on the table, along the bisector) the centroid of a ``tape_mm`` tape lies."""
    return float(tape_mm) * CENTROID_INSET


def mm_to_px(mm: float, z_m: float, fx: float) -> float:
    """Millimetres on a surface ``z_m`` metres from a camera of focal length ``fx`` px, in image pixels (NaN
    without a valid depth)."""
    if not (math.isfinite(z_m) and z_m > 0):
        return float("nan")
    return float(mm) * float(fx) / (float(z_m) * 1000.0)


def unit_rc(angle_deg: np.ndarray) -> np.ndarray:
    """(N, 2) unit (d_row, d_col) image directions of angles in degrees."""
    a = np.radians(np.asarray(angle_deg, dtype=np.float64).reshape(-1))
    return np.stack([-np.sin(a), np.cos(a)], axis=1)


def move_outward(points_rc: np.ndarray, angle_deg: np.ndarray, dist_px: float) -> np.ndarray:
    """Each (row, col) point moved ``dist_px`` along its outward direction (negative: inward); a point whose
    angle is NaN (no direction could be read) stays where it is."""
    pts = np.asarray(points_rc, dtype=np.float64).reshape(-1, 2).copy()
    if not math.isfinite(dist_px) or dist_px == 0 or len(pts) == 0:
        return pts
    u = unit_rc(angle_deg)
    ok = np.isfinite(u).all(axis=1)
    pts[ok] += dist_px * u[ok]
    return pts


def offsets_along(points_rc: np.ndarray, labels_rc: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Signed distance (px) of each point from its label along the label's outward direction: positive when
    the point lies outside the label (towards the tip), negative inside; NaN without a direction."""
    d = np.asarray(points_rc, dtype=np.float64).reshape(-1, 2) - np.asarray(labels_rc, dtype=np.float64).reshape(-1, 2)
    return (d * unit_rc(angle_deg)).sum(axis=1)
