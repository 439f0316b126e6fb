"""Averaging a still scene: the per-pixel median of the last N depth frames, restarted when the scene moves.

``realtime.py --average N`` (and the launch files' ``average`` argument) runs the detector on
:meth:`DepthAverager.add`'s output instead of each raw frame. Depth follows the live frames' convention
(:class:`utils.live.frames.Frame`): float32 metres, 0 = no reading; NaN, infinities and values <= 0 are read as
no reading too. See docs/realtime.md, "Averaging a still scene".
"""

from __future__ import annotations

import collections
from collections.abc import Sequence

import numpy as np

# realtime.py's --average, --average_reset_mm and --average_reset_frac show these defaults
AVERAGE = 1  # frames in the window; 1 = no averaging
# A pixel "moved" when the new frame differs from the window's median there by more than this. An Xtion / Kinect v1
# reads a surface at 1-1.5 m with a frame-to-frame std of a few mm, in depth steps of about 3 mm at 1 m and 6 mm at
# 1.5 m (both grow with the square of the distance): 20 mm is several of either, so noise alone almost never crosses
# it, while a towel picked up, a fold pulled or a hand in view moves its pixels by centimetres.
RESET_MM = 20.0
# The window restarts when more than this fraction of the pixels valid in both frames moved. Not 0: flying pixels at
# depth edges and speckle cross any depth threshold in a few pixels of every frame, and must not keep restarting it.
RESET_FRAC = 0.05
SORT_NETWORK_MAX = 16  # frames up to which sort_frames uses its network (see there)


def sort_frames(stack: np.ndarray) -> np.ndarray:
    """``stack`` (N, H, W) sorted along its first axis, in place for N <= SORT_NETWORK_MAX.

    An odd-even transposition network of whole-frame minimum / maximum: N rounds of N/2 compare-exchanges, each a
    vectorised pass over contiguous frames, while ``np.sort(axis=0)`` walks N-element columns H x W apart in memory.
    Measured on a 480x640 frame (2-core EPYC, one core busy): 1.4 ms against 22 ms at N = 4, 6 against 18 at 8,
    31 against 52 at 16; beyond that the network's N^2 / 2 passes lose and np.sort takes over. Both sort exactly.
    """
    n = len(stack)
    if n > SORT_NETWORK_MAX:
        return np.sort(stack, axis=0)
    for r in range(n):
        for i in range(r % 2, n - 1, 2):
            lo = np.minimum(stack[i], stack[i + 1])
            np.maximum(stack[i], stack[i + 1], out=stack[i + 1])
            stack[i] = lo
    return stack


def valid_median(frames: Sequence[np.ndarray]) -> np.ndarray:
    """Per-pixel median of the valid (finite) readings of equally shaped frames, NaN where no frame has one.

    Why the median and not the mean: the frame-to-frame noise of a depth camera is not only gaussian; speckle and
    flying pixels at depth edges give single readings centimetres to metres away, and a mean would drag the pixel
    by a 1/N share of that, while the median ignores it as long as most readings are good. (With two readings the
    median is their mean; it rejects an outlier from three readings on.)
    """
    stack = np.stack([np.asarray(f, dtype=np.float32) for f in frames])
    valid = np.isfinite(stack)
    k = valid.sum(axis=0, dtype=np.int32)  # readings per pixel
    # no reading sorts after every reading (+inf, where NaN would break the minimum / maximum network), so each
    # pixel's k readings come first and in order
    np.copyto(stack, np.float32(np.inf), where=~valid)
    ordered = sort_frames(stack)
    n = len(ordered)
    med = 0.5 * (ordered[(n - 1) // 2] + ordered[n // 2])  # where every frame has a reading
    for j in range(n - 1, -1, -1):  # the others by their count: whole-frame passes, no gather
        sel = k == j
        if sel.any():
            np.copyto(med, 0.5 * (ordered[(j - 1) // 2] + ordered[j // 2]) if j else np.float32(np.nan), where=sel)
    return med


def moved_fraction(new: np.ndarray, ref: np.ndarray, reset_mm: float = RESET_MM) -> float | None:
    """Fraction of the pixels valid (finite) in both ``new`` and ``ref`` whose depths differ by more than
    ``reset_mm``; None when no pixel is valid in both. Pixels that gain or lose a reading do not count: holes in a
    still scene's depth come and go from frame to frame."""
    both = np.isfinite(new) & np.isfinite(ref)
    n = int(both.sum())
    if n == 0:
        return None
    return float((np.abs(new[both] - ref[both]) > reset_mm / 1000.0).sum()) / n


class DepthAverager:
    """Keeps the last ``n`` depth frames and gives their :func:`valid_median`, restarting on a moving scene.

    ``add(depth)`` returns the averaged depth (float32 metres, 0 = no reading, the frames' own convention) and how
    many frames it used. The reset test compares each new frame with the median given for the frame before: when
    more than ``reset_frac`` of the pixels valid in both differ by more than ``reset_mm``, or no pixel is valid in
    both, or the frame size changed, the window is cleared and starts again from the new frame (which is then
    returned as it is, 1 frame used). ``n == 1`` returns each frame itself, untouched: no averaging at all.
    """

    def __init__(self, n: int = AVERAGE, reset_mm: float = RESET_MM, reset_frac: float = RESET_FRAC):
        if int(n) != n or n < 1:
            raise ValueError(f"average window must be an integer of at least 1, got {n!r}")
        if not reset_mm > 0 or not np.isfinite(reset_mm):
            raise ValueError(f"reset threshold must be a finite number of mm > 0, got {reset_mm!r}")
        if not 0 <= reset_frac <= 1:
            raise ValueError(f"reset fraction must be in [0, 1], got {reset_frac!r}")
        self.n, self.reset_mm, self.reset_frac = int(n), float(reset_mm), float(reset_frac)
        self.frames: collections.deque[np.ndarray] = collections.deque(maxlen=self.n)
        self.median: np.ndarray | None = None  # the last output, NaN = no reading: the reference of the reset test
        self.resets = 0  # restarts after the first frame (the window filling up is none)

    def moved(self, depth: np.ndarray) -> bool:
        """True when ``depth`` (NaN = no reading) is another scene than the current median (see the class)."""
        if self.median is None:
            return False
        if self.median.shape != depth.shape:
            return True
        frac = moved_fraction(depth, self.median, self.reset_mm)
        return frac is None or frac > self.reset_frac

    def add(self, depth_m: np.ndarray) -> tuple[np.ndarray, int]:
        """The next frame in; the depth to detect on and the number of frames it is the median of."""
        if self.n == 1:
            return depth_m, 1
        d = np.asarray(depth_m, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            d = np.where(np.isfinite(d) & (d > 0), d, np.nan)
        if self.moved(d):
            self.frames.clear()
            self.resets += 1
        self.frames.append(d)
        self.median = valid_median(self.frames)
        return np.nan_to_num(self.median, nan=0.0), len(self.frames)

    def summary(self) -> str:
        """The final line's part: the window and how often a moving scene restarted it."""
        return f"median of up to {self.n} frames, {self.resets} restart{'' if self.resets == 1 else 's'}"
