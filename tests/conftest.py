"""Fixtures every test folder shares: tiny datasets and checkpoints, and the devices to run on."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from data.synthetic.tiny import write_dataset
from tests.helpers.checkpoints import tiny_checkpoint

# CUDA joins when this machine has it, so a GPU machine checks the same code paths on both
DEVICES = ("cpu", *(("cuda",) if torch.cuda.is_available() else ()))


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    """Each device-dependent test runs once per device here: on CPU, and on CUDA when present."""
    return torch.device(request.param)


@pytest.fixture
def tiny_dataset(tmp_path) -> Callable[..., Path]:
    """``tiny_dataset(n_train, n_val, seed=...)``: a fresh folder holding train_dataset/ and val_dataset/ of
    towel-like samples in the report's layout (``data.synthetic.tiny.write_dataset``'s arguments)."""
    made = []

    def make(*args, **kwargs) -> Path:
        made.append(None)
        return write_dataset(tmp_path / f"data{len(made)}", *args, **kwargs)

    return make


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    """A features-16, 64-px hourglass checkpoint (random weights with distinct peaks), one per test module."""
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pth")
