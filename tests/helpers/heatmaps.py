"""Heatmaps shaped as the network draws them."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from utils.heatmaps.subpixel import GRID_STRIDE


def grid_peak(centre: tuple[float, float], size: int = 256, sigma_grid: float = 1.3) -> np.ndarray:
    """A gaussian on the hourglass's stride-4 grid, upsampled bilinearly to ``size`` as models/hourglass.py does.

    Grid node i sits at input pixel GRID_STRIDE * i + (GRID_STRIDE - 1) / 2 (align_corners False)."""
    node = np.arange(size // GRID_STRIDE) * GRID_STRIDE + (GRID_STRIDE - 1) / 2.0
    yy, xx = np.meshgrid(node, node, indexing="ij")
    s = sigma_grid * GRID_STRIDE
    coarse = np.exp(-((yy - centre[0]) ** 2 + (xx - centre[1]) ** 2) / (2 * s * s)).astype(np.float32)
    up = F.interpolate(torch.from_numpy(coarse)[None, None], size=(size, size), mode="bilinear", align_corners=False)
    return up[0, 0].numpy()
