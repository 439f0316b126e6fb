"""MPII weights in bearpaw/pytorch-pose's ``hg_s2_b1`` layout, mapped onto the stacked hourglass's names."""

from __future__ import annotations

import re

import torch

from models.hourglass import StackedHourglass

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
