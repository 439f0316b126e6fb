"""Peaks of a heatmap and the report's recall and n-precision (section 5.1). Pure functions.

Peaks: local maxima (the maximum of their (2d+1)-square window, d = ``min_distance``)
that reach ``rel_threshold`` times the heatmap's maximum, ranked by value (ties by
raster order), then greedily thinned so that no two are closer than ``min_distance``
(Euclidean). :func:`find_peaks` is the numpy reference; :func:`find_peaks_torch` is the
batched max-pool version used in training and live; both give the same peaks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

N_PRECISION = 4


def _thin(cands: np.ndarray, values: np.ndarray, min_distance: float) -> np.ndarray:
    order = np.lexsort((np.arange(len(values)), -values))  # by value desc, then raster order
    kept: list[int] = []
    for i in order:
        p = cands[i]
        if all((p[0] - cands[j][0]) ** 2 + (p[1] - cands[j][1]) ** 2 >= min_distance ** 2 for j in kept):
            kept.append(i)
    return np.array(kept, dtype=np.int64)


def find_peaks(heatmap: np.ndarray, min_distance: float = 19, rel_threshold: float = 0.1
               ) -> tuple[np.ndarray, np.ndarray]:
    """Peaks of one HxW heatmap: ``(P, 2)`` int (row, col) and their values, best first."""
    h = np.asarray(heatmap, dtype=np.float32)
    top = float(h.max()) if h.size else 0.0
    if not np.isfinite(top) or top <= 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.float32)
    r = int(np.ceil(min_distance))
    pad = np.pad(h, r, mode="constant", constant_values=-np.inf)
    win = 2 * r + 1
    m = np.lib.stride_tricks.sliding_window_view(pad, win, axis=0).max(axis=-1)
    m = np.lib.stride_tricks.sliding_window_view(m, win, axis=1).max(axis=-1)
    mask = (h == m) & (h >= rel_threshold * top)
    cands = np.argwhere(mask)
    vals = h[mask]
    kept = _thin(cands, vals, min_distance)
    return cands[kept].astype(np.int64), vals[kept]


def find_peaks_torch(heatmaps: torch.Tensor, min_distance: float = 19, rel_threshold: float = 0.1,
                     max_peaks: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Batched peaks of (B, 1, H, W) or (B, H, W) heatmaps by max-pool non-maximum suppression."""
    x = heatmaps.detach().float()
    if x.dim() == 4:
        x = x[:, 0]
    r = int(np.ceil(min_distance))
    # a square window's maximum is separable: two 1-D pools cost O(2k) per pixel instead of O(k^2)
    k = 2 * r + 1
    pooled = F.max_pool2d(F.max_pool2d(x[:, None], (k, 1), stride=1, padding=(r, 0)), (1, k), stride=1,
                          padding=(0, r))[:, 0]
    top = x.flatten(1).max(dim=1).values
    mask = (x == pooled) & (x >= rel_threshold * top[:, None, None]) & (top[:, None, None] > 0)
    out = []
    idx = mask.nonzero().cpu().numpy()
    vals_all = x[mask].cpu().numpy()
    for b in range(x.shape[0]):
        sel = idx[:, 0] == b
        cands, vals = idx[sel, 1:], vals_all[sel]
        kept = _thin(cands, vals, min_distance)
        if max_peaks is not None:
            kept = kept[:max_peaks]
        out.append((cands[kept].astype(np.int64), vals[kept]))
    return out


def match_peaks(peaks: np.ndarray, corners: np.ndarray, match_px: float = 8.0) -> np.ndarray:
    """True-positive flag of each ranked peak: within ``match_px`` of a visible corner not yet taken.

    Peaks are taken best first; each takes the nearest free corner in reach.
    """
    peaks = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    vis = corners[np.isfinite(corners).all(axis=1)]
    taken = np.zeros(len(vis), dtype=bool)
    tp = np.zeros(len(peaks), dtype=bool)
    for i, p in enumerate(peaks):
        if not len(vis):
            break
        d = np.hypot(*(vis - p).T)
        d[taken] = np.inf
        j = int(np.argmin(d))
        if d[j] <= match_px:
            tp[i] = True
            taken[j] = True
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


def score_image(peaks: np.ndarray, corners: np.ndarray, match_px: float = 8.0) -> ImageScore:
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


# --- F1 at a pixel radius (the ViCoS towel benchmark's measure) -------------------------
def f1_counts(peaks: np.ndarray, values: np.ndarray, corners: np.ndarray, threshold: float = 0.5,
              radius: float = 20.0) -> tuple[int, int, int]:
    """(TP, FP, FN) of one image: peaks with value >= ``threshold`` matched one-to-one to visible corners.

    Greedy: peaks are taken by value, best first, and each takes the nearest free corner
    within ``radius`` (inclusive); an unmatched peak is a FP, an unmatched corner a FN.
    """
    peaks = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) != len(peaks):
        raise ValueError(f"{len(peaks)} peaks but {len(values)} values")
    keep = values >= threshold
    # a stable sort keeps raster order among equal values, as find_peaks ranks them
    order = np.argsort(-values[keep], kind="stable")
    tp = match_peaks(peaks[keep][order], corners, radius)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    n_vis = int(np.isfinite(corners).all(axis=1).sum())
    n_tp = int(tp.sum())
    return n_tp, int(len(tp) - n_tp), n_vis - n_tp


def f1_at(peaks: list, corners: list, threshold: float = 0.5, radius: float = 20.0) -> dict:
    """Precision, recall and F1 (percent) from TP/FP/FN summed over a dataset.

    ``peaks`` holds per image ``(coords (P, 2), values (P,))`` as :class:`EvalResult` keeps
    them; ``corners`` per image ``(K, 2)`` with NaN rows for invisible corners. A ratio
    with a zero denominator is NaN (no peaks: precision; no corners: recall; neither: F1).
    """
    if len(peaks) != len(corners):
        raise ValueError(f"{len(peaks)} images with peaks but {len(corners)} with corners")
    tp = fp = fn = 0
    for (pk, val), c in zip(peaks, corners):
        a, b, m = f1_counts(pk, val, c, threshold, radius)
        tp, fp, fn = tp + a, fp + b, fn + m
    return f1_summary(tp, fp, fn)


def f1_summary(tp: int, fp: int, fn: int) -> dict:
    """Percentages from summed counts; F1 = 2TP / (2TP + FP + FN)."""

    def pct(num: int, den: int) -> float:
        return 100.0 * num / den if den else float("nan")

    return {"f1_precision": pct(tp, tp + fp), "f1_recall": pct(tp, tp + fn), "f1": pct(2 * tp, 2 * tp + fp + fn),
            "tp": tp, "fp": fp, "fn": fn}


def format_f1_line(f1: dict, radius: float, threshold: float) -> str:
    """The line printed after the report's: precision, recall and F1 at ``radius`` pixels."""
    return (f" * F1@{radius:g}px (peaks >= {threshold:g}): Precision(%): {f1['f1_precision']:.3f}"
            f"\tRecall(%): {f1['f1_recall']:.3f}\tF1(%): {f1['f1']:.3f}"
            f"\t(TP {f1['tp']}, FP {f1['fp']}, FN {f1['fn']})")
