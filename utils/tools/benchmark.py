"""Speed of this project beside the peer package, measured in one run: ``python -m utils.tools.benchmark``.

Every figure is a median (and p95) of at least 10 timed repetitions after warm-up. Ours and
the peer (``pytorch-stacked-hourglass``, ``hg2``) are timed interleaved, one repetition each in
turn, so load from other processes on a shared machine hits both alike and the ratios hold.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from models.folding import fold_batchnorm, inference_kwargs
from models.hourglass import StackedHourglass, build_model
from utils.runtime import (
    DTYPES,
    cpu_has_fast_bf16,
    cpu_info,
    cpu_info_field,
    cpu_model,
    resident_mib,
    resolve_precision,
)
from utils.training.epoch import heatmap_loss, optimizer_step

FULL_MODEL = {"channels": "dec", "depth": True, "stacks": 2, "blocks": 1, "features": 256, "joints": 1}
PEER_MULTIPLE = 64  # the peer's hourglass upsamples by exact factors of 2: its input must be a multiple of 64


@dataclass
class Row:
    section: str
    case: str
    input: int
    batch: int
    precision: str
    median_ms: float
    p95_ms: float
    n: int
    value: float | None = None  # samples/s, GFLOP/s, MB or a ratio, per ``unit``
    unit: str = ""
    note: str = ""
    extra: dict = field(default_factory=dict)


def _stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def time_interleaved(fns: dict[str, Callable[[], object]], reps: int, warmup: int = 2,
                     sync: Callable[[], None] = lambda: None) -> dict[str, list[float]]:
    """Seconds per call of each function, taking turns (warm-up calls not counted)."""
    for f in fns.values():
        for _ in range(warmup):
            f()
        sync()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            sync()
            t = time.perf_counter()
            f()
            sync()
            out[k].append(time.perf_counter() - t)
    return out


def peer_model() -> torch.nn.Module | None:
    """The peer's two-stack hourglass, randomly initialised (never downloads weights)."""
    try:
        import stacked_hourglass
    except ImportError:
        return None
    return stacked_hourglass.hg2(pretrained=False)


def peer_input(size: int) -> int:
    return -(-size // PEER_MULTIPLE) * PEER_MULTIPLE


def forward_fn(model: torch.nn.Module, size: int, mode: str, device: torch.device) -> Callable[[], object]:
    """One batch-1 inference call. Modes: fp32; bf16/fp16 (autocast, channels_last, as evaluate runs);
    fast (BatchNorm folded, weights and input in bf16 (CPU) / fp16 (CUDA), channels_last); fused (CPU:
    ``models.fused.FusedHourglass`` at ``--precision auto``, what the detector runs; None for the peer); compiled."""
    m = copy.deepcopy(model).eval().to(device)
    x = torch.randn(1, 3, size, size, device=device)
    kw = inference_kwargs(m)  # ours runs as the detector does: the last stack's heatmap only
    if mode == "fp32":
        def run():
            with torch.inference_mode():
                return m(x, **kw)
        return run
    cl = torch.channels_last
    if mode == "compiled":
        from utils.runtime import compiled_inference

        net = compiled_inference(m, resolve_precision("auto", device), device)

        def run_c():
            return net(x)
        t0 = time.perf_counter()
        try:
            run_c()  # compiles
        except RuntimeError as e:
            print(f"note: no compiled rows ({e})", file=sys.stderr)
            return None
        run_c.compile_s = time.perf_counter() - t0
        return run_c
    if mode == "fused":  # the eager CPU fast path (models.fused) at the detector's --precision auto: ours only
        from models.fused import FusedHourglass, available

        dtype = DTYPES[resolve_precision("auto", device)]
        if not isinstance(m, StackedHourglass) or device.type != "cpu" or not available(dtype):
            return None
        net_f = FusedHourglass(m, dtype)

        def run_fused():
            return net_f(x)
        return run_fused
    if mode == "fast":
        dtype = torch.bfloat16 if device.type == "cpu" else torch.float16
        if isinstance(m, StackedHourglass):
            m = fold_batchnorm(m)
        m = m.to(memory_format=cl).to(dtype)
        xf = x.to(memory_format=cl).to(dtype)

        def run_fast():
            with torch.inference_mode():
                return m(xf, **kw)
        return run_fast
    dtype = torch.bfloat16 if mode == "bf16" else torch.float16
    m = m.to(memory_format=cl)
    xc = x.contiguous(memory_format=cl)

    def run_amp():
        with torch.inference_mode(), torch.autocast(device.type, dtype=dtype):
            return m(xc, **kw)
    return run_amp


def count_flops(model: torch.nn.Module, size: int) -> float:
    """FLOPs of one batch-1 forward pass (convolutions and matrix products, torch.utils.flop_counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    m = copy.deepcopy(model).eval()
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        m(torch.randn(1, 3, size, size))
    return float(fc.get_total_flops())


def onnx_fn(model: torch.nn.Module, size: int, threads: int, tmp: Path) -> Callable[[], object] | None:
    """ONNX Runtime session of ``model`` (fp32, CPU); None when onnxruntime or the exporter is missing."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    path = tmp / f"model{size}.onnx"
    x = torch.randn(1, 3, size, size)
    try:
        torch.onnx.export(copy.deepcopy(model).eval(), (x,), str(path), input_names=["x"], opset_version=17,
                          dynamo=False)
    except Exception as e:  # the exporter's own dependencies may be absent: report, do not fail
        print(f"note: ONNX export failed ({type(e).__name__}: {str(e)[:120]})", file=sys.stderr)
        return None
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    # no busy-waiting after a run: its spinning threads slowed the next interleaved call (ours fp32 at 256
    # measured 1.25x the peer with it, 1.01x without)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    feed = {"x": x.numpy()}
    return lambda: sess.run(None, feed)


def bench_inference(args, device: torch.device, rows: list[Row], tmp: Path) -> None:
    ours = build_model(FULL_MODEL, 3)
    peer = peer_model()
    threads = torch.get_num_threads()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    half = "bf16" if device.type == "cpu" else "fp16"  # the folded fast path's dtype
    auto = resolve_precision("auto", device)  # the compiled path's
    for size in args.sizes:
        psize = peer_input(size)
        flops = count_flops(ours, size)
        pflops = count_flops(peer, psize) if peer is not None else None
        if device.type == "cpu":
            # without native bf16 (an AVX2-only CPU) bf16 is emulated, 8x slower than fp32: those rows are left out
            modes = ["fp32", "bf16", "fast", "fused"] if auto == "bf16" else ["fp32", "fused"]
        else:
            modes = ["fp32", "fp16", "bf16", "fast"] if torch.cuda.is_bf16_supported() else ["fp32", "fp16", "fast"]
        if args.compile:
            modes.append("compiled")
        fns, info = {}, {}
        for mode in modes:
            f = forward_fn(ours, size, mode, device)
            if f is None:  # the compiled path failed (reported), or the fused one is not available here
                if mode == "fused":
                    print("note: no fused rows (models.fused.available is False for --precision auto here)",
                          file=sys.stderr)
                continue
            fns[f"ours {mode}"] = f
            info[f"ours {mode}"] = ("ours", mode, size, flops)
            if peer is not None and mode not in ("fast", "fused"):  # the peer has no folding of its own
                f = forward_fn(peer, psize, mode, device)
                if f is not None:
                    fns[f"peer {mode}"] = f
                    info[f"peer {mode}"] = ("peer", mode, psize, pflops)
        if device.type == "cpu" and not args.no_onnx:
            f = onnx_fn(ours, size, threads, tmp)
            if f is not None:
                fns["ours onnxruntime"] = f
                info["ours onnxruntime"] = ("ours", "ort-fp32", size, flops)
        ts = time_interleaved(fns, args.reps, warmup=args.warmup, sync=sync)
        med = {}
        for k, t in ts.items():
            who, mode, s, fl = info[k]
            m, p = _stats(t)
            med[k] = m
            note = "peer input padded to a multiple of 64" if who == "peer" and s != size else ""
            if mode == "compiled":
                note = "; ".join(x for x in (note, f"compiled in {fns[k].compile_s:.0f} s") if x)
            prec = {"fast": f"{half} folded", "fused": f"{auto} fused", "compiled": f"{auto} compiled"}.get(mode, mode)
            gf = fl / (m / 1e3) / 1e9 if fl else None
            rows.append(Row("inference", f"{who} {prec}", s, 1, prec, m, p, len(t), gf, "GFLOP/s", note,
                            {"gflop": fl / 1e9 if fl else None}))
        for mode in modes:
            base = "peer fp16" if mode == "fast" and device.type == "cuda" else (
                "peer bf16" if mode == "fast" else f"peer {auto}" if mode == "fused" else f"peer {mode}")
            # compiled: the compiled peer; fused: the peer's autocast at the same precision
            if base in med and f"ours {mode}" in med:
                r = med[f"ours {mode}"] / med[base]
                rows.append(Row("inference", f"ours/peer {mode}", size, 1, mode, math_nan(), math_nan(), 0, r,
                                "ratio", f"vs {base} at input {psize}"))


def math_nan() -> float:
    return float("nan")


def train_step_fn(size: int, batch: int, precision: str, device: torch.device,
                  features: int = FULL_MODEL["features"]) -> Callable[[], object]:
    """One RMSprop step of the full model on random data (the loop of utils.training.epoch.train_one_epoch)."""
    from utils.runtime import autocast, memory_format

    mem = memory_format(precision, device)
    model = build_model({**FULL_MODEL, "features": features}, 3).to(device).to(memory_format=mem).train()
    opt = torch.optim.RMSprop(model.parameters(), lr=5e-4)
    x = torch.rand(batch, 3, size, size, device=device).contiguous(memory_format=mem)
    target = torch.rand(batch, 1, size, size, device=device) * 0.1
    scaler = torch.amp.GradScaler("cuda") if precision == "fp16" else None

    def step():
        with autocast(precision, device):
            out = model(x)
        loss = heatmap_loss(out, target)
        optimizer_step(loss, opt, scaler)
        return loss.item()
    return step


def bench_training(args, device: torch.device, rows: list[Row]) -> dict:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    if device.type == "cuda":
        precs = ["fp32", "fp16", "bf16"]
    else:  # bf16 on a CPU without native bf16 is emulated (an AVX2 EPYC: an inference 8x slower than fp32): left out
        precs = ["fp32", "bf16"] if cpu_has_fast_bf16() else ["fp32"]
    rates = {}
    for size in args.train_sizes:
        for batch in (1, 4):
            for prec in precs:
                f = train_step_fn(size, batch, prec, device)
                t = time_interleaved({"s": f}, args.train_reps, warmup=args.warmup, sync=sync)["s"]
                m, p = _stats(t)
                rates[(size, batch, prec)] = batch / (m / 1e3)
                rows.append(Row("training", "ours step", size, batch, prec, m, p, len(t), batch / (m / 1e3),
                                "samples/s"))
                del f
    return rates


# the shipped model's recipe (README): 128 features, input 256, batch 4, bf16; 312 training + 88 validation samples
RECIPE = {"features": 128, "input": 256, "batch": 4, "train": 312, "val": 88}


def eval_batch_fn(size: int, batch: int, precision: str, device: torch.device, features: int) -> Callable[[], object]:
    """One evaluation batch as ``utils.training.epoch.evaluate`` runs it (autocast, channels_last, all stacks,
    loss)."""
    from utils.runtime import autocast, memory_format

    mem = memory_format(precision, device)
    model = build_model({**FULL_MODEL, "features": features}, 3).to(device).to(memory_format=mem).eval()
    x = torch.rand(batch, 3, size, size, device=device).contiguous(memory_format=mem)
    target = torch.rand(batch, 1, size, size, device=device) * 0.1

    def run():
        with torch.inference_mode(), autocast(precision, device):
            out = model(x)
        return heatmap_loss(out, target).item()
    return run


def bench_recipe(args, device: torch.device, rows: list[Row]) -> None:
    """The shipped recipe's training step and evaluation batch (for issue 16's epoch target), interleaved."""
    prec = resolve_precision("auto", device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    size, batch, feat = RECIPE["input"], RECIPE["batch"], RECIPE["features"]
    fns = {"step": train_step_fn(size, batch, prec, device, feat),
           "eval": eval_batch_fn(size, batch, prec, device, feat)}
    ts = time_interleaved(fns, args.train_reps, warmup=args.warmup, sync=sync)
    for k, case in (("step", f"recipe step ({feat} features)"), ("eval", f"recipe eval batch ({feat} features)")):
        m, p = _stats(ts[k])
        rows.append(Row("training", case, size, batch, prec, m, p, len(ts[k]), batch / (m / 1e3), "samples/s"))


def bench_conv_peak(args, rows: list[Row]) -> None:
    """The fastest convolution of the network (3x3, 128 -> 128 channels at 124 x 124, bf16 channels_last,
    oneDNN), as a measured peak: the inference and training rows are read as fractions of it."""
    import torch.nn.functional as F

    c, s = 128, 124
    dtype = torch.bfloat16 if cpu_has_fast_bf16() else torch.float32
    x = torch.randn(1, c, s, s).to(dtype).contiguous(memory_format=torch.channels_last)
    w = (torch.randn(c, c, 3, 3) * 0.03).to(dtype).contiguous(memory_format=torch.channels_last)

    def run():
        with torch.inference_mode():
            return F.conv2d(x, w, padding=1)
    t = time_interleaved({"c": run}, args.reps, warmup=args.warmup)["c"]
    m, p = _stats(t)
    flop = 2 * s * s * c * c * 9
    rows.append(Row("peak", "conv 3x3 128->128 at 124 (measured peak)", s, 1, str(dtype).split(".")[-1], m, p,
                    len(t), flop / (m / 1e3) / 1e9, "GFLOP/s", "the network's best-shaped convolution"))


def _loader_dataset(root: Path, n: int) -> Path:
    """Towel-like samples (data/synthetic/tiny.py) at the real crop size; corners outside the frame redrawn."""
    from data.files.crop import CROP_SHAPE
    from data.files.images import write_depth_tif
    from data.files.labels import write_corners_csv
    from data.synthetic.tiny import make_sample

    rng = np.random.default_rng(0)
    d = root / "train_dataset"
    d.mkdir(parents=True, exist_ok=True)
    i = 0
    while i < n:
        depth, _, labels = make_sample(rng, CROP_SHAPE)
        vis = labels[np.isfinite(labels).all(axis=1)]
        if (vis < 0).any() or (vis[:, 0] > CROP_SHAPE[0] - 1).any() or (vis[:, 1] > CROP_SHAPE[1] - 1).any():
            continue
        write_depth_tif(d / f"image{i}.tif", depth, "uint16")
        write_corners_csv(d / f"image{i}.csv", labels)
        i += 1
    return root


def bench_loader(args, rows: list[Row], rates: dict, tmp: Path) -> None:
    """Samples per second of the real data pipeline (DEC channels, augmentation on), batch 4."""
    from utils.builders import make_dataset, make_loader
    from utils.config import Config

    data = Path(args.data_dir) if args.data_dir else None
    if data is None or not (data / "train_dataset").is_dir():
        data = _loader_dataset(tmp / "data", args.loader_samples)
    batch = 4
    for size in args.train_sizes:
        for workers in (0, 2):
            cfg = Config.of(data_dir=str(data), input_size=size, channels="dec", augment=True, workers=workers,
                            batch_size=batch, max_samples=args.loader_samples)
            ds = make_dataset(cfg, "train", train=True)
            ds.set_epoch(1)
            loader = make_loader(ds, cfg, shuffle=True, device=torch.device("cpu"))
            it = iter(loader)
            next(it)  # worker start-up and first decode: warm-up
            ts = []
            t = time.perf_counter()
            for _ in it:
                now = time.perf_counter()
                ts.append(now - t)
                t = now
            m, p = _stats(ts)
            sps = batch / (m / 1e3)
            train = max((v for (s, b, _), v in rates.items() if s == size and b == batch), default=None)
            ratio = sps / train if train else None
            rows.append(Row("data", f"loader workers={workers}", size, batch, "-", m, p, len(ts), sps,
                            "samples/s", f"{ratio:.1f}x the fastest training step" if ratio else "",
                            {"ratio_to_training": ratio}))


def bench_throughput(args, rows: list[Row], tmp: Path) -> None:
    """Training samples per second of the shipped recipe (256 px, 128 features, batch 4, the wide augmentations),
    the whole loop (reading, augmentation, step) on generated wide samples, in two settings taking turns:

    - old: how the shipped model's rounds trained, ``main.py``'s epoch loop (each batch's peaks scored for the
      training log) on one thread, samples read in the training process;
    - threads: the campaign's ``--procs 1`` (:mod:`utils.tools.campaign`): every core as threads of one process,
      channels_last, one loader process, no training-batch scoring;
    - procs: the campaign's ``--procs 0``: one process of one thread per core, each reading and augmenting its
      equal share of every batch, their gradients averaged (:mod:`utils.training.ranks`); at the recipe's batch
      and at twice it (a larger batch, the issue's last lever: its learning rate is the campaign's to choose);
    all at ``--precision auto`` (bf16 where the CPU has native bf16, else fp32).
    """
    from torch.utils.data import DataLoader, Subset

    from data.samples.dataset import CornerDataset, collate
    from data.synthetic.generate import GenParams, generate
    from utils.builders import data_config, make_loader
    from utils.config import Config
    from utils.training.campaign import train_step
    from utils.training.epoch import EvalSettings, train_one_epoch

    n, batch, size, feat = args.throughput_samples, RECIPE["batch"], RECIPE["input"], RECIPE["features"]
    data = tmp / "throughput"
    big = 2 * batch  # the larger batch of the "procs batch" case
    total = 2 * big + -(-n // big) * big  # its two warm-up steps and enough whole steps for n timed samples
    generate(data, GenParams(num=total, seed=0, engine="procedural", profile="wide", val_fraction=0.0),
             workers=1, progress=False)
    flags = dict(data_dir=str(data), input_size=size, sigma=10.0, channels="dec", depth_norm="plane", rotate=180.0,
                 scale_aug=0.3, warp_aug=0.04, noise_aug=0.03, batch_size=batch, workers=0)
    cfg = Config.of(**flags)
    ds = CornerDataset(data / "train_dataset", data_config(cfg, train=True))
    ds.set_epoch(1)
    device = torch.device("cpu")
    prec = resolve_precision("auto", device)
    cores_all = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads_before = torch.get_num_threads()
    warm, timed = Subset(ds, range(2 * batch)), Subset(ds, range(2 * batch, 2 * batch + n))

    def old() -> float:
        from utils.runtime import memory_format

        torch.set_num_threads(1)
        mem = memory_format(prec, device)
        model = build_model({**FULL_MODEL, "features": feat}, 3).to(memory_format=mem).train()
        opt = torch.optim.RMSprop(model.parameters(), lr=1e-4)
        kw = dict(precision=prec, stack_loss="all", ev=EvalSettings(), epoch=1, mem_format=mem, show_progress=False)
        train_one_epoch(model, make_loader(warm, cfg, shuffle=False, device=device), opt, device, **kw)
        t = time.perf_counter()
        train_one_epoch(model, make_loader(timed, cfg, shuffle=False, device=device), opt, device, **kw)
        return time.perf_counter() - t

    def new() -> float:
        torch.set_num_threads(cores_all)
        mem = torch.channels_last
        model = build_model({**FULL_MODEL, "features": feat}, 3).to(memory_format=mem).train()
        opt = torch.optim.RMSprop(model.parameters(), lr=1e-4)
        loader = DataLoader(Subset(ds, range(2 * batch + n)), batch_size=batch, num_workers=1, collate_fn=collate,
                            prefetch_factor=4, multiprocessing_context="spawn")
        t = None
        for k, b in enumerate(loader):
            if k == 2:  # the loader process has started and two steps warmed up
                t = time.perf_counter()
            train_step(model, opt, b, mem, prec)
        return time.perf_counter() - t

    def procs(global_batch: int) -> float:
        from utils.training.ranks import Ranks

        spec = {"data": str(data), "cfg": flags, "features": feat, "precision": prec}
        torch.set_num_threads(1)
        with Ranks(cores_all, global_batch, _throughput_replica, spec) as group:
            replica = _throughput_replica(spec)
            steps = 2 + -(-n // global_batch)
            for k in range(steps):
                if k == 2:  # the followers have started and two steps warmed up
                    t = time.perf_counter()
                group.step(replica, 0, 1, 1e-4, list(range(k * global_batch, (k + 1) * global_batch)))
            return (time.perf_counter() - t) * n / ((steps - 2) * global_batch)  # seconds for n samples

    cases = {"old": old, "threads": new}
    if cores_all > 1 and batch % cores_all == 0 and batch // cores_all >= 2:
        cases["procs"] = lambda: procs(batch)
    if cores_all > 1:
        cases[f"procs batch {2 * batch}"] = lambda: procs(2 * batch)
    ts: dict[str, list[float]] = {k: [] for k in cases}
    try:
        for _ in range(args.throughput_rounds):
            for k, f in cases.items():
                ts[k].append(f())
    finally:
        torch.set_num_threads(threads_before)
    rates = {}
    notes = {"old": "the rounds' settings: main.py loop, 1 thread",
             "threads": f"campaign --procs 1: {cores_all} threads, channels_last, loader process",
             "procs": f"campaign --procs 0: {cores_all} processes of 1 thread, each reading its share",
             f"procs batch {2 * batch}": f"{cores_all} processes of 1 thread at batch {2 * batch} (a larger batch)"}
    for k in cases:
        m = float(np.median(ts[k]))
        rates[k] = n / m
        b = 2 * batch if k.startswith("procs batch") else batch
        rows.append(Row("training", f"throughput {k}", size, b, prec, m / (n / b) * 1e3, math_nan(),
                        len(ts[k]), rates[k], "samples/s", f"{notes[k]}; {n} samples a round, wide recipe"))
    for k in cases:
        if k != "old":
            b = 2 * batch if k.startswith("procs batch") else batch
            rows.append(Row("training", f"throughput {k}/old", size, b, prec, math_nan(), math_nan(),
                            len(ts["old"]), rates[k] / rates["old"], "ratio",
                            "samples/s over the rounds' (target 2.0)"))


class _ThroughputReplica:
    """The throughput row's training process (every rank): the recipe's model and augmented samples."""

    def __init__(self, spec: dict) -> None:
        from data.samples.dataset import CornerDataset
        from utils.builders import data_config
        from utils.config import Config

        self.ds = CornerDataset(Path(spec["data"]) / "train_dataset", data_config(Config.of(**spec["cfg"]), train=True))
        self.ds.set_epoch(1)
        self.precision = spec["precision"]
        self.module = build_model({**FULL_MODEL, "features": spec["features"]}, 3).to(
            memory_format=torch.channels_last).train()
        self.model = (torch.nn.parallel.DistributedDataParallel(self.module, gradient_as_bucket_view=True)
                      if torch.distributed.is_initialized() else self.module)
        self.opt = torch.optim.RMSprop(self.model.parameters(), lr=1e-4)

    def step(self, chunk: int, epoch: int, lr: float, indices: list[int]) -> float:
        from data.samples.dataset import collate
        from utils.training.campaign import train_step

        return train_step(self.model, self.opt, collate([self.ds[i] for i in indices]), torch.channels_last,
                          self.precision)


def _throughput_replica(spec: dict) -> _ThroughputReplica:
    return _ThroughputReplica(spec)


def bench_peaks(args, rows: list[Row]) -> None:
    """Peak finding (torch NMS, batched; numpy reference) and scoring, per 495 heatmap."""
    from data.samples.targets import gaussian_heatmap
    from utils.heatmaps.peaks import find_peaks, find_peaks_torch
    from utils.metrics.report import score_image

    rng = np.random.default_rng(0)
    size, batch = 495, 8
    corners = [rng.uniform(40, 450, (4, 2)) for _ in range(batch)]
    heat = np.stack([gaussian_heatmap(c, (size, size), 7.0) for c in corners]).astype(np.float32)
    heat += rng.uniform(0, 0.05, heat.shape).astype(np.float32)
    ht = torch.from_numpy(heat)[:, None]
    peaks = find_peaks_torch(ht, 19, 0.1)
    ts = time_interleaved({
        "torch": lambda: find_peaks_torch(ht, 19, 0.1),
        "numpy": lambda: [find_peaks(h, 19, 0.1) for h in heat],
        "score": lambda: [score_image(p, c, 8.0) for (p, _), c in zip(peaks, corners)],
    }, args.reps, warmup=1)
    names = {"torch": "peaks, max-pool NMS (batched)", "numpy": "peaks, numpy reference",
             "score": "match + score_image"}
    for k, t in ts.items():
        m, p = _stats([x / batch for x in t])
        rows.append(Row("peaks", names[k], size, batch, "fp32", m, p, len(t), None, "", "per image"))


def memory_probe(size: int, batch: int, precision: str, steps: int) -> dict:
    """Run in a fresh process: a few training steps, then this process's peak resident memory."""
    f = train_step_fn(size, batch, precision, torch.device("cpu"))
    for _ in range(steps):
        f()
    return {"peak_rss_mb": resident_mib(peak=True)}


def bench_memory(args, rows: list[Row]) -> None:
    root = Path(__file__).resolve().parents[2]
    for prec in args.mem_precisions:
        cmd = [sys.executable, "-m", "utils.tools.benchmark", "--_memprobe", f"495,4,{prec},{args.mem_steps}"]
        env = {**os.environ, "PYTHONPATH": str(root)}
        t = time.perf_counter()
        r = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t
        if r.returncode != 0:
            rows.append(Row("memory", "training process", 495, 4, prec, math_nan(), math_nan(), 0, None, "MB",
                            f"probe failed: {r.stderr[-200:]}"))
            continue
        mb = json.loads(r.stdout.strip().splitlines()[-1])["peak_rss_mb"]
        rows.append(Row("memory", "training process peak RSS", 495, 4, prec, math_nan(), math_nan(),
                        args.mem_steps, mb, "MB", f"{args.mem_steps} steps, fresh process, {dt:.0f} s"))


def _progress(rows: list[Row]) -> None:
    """Rows so far, on stderr: a run cut short still shows what it measured."""
    for r in rows[getattr(_progress, "done", 0):]:
        print(f"  {r.section:9s} {r.case:32s} {r.input:4d} b{r.batch} {r.precision:11s} "
              f"{r.median_ms:9.1f} ms  {'' if r.value is None else f'{r.value:.2f} {r.unit}'}", file=sys.stderr,
              flush=True)
    _progress.done = len(rows)


def cpu_peak_gflops(cores: int) -> dict:
    """Theoretical peak from the clock: fp32 FLOP/cycle/core of 2 FMA units (an assumption) 512 bits wide with
    AVX-512 (64), 256 with AVX2 (32), and 1024 bf16 FLOP/cycle/core with AMX."""
    ghz = float(cpu_info_field("cpu MHz") or 0) / 1e3
    flags = cpu_info()
    per_cycle = 64 if "avx512f" in flags else 32 if "avx2" in flags else 16
    return {"ghz": ghz, "fp32": cores * ghz * per_cycle,
            "bf16_amx": cores * ghz * 1024 if "amx_bf16" in flags else None}


ISSUE16 = {  # issue 16's targets (the README's speed section)
    "train": 12.0,  # training step, 256 px, batch 4, bf16, 256 features: samples/s, at least
    "epoch": 15.0,  # an epoch of the shipped recipe, data and validation included: s, at most
    "eager": 90.0,  # inference 495, eager, --precision auto, folded: ms, at most
    "compiled": 60.0,  # inference 495, --compile: ms, at most
    "ratio": 0.8,  # ours / peer, eager at --precision auto (bf16 with native bf16), same input: at most
    "peaks": 2.0,  # peak finding at 495, batched, per image: ms, at most
}


def check_targets(rows: list[Row], auto: str | None = None) -> list[dict]:
    """Issue 16's targets, each MET, MISSED or not measured in this run, with the peer's figure beside ours
    where the peer runs the same thing, then the memory targets. ``auto``: what ``--precision auto`` is on the
    measuring CPU (bf16 with native bf16, else fp32; default: this one's), the precision of the eager, compiled
    and fused rows judged."""
    def get(section, case, size, batch=None, prec=None):
        for r in rows:
            if (r.section == section and r.case == case and r.input == size and (batch is None or r.batch == batch)
                    and (prec is None or r.precision == prec)):
                return r
        return None

    def target(name, measured, ok, unit, peer="", note=""):
        return {"target": name, "measured": measured, "met": None if measured is None else ok(measured),
                "unit": unit, "peer": peer, "note": note}

    def peer_ms(prec, size):
        r = get("inference", f"peer {prec}", peer_input(size))
        return f"peer {prec} at {r.input}: {r.median_ms:.1f} ms" if r else ""

    out = []
    t = ISSUE16
    auto = auto or resolve_precision("auto", torch.device("cpu"))
    tr = get("training", "ours step", 256, 4, "bf16")
    out.append(target(f"training step 256, batch 4, bf16, 256 features >= {t['train']:g} samples/s",
                      tr.value if tr else None, lambda v: v >= t["train"], "samples/s",
                      note="" if tr else "no bf16 training row" + (" (no native bf16 on this CPU)"
                                                                   if auto != "bf16" else "")))
    step = get("training", f"recipe step ({RECIPE['features']} features)", RECIPE["input"], RECIPE["batch"])
    ev = get("training", f"recipe eval batch ({RECIPE['features']} features)", RECIPE["input"], RECIPE["batch"])
    load = get("data", "loader workers=0", RECIPE["input"], RECIPE["batch"])
    epoch = None
    if step and ev:
        epoch = RECIPE["train"] / step.value + RECIPE["val"] / ev.value + (
            (RECIPE["train"] + RECIPE["val"]) / load.value if load else 0.0)
    out.append(target(f"epoch of the shipped recipe (312 + 88 samples, 256 px, 128 features, batch 4) <= "
                      f"{t['epoch']:g} s (estimate: steps + validation + loader, serial)", epoch,
                      lambda v: v <= t["epoch"], "s", note="" if load else "loader not measured: left out"))
    eager = get("inference", f"ours {auto} fused", 495) or get(
        "inference", "ours bf16 folded" if auto == "bf16" else "ours fp32", 495)
    out.append(target(f"inference 495, eager, --precision auto, folded <= {t['eager']:g} ms",
                      eager.median_ms if eager else None, lambda v: v <= t["eager"], "ms",
                      peer_ms(auto, 495), eager.case if eager else "no 495 inference rows"))
    comp = get("inference", f"ours {auto} compiled", 495)
    out.append(target(f"inference 495, --compile <= {t['compiled']:g} ms", comp.median_ms if comp else None,
                      lambda v: v <= t["compiled"], "ms", peer_ms(f"{auto} compiled", 495),
                      "" if comp else "compiled rows not run (--quick: add --compile)"))
    for mode, what in (("bf16", "autocast both"),
                       ("fused", "ours fused, the peer autocast" if auto == "bf16" else "ours fused, the peer plain")):
        # the peer needs a multiple of 64: 512 (full run) and 256 are the same input for both
        r = get("inference", f"ours/peer {mode}", 512) or get("inference", f"ours/peer {mode}", 256)
        ours = r and get("inference", f"ours {auto} fused" if mode == "fused" else "ours bf16", r.input)
        # the peer's time in the same group of rows as the ratio (at 512 the 495 group also has a peer row)
        peer = f"ours {ours.median_ms:.1f} ms, peer {ours.median_ms / r.value:.1f} ms" if ours else ""
        why = ("no native bf16 on this CPU: bf16 rows left out" if mode == "bf16" and auto != "bf16"
               else "no peer (pip install pytorch-stacked-hourglass)" if any(x.section == "inference" for x in rows)
               else "inference rows not run")
        prec = "bf16" if mode == "bf16" else auto
        out.append(target(f"ours/peer eager {prec} ({what}) at {r.input if r else 512} <= {t['ratio']:g}",
                          r.value if r else None, lambda v: v <= t["ratio"], "ratio", peer, "" if r else why))
    pk = get("peaks", "peaks, max-pool NMS (batched)", 495)
    ref = get("peaks", "peaks, numpy reference", 495)
    out.append(target(f"peak finding at 495, batched, per image <= {t['peaks']:g} ms", pk.median_ms if pk else None,
                      lambda v: v <= t["peaks"], "ms", "", f"numpy reference {ref.median_ms:.1f} ms" if ref else ""))
    for r in (r for r in rows if r.section == "memory" and r.value is not None):
        out.append(target(f"training peak memory 495 batch 4 {r.precision} < 4096 MB", r.value,
                          lambda v: v < 4096, "MB"))
    return out


def format_target(t: dict) -> str:
    word = {True: "MET    ", False: "MISSED ", None: "NOT RUN"}[t["met"]]
    line = f"- {word} {t['target']}"
    if t["measured"] is not None:
        line += f": measured {t['measured']:.2f} {t['unit']}"
    extra = "; ".join(x for x in (t.get("peer"), t.get("note")) if x)
    return line + (f" ({extra})" if extra else "")


def format_table(rows: list[Row], meta: dict, targets: list[dict]) -> str:
    peak = meta.get("cpu_peak_gflops") or {}
    peak_txt = (f"  peak (from the clock) fp32 {peak['fp32']:.0f} GFLOP/s" if peak.get("fp32") else "") + (
        f", AMX bf16 {peak['bf16_amx']:.0f} GFLOP/s" if peak.get("fp32") and peak.get("bf16_amx") else "")
    lines = [f"benchmark {meta['date']}  {meta['cpu']}  torch {meta['torch']}  threads {meta['threads']}  "
             f"device {meta['device']}  load average {meta['load_before']} -> {meta['load_after']}{peak_txt}",
             "",
             "| section | case | input | batch | precision | median ms | p95 ms | n | value | note |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        med = "" if r.median_ms != r.median_ms else f"{r.median_ms:.1f}"
        p95 = "" if r.p95_ms != r.p95_ms else f"{r.p95_ms:.1f}"
        val = "" if r.value is None else f"{r.value:.2f} {r.unit}"
        lines.append(f"| {r.section} | {r.case} | {r.input} | {r.batch} | {r.precision} | {med} | {p95} | {r.n} "
                     f"| {val} | {r.note} |")
    if targets:
        lines.append("")
        for t in targets:
            lines.append(format_target(t))
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer cases and repetitions (under 2 min on 2 cores)")
    p.add_argument("--json", default="", help="also write the table as JSON to this file")
    p.add_argument("--markdown", default="", help="also write the table (markdown) to this file")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--data_dir", default="", help="dataset for the loader figures (default: generated)")
    p.add_argument("--no_onnx", action="store_true", help="skip ONNX Runtime")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="add torch.compile rows, ours and the peer (default: on, off with --quick)")
    p.add_argument("--only", default="", help="comma-separated sections to run (peak, inference, training, recipe, "
                                               "throughput, data, memory, peaks; default all): a partial table")
    p.add_argument("--sizes", dest="only_sizes", default="",
                   help="comma-separated inference inputs instead of the run's (e.g. 495)")
    p.add_argument("--_memprobe", default="", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.warmup = 2
    if a.compile is None:
        a.compile = not a.quick
    # the memory probe's precision: bf16 only with native bf16 (emulated, its 2 steps took 286 s on an AVX2 EPYC)
    fast_bf16 = cpu_has_fast_bf16()
    if a.quick:
        a.sizes, a.train_sizes, a.reps, a.train_reps = [495, 256], [256], 10, 10
        a.mem_precisions, a.mem_steps, a.loader_samples = ["bf16" if fast_bf16 else "fp32"], 2, 44
        a.throughput_samples, a.throughput_rounds = 24, 1
    else:
        a.sizes, a.train_sizes, a.reps, a.train_reps = [495, 512, 256], [495, 256], 20, 10
        a.mem_precisions, a.mem_steps, a.loader_samples = ["fp32", "bf16"] if fast_bf16 else ["fp32"], 3, 44
        a.throughput_samples, a.throughput_rounds = 48, 2
    if a.only_sizes:
        a.sizes = [int(v) for v in a.only_sizes.split(",")]
    a.sections = set(a.only.split(",")) if a.only else set(SECTIONS)
    unknown = a.sections - set(SECTIONS)
    if unknown:
        p.error(f"--only: unknown sections {sorted(unknown)}; choose from {', '.join(SECTIONS)}")
    return a


SECTIONS = ("peak", "inference", "training", "recipe", "throughput", "data", "memory", "peaks")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args._memprobe:
        size, batch, prec, steps = args._memprobe.split(",")
        print(json.dumps(memory_probe(int(size), int(batch), prec, int(steps))))
        return 0
    if args.device == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    device = torch.device(args.device)
    torch.manual_seed(0)
    t0 = time.time()
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpu": cpu_model(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "device": args.device if args.device == "cpu"
            else torch.cuda.get_device_name(), "mkldnn": torch.backends.mkldnn.is_available(),
            "fast_bf16": cpu_has_fast_bf16(), "load_before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
            "quick": args.quick, "sections": sorted(args.sections),
            "cpu_peak_gflops": cpu_peak_gflops(torch.get_num_threads())}
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        want = args.sections.__contains__
        if device.type == "cpu" and want("peak"):
            bench_conv_peak(args, rows)
        if want("inference"):
            bench_inference(args, device, rows, tmp)
            _progress(rows)
        rates = bench_training(args, device, rows) if want("training") else {}
        if want("recipe"):
            bench_recipe(args, device, rows)
        _progress(rows)
        if want("throughput") and device.type == "cpu":
            bench_throughput(args, rows, tmp)
            _progress(rows)
        if device.type == "cpu":
            if want("data"):
                bench_loader(args, rows, rates, tmp)
                _progress(rows)
            if want("memory"):
                bench_memory(args, rows)
                _progress(rows)
        if want("peaks"):
            bench_peaks(args, rows)
    meta["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    meta["seconds"] = round(time.time() - t0, 1)
    targets = check_targets(rows) if device.type == "cpu" else []
    table = format_table(rows, meta, targets)
    print(table)
    print(f"({meta['seconds']} s)")
    if args.markdown:
        Path(args.markdown).write_text(table + f"\n\n({meta['seconds']} s in all)\n")
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": [asdict(r) for r in rows],
                                               "targets": targets}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
