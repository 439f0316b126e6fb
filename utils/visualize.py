"""Pictures of what the network sees and says: depth | heatmap (afmhot) | RGB with peaks."""

from __future__ import annotations

import numpy as np

from data.files.opencv import cv2
from data.samples.letterbox import Letterbox

PEAK_COLORS = ((255, 0, 0), (0, 255, 0), (255, 255, 0), (0, 128, 255))  # rank 1..4, RGB


def afmhot(x: np.ndarray) -> np.ndarray:
    """Matplotlib's afmhot colormap for values in [0, 1], as uint8 RGB."""
    x = np.clip(np.nan_to_num(x), 0, 1)[..., None]
    rgb = np.clip(np.concatenate([2 * x, 2 * x - 0.5, 2 * x - 1], axis=-1), 0, 1)
    return (rgb * 255).astype(np.uint8)


def gray(x: np.ndarray) -> np.ndarray:
    """A [0, 1] image as uint8 RGB."""
    g = (np.clip(np.nan_to_num(x), 0, 1) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def depth_display(depth: np.ndarray) -> np.ndarray:
    """Depth stretched over its valid range for viewing, near bright, no reading black."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32))
    valid = d > 0
    if not valid.any():
        return np.zeros_like(d)
    lo, hi = float(d[valid].min()), float(d[valid].max())
    out = np.where(valid, (hi - d) / (hi - lo) * 0.8 + 0.2 if hi > lo else 1.0, 0.0)
    return out.astype(np.float32)


def heatmap_to_image_frame(heat: np.ndarray, geom: Letterbox, shape: tuple[int, int]) -> np.ndarray:
    """Cut the image's part out of the square input-frame heatmap and resize it to ``shape``."""
    h, w = shape
    nh, nw = int(round(h * geom.scale)), int(round(w * geom.scale))
    part = heat[geom.off_row:geom.off_row + nh, geom.off_col:geom.off_col + nw]
    if part.shape != (h, w):
        part = cv2.resize(part.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return part


def draw_peaks(rgb: np.ndarray, peaks: np.ndarray, radius: int = 8, corners: np.ndarray | None = None
               ) -> np.ndarray:
    """Circle the top 4 peaks (rank colours) and mark labelled corners with small white crosses."""
    out = np.ascontiguousarray(rgb.copy())
    if corners is not None:
        for r, c in np.asarray(corners).reshape(-1, 2):
            if np.isfinite(r) and np.isfinite(c):
                cv2.drawMarker(out, (int(round(c)), int(round(r))), (255, 255, 255), cv2.MARKER_CROSS, 7, 1)
    for k, (r, c) in enumerate(np.asarray(peaks).reshape(-1, 2)[:4]):
        cv2.circle(out, (int(round(c)), int(round(r))), radius, PEAK_COLORS[k], 2)
    return out


def output_panel(depth01: np.ndarray, heat: np.ndarray, rgb: np.ndarray | None, peaks: np.ndarray,
                 corners: np.ndarray | None = None) -> np.ndarray:
    """The --save_imgs picture: depth | network output | RGB (or depth) with the top 4 peaks."""
    top = float(np.max(heat)) if heat.size else 0.0
    hm = afmhot(heat / top if top > 0 else heat)
    dview = gray(depth_display(depth01))
    base = rgb if rgb is not None else dview
    sep = np.full((depth01.shape[0], 4, 3), 255, dtype=np.uint8)
    return np.concatenate([dview, sep, hm, sep, draw_peaks(base, peaks, corners=corners)], axis=1)


def input_preview(x: np.ndarray) -> np.ndarray:
    """Channels of a network input (C, H, W) side by side, each scaled to [0, 1]."""
    panels = []
    for ch in x:
        lo, hi = float(ch.min()), float(ch.max())
        panels.append((ch - lo) / (hi - lo) if hi > lo else np.zeros_like(ch))
    return np.concatenate(panels, axis=1)
