"""F1 as the ViCoS towel benchmark computes it: one-to-one peak-corner assignment, per-image means. Pure functions."""

from __future__ import annotations

import numpy as np

F1_PX = 20.0  # the benchmark's assignment radius, cropped-frame pixels; the flag's default and every caller's

# --- F1 as the ViCoS towel benchmark (CeDiRNet-3DoF) computes it ---------------------------
# Per image: the peaks whose score exceeds a threshold are assigned one to one to the visible corners
# (Hungarian algorithm); an assigned pair closer than the radius (strictly) is a true positive.
# Precision, recall and F1 are computed per image and averaged over the images; the reported F1 is the
# best of the thresholds 0.01, 0.02, ..., 0.99, named with the threshold that gave it.
F1_THRESHOLDS = tuple(round(0.01 * k, 2) for k in range(1, 100))


def assign_one_to_one(peaks: np.ndarray, corners: np.ndarray, radius: float = F1_PX) -> list[tuple[int, int]]:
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


def f1_at(peaks: list, corners: list, threshold: float = 0.0, radius: float = F1_PX,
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
