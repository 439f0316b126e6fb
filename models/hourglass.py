"""Stacked hourglass network (Newell et al., ECCV 2016) with one corner heatmap per stack.

Pre-activation bottleneck residuals; a 7x7/2 convolution, residual and max-pool stem
(so the hourglasses work at 1/4 of the input); each stack's heatmap is upsampled to the
input resolution, and its features and prediction are remapped and added back before
the next stack (intermediate supervision).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class Residual(nn.Module):
    """Pre-activation bottleneck: BN-ReLU-1x1, BN-ReLU-3x3, BN-ReLU-1x1, plus a skip."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        mid = cout // 2
        self.bn1, self.conv1 = nn.BatchNorm2d(cin), nn.Conv2d(cin, mid, 1)
        self.bn2, self.conv2 = nn.BatchNorm2d(mid), nn.Conv2d(mid, mid, 3, padding=1)
        self.bn3, self.conv3 = nn.BatchNorm2d(mid), nn.Conv2d(mid, cout, 1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # in place where the tensor is fresh and its producer's backward does not need it
        # (BatchNorm and convolution keep their inputs, not their outputs): one memory pass less each
        # (bn2 and bn3 become Identity once folded, and conv1/conv2's outputs are still fresh then)
        y = self.conv1(F.relu(self.bn1(x), inplace=True))
        y = self.conv2(F.relu(self.bn2(y), inplace=True))
        y = self.conv3(F.relu(self.bn3(y), inplace=True))
        return y.add_(self.skip(x))


def residuals(n: int, cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(*[Residual(cin if i == 0 else cout, cout) for i in range(n)])


class Hourglass(nn.Module):
    """One hourglass of ``depth`` levels; sizes need not be even (upsampling matches the skip)."""

    def __init__(self, depth: int, features: int, blocks: int):
        super().__init__()
        self.up = residuals(blocks, features, features)
        self.down = residuals(blocks, features, features)
        self.inner = Hourglass(depth - 1, features, blocks) if depth > 1 else residuals(blocks, features, features)
        self.after = residuals(blocks, features, features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = self.up(x)
        y = self.after(self.inner(self.down(F.max_pool2d(x, 2, 2))))
        return skip.add_(F.interpolate(y, size=skip.shape[-2:], mode="nearest"))


class Stack(nn.Module):
    """Hourglass, head producing ``joints`` heatmaps, and the remaps feeding the next stack."""

    def __init__(self, features: int, blocks: int, joints: int, last: bool):
        super().__init__()
        self.hourglass = Hourglass(4, features, blocks)
        self.res = residuals(blocks, features, features)
        self.fc = nn.Sequential(nn.Conv2d(features, features, 1), nn.BatchNorm2d(features), nn.ReLU(inplace=True))
        self.score = nn.Conv2d(features, joints, 1)
        self.remap_features = None if last else nn.Conv2d(features, features, 1)
        self.remap_score = None if last else nn.Conv2d(joints, features, 1)


class StackedHourglass(nn.Module):
    """Corner detector: input (B, C, H, W) -> list of ``stacks`` heatmaps (B, 1, H, W)."""

    def __init__(self, in_channels: int = 3, stacks: int = 2, blocks: int = 1, features: int = 256,
                 joints: int = 1, lift_conv: bool = False):
        super().__init__()
        if stacks < 1 or blocks < 1 or features < 8 or features % 2:
            raise ValueError(f"bad model size: stacks={stacks}, blocks={blocks}, features={features}")
        # `conv` mode: the report's learned 1x1 convolution from depth to 3 channels
        self.lift = nn.Conv2d(1, 3, 1) if lift_conv else None
        cin = 3 if lift_conv else in_channels
        stem = max(features // 4, 8)
        self.stem_conv = nn.Conv2d(cin, stem, 7, stride=2, padding=3)
        self.stem_bn = nn.BatchNorm2d(stem)
        self.stem_res1 = residuals(1, stem, 2 * stem)
        self.stem_res2 = residuals(1, 2 * stem, features)
        self.stem_res3 = residuals(1, features, features)
        self.stacks = nn.ModuleList(Stack(features, blocks, joints, i == stacks - 1) for i in range(stacks))
        # MPII weights predict 16 joints; a 1x1 convolution merges them into the corner map
        self.to_corner = nn.Conv2d(joints, 1, 1) if joints != 1 else None
        self._init_heads()

    def _init_heads(self) -> None:
        # start from a near-zero heatmap: the target is zero almost everywhere
        for s in self.stacks:
            nn.init.normal_(s.score.weight, std=1e-3)
            nn.init.zeros_(s.score.bias)

    def forward(self, x: torch.Tensor, last_only: bool = False) -> list[torch.Tensor]:
        """Heatmaps of every stack at the input's resolution; ``last_only`` (inference): the last stack's
        alone, the others not upsampled (a detector reads only the last)."""
        size = x.shape[-2:]
        if self.lift is not None:
            x = self.lift(x)
        x = F.relu(self.stem_bn(self.stem_conv(x)))
        x = self.stem_res1(x)
        x = F.max_pool2d(x, 2, 2)
        x = self.stem_res3(self.stem_res2(x))
        outs = []
        for i, s in enumerate(self.stacks):
            y = s.fc(s.res(s.hourglass(x)))
            # the heatmap head runs in its weights' dtype (fp32 unless cast) even under autocast:
            # a bf16 heatmap has 8 mantissa bits, enough to reorder near-equal peaks
            with torch.autocast(device_type=y.device.type, enabled=False):
                score = s.score(y.to(s.score.weight.dtype))
                if not last_only or i == len(self.stacks) - 1:
                    heat = self.to_corner(score) if self.to_corner is not None else score
                    outs.append(F.interpolate(heat, size=size, mode="bilinear", align_corners=False))
            if s.remap_features is not None:
                x = x + s.remap_features(y) + s.remap_score(score.to(s.remap_score.weight.dtype)).to(x.dtype)
        return outs


def build_model(cfg: dict, in_channels: int) -> StackedHourglass:
    """Model from a configuration dict (keys of ``utils.config.MODEL_KEYS``) and its input channel count
    (``data.samples.channels.input_channels`` of the channel mode; ``utils.builders.model_from_dict`` does both)."""
    return StackedHourglass(in_channels=int(in_channels), stacks=int(cfg["stacks"]), blocks=int(cfg["blocks"]),
                            features=int(cfg["features"]), joints=int(cfg.get("joints", 1)),
                            lift_conv=cfg.get("depth", True) and cfg["channels"] == "conv")
