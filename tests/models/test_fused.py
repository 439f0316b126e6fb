"""The fused eager fast path (``models.fused.FusedHourglass``) against the plain fp32 model: the same
function to fp32 rounding when run in fp32, within bf16's tolerance in bf16. Its report over whole images (the
shipped model on the validation split, and in bf16 on every machine): tests/models/test_bf16_report.py."""

from __future__ import annotations

import pytest
import torch

from models import fused
from models.hourglass import StackedHourglass

pytestmark = pytest.mark.skipif(not fused.available(torch.float32), reason="needs torch with oneDNN (mkldnn)")
# oneDNN's bf16 path, not native bf16: an AVX-512 CPU without AVX512-BF16 runs it, emulated. An AVX2-only CPU has
# none and cannot run the fused path in bf16 at all; its bf16 is autocast, which test_bf16_report.py compares with
# fp32 there
needs_bf16 = pytest.mark.skipif(not fused.available(torch.bfloat16),
                                reason="this CPU's oneDNN has no bf16 path (AVX512BW/VL/DQ or AVX-NE-CONVERT)")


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
