"""The fused eager fast path (``models.fused.FusedHourglass``) against the plain fp32 model: the same
function to fp32 rounding when run in fp32, within bf16's tolerance in bf16, and on the shipped model
over the default validation split the same metrics and corners (the fast-path peaks also equal to the
numpy reference's on its heatmaps)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from models import fused
from models.hourglass import StackedHourglass
from tests.helpers.cli import ROOT
from utils.heatmaps.peaks import find_peaks, find_peaks_torch
from utils.runtime import DTYPES, resolve_precision

pytestmark = pytest.mark.skipif(not fused.available(torch.float32), reason="needs torch with oneDNN (mkldnn)")
needs_bf16 = pytest.mark.skipif(not fused.available(torch.bfloat16),
                                reason="this CPU's oneDNN has no bf16 path (AVX512BW/VL/DQ or AVX-NE-CONVERT)")
# what the detector runs here at --precision auto: bf16 where the CPU has native bf16 (an AVX-512 CPU without
# AVX512-BF16 has a oneDNN bf16 path, emulated, and runs fp32)
AUTO = DTYPES[resolve_precision("auto", torch.device("cpu"))]

SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"
DATA = Path(os.environ.get("TOWEL_DATA_DIR", ROOT / "data"))


def _trained_like(seed: int = 0, **kw) -> StackedHourglass:
    """A small model with BatchNorm statistics and weights as after training, not the identity."""
    torch.manual_seed(seed)
    m = StackedHourglass(**{"stacks": 2, "features": 16, **kw}).eval()
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.3, 0.3)
        if isinstance(mod, torch.nn.Conv2d):
            torch.nn.init.normal_(mod.weight, std=(2 / mod.weight[0].numel()) ** 0.5)
            torch.nn.init.uniform_(mod.bias, -0.1, 0.1)
    return m


def _close_fp32(model: StackedHourglass, x: torch.Tensor) -> None:
    with torch.no_grad():
        ref = model(x)
        got = fused.FusedHourglass(model, torch.float32)(x, last_only=False)
        last = fused.FusedHourglass(model, torch.float32)(x)
    assert len(got) == len(ref) and len(last) == 1
    for a, b in zip(ref, got):
        assert b.shape == a.shape and b.dtype == torch.float32
        torch.testing.assert_close(b, a, atol=1e-5 * float(a.abs().max()), rtol=1e-4)
    torch.testing.assert_close(last[0], got[-1])


@pytest.mark.parametrize("size", [96, 95, 64 + 33])
def test_fp32_fused_is_the_same_function(size: int) -> None:
    """Folding, BN+ReLU re-association, fused additions and the upsample+add view: exact algebra."""
    _close_fp32(_trained_like(), torch.randn(2, 3, size, size))


@pytest.mark.parametrize("kw", [{"stacks": 1}, {"stacks": 3, "blocks": 2}, {"joints": 16}, {"lift_conv": True},
                                {"in_channels": 1}])
def test_fp32_fused_other_model_shapes(kw: dict) -> None:
    cin = 1 if kw.get("lift_conv") or kw.get("in_channels") == 1 else 3
    _close_fp32(_trained_like(1, **kw), torch.randn(1, cin, 80, 80))


def test_blocks_with_non_positive_batchnorm_scales_keep_batchnorm() -> None:
    """relu(s*z + t) is s*max(z, -t/s) + t only for s > 0: a block with a scale <= 0 keeps BN + ReLU."""
    m = _trained_like(2)
    bn = m.stacks[0].hourglass.up[0].bn1
    bn.weight.data[:3] = torch.tensor([-0.7, 0.0, -1.2])
    net = fused.FusedHourglass(m, torch.float32)
    assert net.stacks[0]["hourglass"].up[0].bn is not None
    assert net.stacks[0]["hourglass"].down[0].bn is None  # the others are re-associated
    _close_fp32(m, torch.randn(1, 3, 64, 64))


def test_available_says_whether_this_cpu_runs_bf16() -> None:
    """bf16 only where oneDNN has a bf16 path (an AVX2-only CPU fails at the first weight reorder); fp32 anywhere."""
    assert fused.available(torch.bfloat16) == bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    if not fused.available(torch.bfloat16):
        with pytest.raises(RuntimeError, match="bf16 path"):
            fused.FusedHourglass(_trained_like(), torch.bfloat16)


def test_detector_network_runs_the_fused_path_at_its_precision(monkeypatch) -> None:
    """torch_network on the CPU: fp32 and (where supported) bf16 go through FusedHourglass in that dtype."""
    from utils.live import inference

    built = []
    real = fused.FusedHourglass

    def spy(model, dtype=torch.bfloat16):
        built.append(dtype)
        return real(model, dtype)
    monkeypatch.setattr(fused, "FusedHourglass", spy)
    m = _trained_like(4)
    x = torch.rand(1, 3, 64, 64)
    out = inference.torch_network(m, "fp32", torch.device("cpu"))(x)
    assert built == [torch.float32]
    with torch.no_grad():
        ref = m(x, last_only=True)[-1]
    torch.testing.assert_close(out, ref, atol=1e-5 * float(ref.abs().max()), rtol=1e-4)
    bf16 = inference.torch_network(m, "bf16", torch.device("cpu"))(x)
    if fused.available(torch.bfloat16):
        assert built[-1] == torch.bfloat16
    else:  # where the fused bf16 path used to crash: autocast runs instead
        assert built == [torch.float32]
    assert bf16.dtype == torch.float32 and bf16.shape == out.shape and torch.isfinite(bf16).all()


def test_not_on_arm(monkeypatch) -> None:
    """oneDNN on Arm runs on the Arm Compute Library, which has refused fused post-ops: the plain model there."""
    import platform

    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    assert not fused.available(torch.float32) and not fused.available(torch.bfloat16)


@needs_bf16
def test_bf16_fused_within_tolerance_of_fp32_and_channels_last_throughout() -> None:
    m = _trained_like(3, features=32)
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        ref = m(x, last_only=True)[-1]
        got = fused.FusedHourglass(m)(x)[-1]
    assert got.dtype == torch.float32 and got.shape == ref.shape
    err = float((got - ref).abs().max() / ref.abs().max())
    assert err < 0.05, err  # bf16 activations: 8 mantissa bits through ~30 layers


def _val_batches(cfg):
    from utils.builders import make_dataset, make_loader

    ds = make_dataset(cfg, "val", train=False)
    return make_loader(ds, cfg, shuffle=False, device=torch.device("cpu"))


@pytest.mark.skipif(not (DATA / "val_dataset").is_dir(), reason="no default dataset (bash data/get_dataset.sh, "
                                                                  "or TOWEL_DATA_DIR=its folder)")
def test_shipped_model_fast_path_over_the_validation_split() -> None:
    """fp32 model against the fused path at --precision auto (bf16 where the CPU has it, else fp32) on the 88
    validation images: the same report metrics, F1
    counts within one corner; the same top-4 peaks except near-ties (fp32 values within 0.5%) and flat
    tops (moved at most 3 input px); heatmaps within 0.05 of the fp32 ones (the heatmap's peak is 1); and
    on both, the batched
    peak finder's peaks equal the numpy reference's."""
    from utils.builders import load_for_inference
    from utils.config import Config
    from utils.metrics.f1 import f1_at
    from utils.metrics.report import score_image, summarize
    from utils.training.epoch import EvalSettings, peaks_in_image_frame

    cfg = Config.of(data_dir=str(DATA))
    model, _ = load_for_inference(str(SHIPPED), cfg, set())
    model.eval()
    net = fused.FusedHourglass(model, AUTO)
    ev = EvalSettings(cfg.peaks.min_distance, cfg.peaks.peak_threshold, cfg.eval.match_px)
    md = ev.min_distance * cfg.data.input_size / 495
    peaks = {"fp32": [], "fast": []}
    scores = {"fp32": [], "fast": []}
    corners, worst = [], 0.0
    with torch.no_grad():
        for batch in _val_batches(cfg):
            heat = {"fp32": model(batch["image"], last_only=True)[-1], "fast": net(batch["image"])[-1]}
            worst = max(worst, float((heat["fast"] - heat["fp32"]).abs().max()))
            corners += [c.numpy() for c in batch["corners"]]
            for k, h in heat.items():
                pk = peaks_in_image_frame(h, batch["geom"], ev)
                peaks[k] += pk
                scores[k] += [score_image(p, c.numpy(), ev.match_px) for (p, _), c in zip(pk, batch["corners"])]
                for hh, (got_pk, got_val) in zip(h[:, 0].numpy(), find_peaks_torch(h, md, ev.peak_threshold)):
                    ref_pk, ref_val = find_peaks(hh, md, ev.peak_threshold)
                    np.testing.assert_array_equal(got_pk, ref_pk)
                    np.testing.assert_array_equal(got_val, ref_val)
    assert len(scores["fp32"]) == 88
    assert summarize(scores["fast"]) == summarize(scores["fp32"])
    # the F1 sweep rescans the peaks' scores at 99 thresholds, so a bf16 score moved across one of them can move
    # one match (seen on the wide model: TP 206 against 207): counts within one corner, F1 within 0.5 points,
    # the chosen threshold within two steps
    f_fast, f_ref = f1_at(peaks["fast"], corners), f1_at(peaks["fp32"], corners)
    for k in ("tp", "fp", "fn"):
        assert abs(f_fast[k] - f_ref[k]) <= 1, (k, f_fast[k], f_ref[k])
    assert abs(f_fast["f1"] - f_ref["f1"]) <= 0.5
    assert abs(f_fast["threshold"] - f_ref["threshold"]) <= 0.021
    assert worst <= 0.05, worst  # bf16 weights and activations: 0.03 on the first model, 0.042 on the wide one
    px = 495 / cfg.data.input_size  # crop pixels per input pixel
    for (a, va), (b, _) in zip(peaks["fp32"], peaks["fast"]):
        a, b, va = a[:4], b[:4], va[:4]
        assert len(a) == len(b)
        for i in range(len(a)):
            j = int(np.argmin(np.hypot(*(b - a[i]).T)))
            moved = float(np.hypot(*(b[j] - a[i])))
            assert moved <= 3 * px + 1e-6, (a, b)
            if j != i:  # reordered: only among near-equal peaks
                assert abs(va[i] - va[j]) <= 0.005 * va[i], (va, a, b)
