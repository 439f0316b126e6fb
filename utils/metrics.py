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


# --- F1 as the ViCoS towel benchmark (CeDiRNet-3DoF) computes it ---------------------------
# Per image: the peaks whose score exceeds a threshold are assigned one to one to the visible corners
# (Hungarian algorithm); an assigned pair closer than the radius (strictly) is a true positive.
# Precision, recall and F1 are computed per image and averaged over the images; the reported F1 is the
# best of the thresholds 0.01, 0.02, ..., 0.99, named with the threshold that gave it.
F1_THRESHOLDS = tuple(round(0.01 * k, 2) for k in range(1, 100))


def assign_one_to_one(peaks: np.ndarray, corners: np.ndarray, radius: float = 20.0) -> list[tuple[int, int]]:
    """Pairs (peak index, corner index) of the benchmark's one-to-one assignment, each closer than ``radius``.

    As the benchmark's evaluation does, the assignment maximises the sum of the inverse distances of
    the pairs (``scipy.optimize.linear_sum_assignment``), over pairs closer than ``radius``: a near
    pair weighs much more than a far one, so this is not always the assignment with the most pairs
    (peaks (0, 1) and (0, -11) for corners (0, 0) and (0, 10): one pair, (0, 1)-(0, 0), weighs 1,
    the two pairs 1/9 + 1/11). ``corners`` rows with NaN are invisible and take no part.
    """
    from scipy.optimize import linear_sum_assignment

    peaks = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    vis = np.flatnonzero(np.isfinite(corners).all(axis=1))
    if not len(peaks) or not len(vis):
        return []
    d = np.hypot(peaks[:, None, 0] - corners[None, vis, 0], peaks[:, None, 1] - corners[None, vis, 1])
    near = d < radius  # strict, as the benchmark's
    if not near.any():
        return []
    weight = np.where(near, 1.0 / (d + 1e-10), 0.0)
    rows, cols = linear_sum_assignment(weight, maximize=True)
    return [(int(r), int(vis[c])) for r, c in zip(rows, cols) if near[r, c]]


def image_f1(tp: int, n_peaks: int, n_corners: int) -> tuple[float, float, float]:
    """(precision, recall, F1) of one image, as fractions, by the benchmark's conventions.

    A ratio whose denominator is 0 is 0, so an image with no peaks has precision 0, one with no
    visible corner recall 0, and an image with neither has F1 0 (CeDiRNet-3DoF's evaluation does
    the same: such an image can only lower the mean).
    """
    precision = tp / n_peaks if n_peaks else 0.0
    recall = tp / n_corners if n_corners else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def _image_table(coords: np.ndarray, values: np.ndarray, corners: np.ndarray, radius: float
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """Peak values sorted high to low, TP when the k best peaks are kept (k = 0..P), visible corners.

    The peaks above a threshold are always the first k of this order, so k = P + 1 assignments
    cover every threshold.
    """
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) != len(coords):
        raise ValueError(f"{len(coords)} peaks but {len(values)} values")
    order = np.argsort(-values, kind="stable")
    coords, values = coords[order], values[order]
    tp = np.array([len(assign_one_to_one(coords[:k], corners, radius)) for k in range(len(values) + 1)])
    n_vis = int(np.isfinite(np.asarray(corners, dtype=np.float64).reshape(-1, 2)).all(axis=1).sum())
    return values, tp, n_vis


def f1_at(peaks: list, corners: list, threshold: float = 0.0, radius: float = 20.0,
          thresholds: tuple[float, ...] = F1_THRESHOLDS) -> dict:
    """The benchmark's F1 (percent) over a dataset: per-image precision, recall and F1 averaged over images.

    ``peaks`` holds per image ``(coords (P, 2), values (P,))`` as :class:`EvalResult` keeps them;
    ``corners`` per image ``(K, 2)`` with NaN rows for invisible corners. A peak counts when its
    value exceeds the threshold (strictly, as the benchmark's). ``threshold`` 0 takes the best of
    ``thresholds`` by mean F1 (the lowest on a tie); another value fixes it. Also returned: the
    threshold used, and TP, FP and FN summed over the images at it. No images: NaN.
    """
    if len(peaks) != len(corners):
        raise ValueError(f"{len(peaks)} images with peaks but {len(corners)} with corners")
    tables = [_image_table(pk, val, c, radius) for (pk, val), c in zip(peaks, corners)]
    best = None
    for t in ([threshold] if threshold > 0 else thresholds):
        per_image: list[tuple[float, float, float]] = []
        tp = fp = fn = 0
        for values, tps, n_vis in tables:
            k = int((values > t).sum())
            a = int(tps[k])
            per_image.append(image_f1(a, k, n_vis))
            tp, fp, fn = tp + a, fp + k - a, fn + n_vis - a
        m = 100.0 * np.mean(per_image, axis=0) if per_image else np.full(3, np.nan)
        row = {"f1_precision": float(m[0]), "f1_recall": float(m[1]), "f1": float(m[2]), "threshold": float(t),
               "best_of_sweep": threshold <= 0, "tp": tp, "fp": fp, "fn": fn}
        if best is None or row["f1"] > best["f1"]:
            best = row
    return best


def format_f1_line(f1: dict, radius: float) -> str:
    """The line printed after the report's: the benchmark's precision, recall and F1 at ``radius`` pixels."""
    how = (f"best threshold {f1['threshold']:.2f} of 0.01..0.99" if f1["best_of_sweep"]
           else f"threshold {f1['threshold']:g}")
    return (f" * F1@{radius:g}px (ViCoS: per-image mean, {how}): Precision(%): {f1['f1_precision']:.3f}"
            f"\tRecall(%): {f1['f1_recall']:.3f}\tF1(%): {f1['f1']:.3f}"
            f"\t(TP {f1['tp']}, FP {f1['fp']}, FN {f1['fn']})")
