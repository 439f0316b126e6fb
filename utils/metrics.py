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
# The method's peak and scoring constants: the flags' defaults (utils/config.py) and every caller's.
MIN_DISTANCE = 19.0  # between two peaks, cropped-frame pixels
PEAK_THRESHOLD = 0.1  # of the heatmap's maximum
MATCH_PX = 8.0  # the report's true-positive radius, cropped-frame pixels
F1_PX = 20.0  # the ViCoS benchmark's assignment radius, cropped-frame pixels


def _thin(cands: np.ndarray, values: np.ndarray, min_distance: float) -> np.ndarray:
    order = np.lexsort((np.arange(len(values)), -values))  # by value desc, then raster order
    kept: list[int] = []
    for i in order:
        p = cands[i]
        if all((p[0] - cands[j][0]) ** 2 + (p[1] - cands[j][1]) ** 2 >= min_distance ** 2 for j in kept):
            kept.append(i)
    return np.array(kept, dtype=np.int64)


def find_peaks(heatmap: np.ndarray, min_distance: float = MIN_DISTANCE, rel_threshold: float = PEAK_THRESHOLD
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


def _window_max_dense(x: torch.Tensor, r: int) -> torch.Tensor:
    """Maximum of every pixel's (2r+1)-square window, (B, H, W) -> (B, H, W); outside the image is -inf.

    A square window's maximum is separable: two 1-D pools, O(2k) per pixel instead of O(k^2). Used for
    small windows and as the fallback of :func:`find_peaks_torch` when candidates are too many.
    """
    k = 2 * r + 1
    return F.max_pool2d(F.max_pool2d(x[:, None], (k, 1), stride=1, padding=(r, 0)), (1, k), stride=1,
                        padding=(0, r))[:, 0]


def _thin_few(cands: np.ndarray, values: np.ndarray, min_distance: float) -> np.ndarray:
    """:func:`_thin` for the few candidates max-pool NMS leaves: the same greedy rule, distances in one go."""
    n = len(values)
    if n <= 1:
        return np.arange(n, dtype=np.int64)
    if n > 256:  # plateaus: the n x n distances would not pay
        return _thin(cands, values, min_distance)
    order = np.lexsort((np.arange(n), -values))
    c = cands[order].astype(np.int64)
    d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
    close = d2 < min_distance ** 2
    kept = np.zeros(n, dtype=bool)
    for i in range(n):
        if not (close[i, :i] & kept[:i]).any():
            kept[i] = True
    return order[kept].astype(np.int64)


def _block_max(x: torch.Tensor, b: int) -> torch.Tensor:
    """Maximum of each b x b block, (B, H, W) -> (B, ceil(H/b), ceil(W/b)) (the last blocks partial).

    Rows first, as a reduction over a strided axis (vectorised along the rows: one pass over the
    heatmap), then columns on the b times smaller result. NaN propagates, as in ``max``.
    """
    def reduce(t: torch.Tensor, dim: int) -> torch.Tensor:
        n = t.shape[dim]
        full = n // b * b
        head = t.narrow(dim, 0, full)
        head = head.unflatten(dim, (n // b, b)).amax(dim=dim + 1)
        if full == n:
            return head
        return torch.cat([head, t.narrow(dim, full, n - full).amax(dim=dim, keepdim=True)], dim=dim)

    return reduce(reduce(x, 1), 2)


def _grid_window_max(g: torch.Tensor, c: int) -> torch.Tensor:
    """Maximum of every (2c+1)-square window of a small (B, Gh, Gw) grid, -inf outside: shifted maxima
    (on this CPU 10x faster than ``max_pool2d`` on the grid)."""
    p = F.pad(g, (c, c, c, c), value=float("-inf"))
    gh, gw = g.shape[-2:]
    rows = p[:, 0:gh]
    for i in range(1, 2 * c + 1):
        rows = torch.maximum(rows, p[:, i:i + gh])
    out = rows[:, :, 0:gw]
    for j in range(1, 2 * c + 1):
        out = torch.maximum(out, rows[:, :, j:j + gw])
    return out


def _block_index(b: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    a = torch.arange(b, device=device)
    return a.repeat_interleave(b), a.repeat(b)


def find_peaks_torch(heatmaps: torch.Tensor, min_distance: float = MIN_DISTANCE, rel_threshold: float = PEAK_THRESHOLD,
                     max_peaks: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Batched peaks of (B, 1, H, W) or (B, H, W) heatmaps by max-pool non-maximum suppression.

    The same peaks (positions, order, values) as :func:`find_peaks`, found without a full-resolution
    window maximum: with blocks of b = (r+1)//2 pixels (r = ceil(min_distance)) a peak is the maximum of
    its block, and its block's maximum is a local maximum of the block grid's 3x3 neighbourhood (every
    neighbouring block lies inside the window of every pixel of the block). One b x b max-pool over the
    heatmap and pools on the (H/b, W/b) grid leave a few candidates; each is accepted when it reaches the
    maximum of the blocks that cover its window, else checked against its exact window. Thinning runs on
    the candidates. One transfer to the host per call, none per image.
    """
    x = heatmaps.detach().float()
    if x.dim() == 4:
        x = x[:, 0]
    n_img, h, w = x.shape
    r = int(np.ceil(min_distance))
    b = (r + 1) // 2
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.float32))
    if n_img == 0 or h == 0 or w == 0:
        return [empty for _ in range(n_img)]
    if b < 2:  # small windows: the dense window maximum is cheap
        blocks = x[:, None]
        top = x.flatten(1).amax(dim=1)
    else:
        blocks = _block_max(x, b)[:, None]  # (B, 1, Gh, Gw)
        top = blocks.flatten(1).amax(dim=1)
    # the reference's threshold: rel * top in double, compared in float32
    thr = (top.double() * rel_threshold).float()
    ok = torch.isfinite(top) & (top > 0)
    if b < 2:
        m = _window_max_dense(x, r)
        mask = (x == m) & (x >= thr[:, None, None]) & ok[:, None, None]
        key = mask.flatten().nonzero()[:, 0]
        vals = x.flatten()[key]
    else:
        key, vals = _block_candidates(x, blocks[:, 0], thr, ok, r, b)
    return _thin_per_image(key.cpu().numpy(), vals.cpu().numpy(), n_img, h, w, min_distance, max_peaks)


def _block_candidates(x: torch.Tensor, blocks: torch.Tensor, thr: torch.Tensor, ok: torch.Tensor, r: int,
                      b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Peaks before thinning, as flat indices into ``x`` (ascending: image, then raster order) and values."""
    n_img, h, w = x.shape
    gh, gw = blocks.shape[-2:]
    local = blocks == _grid_window_max(blocks, 1)
    cb = (local & (blocks >= thr[:, None, None]) & ok[:, None, None]).flatten().nonzero()[:, 0]
    # the pixels of each candidate block that equal its maximum (all of them: ties are peaks too)
    bi, rem = cb // (gh * gw), cb % (gh * gw)
    dr, dc = _block_index(b, x.device)
    rows = (rem // gw * b)[:, None] + dr
    cols = (rem % gw * b)[:, None] + dc
    inside = (rows < h) & (cols < w)
    flat = bi[:, None] * (h * w) + rows.clamp(max=h - 1) * w + cols.clamp(max=w - 1)
    xf = x.flatten()
    v = xf[flat]
    hit = (v == blocks.flatten()[cb][:, None]) & inside
    key, vals = flat[hit], v[hit]
    # accepted outright when the value reaches every block its window can touch
    c = -(-r // b)
    cover = _grid_window_max(blocks, c).flatten()
    sure = vals >= cover[cb[:, None].expand_as(hit)[hit]]
    unsure = (~sure).nonzero()[:, 0]
    if len(unsure):
        sure[unsure] = _is_window_max(x, key[unsure], vals[unsure], r)
    key, vals = key[sure], vals[sure]
    order = torch.argsort(key)
    return key[order], vals[order]


def _is_window_max(x: torch.Tensor, key: torch.Tensor, vals: torch.Tensor, r: int) -> torch.Tensor:
    """Whether each pixel (flat index into ``x``) is the maximum of its (2r+1)-square window."""
    n_img, h, w = x.shape
    k = 2 * r + 1
    if len(key) * k > 2 * x.numel():  # as costly as the dense window maximum: use it
        return vals >= _window_max_dense(x, r).flatten()[key]
    bi, rem = key // (h * w), key % (h * w)
    pr, pc = rem // w, rem % w
    off = torch.arange(-r, r + 1, device=x.device)
    xf = x.flatten()
    out = torch.empty(len(key), dtype=torch.bool, device=x.device)
    step = max(1, (1 << 18) // (k * k))  # candidates per chunk: index tensors of at most 2 MB
    for s in range(0, len(key), step):
        sl = slice(s, s + step)
        # clamped indices stay inside the window (a clamped row or column is nearer the pixel)
        rr = (pr[sl, None] + off).clamp(0, h - 1)
        cc = (pc[sl, None] + off).clamp(0, w - 1)
        flat = (bi[sl, None, None] * (h * w) + rr[:, :, None] * w + cc[:, None, :]).flatten(1)
        out[sl] = vals[sl] >= xf[flat].amax(dim=1)
    return out


def _thin_per_image(key: np.ndarray, vals: np.ndarray, n_img: int, h: int, w: int, min_distance: float,
                    max_peaks: int | None) -> list[tuple[np.ndarray, np.ndarray]]:
    img = key // (h * w)
    bounds = np.searchsorted(img, np.arange(n_img + 1))
    out = []
    for i in range(n_img):
        k = key[bounds[i]:bounds[i + 1]] - i * h * w
        cands = np.stack([k // w, k % w], axis=1).astype(np.int64)
        v = vals[bounds[i]:bounds[i + 1]]
        kept = _thin_few(cands, v, min_distance)
        if max_peaks is not None:
            kept = kept[:max_peaks]
        out.append((cands[kept], v[kept]))
    return out


def match_peaks(peaks: np.ndarray, corners: np.ndarray, match_px: float = MATCH_PX) -> np.ndarray:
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
