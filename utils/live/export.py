"""Export a checkpoint's network to ONNX: ``python -m utils.live.export --ckpt CKPT --out model.onnx``.

The graph takes the checkpoint's input (batch, C, S, S) float32 with a dynamic batch
axis and returns the last stack's heatmap (batch, 1, S, S). The preprocessing stays
with the checkpoint (``realtime.py --backend onnx`` reads it from there); it is also
written into the model's metadata for reference. :func:`onnx_input` turns a frame into
the graph's input through :func:`data.samples.preprocess.preprocess`, the dataset's own path.
"""

from __future__ import annotations

import argparse
import io
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

OPSET = 17  # supported by every onnxruntime since 1.11


def onnx_input(depth_m: np.ndarray, spec, rgb: np.ndarray | None = None) -> np.ndarray:
    """The exported graph's input (1, C, S, S) float32 for one frame, by the checkpoint's ``spec``
    (a :class:`data.samples.preprocess.PreprocessSpec`)."""
    from data.samples.preprocess import preprocess

    x = preprocess(depth_m, spec, rgb=rgb).x[None]
    return np.ascontiguousarray(x.numpy(), dtype=np.float32)


class LastHeatmap(torch.nn.Module):
    """The model with only its last stack's heatmap as output (what inference uses)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x, last_only=True)[-1]


def export_onnx(ckpt: str | Path, out: str | Path, opset: int = OPSET, verify: bool = True,
                input_size: int = 0) -> float | None:
    """Write ``out``; with ``verify``, return the max abs heatmap difference to torch on a test input.

    ``input_size`` > 0: the graph's input side instead of the checkpoint's (realtime.py --input_size)."""
    from data.files.atomic import atomic_write_bytes
    from utils.optional import require

    onnx = require("onnx", "ONNX export (python -m utils.live.export)")
    if verify:  # before the export's work, not after it
        require("onnxruntime",
                "the check of the export against torch (python -m utils.live.export; --no_verify skips it)")
    from utils.live.inference import load_checkpoint_model, weights_fingerprint

    model, spec = load_checkpoint_model(ckpt, input_size)
    net = LastHeatmap(model).eval()
    x = torch.rand(1, spec.in_channels, spec.input_size, spec.input_size, generator=torch.Generator().manual_seed(0))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript (not installed)
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), buf, dynamo=False, opset_version=opset, input_names=["input"],
                          output_names=["heatmap"], dynamic_axes={"input": {0: "batch"}, "heatmap": {0: "batch"}},
                          do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    meta = {"crop": str(spec.crop) if spec.crop is not None else "none", "input_size": str(spec.input_size),
            "channels": spec.channels, "depth": str(spec.depth), "depth_norm": spec.depth_norm,
            "source_checkpoint": str(ckpt), "weights_sha256": weights_fingerprint(model)}
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, proto.SerializeToString())
    if not verify:
        return None
    return max_abs_difference(net, out, x)


def max_abs_difference(net: torch.nn.Module, onnx_path: str | Path, x: torch.Tensor) -> float:
    """Max abs difference between torch's and onnxruntime's heatmaps for input ``x``."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with torch.inference_mode():
        ref = net(x).numpy()
    got = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
    return float(np.max(np.abs(ref - got)))


def main(argv: list[str] | None = None) -> int:
    from data.files.errors import DatasetError
    from utils.checkpoint import CheckpointError
    from utils.config import ConfigError
    from utils.optional import MissingPackageError

    ap = argparse.ArgumentParser(allow_abbrev=False, prog="python -m utils.live.export",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint written by training (model.pth)")
    ap.add_argument("--out", required=True, help="ONNX file to write")
    ap.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")
    ap.add_argument("--no_verify", action="store_true", help="skip the onnxruntime-versus-torch check")
    ap.add_argument("--input_size", type=int, default=0,
                    help="the graph's input side (default 0: the checkpoint's); realtime.py --input_size must match")
    args = ap.parse_args(argv)
    try:
        diff = export_onnx(args.ckpt, args.out, args.opset, verify=not args.no_verify, input_size=args.input_size)
    except (CheckpointError, ConfigError, DatasetError, OSError, MissingPackageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = f", input {args.input_size}" if args.input_size else ""
    msg = f"wrote {args.out} (opset {args.opset}, dynamic batch{size})"
    if diff is not None:
        msg += f"; onnxruntime vs torch max abs heatmap difference {diff:.2e}"
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
