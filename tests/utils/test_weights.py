"""Weights: the shipped model and checkpoints/get_weights.sh."""

from __future__ import annotations

import hashlib
import subprocess

import pytest
import torch

from tests.helpers.cli import ROOT
from utils.builders import model_from_dict
from utils.checkpoint import load_model_state, read_checkpoint

SCRIPT = ROOT / "checkpoints" / "get_weights.sh"
SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def test_shipped_model_is_small_self_describing_and_verified():
    assert SHIPPED.stat().st_size <= 30 * 2 ** 20
    ck = read_checkpoint(SHIPPED)
    model = model_from_dict(ck["model_config"])
    load_model_state(model, SHIPPED, ck["model_state_dict"])
    assert all(p.dtype == torch.float32 for p in model.parameters())  # fp16 storage loads as fp32
    assert {"crop", "input_size", "channels"} <= set(ck["data_config"])
    r = _run()
    assert r.returncode == 0, r.stderr
    assert "shipped model OK" in r.stdout


def test_download_verifies_checksum_and_never_overwrites(tmp_path):
    src = tmp_path / "weights.pth"
    src.write_bytes(b"not really weights" * 100)
    good = hashlib.sha256(src.read_bytes()).hexdigest()
    out = tmp_path / "got" / "w.pth"
    r = _run("--url", f"file://{src}", "--sha256", "0" * 64, "--out", str(out))
    assert r.returncode == 1 and "checksum mismatch" in r.stderr
    assert not out.exists() and list(out.parent.iterdir()) == []  # nothing written, no temp file left
    r = _run("--url", f"file://{src}", "--sha256", good, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == src.read_bytes()
    r = _run("--url", f"file://{src}", "--sha256", good, "--out", str(out))
    assert r.returncode == 1 and "--force" in r.stderr
    assert _run("--url", f"file://{src}", "--sha256", good, "--out", str(out), "--force").returncode == 0


@pytest.mark.parametrize("args", [["--url", "file:///x"], ["--bogus"]])
def test_bad_arguments(args):
    assert _run(*args).returncode == 2
