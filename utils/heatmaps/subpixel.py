"""Sub-pixel peak positions: a parabola through each peak and its neighbours on the heatmap's grid. Pure.

The hourglass predicts its heatmap on a grid of :data:`GRID_STRIDE` input pixels and upsamples it
bilinearly to the input (models/hourglass.py). A bilinear surface peaks next to a grid node, so an integer
peak is tied to that grid: its nodes are 7.7 cropped-frame pixels apart at input 256, and an integer peak
is off by up to 2 input pixels (3.9 crop pixels) per axis, half the 8 px match radius. Fitting a
parabola along each axis through the values one grid step either side recovers the maximum between
nodes, as the pose-estimation hourglasses shift their peaks (Newell et al. 2016 move a quarter pixel
towards the higher neighbour; the parabola is the exact version for a smooth peak).
"""

from __future__ import annotations

import numpy as np

# input pixels per heatmap grid cell: the hourglass stem's stride-2 convolution and max-pool (at 495 the grid
# has 124 cells, 3.99 px each: the step's error is far below the parabola's own)
GRID_STRIDE = 4


def refine_peaks(heatmap: np.ndarray, peaks: np.ndarray, step: int = GRID_STRIDE) -> np.ndarray:
    """(P, 2) integer (row, col) peaks of one HxW heatmap -> (P, 2) float64 positions.

    Along each axis, the vertex of the parabola through the values at ``p - step``, ``p`` and
    ``p + step``, limited to half a step either side (a local maximum's vertex lies there). An axis
    stays put where a neighbour falls outside the heatmap or the values do not curve downwards.
    """
    h = np.asarray(heatmap, dtype=np.float64)
    pk = np.asarray(peaks).reshape(-1, 2)
    out = pk.astype(np.float64)
    if len(pk) == 0 or step < 1:
        return out
    size = np.array(h.shape[:2])
    for ax in (0, 1):
        d = np.zeros(2, dtype=np.int64)
        d[ax] = step
        lo, hi = pk - d, pk + d
        inside = (lo[:, ax] >= 0) & (hi[:, ax] < size[ax])
        lo_c = np.clip(lo, 0, size - 1)
        hi_c = np.clip(hi, 0, size - 1)
        v0 = h[pk[:, 0], pk[:, 1]]
        vm = h[lo_c[:, 0], lo_c[:, 1]]
        vp = h[hi_c[:, 0], hi_c[:, 1]]
        curve = vm - 2.0 * v0 + vp
        ok = inside & (curve < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(ok, 0.5 * step * (vm - vp) / np.where(ok, curve, 1.0), 0.0)
        out[:, ax] += np.clip(shift, -0.5 * step, 0.5 * step)
    return out
