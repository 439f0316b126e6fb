"""Checkpoints: written atomically, loaded safely (``weights_only``) onto any device."""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path

import torch

from data.files.atomic import atomic_write_bytes

FORMAT_VERSION = 1


class CheckpointError(Exception):
    """A checkpoint is missing, truncated, unsafe, foreign or does not match the model."""


def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    """Serialise ``payload`` and replace ``path`` atomically (temp file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, **payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def _looks_like(head: bytes) -> str:
    """What a file that is not a checkpoint seems to be, from its first bytes, for the error message."""
    for magic, kind in ((b"\x89PNG", "a PNG image"), (b"II*\x00", "a TIFF image"), (b"MM\x00*", "a TIFF image"),
                        (b"\xff\xd8", "a JPEG image"), (b"\x93NUMPY", "a numpy .npy array"),
                        (b"#ROSBAG", "a ROS bag")):
        if head.startswith(magic):
            return f"it is {kind}"
    if head[:1] == b"\x08" and head[2:3] == b"\x12":  # protobuf: ir_version, then producer_name
        return "it looks like an ONNX export: realtime.py runs one with --backend onnx --onnx FILE beside --ckpt"
    if head and all(32 <= b < 127 or b in (9, 10, 13) for b in head):
        return "it is a text file"
    return "neither a zip archive nor a pickle"


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint file on the CPU with ``weights_only=True``; clear errors otherwise."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: a folder, not a checkpoint file (e.g. {path / 'best_ckpt' / 'model.pth'})")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: checkpoint is empty")
    with open(path, "rb") as f:
        head = f.read(8)
    # torch.save writes a zip archive (PK); its legacy format, a pickle (protocol byte 0x80)
    if not head.startswith((b"PK", b"\x80")):
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({_looks_like(head)})")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: refused: the file holds objects other than tensors and plain "
                              f"data, which could run code when loaded ({str(e).splitlines()[0][:200]})") from e
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated or foreign file: "
                              f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''})") from e
    except Exception as e:  # torch raises assorted types for corrupt archives
        raise CheckpointError(f"{path}: cannot load checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: checkpoint is a {type(obj).__name__}, expected a dict")
    return obj


def check_config(path: str | os.PathLike, stored: dict, requested: dict, given: set[str]) -> None:
    """Raise if a setting the user gave explicitly differs from the checkpoint's."""
    for k, v in requested.items():
        if k in given and k in stored and stored[k] != v:
            raise CheckpointError(f"{path}: checkpoint was trained with --{k} {stored[k]}, "
                                  f"but --{k} {v} was requested")


def load_model_state(model: torch.nn.Module, path: str | os.PathLike, state: dict) -> None:
    """Load weights (stored float16 weights become float32) and name what does not fit."""
    own = model.state_dict()
    state = {k: (v.to(own[k].dtype) if k in own and v.is_floating_point() else v) for k, v in state.items()}
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and own[k].shape != state[k].shape]
    if missing or unexpected or wrong:
        parts = []
        if wrong:
            k = wrong[0]
            parts.append(f"{len(wrong)} tensors differ in shape (e.g. {k}: checkpoint "
                         f"{tuple(state[k].shape)}, model {tuple(own[k].shape)})")
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise CheckpointError(f"{path}: weights do not match the model: " + "; ".join(parts))
    model.load_state_dict(state)
