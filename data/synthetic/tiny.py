"""Tiny generated datasets for tests: a raised quadrilateral towel on a flat table."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data.files.crop import CROP_SHAPE
from data.files.images import write_depth_tif, write_rgb_png
from data.files.labels import write_corners_csv
from data.files.opencv import cv2


def make_sample(rng: np.random.Generator, shape: tuple[int, int] = CROP_SHAPE, hide: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth (metres, 0 = no reading), RGB and corners (4, 2) of one towel-like quadrilateral."""
    h, w = shape
    centre = np.array([h * rng.uniform(0.4, 0.6), w * rng.uniform(0.4, 0.6)])
    half = np.array([h * rng.uniform(0.2, 0.3), w * rng.uniform(0.15, 0.25)])
    ang = rng.uniform(-0.5, 0.5)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    base = np.array([[-1, -1], [-1, 1], [1, 1], [1, -1]], dtype=float) * half
    corners = base @ rot.T + centre + rng.normal(0, 3, (4, 2))
    depth = np.full((h, w), 1.0, dtype=np.float32) + rng.normal(0, 0.001, (h, w)).astype(np.float32)
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(corners[:, ::-1]).astype(np.int32)], 1)
    depth[mask > 0] -= 0.03
    rgb = np.full((h, w, 3), 120, dtype=np.uint8)
    rgb[mask > 0] = (200, 200, 190)
    depth[rng.random((h, w)) < 0.002] = 0.0  # a few missing readings
    labels = corners.copy()
    if hide and rng.random() < 0.3:
        labels[int(rng.integers(0, 4))] = np.nan  # pretend a corner is folded under
    return depth, rgb, labels


def write_dataset(root: Path, n_train: int = 6, n_val: int = 3, seed: int = 0, fmt: str = "uint16",
                  shape: tuple[int, int] = CROP_SHAPE, rgb: bool = True) -> Path:
    """Write ``root/train_dataset`` and ``root/val_dataset`` in the report's layout."""
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        d = Path(root) / f"{split}_dataset"
        d.mkdir(parents=True, exist_ok=True)
        for i in range(n):
            depth, im, labels = make_sample(rng, shape)
            write_depth_tif(d / f"image{i}.tif", depth, fmt)
            if rgb:
                write_rgb_png(d / f"image{i}.png", im)
            write_corners_csv(d / f"image{i}.csv", labels)
    return Path(root)
