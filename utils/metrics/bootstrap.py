"""How sure a change of the benchmark's median recall is: a paired bootstrap over each row's images. Pure.

Two columns of the generalisation benchmark are read on the same images, so the images are resampled
once per draw and both columns are scored on the same draw (paired): what varies between draws is which
towels a row happened to hold, the noise that "within the rows' noise" meant before it was measured.
A row's recall is the mean of its images' recalls (images without a visible corner do not count), as
the report's metric (:func:`utils.metrics.report.summarize`); the statistic is the median over the rows.
"""

from __future__ import annotations

import numpy as np

DRAWS = 2000
LEVEL = 0.95


def _row_means(per_image: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(draws,) mean recall of one row over resampled image indices (draws, n); NaN images left out."""
    x = per_image[idx]
    fin = np.isfinite(x)
    count = fin.sum(axis=1)
    total = np.where(fin, x, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _nan_median(rows: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN, NaN where a column has none (without numpy's empty-slice warning)."""
    out = np.full(rows.shape[1], np.nan)
    ok = np.isfinite(rows).any(axis=0)
    if ok.any():
        out[ok] = np.nanmedian(rows[:, ok], axis=0)
    return out


def median_change(rows_a: list, rows_b: list, draws: int = DRAWS, level: float = LEVEL, seed: int = 0
                  ) -> dict:
    """Median-over-rows recall of column b minus column a, in points, with a percentile interval.

    ``rows_a`` and ``rows_b``: per row, the images' recalls in percent (NaN: no visible corner), the same
    images in the same order for both columns. Returns ``change``, ``low``, ``high`` (NaN when no row
    has a scored image) and ``draws``.
    """
    if len(rows_a) != len(rows_b):
        raise ValueError(f"{len(rows_a)} rows against {len(rows_b)}")
    a = [np.asarray(r, dtype=np.float64) for r in rows_a]
    b = [np.asarray(r, dtype=np.float64) for r in rows_b]
    for i, (ra, rb) in enumerate(zip(a, b)):
        if ra.shape != rb.shape:
            raise ValueError(f"row {i}: {ra.size} images against {rb.size}; the columns must read the same images")

    def med(rows: list[np.ndarray]) -> float:
        means = [np.nanmean(r) for r in rows if np.isfinite(r).any()]
        return float(np.median(means)) if means else float("nan")

    change = med(b) - med(a)
    rng = np.random.default_rng(seed)
    ma, mb = [], []
    for ra, rb in zip(a, b):
        if not np.isfinite(ra).any() and not np.isfinite(rb).any():
            continue
        idx = rng.integers(0, ra.size, (draws, ra.size))
        ma.append(_row_means(ra, idx))
        mb.append(_row_means(rb, idx))
    if not ma:
        return {"change": change, "low": float("nan"), "high": float("nan"), "draws": draws}
    # a draw whose row picked no scored image leaves that row out of that draw's median, as med() does
    diff = _nan_median(np.stack(mb)) - _nan_median(np.stack(ma))
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.nanpercentile(diff, [tail, 100.0 - tail])
    return {"change": change, "low": float(low), "high": float(high), "draws": draws}
