"""Geometric transforms of an image and its corners: the augmentation steps.

Images are numpy arrays HxW or HxWxC; corners are (N, 2) float (row, col) in pixel
centres, NaN for invisible. A corner moved outside the image becomes invisible.
The pixel-centre convention matches OpenCV: a resize by ``s`` maps ``p`` to
``(p + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import numpy as np

from data.files.opencv import cv2


def outside_to_nan(corners: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Corners outside the image (pixel centres 0..shape-1) become invisible."""
    c = corners.copy()
    with np.errstate(invalid="ignore"):
        bad = ~((c[:, 0] >= 0) & (c[:, 0] <= shape[0] - 1) & (c[:, 1] >= 0) & (c[:, 1] <= shape[1] - 1))
    c[bad] = np.nan
    return c


def hflip(image: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror left-right."""
    w = image.shape[1]
    c = corners.copy()
    c[:, 1] = (w - 1) - c[:, 1]
    return np.ascontiguousarray(image[:, ::-1]), c


def crop_rescale(image: np.ndarray, corners: np.ndarray, top: int, left: int, height: int, width: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Crop a window and resize it back to the full image size."""
    h, w = image.shape[:2]
    window = image[top:top + height, left:left + width]
    out = cv2.resize(window, (w, h), interpolation=cv2.INTER_LINEAR)
    if image.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    sy, sx = h / height, w / width
    c = corners.copy()
    c[:, 0] = (c[:, 0] - top + 0.5) * sy - 0.5
    c[:, 1] = (c[:, 1] - left + 0.5) * sx - 0.5
    return out, outside_to_nan(c, (h, w))


def rotate(image: np.ndarray, corners: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate about the image centre (counter-clockwise for positive degrees), zeros outside."""
    h, w = image.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), degrees, 1.0)
    out = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if image.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    xy1 = np.stack([corners[:, 1], corners[:, 0], np.ones(len(corners))], axis=1)
    xy = xy1 @ m.T
    c = np.stack([xy[:, 1], xy[:, 0]], axis=1)
    return out, outside_to_nan(c, (h, w))


def homography(image: np.ndarray, corners: np.ndarray, src: np.ndarray, dst: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Warp by the homography taking the four (x, y) points ``src`` to ``dst``, zeros outside."""
    h, w = image.shape[:2]
    m = cv2.getPerspectiveTransform(np.asarray(src, np.float32), np.asarray(dst, np.float32))
    out = cv2.warpPerspective(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
    if image.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    xy1 = np.stack([corners[:, 1], corners[:, 0], np.ones(len(corners))], axis=1) @ m.T
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.stack([xy1[:, 1] / xy1[:, 2], xy1[:, 0] / xy1[:, 2]], axis=1)
    return out, outside_to_nan(c, (h, w))
