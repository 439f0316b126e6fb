"""The fast paths give the results of the slow ones: torch peaks, folded BatchNorm, and metrics at a
smaller input size still in cropped-frame pixels (bf16 evaluation: tests/utils/training/test_training.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.folding import fold_batchnorm
from models.hourglass import StackedHourglass
from utils.builders import make_dataset, make_loader
from utils.config import Config
from utils.heatmaps.peaks import find_peaks, find_peaks_torch
from utils.metrics.report import summarize
from utils.training.epoch import EvalSettings, peaks_in_image_frame, score_batch


def _same_peaks(heat: np.ndarray, md: float, thr: float) -> None:
    got = find_peaks_torch(torch.from_numpy(heat)[:, None], md, thr)
    for h, (pk, val) in zip(heat, got):
        ref_pk, ref_val = find_peaks(h, md, thr)
        np.testing.assert_array_equal(pk, ref_pk)
        np.testing.assert_array_equal(val, ref_val)


@pytest.mark.parametrize("md", [1, 3, 5.5, 19])
@pytest.mark.parametrize("quantise", [False, True])
def test_torch_peaks_equal_reference_on_random_heatmaps(md: float, quantise: bool) -> None:
    rng = np.random.default_rng(int(md * 10) + quantise)
    heat = rng.random((5, 47, 61)).astype(np.float32)
    if quantise:  # many ties and plateaus
        heat = np.round(heat * 6) / 6
    heat[1] *= -1  # all non-positive: no peaks
    heat[2] = 0.0
    _same_peaks(heat, md, 0.1)
    _same_peaks(heat, md, 0.7)


def test_torch_peaks_equal_reference_on_hand_built_heatmaps() -> None:
    h = np.zeros((6, 40, 50), dtype=np.float32)
    h[0, 10, 10] = h[0, 30, 40] = 1.0  # two separate peaks
    h[1, 5, 5:8] = 0.9  # a flat ridge: equal maxima, thinned to the first in raster order
    h[2, 0, 0], h[2, 39, 49] = 0.5, 0.6  # on the borders
    h[3, 20, 20], h[3, 20, 24] = 1.0, 0.95  # closer than min_distance: one survives
    h[4, 20, 20], h[4, 2, 2] = 1.0, 0.05  # the second is under the relative threshold
    h[5] = np.nan  # no finite maximum: no peaks
    _same_peaks(h, 5, 0.1)
    got = find_peaks_torch(torch.from_numpy(h), 5, 0.1)
    assert got[0][0].tolist() == [[10, 10], [30, 40]]
    assert got[1][0].tolist() == [[5, 5]]
    assert got[3][0].tolist() == [[20, 20]] and got[4][0].tolist() == [[20, 20]] and len(got[5][0]) == 0


def test_folded_batchnorm_gives_the_same_heatmaps() -> None:
    """The folded copy has no BatchNorm left but each pre-activation block's first, its convolutions differ
    from the original's, and it gives the original's heatmaps; the original is untouched."""
    from models.hourglass import Residual

    torch.manual_seed(0)
    m = StackedHourglass(stacks=2, features=16).eval()
    for mod in m.modules():  # BatchNorm statistics as after training, not the identity
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
    x = torch.randn(2, 3, 96, 96)
    n_bn = sum(isinstance(mod, torch.nn.BatchNorm2d) for mod in m.modules())
    n_res = sum(isinstance(mod, Residual) for mod in m.modules())
    before = {k: v.clone() for k, v in m.state_dict().items()}
    with torch.no_grad():
        ref = m(x)
        folded = fold_batchnorm(m)
        got = folded(x)
    assert folded is not m
    assert sum(isinstance(mod, torch.nn.BatchNorm2d) for mod in folded.modules()) == n_res < n_bn
    assert not torch.equal(folded.stem_conv.weight, m.stem_conv.weight)  # the stem's BatchNorm is in it now
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in before.items())
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)


def test_metrics_at_smaller_inputs_are_in_crop_pixels(tmp_path: Path, tiny_dataset) -> None:
    """Perfect heatmaps (the targets) at input 128 and 256 score the same, with peaks in crop pixels."""
    data = tiny_dataset(n_train=1, n_val=4, seed=3)
    for size in (128, 256):
        cfg = Config.of(data_dir=str(data), input_size=size, augment=False, batch_size=4)
        batch = next(iter(make_loader(make_dataset(cfg, "val", train=False), cfg, False, torch.device("cpu"))))
        ev = EvalSettings()
        summary = summarize(score_batch(batch["target"], batch, ev))
        assert summary["recall"] == 100.0 and summary["precision1"] == 100.0, (size, summary)
        for (p, _), c in zip(peaks_in_image_frame(batch["target"], batch["geom"], ev), batch["corners"]):
            vis = c[torch.isfinite(c).all(dim=1)].numpy()
            # each visible corner has a peak within about one input pixel (~3.9 crop px at 128, ~1.9 at 256)
            d = np.hypot(*(p[:, None, :] - vis[None]).transpose(2, 0, 1)).min(axis=0)
            assert d.max() <= 495 / size + 1.0, (size, d)
            assert p[:, 0].max() < 304 and p[:, 1].max() < 496  # the crop frame, not the input's
