"""The approach direction of a detected corner, from the cloth around its peak. Pure functions.

Around a corner the cloth covers a wedge whose bisector is the corner's inward bisector; the centroid of the
cloth pixels in a disc about the peak lies on it, whatever the wedge's angle and wherever along the bisector
the peak sits (a tape centroid lies 1-2 cm inside the tip). The outward direction is therefore the one from
that centroid to the peak. Cloth is what stands more than ``min_height`` above the table in the network's
height channel (``--depth_norm plane`` or ``height``: channel 0 is the height above the fitted table over
``HEIGHT_RANGE_M``), so the estimate needs no learned head and reads the same input in evaluation, live and
ONNX. A disc that holds almost no cloth or almost only cloth (a peak in the towel's interior) has no
direction: NaN.
"""

from __future__ import annotations

import math

import numpy as np

from data.samples.angles import image_angle_deg

APPROACH_RADIUS = 24.0  # disc radius, cropped-frame pixels (scaled to the network input by the caller)
MIN_HEIGHT_M = 0.003  # cloth: at least this above the table (a towel layer is 1-8 mm; sensor noise is less)
MIN_CLOTH, MAX_CLOTH = 0.05, 0.85  # fractions of the disc: too little cloth, or a peak inside the towel


def approach_angles(height: np.ndarray, peaks: np.ndarray, radius: float, min_height: float
                    ) -> np.ndarray:
    """Degrees (data/samples/angles.py) of the outward direction at each (row, col) peak of
    ``height`` (same frame); NaN where the disc of ``radius`` px says nothing."""
    h = np.asarray(height, dtype=np.float32)
    pk = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    out = np.full(len(pk), np.nan)
    r = max(1, int(math.ceil(radius)))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = dy * dy + dx * dx <= radius * radius
    for i, (pr, pc) in enumerate(pk):
        if not (np.isfinite(pr) and np.isfinite(pc)):
            continue
        rr, cc = int(round(pr)) + dy, int(round(pc)) + dx
        inside = disc & (rr >= 0) & (rr < h.shape[0]) & (cc >= 0) & (cc < h.shape[1])
        if not inside.any():
            continue
        cloth = np.zeros_like(inside)
        cloth[inside] = h[rr[inside], cc[inside]] > min_height
        frac = cloth.sum() / disc.sum()
        if not MIN_CLOTH <= frac <= MAX_CLOTH:
            continue
        # from the centroid to the peak itself (not the disc's integer centre: the peak is subpixel)
        d_row, d_col = pr - rr[cloth].mean(), pc - cc[cloth].mean()
        if math.hypot(d_row, d_col) < 1e-6:
            continue
        out[i] = image_angle_deg(d_row, d_col)
    return out
