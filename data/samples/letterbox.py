"""The letterbox: an image (the crop) padded to the report's square canvas and resized to the network input, and
the map of points between the two. Points follow data/samples/transforms.py's pixel-centre convention."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.files.crop import CANVAS
from data.files.opencv import cv2
from data.samples.transforms import outside_to_nan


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
    return image[:nh, :nw], outside_to_nan(corners, (nh, nw))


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
