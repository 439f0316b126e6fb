"""Tiny checkpoints, saved the way training saves them."""

from __future__ import annotations

from pathlib import Path

import torch

from utils.builders import model_from_dict
from utils.checkpoint import save_checkpoint
from utils.config import Config


def tiny_checkpoint(path: Path, channels: str = "dec", seed: int = 0, depth_norm: str = "max") -> Path:
    """A features-16, 64-px StackedHourglass saved the way training saves it."""
    cfg = Config.of(features=16, input_size=64, stacks=1, channels=channels, depth_norm=depth_norm)
    torch.manual_seed(seed)
    model = model_from_dict(cfg.model_config())
    for s in model.stacks:  # a stronger head than the near-zero init: distinct peaks to compare
        torch.nn.init.normal_(s.score.weight, std=0.5)
        torch.nn.init.constant_(s.score.bias, 1.0)  # mostly positive, so thresholds find peaks
    payload = {"model_state_dict": model.state_dict(),
               "model_config": cfg.model_config(),
               "data_config": cfg.data_config()}
    save_checkpoint(path, payload)
    return path
