"""Directions in the image as angles: the convention every approach direction uses. Pure functions.

Degrees counter-clockwise from the image's +column axis; rows grow downwards, so a direction (d_row, d_col)
is ``atan2(-d_row, d_col)``, in (-180, 180]. The letterbox scales both axes alike, so an angle is the same in
the cropped frame and in the network's input.
"""

from __future__ import annotations

import math


def image_angle_deg(d_row: float, d_col: float) -> float:
    """The angle of an image direction (see the module)."""
    a = math.degrees(math.atan2(-d_row, d_col))
    return 180.0 if a == -180.0 else a


def angle_difference_deg(a: float, b: float) -> float:
    """The smaller angle between two directions given in degrees: 0..180."""
    d = abs((a - b) % 360.0)
    return min(d, 360.0 - d)
