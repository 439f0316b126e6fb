"""Geometric transforms of an image and its corners, and the letterbox to the network input.

Images are numpy arrays HxW or HxWxC; corners are (N, 2) float (row, col) in pixel
centres, NaN for invisible. A corner moved outside the image becomes invisible.
The pixel-centre convention matches OpenCV: a resize by ``s`` maps ``p`` to
``(p + 0.5) * s - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.files.crop import CANVAS
from data.files.opencv import cv2


def _outside_to_nan(corners: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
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
    return out, _outside_to_nan(c, (h, w))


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
    return out, _outside_to_nan(c, (h, w))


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
    return out, _outside_to_nan(c, (h, w))


@dataclass(frozen=True)
class Letterbox:
    """Map between the (cropped) image frame and the square network input."""

    scale: float
    off_row: int
    off_col: int
    size: int

    def to_input(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return (p + 0.5) * self.scale - 0.5 + np.array([self.off_row, self.off_col])

    def to_image(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return (p - np.array([self.off_row, self.off_col]) + 0.5) / self.scale - 0.5

    def as_array(self) -> np.ndarray:
        return np.array([self.scale, self.off_row, self.off_col, self.size], dtype=np.float64)

    @classmethod
    def from_array(cls, a) -> Letterbox:
        a = [float(x) for x in a]
        return cls(a[0], int(a[1]), int(a[2]), int(a[3]))


def trim_excess(image: np.ndarray, corners: np.ndarray, canvas: int = CANVAS) -> tuple[np.ndarray, np.ndarray]:
    """Drop a one-pixel excess over the canvas (the report's 304x496 crop fits a 495 square).

    The report's Figure 2 calls the crop 304x495; the capture wrote 496 columns. The last
    column is dropped; a corner on it becomes invisible.
    """
    h, w = image.shape[:2]
    nh, nw = (canvas if h == canvas + 1 else h), (canvas if w == canvas + 1 else w)
    if (nh, nw) == (h, w):
        return image, corners
    return image[:nh, :nw], _outside_to_nan(corners, (nh, nw))


def letterbox_geometry(shape: tuple[int, int], size: int, canvas: int = CANVAS) -> Letterbox:
    """Geometry of padding an image to a centred ``canvas`` square, then resizing it to ``size``.

    An image larger than the canvas is first scaled down to fit it, keeping its aspect ratio.
    """
    h, w = shape
    scale = size / max(canvas, h, w)
    nh, nw = int(round(h * scale)), int(round(w * scale))
    return Letterbox(scale=scale, off_row=(size - nh) // 2, off_col=(size - nw) // 2, size=size)


def letterbox(image: np.ndarray, geom: Letterbox) -> np.ndarray:
    """Place the image (HxWxC float) into a zero ``geom.size`` square."""
    h, w = image.shape[:2]
    nh, nw = int(round(h * geom.scale)), int(round(w * geom.scale))
    if (nh, nw) != (h, w):
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if geom.scale < 1 else cv2.INTER_LINEAR)
        if image.ndim == 2:
            image = image[:, :, None]
    out = np.zeros((geom.size, geom.size, image.shape[2]), dtype=image.dtype)
    out[geom.off_row:geom.off_row + nh, geom.off_col:geom.off_col + nw] = image
    return out
