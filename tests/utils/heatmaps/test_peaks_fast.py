"""The block max-pool peak finder (``find_peaks_torch``) gives exactly the numpy reference's peaks:
positions, order and values, on random, plateau, non-finite and benchmark-like heatmaps, and through
each of its branches (accepted by the block cover, checked against the exact window, dense fallback)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.samples.targets import gaussian_heatmap
from utils.heatmaps import peaks as metrics
from utils.heatmaps.peaks import find_peaks, find_peaks_torch


def _assert_same(heat: np.ndarray, md: float, rel: float, device: torch.device | None = None) -> list:
    got = find_peaks_torch(torch.from_numpy(heat).to(device), md, rel)
    assert len(got) == len(heat)
    for i, (pk, val) in enumerate(got):
        ref_pk, ref_val = find_peaks(heat[i], md, rel)
        assert pk.dtype == ref_pk.dtype == np.int64 and val.dtype == ref_val.dtype == np.float32
        assert pk.shape == ref_pk.shape, (i, md, rel, pk.shape, ref_pk.shape)
        np.testing.assert_array_equal(pk, ref_pk)
        np.testing.assert_array_equal(val, ref_val)
    return got


def _random_maps(rng: np.random.Generator, kind: int, b: int, h: int, w: int) -> np.ndarray:
    if kind == 0:  # noise: many local maxima
        return rng.random((b, h, w)).astype(np.float32)
    if kind == 1:  # a few levels: ties and plateaus everywhere
        return (np.round(rng.random((b, h, w)) * rng.integers(1, 5)) / 4).astype(np.float32)
    if kind == 2:  # smooth bumps, some with noise (what a network outputs)
        yy, xx = np.mgrid[:h, :w]
        heat = np.zeros((b, h, w), np.float32)
        for i in range(b):
            for _ in range(rng.integers(0, 6)):
                cy, cx, s = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(1, 10)
                heat[i] += rng.uniform(0.1, 1) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s * s))
        return heat + rng.uniform(0, 0.05, heat.shape).astype(np.float32) * rng.integers(0, 2)
    if kind == 3:  # sparse spikes of equal heights
        heat = np.zeros((b, h, w), np.float32)
        m = rng.random((b, h, w)) < 0.05
        heat[m] = rng.choice([0.5, 1.0, 0.25], m.sum())
        return heat
    if kind == 4:  # signed
        return rng.standard_normal((b, h, w)).astype(np.float32)
    heat = rng.random((b, h, w)).astype(np.float32)  # NaN / inf somewhere: no peaks in that image
    heat[rng.random((b, h, w)) < 0.01] = rng.choice([np.nan, np.inf, -np.inf])
    return heat


@pytest.mark.parametrize("seed", range(4))
def test_equal_to_reference_on_random_maps_sizes_and_distances(seed: int, device: torch.device) -> None:
    rng = np.random.default_rng(100 + seed)
    for _ in range(25):
        h, w = (int(v) for v in rng.integers(1, 70, 2))
        kind = int(rng.integers(0, 6))
        heat = _random_maps(rng, kind, int(rng.integers(1, 4)), h, w)
        # (tiny distances on dense maps leave thousands of peaks: the reference's thinning is quadratic)
        md = float(rng.choice([0, 1, 2, 3, 4.5] if kind in (2, 3) else [3, 4.5, 5.5, 7, 9.8, 10, 19, 25, 40]))
        _assert_same(heat, md, float(rng.choice([0.0, 0.1, 0.3, 0.7, 1.0])), device)


def test_equal_to_reference_at_495_on_benchmark_like_maps() -> None:
    """The benchmark's heatmaps (4 gaussians and noise) at the report's size, and at 256's scaled distance."""
    rng = np.random.default_rng(0)
    heat = np.stack([gaussian_heatmap(rng.uniform(40, 450, (4, 2)), (495, 495), 7.0) for _ in range(3)])
    heat = (heat + rng.uniform(0, 0.05, heat.shape)).astype(np.float32)
    got = _assert_same(heat, 19, 0.1)
    assert all(len(pk) >= 3 for pk, _ in got)
    _assert_same(heat[:1], 19 * 256 / 495, 0.1)
    _assert_same(heat[:1], 19, 0.0)  # every noise maximum a candidate


def test_candidates_not_covered_by_their_blocks_are_checked_exactly() -> None:
    """With d = 19 the blocks are 10 px: a higher pixel two blocks away may or may not be in the window."""
    h = np.zeros((2, 80, 80), np.float32)
    h[:, 25, 25] = 0.8
    h[0, 25, 44] = 1.0  # 19 columns away: inside the window, (25, 25) is no peak
    h[1, 25, 45] = 1.0  # 20 columns away: outside, (25, 25) is a peak
    got = _assert_same(h, 19, 0.1)
    assert got[0][0].tolist() == [[25, 44]]
    assert got[1][0].tolist() == [[25, 45], [25, 25]]


def test_threshold_is_the_references_rounding() -> None:
    """rel x max rounded once from double (as numpy compares), not float32(rel) x max in float32."""
    rng = np.random.default_rng(1)
    for top in rng.uniform(0.5, 1.0, 10000).astype(np.float32):
        exact = np.float32(0.1 * float(top))
        single = np.float32(np.float32(0.1) * top)
        if exact != single:
            break
    else:
        pytest.skip("no float32 maximum with differing roundings found")
    h = np.zeros((1, 60, 60), np.float32)
    h[0, 10, 10] = top
    h[0, 40, 40] = min(exact, single)  # on the threshold by one rounding, under it by the other
    got = _assert_same(h, 5, 0.1)
    assert len(got[0][0]) == (2 if exact < single else 1)


def test_many_unresolved_candidates_take_the_dense_window(monkeypatch: pytest.MonkeyPatch) -> None:
    """A plateau two blocks from a higher pixel: hundreds of candidates need their exact window."""
    h = np.full((1, 100, 100), 0.5, np.float32)
    h[0, 55, 55] = 1.0
    calls = []
    dense = metrics._window_max_dense
    monkeypatch.setattr(metrics, "_window_max_dense", lambda x, r: calls.append(r) or dense(x, r))
    _assert_same(h, 19, 0.1)
    assert calls == [19]  # the fallback ran (and gave the reference's peaks)
    calls.clear()
    h = np.zeros((1, 200, 200), np.float32)  # fewer for the image's size: exact windows, in chunks
    h[0, 81:120, 81:120] = 0.5
    h[0, 100, 100] = 1.0
    window = metrics._is_window_max
    checked = []
    monkeypatch.setattr(metrics, "_is_window_max", lambda x, k, v, r: checked.append(len(k)) or window(x, k, v, r))
    got = _assert_same(h, 19, 0.1)
    assert got[0][0].tolist() == [[100, 100]]
    assert calls == [] and checked and checked[0] > (1 << 18) // 39 ** 2  # more than one chunk


def test_layouts_and_empty_batches() -> None:
    rng = np.random.default_rng(3)
    heat = rng.random((3, 1, 50, 70)).astype(np.float32)
    a = find_peaks_torch(torch.from_numpy(heat), 7, 0.1)
    b = find_peaks_torch(torch.from_numpy(heat).contiguous(memory_format=torch.channels_last), 7, 0.1)
    c = find_peaks_torch(torch.from_numpy(heat[:, 0]).to(torch.bfloat16).float(), 7, 0.1)  # any float input
    for (pa, va), (pb, vb), h in zip(a, b, heat[:, 0]):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(pa, find_peaks(h, 7, 0.1)[0])
    assert len(c) == 3
    assert find_peaks_torch(torch.zeros(0, 1, 20, 20)) == []
    (pk, val), = find_peaks_torch(torch.rand(1, 1, 40, 40), 5, 0.1, max_peaks=2)
    assert len(pk) == len(val) == 2
