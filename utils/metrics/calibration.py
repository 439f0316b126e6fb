"""A calibrated probability per peak: that it lies within 8 px of a visible corner. Pure functions.

The heatmap's peak value is not a probability (targets peak at 1.0 and a weak corner reads 0.3), and the
fourth peak of an image is wrong more often than the first at the same value. The calibration is a logistic
regression (Platt scaling with more than one input) on the features :func:`peak_features` computes: the peak
value, its rank in the image, and the value relative to the image's best peak. It is fitted by Newton's method
(:func:`fit_logistic`) on the peaks of a validation split and stored in the checkpoint as a plain dict
(:func:`calibration_record`), so that evaluation, live, ROS and ONNX read one model. The expected calibration
error (:func:`expected_calibration_error`) is the bin-weighted gap between the predicted probability and the
observed frequency over ``ECE_BINS`` equal-width bins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from utils.metrics.report import MATCH_PX

FEATURES = ("value", "rank", "relative")  # the columns of peak_features, in order; stored with the fit
ECE_BINS = 10
MAX_RANK = 8  # peaks ranked below this are given this rank: too few to fit a weight each
L2 = 1e-3  # a ridge on the weights (not the intercept): keeps a separable fit finite


def peak_features(values: Sequence[float]) -> np.ndarray:
    """(P, 3) features of one image's ranked peaks (best first): value, rank / MAX_RANK, value / best value."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if not len(v):
        return np.zeros((0, len(FEATURES)))
    rank = np.minimum(np.arange(len(v)), MAX_RANK) / MAX_RANK
    best = v[0] if v[0] > 0 else 1.0
    return np.stack([v, rank, v / best], axis=1)


def near_corner(peaks: np.ndarray, corners: np.ndarray, match_px: float = MATCH_PX) -> np.ndarray:
    """Whether each peak lies within ``match_px`` of any visible corner (not one-to-one: this is what a robot
    grasping at that peak would find, whatever the other peaks do)."""
    peaks = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    vis = corners[np.isfinite(corners).all(axis=1)]
    if not len(peaks) or not len(vis):
        return np.zeros(len(peaks), dtype=bool)
    d = np.hypot(peaks[:, None, 0] - vis[None, :, 0], peaks[:, None, 1] - vis[None, :, 1])
    return d.min(axis=1) <= match_px


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # no overflow for large |z|


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = L2, iters: int = 50) -> tuple[np.ndarray, float]:
    """Weights and intercept maximising the log-likelihood of ``y`` (0/1) given ``x`` (N, F), minus ``l2``/2 |w|^2
    times N (Newton's method; the objective is concave, so it converges from zero)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    n, f = x.shape
    if n == 0:
        raise ValueError("no peaks to fit a calibration on")
    a = np.hstack([x, np.ones((n, 1))])
    beta = np.zeros(f + 1)
    ridge = np.diag([l2 * n] * f + [0.0])
    for _ in range(iters):
        p = _sigmoid(a @ beta)
        grad = a.T @ (y - p) - ridge @ beta
        hess = (a * (p * (1 - p))[:, None]).T @ a + ridge + 1e-9 * np.eye(f + 1)
        step = np.linalg.solve(hess, grad)
        beta += step
        if np.abs(step).max() < 1e-10:
            break
    return beta[:f], float(beta[f])


def calibration_record(weights: np.ndarray, intercept: float, fitted_on: str, peaks: int) -> dict:
    """What a checkpoint stores under ``"calibration"``."""
    return {"model": "logistic", "features": list(FEATURES), "weights": [float(w) for w in weights],
            "intercept": float(intercept), "match_px": MATCH_PX, "fitted_on": fitted_on, "peaks": int(peaks)}


def probability(record: dict, values: Sequence[float]) -> np.ndarray:
    """Calibrated probability of each of one image's ranked peaks (best first)."""
    if record.get("model") != "logistic" or record.get("features") != list(FEATURES):
        raise ValueError(f"calibration {record.get('model')!r} on {record.get('features')!r} is not the "
                         f"logistic model on {list(FEATURES)} this version reads")
    x = peak_features(values)
    return _sigmoid(x @ np.asarray(record["weights"], dtype=np.float64) + float(record["intercept"]))


def reliability(p: np.ndarray, y: np.ndarray, bins: int = ECE_BINS) -> list[tuple[float, float, float, int]]:
    """Per bin of predicted probability: (lower edge, mean prediction, observed frequency, count); empty bins
    are left out."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    idx = np.minimum((p * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        m = idx == b
        if m.any():
            out.append((b / bins, float(p[m].mean()), float(y[m].mean()), int(m.sum())))
    return out


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = ECE_BINS) -> float:
    """Sum over the bins of (count / N) |mean prediction - observed frequency|; NaN without peaks."""
    n = len(np.asarray(p).reshape(-1))
    if n == 0:
        return float("nan")
    return float(sum(c / n * abs(mp - fy) for _, mp, fy, c in reliability(p, y, bins)))


def ece_floor(p: np.ndarray, draws: int = 200, seed: int = 0, bins: int = ECE_BINS) -> float:
    """The ECE a perfectly calibrated predictor would still measure on these peaks: the mean over ``draws`` of the
    error of labels drawn from ``p`` itself. Binning makes the estimate positive on a finite sample (about
    ``sqrt(p(1-p)/count)`` a bin), so a row's ECE is read against this floor; NaN without peaks."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    if not len(p):
        return float("nan")
    rng = np.random.default_rng(seed)
    return float(np.mean([expected_calibration_error(p, rng.random(len(p)) < p, bins) for _ in range(draws)]))


def calibration_summary(record: dict | None, peaks: Sequence, corners: Sequence) -> dict:
    """The evaluation's calibration figures: ECE of the checkpoint's calibration over every ranked peak of the
    split (``peaks``: per image (peaks, values); ``corners``: per image (K, 2), NaN = invisible)."""
    if record is None:
        return {"ece": float("nan"), "ece_peaks": 0}
    p = [probability(record, np.asarray(v, dtype=np.float64)) for _, v in peaks]
    y = [near_corner(pk, c, float(record.get("match_px", MATCH_PX))) for (pk, _), c in zip(peaks, corners)]
    p_all = np.concatenate(p) if p else np.zeros(0)
    y_all = np.concatenate(y) if y else np.zeros(0)
    return {"ece": expected_calibration_error(p_all, y_all), "ece_peaks": int(len(p_all))}


def approach_summary(errors: Sequence[float], offsets: Sequence[float] = ()) -> dict:
    """The evaluation's approach figures: median angle error (degrees) of the matched corners with a known
    approach, over those the estimate gave one for, and how many that was; the median offset (px) of their
    peaks from the labels along the true direction, positive outward (NaN without offsets)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    ok = e[np.isfinite(e)]
    o = np.asarray(offsets, dtype=np.float64).reshape(-1)
    o = o[np.isfinite(o)]
    return {"approach_median_deg": float(np.median(ok)) if len(ok) else float("nan"),
            "approach_estimated": int(len(ok)), "approach_matched": int(len(e)),
            "approach_offset_px": float(np.median(o)) if len(o) else float("nan")}


def format_grasp_line(approach: dict, calib: dict) -> str:
    """The evaluation's line after the report's two: the approach directions and the calibration."""
    if approach["approach_matched"]:
        a = (f" * Approach(deg): median error {approach['approach_median_deg']:.1f} over "
             f"{approach['approach_estimated']} of {approach['approach_matched']} matched corners")
        off = approach.get("approach_offset_px", float("nan"))
        if math.isfinite(off):
            a += f", peaks {abs(off):.1f} px {'outside' if off > 0 else 'inside'} the labels along it (median)"
    else:
        a = " * Approach(deg): - (no matched corner with a known approach: sidecars imageN.json give it)"
    if calib["ece_peaks"]:
        c = f" * Calibration: ECE {calib['ece']:.3f} over {calib['ece_peaks']} peaks (p within 8 px of a corner)"
    else:
        c = " * Calibration: none in this checkpoint (python -m utils.tools.calibrate fits one)"
    return f"{a}\t{c}"
