"""Depth frames of a flat towel on a table that the shipped model finds the corners of.

The raised quadrilateral of data/synthetic/tiny.py has a sharp 3 cm step at its edge, which the shipped model (trained
on simulated cloth) does not take for a towel: no corner reaches the threshold. A towel's edge seen in depth is soft:
blurred by 5 px, a 2 cm towel is found at every corner (100% recall on eight such images at the default settings).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data.files.crop import CROP_SHAPE
from data.files.images import write_depth_tif
from data.files.labels import write_corners_csv
from data.files.opencv import cv2

TABLE_M = 1.0  # the camera's distance to the table
HEIGHT_M = 0.02
EDGE_BLUR_PX = 5.0


def towel_depth(shape: tuple[int, int], corners: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Depth (metres) of a table with a towel whose corners are ``corners`` ((4, 2) row, col), 1 mm of noise."""
    mask = np.zeros(shape, np.float32)
    cv2.fillPoly(mask, [np.round(np.asarray(corners)[:, ::-1]).astype(np.int32)], 1.0)
    mask = cv2.GaussianBlur(mask, (0, 0), EDGE_BLUR_PX)
    noise = rng.normal(0, 0.001, shape)
    return (TABLE_M + noise - HEIGHT_M * mask).astype(np.float32)


def random_corners(rng: np.random.Generator, shape: tuple[int, int] = CROP_SHAPE) -> np.ndarray:
    """A rotated, jittered rectangle well inside an image of ``shape``."""
    h, w = shape
    centre = np.array([h * rng.uniform(0.4, 0.6), w * rng.uniform(0.4, 0.6)])
    half = np.array([h * rng.uniform(0.15, 0.25), w * rng.uniform(0.12, 0.2)])
    ang = rng.uniform(-0.5, 0.5)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    return np.array([[-1, -1], [-1, 1], [1, 1], [1, -1]], float) * half @ rot.T + centre


def write_towel_split(folder: Path, n: int, seed: int = 0) -> Path:
    """``n`` cropped-size samples (imageN.tif, float metres, + imageN.csv) in the report's layout."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        corners = random_corners(rng)
        write_depth_tif(folder / f"image{i}.tif", towel_depth(CROP_SHAPE, corners, rng), "float", durable=False)
        write_corners_csv(folder / f"image{i}.csv", corners)
    return folder
