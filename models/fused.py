"""Eager CPU inference fast path of the stacked hourglass: fused oneDNN convolutions, no torch.compile.

Built from a trained :class:`~models.hourglass.StackedHourglass` (any size), it computes the same
network with fewer memory passes, all in bf16 (or fp32, on CPUs without native bf16) channels_last (no layout
flips) except the heatmap heads:

- every BatchNorm that follows a convolution is folded into it (``fold_batchnorm``);
- each ReLU that follows a convolution runs inside it (oneDNN post-op), and so does each residual
  addition (``conv3(y) + skip`` and the stacks' remaps are written once, by the convolution);
- a pre-activation block's first BatchNorm + ReLU, which cannot be folded (the skip reads the block's
  input), is re-associated: for a channel with scale s > 0, ``relu(s*z + t) = s*max(z, -t/s) + t``, so
  the scale and the shift go into the block's 1x1 ``conv1`` (weights times s, bias plus ``W @ t``) and
  one ``maximum`` pass is left (a block with a scale <= 0 keeps BatchNorm + ReLU);
- the hourglass's nearest upsampling by exactly 2 is added to the skip as a broadcast view, in the
  same pass that makes the tensor the skip branch's last convolution then adds into;
- an identity skip adds into the block's input in place where nothing else reads that tensor;
- the weights are reordered into oneDNN's layout once per input shape, not at every call;
- the heatmap heads run in fp32 (a bf16 heatmap has 8 mantissa bits, enough to reorder near-equal
  peaks), as ``fast_inference_model`` runs them, as one matrix product on the channels_last features.

``FusedHourglass(model)(x)`` takes a float32 (B, C, H, W) input and returns the list that
``model(x, last_only=True)`` returns (``last_only=False``: every stack's heatmap).
"""

from __future__ import annotations

import platform

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.folding import fold_batchnorm
from models.hourglass import Hourglass, Residual, StackedHourglass

CL = torch.channels_last


def available(dtype: torch.dtype = torch.bfloat16) -> bool:
    """oneDNN (mkldnn) with the fused convolution operators inductor uses (CPU builds of torch >= 2.1) on an x86
    CPU, and for bf16 one whose oneDNN has a bf16 path (AVX512BW/VL/DQ or AVX-NE-CONVERT: an AVX2-only CPU has
    none). Not on Arm: there oneDNN runs on the Arm Compute Library, which has refused fused post-ops and
    fallen back to reference kernels; the plain model runs instead."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    if not (torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled
            and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    return dtype != torch.bfloat16 or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


class _Conv:
    """A folded convolution as oneDNN runs it: optional ReLU, optional addition into a tensor."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, conv: nn.Conv2d, dtype: torch.dtype,
                 relu: bool = False):
        self.w = weight.detach().to(dtype).contiguous(memory_format=CL)
        # oneDNN adds a fp32 bias in its fp32 accumulator (no rounding to bf16 first); the fused addition
        # takes the input's dtype only
        self.b = None if bias is None else bias.detach().float()
        self.b_low = None if bias is None else bias.detach().to(dtype)
        self.args = (list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups)
        self.unary = "relu" if relu else "none"
        self.packed: dict[tuple, torch.Tensor] = {}

    @classmethod
    def of(cls, conv: nn.Conv2d, dtype: torch.dtype, relu: bool = False) -> _Conv:
        return cls(conv.weight, conv.bias, conv, dtype, relu)

    def weight(self, x: torch.Tensor) -> torch.Tensor:
        """The weights in oneDNN's own layout for this input shape, reordered once (not at every call)."""
        w = self.packed.get(tuple(x.shape))
        if w is None:
            pad, stride, dil, groups = self.args
            w = torch.ops.mkldnn._reorder_convolution_weight(self.w, pad, stride, dil, groups, list(x.shape))
            self.packed[tuple(x.shape)] = w
        return w

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._convolution_pointwise(x, self.weight(x), self.b, *self.args, self.unary, [], "")

    def add_into(self, other: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``other += conv(x)`` in one pass (oneDNN's sum post-op); returns ``other``."""
        return torch.ops.mkldnn._convolution_pointwise_.binary(other, x, self.weight(x), self.b_low, *self.args,
                                                                "add", None, None, [], None)

    def add(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """``conv(x) + other`` as a new tensor, in one pass."""
        return torch.ops.mkldnn._convolution_pointwise.binary(x, other, self.weight(x), self.b_low, *self.args,
                                                               "add", None, None, [], None)


class _Block:
    """A folded pre-activation residual (bn2 and bn3 already in conv1 and conv2)."""

    def __init__(self, r: Residual, dtype: torch.dtype):
        bn = r.bn1
        s = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().double()
        t = (bn.bias.detach() - bn.running_mean * s).double()
        w1 = r.conv1.weight.detach().double()
        b1 = r.conv1.bias.detach().double() if r.conv1.bias is not None else torch.zeros(w1.shape[0]).double()
        self.bn = None
        if bool((s > 0).all()):
            # relu(s*z + t) = s * max(z, -t/s) + t; s and t move into the 1x1 conv1
            self.floor = (-t / s).to(dtype).view(1, -1, 1, 1)
            w1s = w1 * s.view(1, -1, 1, 1)
            b1s = b1 + w1[:, :, 0, 0] @ t
            self.conv1 = _Conv(w1s.float(), b1s.float(), r.conv1, dtype, relu=True)
        else:  # a scale <= 0 flips or flattens the ReLU: keep BatchNorm + ReLU for this block
            self.bn = (bn.running_mean.to(dtype), bn.running_var.to(dtype), bn.weight.detach().to(dtype),
                       bn.bias.detach().to(dtype), bn.eps)
            self.conv1 = _Conv.of(r.conv1, dtype, relu=True)
        self.conv2 = _Conv.of(r.conv2, dtype, relu=True)
        self.conv3 = _Conv.of(r.conv3, dtype)
        self.skip = None if isinstance(r.skip, nn.Identity) else _Conv.of(r.skip, dtype)

    def __call__(self, z: torch.Tensor, base: torch.Tensor | None = None, own: bool = True) -> torch.Tensor:
        """The block's output; ``base`` (identity skip only): a tensor holding ``z`` plus something, which
        becomes the output (``base + conv3(...)``), written in place. ``own``: nothing reads ``z`` after
        this block, so an identity skip adds into it in place (oneDNN's sum post-op, cheaper than its
        out-of-place addition)."""
        if self.bn is None:
            u = torch.maximum(z, self.floor)
        else:
            mean, var, w, b, eps = self.bn
            u = F.relu_(F.batch_norm(z, mean, var, w, b, False, 0.0, eps))
        y = self.conv2(self.conv1(u))
        if self.skip is not None:
            return self.conv3.add_into(self.skip(z), y)
        if base is not None:
            return self.conv3.add_into(base, y)
        return self.conv3.add_into(z, y) if own else self.conv3.add(y, z)


def _seq(blocks: nn.Sequential, dtype: torch.dtype) -> list[_Block]:
    return [_Block(r, dtype) for r in blocks]


def _run(blocks: list[_Block], x: torch.Tensor, own: bool = True) -> torch.Tensor:
    """The blocks in turn; ``own``: ``x`` is read by nothing else (the first block may overwrite it)."""
    for i, b in enumerate(blocks):
        x = b(x, own=own or i > 0)
    return x


def _upsample_add(x: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
    """``x + interpolate(low, size=x's, mode='nearest')`` in one pass where the factor is exactly 2."""
    h, w = x.shape[-2:]
    lh, lw = low.shape[-2:]
    if h != 2 * lh or w != 2 * lw:  # odd sizes: nearest picks floor(i * lh / h), not i // 2
        return x + F.interpolate(low, size=(h, w), mode="nearest")
    out = torch.empty_like(x, memory_format=CL)
    torch.add(x.unflatten(2, (lh, 2)).unflatten(4, (lw, 2)), low[:, :, :, None, :, None],
              out=out.unflatten(2, (lh, 2)).unflatten(4, (lw, 2)))
    return out


class _Hourglass:
    def __init__(self, hg: Hourglass, dtype: torch.dtype):
        self.up = _seq(hg.up, dtype)
        self.down = _seq(hg.down, dtype)
        self.inner = _Hourglass(hg.inner, dtype) if isinstance(hg.inner, Hourglass) else _seq(hg.inner, dtype)
        self.after = _seq(hg.after, dtype)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        low = _run(self.down, F.max_pool2d(x, 2, 2))
        low = self.inner(low) if isinstance(self.inner, _Hourglass) else _run(self.inner, low)
        low = _run(self.after, low)
        z = _run(self.up[:-1], x, own=False)  # x may be a stack's input, which its remap reads later
        return self.up[-1](z, base=_upsample_add(z, low))


def _head(y: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The fp32 1x1 heatmap convolution as one matrix product on the channels_last features (a fp32
    convolution on channels_last input takes torch's slow path and a layout copy here)."""
    n, c, h, wd = y.shape
    flat = y.float().permute(0, 2, 3, 1).reshape(n * h * wd, c)  # channels_last: a view
    out = torch.addmm(b, flat, w.view(w.shape[0], c).t())
    return out.view(n, h, wd, -1).permute(0, 3, 1, 2)


class FusedHourglass:
    """Inference callable of a StackedHourglass with fused oneDNN convolutions (see the module doc)."""

    def __init__(self, model: StackedHourglass, dtype: torch.dtype = torch.bfloat16):
        if not available(dtype):
            raise RuntimeError(f"the fused fast path in {dtype} needs torch with oneDNN (mkldnn) on the CPU"
                               + (" and a CPU with a oneDNN bf16 path (AVX512BW/VL/DQ or AVX-NE-CONVERT)"
                                  if dtype == torch.bfloat16 else ""))
        m = fold_batchnorm(model.cpu()).eval()
        self.dtype = dtype
        self.lift = None if m.lift is None else _Conv.of(m.lift, dtype)
        self.stem = _Conv.of(m.stem_conv, dtype, relu=True)  # stem_bn folded
        self.stem_res1, self.stem_res2, self.stem_res3 = (_seq(r, dtype) for r in (m.stem_res1, m.stem_res2,
                                                                                  m.stem_res3))
        self.stacks = []
        for s in m.stacks:
            self.stacks.append({
                "hourglass": _Hourglass(s.hourglass, dtype), "res": _seq(s.res, dtype),
                "fc": _Conv.of(s.fc[0], dtype, relu=True),  # fc's BatchNorm folded, its ReLU fused
                "score": (s.score.weight.detach().float(), s.score.bias.detach().float()),
                "remap_features": None if s.remap_features is None else _Conv.of(s.remap_features, dtype),
                "remap_score": None if s.remap_score is None else _Conv.of(s.remap_score, dtype),
            })
        self.to_corner = None if m.to_corner is None else (m.to_corner.weight.detach().float(),
                                                           m.to_corner.bias.detach().float())

    @torch.inference_mode()
    def __call__(self, x: torch.Tensor, last_only: bool = True) -> list[torch.Tensor]:
        size = x.shape[-2:]
        x = x.to(self.dtype).contiguous(memory_format=CL)
        if self.lift is not None:
            x = self.lift(x)
        x = _run(self.stem_res1, self.stem(x))
        x = F.max_pool2d(x, 2, 2)
        x = _run(self.stem_res3, _run(self.stem_res2, x))
        outs = []
        for i, s in enumerate(self.stacks):
            y = s["fc"](_run(s["res"], s["hourglass"](x)))
            score = _head(y, *s["score"])  # fp32
            if not last_only or i == len(self.stacks) - 1:
                heat = F.conv2d(score, *self.to_corner) if self.to_corner is not None else score
                outs.append(F.interpolate(heat, size=size, mode="bilinear", align_corners=False)
                            .contiguous())
            if s["remap_features"] is not None:
                # x is this stack's input, no longer needed: x += remap_features(y) + remap_score(score)
                x = s["remap_features"].add_into(x, y)
                x = s["remap_score"].add_into(x, score.to(self.dtype).contiguous(memory_format=CL))
        return outs
