"""Stacked hourglass network (Newell et al., ECCV 2016) with one corner heatmap per stack.

Pre-activation bottleneck residuals; a 7x7/2 convolution, residual and max-pool stem
(so the hourglasses work at 1/4 of the input); each stack's heatmap is upsampled to the
input resolution, and its features and prediction are remapped and added back before
the next stack (intermediate supervision).
"""

from __future__ import annotations

import re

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


# --- MPII weights in bearpaw/pytorch-pose layout ---------------------------------
_BLOCK = {"bn1": "bn1", "bn2": "bn2", "bn3": "bn3", "conv1": "conv1", "conv2": "conv2", "conv3": "conv3",
          "downsample.0": "skip"}
_HG_BRANCH = {0: "up", 1: "down", 2: "after"}


def _map_block(rest: str) -> str:
    for k, v in _BLOCK.items():
        if rest.startswith(k + "."):
            return v + rest[len(k):]
    raise KeyError(rest)


def map_bearpaw_key(key: str, depth: int = 4) -> str | None:
    """Name in this model of a key of bearpaw's HourglassNet state dict (``module.`` stripped).

    Returns None for keys that have no counterpart here.
    """
    key = key[len("module."):] if key.startswith("module.") else key
    stem = {"conv1.": "stem_conv.", "bn1.": "stem_bn."}
    for k, v in stem.items():
        if key.startswith(k):
            return v + key[len(k):]
    m = re.match(r"layer([123])\.(\d+)\.(.*)$", key)
    if m:
        return f"stem_res{m.group(1)}.{m.group(2)}.{_map_block(m.group(3))}"
    m = re.match(r"hg\.(\d+)\.hg\.(\d+)\.(\d+)\.(\d+)\.(.*)$", key)
    if m:
        stack, level, branch, block = (int(m.group(i)) for i in range(1, 5))
        rest = m.group(5)
        # bearpaw indexes levels bottom-up (level depth-1 is the outermost)
        prefix = f"stacks.{stack}.hourglass." + "inner." * (depth - 1 - level)
        if branch == 3:
            return f"{prefix}inner.{block}.{_map_block(rest)}"
        return f"{prefix}{_HG_BRANCH[branch]}.{block}.{_map_block(rest)}"
    m = re.match(r"res\.(\d+)\.(\d+)\.(.*)$", key)
    if m:
        return f"stacks.{m.group(1)}.res.{m.group(2)}.{_map_block(m.group(3))}"
    m = re.match(r"(fc_|score_|fc|score)\.(\d+)\.(.*)$", key)
    if m:
        name = {"fc": "fc", "score": "score", "fc_": "remap_features", "score_": "remap_score"}[m.group(1)]
        return f"stacks.{m.group(2)}.{name}.{m.group(3)}"
    return None


class PretrainedError(ValueError):
    """Pretrained weights that do not fit the model (``utils.builders`` reports it as a CheckpointError)."""


def load_pretrained(model: StackedHourglass, ckpt: dict, path: str = "pretrained checkpoint") -> list[str]:
    """Load MPII hourglass weights (bearpaw ``hg_s2_b1`` layout, the loaded file's dict) into ``model``;
    return missing keys. ``path`` only names the source in messages.

    The stem must be 64 -> 128 -> 256 channels (``features`` 256) and ``joints`` 16.
    """
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise PretrainedError(f"{path}: no state_dict in the pretrained checkpoint")
    own = model.state_dict()
    mapped = {}
    for k, v in state.items():
        name = map_bearpaw_key(k)
        if name is None or not isinstance(v, torch.Tensor):
            continue
        if name not in own:
            raise PretrainedError(f"{path}: key {k!r} maps to {name!r}, which this model lacks "
                                  f"(use --features 256 --joints 16 with MPII weights)")
        if own[name].shape != v.shape:
            raise PretrainedError(f"{path}: {k!r} has shape {tuple(v.shape)}, the model expects "
                                  f"{tuple(own[name].shape)} (use --features 256 --joints 16)")
        mapped[name] = v
    if not mapped:
        raise PretrainedError(f"{path}: no hourglass weights recognised (expected bearpaw hg_s2_b1 layout)")
    missing = [k for k in own if k not in mapped]
    model.load_state_dict(mapped, strict=False)
    return missing


# --- inference fast path ----------------------------------------------------------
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
