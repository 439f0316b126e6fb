"""Make a distributable checkpoint: weights and configuration only, optionally stored in float16.

``python -m utils.tools.ship --ckpt runs/x/best_ckpt/model.pth --out checkpoints/best_ckpt/model.pth [--fp16]``
keeps what evaluation and the live detector need (weights, model and data configuration, the epoch
and validation history) and drops the optimizer. Float16 storage halves the file; loading turns it
back into float32. An existing output is never replaced without ``--force``.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import torch

from utils.checkpoint import read_checkpoint, save_checkpoint

KEEP = ("epoch", "model_config", "data_config", "config", "history", "best_score", "loss")


def ship(src: str, out: str, fp16: bool = False, force: bool = False) -> str:
    """Write the slim checkpoint; return its SHA-256."""
    ck = read_checkpoint(src)
    state = ck["model_state_dict"]
    if fp16:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    payload = {k: ck[k] for k in KEEP if k in ck}
    payload["model_state_dict"] = state
    payload["stored_dtype"] = "float16" if fp16 else "float32"
    path = Path(out)
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass --force to replace it")
    save_checkpoint(path, payload)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="training checkpoint to slim down")
    ap.add_argument("--out", required=True, help="output file")
    ap.add_argument("--fp16", action="store_true", help="store floating-point weights as float16")
    ap.add_argument("--force", action="store_true", help="replace an existing output")
    args = ap.parse_args(argv)
    try:
        digest = ship(args.ckpt, args.out, args.fp16, args.force)
    except (FileExistsError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = Path(args.out).stat().st_size / 2 ** 20
    print(f"wrote {args.out} ({size:.1f} MiB, SHA-256 {digest})")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
