"""The frame's geometry: the camera frame, the crop window of the report, the padded square input."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from data.files.errors import DatasetError, UserError

FRAME_SHAPE = (480, 640)  # Xtion frame, rows x cols
CANVAS = 495  # side of the report's padded square input


@dataclass(frozen=True)
class CropBox:
    """Crop window of a full camera frame, in frame pixels."""

    top: int = 88
    left: int = 72
    height: int = 304
    width: int = 496

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @classmethod
    def parse(cls, text: str | None) -> CropBox | None:
        """Parse ``top,left,height,width``; ``none`` means no crop at all."""
        if text is None or str(text).lower() == "none":
            return None
        parts = str(text).split(",")
        if len(parts) != 4 or not all(p.strip().lstrip("-").isdigit() for p in parts):
            raise UserError(f"--crop expects top,left,height,width (4 integers), got {text!r}")
        top, left, height, width = (int(p) for p in parts)
        if top < 0 or left < 0 or height <= 0 or width <= 0:
            raise UserError(f"--crop values must be non-negative with positive size, got {text!r}")
        return cls(top, left, height, width)

    def __str__(self) -> str:
        return f"{self.top},{self.left},{self.height},{self.width}"


DEFAULT_CROP = CropBox()
CROP_SHAPE = DEFAULT_CROP.shape


def crop_frame(arr: np.ndarray, crop: CropBox | None, path: str | os.PathLike = "<image>") -> np.ndarray:
    """Crop a full frame with ``crop``; an image already of the crop's size passes through."""
    if crop is None:
        return arr
    h, w = arr.shape[:2]
    if (h, w) == crop.shape:
        return arr
    if h >= crop.top + crop.height and w >= crop.left + crop.width and (h, w) == FRAME_SHAPE:
        return arr[crop.top:crop.top + crop.height, crop.left:crop.left + crop.width]
    if h >= crop.top + crop.height and w >= crop.left + crop.width and (h, w) != FRAME_SHAPE:
        raise DatasetError(f"{path}: image is {h}x{w}; expected a {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} frame "
                           f"or a {crop.height}x{crop.width} crop (use --crop none for other sizes)")
    raise DatasetError(f"{path}: image is {h}x{w}, smaller than the crop box {crop} "
                       f"(expected {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} or {crop.height}x{crop.width})")
