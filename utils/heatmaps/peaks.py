"""Peaks of a heatmap: local maxima, ranked and thinned. Pure functions.

Peaks: local maxima (the maximum of their (2d+1)-square window, d = ``min_distance``)
that reach ``rel_threshold`` times the heatmap's maximum, ranked by value (ties by
raster order), then greedily thinned so that no two are closer than ``min_distance``
(Euclidean). :func:`find_peaks` is the numpy reference; :func:`find_peaks_torch` is the
batched max-pool version used in training and live; both give the same peaks.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

# The peak constants: the flags' defaults (utils/config.py) and every caller's.
MIN_DISTANCE = 19.0  # between two peaks, cropped-frame pixels
PEAK_THRESHOLD = 0.1  # of the heatmap's maximum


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
