"""Training targets: 2-D gaussians on the visible corners."""

from __future__ import annotations

import numpy as np

SIGMA = 7.0  # the report's target std, cropped-frame pixels


def gaussian_heatmap(corners: np.ndarray, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """One heatmap (float32 HxW) with a unit-peak gaussian of std ``sigma`` on each visible corner.

    Gaussians are combined by maximum, so overlapping corners keep peak 1.0; NaN corners
    draw nothing. Only a window of +-4 sigma is evaluated per corner.
    """
    h, w = shape
    out = np.zeros((h, w), dtype=np.float32)
    pts = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    radius = int(np.ceil(4 * sigma))
    for r, c in pts:
        if not (np.isfinite(r) and np.isfinite(c)):
            continue
        r0, r1 = max(0, int(np.floor(r)) - radius), min(h, int(np.ceil(r)) + radius + 1)
        c0, c1 = max(0, int(np.floor(c)) - radius), min(w, int(np.ceil(c)) + radius + 1)
        if r0 >= r1 or c0 >= c1:
            continue
        gy = np.exp(-((np.arange(r0, r1) - r) ** 2) / (2 * sigma ** 2))
        gx = np.exp(-((np.arange(c0, c1) - c) ** 2) / (2 * sigma ** 2))
        np.maximum(out[r0:r1, c0:c1], np.outer(gy, gx).astype(np.float32), out=out[r0:r1, c0:c1])
    return out
