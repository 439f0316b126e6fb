"""Input channels built from a normalised depth image (the report's section 3).

A small registry: each mode maps a depth image in [0, 1] (HxW float32) to an HxWxC
float32 array; ``conv`` gives one channel that the model lifts to three.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from PIL import Image, ImageFilter


def depth_to_uint8(depth01: np.ndarray) -> np.ndarray:
    """8-bit depth as the original fed Pillow's filters (scale by 255, truncate)."""
    return (np.clip(depth01, 0.0, 1.0) * 255.0).astype(np.uint8)


def _pil_filter(d8: np.ndarray, filt) -> np.ndarray:
    return np.asarray(Image.fromarray(d8, mode="L").filter(filt), dtype=np.float32) / 255.0


def dec_channels(depth01: np.ndarray) -> np.ndarray:
    """Depth, edges (Pillow FIND_EDGES) and contours (Pillow CONTOUR) of the 8-bit depth."""
    d8 = depth_to_uint8(depth01)
    return np.stack([depth01.astype(np.float32), _pil_filter(d8, ImageFilter.FIND_EDGES),
                     _pil_filter(d8, ImageFilter.CONTOUR)], axis=2)


def depth3_channels(depth01: np.ndarray) -> np.ndarray:
    """Three copies of depth."""
    d = depth01.astype(np.float32)
    return np.stack([d, d, d], axis=2)


def conv_channels(depth01: np.ndarray) -> np.ndarray:
    """One depth channel; the model's learned 1x1 convolution makes three of it."""
    return depth01.astype(np.float32)[:, :, None]


CHANNEL_MODES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "dec": dec_channels,
    "depth": depth3_channels,
    "conv": conv_channels,
}


def input_channels(mode: str) -> int:
    """Number of channels the model receives for ``mode``."""
    if mode not in CHANNEL_MODES:
        raise ValueError(f"unknown channel mode {mode!r}; choose one of {', '.join(CHANNEL_MODES)}")
    return 1 if mode == "conv" else 3


def make_channels(depth01: np.ndarray, mode: str) -> np.ndarray:
    """Build the input channels for ``mode`` (see :data:`CHANNEL_MODES`)."""
    input_channels(mode)
    return CHANNEL_MODES[mode](depth01)
