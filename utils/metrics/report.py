"""The report's recall and n-precision (section 5.1): ranked peaks matched to the visible corners. Pure functions.

A peak within ``match_px`` of a visible corner not yet taken is a true positive (peaks taken best first).
Recall counts the best min(4, P) peaks of an image; n-precision the best n, over images with at least n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_PRECISION = 4
MATCH_PX = 8.0  # the report's true-positive radius, cropped-frame pixels; the flag's default and every caller's


def match_pairs(peaks: np.ndarray, corners: np.ndarray, match_px: float = MATCH_PX) -> list[tuple[int, int]]:
    """(peak index, corner index) of each true positive: a ranked peak within ``match_px`` of a visible corner
    not yet taken. Peaks are taken best first; each takes the nearest free corner in reach."""
    peaks = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    which = np.flatnonzero(np.isfinite(corners).all(axis=1))
    vis = corners[which]
    taken = np.zeros(len(vis), dtype=bool)
    pairs = []
    for i, p in enumerate(peaks):
        if not len(vis):
            break
        d = np.hypot(*(vis - p).T)
        d[taken] = np.inf
        j = int(np.argmin(d))
        if d[j] <= match_px:
            pairs.append((i, int(which[j])))
            taken[j] = True
    return pairs


def match_peaks(peaks: np.ndarray, corners: np.ndarray, match_px: float = MATCH_PX) -> np.ndarray:
    """True-positive flag of each ranked peak (see :func:`match_pairs`)."""
    tp = np.zeros(len(np.asarray(peaks).reshape(-1, 2)), dtype=bool)
    for i, _ in match_pairs(peaks, corners, match_px):
        tp[i] = True
    return tp


@dataclass
class ImageScore:
    """What one image contributes: visible corners, peak count and true-positive flags."""

    n_visible: int
    tp: np.ndarray  # flags of the ranked peaks

    @property
    def n_peaks(self) -> int:
        return len(self.tp)

    @property
    def recall(self) -> float | None:
        if self.n_visible == 0:
            return None
        k = min(N_PRECISION, self.n_peaks)
        return float(self.tp[:k].sum()) / self.n_visible

    def precision(self, n: int) -> float | None:
        if self.n_peaks < n:
            return None
        return float(self.tp[:n].sum()) / n


def score_image(peaks: np.ndarray, corners: np.ndarray, match_px: float = MATCH_PX) -> ImageScore:
    """Score one image from its ranked peaks and its corners (same frame)."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    n_vis = int(np.isfinite(corners).all(axis=1).sum())
    return ImageScore(n_visible=n_vis, tp=match_peaks(peaks, corners, match_px))


def summarize(scores: list[ImageScore]) -> dict:
    """Recall and 1..4-precision in percent (NaN where no image qualifies), plus counts."""
    rec = [s.recall for s in scores if s.recall is not None]
    out = {"recall": 100.0 * float(np.mean(rec)) if rec else float("nan"), "images": len(scores)}
    for n in range(1, N_PRECISION + 1):
        p = [s.precision(n) for s in scores if s.precision(n) is not None]
        out[f"precision{n}"] = 100.0 * float(np.mean(p)) if p else float("nan")
        out[f"images_with_{n}_peaks"] = len(p)
    return out


def precisions(summary: dict) -> tuple[float, ...]:
    return tuple(summary[f"precision{n}"] for n in range(1, N_PRECISION + 1))


def format_report_line(summary: dict) -> str:
    """The original's evaluation log line."""
    p = ", ".join(f"{v:.3f}" for v in precisions(summary))
    return f" * Recall(%): {summary['recall']:.3f}\t * Precision(%):  ({p})"
