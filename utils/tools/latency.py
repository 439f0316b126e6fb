"""Latency benchmark of the live detector: ``python -m utils.tools.latency --bench``.

Per frame, for each backend (torch, torch.compile, ONNX) and precision: p50/p95 of the
preprocessing, network and peak stages, and the throughput (the README's table). It lives
outside :mod:`utils.live.inference` so that the detector and :mod:`utils.live.export` do not import
each other.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from utils.live.inference import STAGES, CornerDetector, LatencyLog, percentile_ms


# --- benchmark ----------------------------------------------------------------------
def synthetic_frame(seed: int = 0) -> np.ndarray:
    """A full 480x640 depth frame (metres): table plane, a raised towel, some missing readings."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:480, 0:640].astype(np.float32)
    depth = 1.1 + 0.0002 * rows + rng.normal(0, 0.002, (480, 640)).astype(np.float32)
    towel = (np.abs(rows - 250) + 0.6 * np.abs(cols - 330)) < 110
    depth[towel] -= 0.03
    depth[rng.random((480, 640)) < 0.01] = 0.0
    return depth.astype(np.float32)


def bench(ckpt: str | None, frames: int, precisions: Sequence[str], backends: Sequence[str],
          warmup: int = 2, features: int = 256, input_size: int = 495) -> list[dict]:
    """Latency per frame (ms, p50/p95 per stage) and fps for each backend x precision."""
    import tempfile

    from utils.live.export import export_onnx

    with tempfile.TemporaryDirectory() as tmp:
        if ckpt is None:
            ckpt = str(Path(tmp) / "report_size.pth")
            save_report_size_checkpoint(ckpt, features, input_size)
        onnx_path = Path(tmp) / "model.onnx"
        if "onnx" in backends:
            export_onnx(ckpt, onnx_path, verify=False)
        depth = synthetic_frame()
        rows = []
        from utils.live.inference import choose_precision

        for backend in backends:
            done = set()
            for asked in (precisions if backend in ("torch", "compiled") else ["fp32"]):
                # the precision that really runs: bf16 without native support runs (and is timed) as fp32
                precision = choose_precision(asked, torch.device("cpu"), warn=False) if backend != "onnx" else asked
                if precision in done:
                    print(f"{backend}/{asked}: runs as {precision} on this CPU (no native bf16); not timed twice",
                          file=sys.stderr)
                    continue
                done.add(precision)
                # "compiled": the torch backend with torch.compile (its compilation is in the warm-up)
                det = CornerDetector.from_checkpoint(ckpt, backend="torch" if backend == "compiled" else backend,
                                                     onnx_path=onnx_path, precision=precision,
                                                     compile=backend == "compiled")
                for _ in range(warmup):
                    det.detect(depth)
                log = LatencyLog()
                t0 = time.perf_counter()
                for _ in range(frames):
                    log.add(det.detect(depth).timings)
                wall = time.perf_counter() - t0
                row = {"backend": backend, "precision": precision, "frames": frames, "fps": frames / wall}
                for s, v in log.stages.items():
                    row[f"{s}_p50"], row[f"{s}_p95"] = percentile_ms(v, 50), percentile_ms(v, 95)
                rows.append(row)
                print(f"{backend}/{precision}: " + log.summary(wall), file=sys.stderr)
    return rows


BACKENDS = ("torch", "onnx", "compiled")


def save_report_size_checkpoint(path: str | Path, features: int = 256, input_size: int = 495) -> None:
    """A randomly initialised checkpoint of the report's model size (timing does not depend on weights)."""
    from utils.builders import model_from_dict
    from utils.checkpoint import save_checkpoint
    from utils.config import Config

    cfg = Config.of(features=features, input_size=input_size)
    torch.manual_seed(0)
    model = model_from_dict(cfg.model_config())
    save_checkpoint(path, {"model_state_dict": model.state_dict(), "model_config": cfg.model_config(),
                           "data_config": cfg.data_config()})


def bench_table(rows: list[dict]) -> str:
    """Markdown table of :func:`bench` rows."""
    head = ("| backend | precision | preprocess p50 / p95 (ms) | network p50 / p95 (ms) | peaks p50 / p95 (ms) "
            "| total p50 / p95 (ms) | throughput |")
    lines = [head, "|" + "---|" * 7]
    for r in rows:
        cells = [f"{r[f'{s}_p50']:.1f} / {r[f'{s}_p95']:.1f}" for s in (*STAGES, "total")]
        lines.append(f"| {r['backend']} | {r['precision']} | " + " | ".join(cells) + f" | {r['fps']:.1f} fps |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, prog="python -m utils.tools.latency",
                                 description="Latency benchmark of the detector")
    ap.add_argument("--bench", action="store_true", help="run the benchmark (the only action)")
    ap.add_argument("--ckpt", default=None, help="checkpoint (default: random weights of the report's size)")
    ap.add_argument("--frames", type=int, default=10, help="timed frames per configuration")
    ap.add_argument("--precisions", default="fp32,bf16", help="torch precisions, comma separated")
    ap.add_argument("--backends", default="torch,onnx",
                    help="backends, comma separated: torch, onnx, compiled (torch + torch.compile)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--features", type=int, default=256, help="without --ckpt: model width")
    ap.add_argument("--input_size", type=int, default=495, help="without --ckpt: network input side")
    args = ap.parse_args(argv)
    if not args.bench:
        ap.error("nothing to do; pass --bench")
    backends = args.backends.split(",")
    if bad := [b for b in backends if b not in BACKENDS]:
        ap.error(f"--backends: unknown {bad[0]!r}; choose from {', '.join(BACKENDS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    from data.files.errors import DatasetError, UserError
    from utils.checkpoint import CheckpointError
    from utils.optional import MissingPackageError

    try:
        rows = bench(args.ckpt, args.frames, args.precisions.split(","), backends,
                     features=args.features, input_size=args.input_size)
    except (CheckpointError, DatasetError, UserError, MissingPackageError, ValueError, OSError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    import os

    from utils.runtime import cpu_model

    cpu = cpu_model()
    what = args.ckpt or f"random weights, features {args.features}, input {args.input_size}"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"{time.strftime('%Y-%m-%d')}, {cpu}, {cores} cores, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), load average {os.getloadavg()[0]:.1f}; {what}")
    print(bench_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
