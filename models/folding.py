"""The inference fast path: BatchNorm folded into the convolutions, bf16 weights, channels_last (same outputs)."""

from __future__ import annotations

import torch
import torch.nn as nn

from models.hourglass import Residual, StackedHourglass


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> None:
    """Fold an eval-mode BatchNorm that directly follows ``conv`` into the convolution's weights."""
    s = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.weight.data.mul_(s.view(-1, 1, 1, 1))
    conv.bias = nn.Parameter((bias - bn.running_mean) * s + bn.bias.detach())


@torch.no_grad()
def inference_kwargs(model: nn.Module) -> dict:
    """Forward keywords for inference: ``last_only`` for a StackedHourglass (a detector reads only the
    last heatmap), none for another network (the benchmark's peer)."""
    return {"last_only": True} if isinstance(model, StackedHourglass) else {}


def fold_batchnorm(model: StackedHourglass) -> StackedHourglass:
    """Inference copy with every BatchNorm that follows a convolution folded into it (same outputs).

    Pre-activation blocks keep their first BatchNorm (it also feeds the skip); the others
    (after conv1, conv2, the stem convolution and each head) cost a memory pass each.
    """
    import copy

    m = copy.deepcopy(model).eval()
    for mod in m.modules():
        if isinstance(mod, Residual):
            _fold(mod.conv1, mod.bn2)
            _fold(mod.conv2, mod.bn3)
            mod.bn2, mod.bn3 = nn.Identity(), nn.Identity()
    _fold(m.stem_conv, m.stem_bn)
    m.stem_bn = nn.Identity()
    for s in m.stacks:
        _fold(s.fc[0], s.fc[1])
        s.fc[1] = nn.Identity()
    return m


def fast_inference_model(model: StackedHourglass, dtype: torch.dtype = torch.bfloat16) -> StackedHourglass:
    """BatchNorm folded, weights in ``dtype``, channels_last; the heatmap heads stay fp32."""
    m = fold_batchnorm(model).to(dtype).to(memory_format=torch.channels_last)
    for s in m.stacks:
        s.score.float()
    if m.to_corner is not None:
        m.to_corner.float()
    return m
