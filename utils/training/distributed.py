"""Several training processes (``torchrun``): process group, data sharding and metric reduction.

One process per device (or per CPU socket share); DistributedDataParallel averages the
gradients, so N processes with per-process batch b take the same steps as one process
that accumulates the gradients of the same N micro-batches of b (BatchNorm statistics
stay per micro-batch in both). Only rank 0 prints, logs and writes checkpoints.
"""

from __future__ import annotations

import builtins
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import Sampler
from torch.utils.data.distributed import DistributedSampler

from utils.builders import env_rank
from utils.metrics.report import ImageScore, summarize


@dataclass
class DistContext:
    """This process's place in the run; ``world_size == 1`` means no process group."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> tuple[DistContext, torch.device]:
    """Join the process group torchrun describes (gloo on CPU, NCCL on CUDA); a no-op when alone.

    On CUDA each process takes the GPU of its local rank. Ranks other than 0 stop printing.
    """
    rank, local_rank, world = env_rank()
    ctx = DistContext(rank, local_rank, world)
    if not ctx.enabled:
        return ctx, device
    if device.type == "cuda":
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # torchrun sets OMP_NUM_THREADS=1 itself; this covers other launchers: share the cores
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, world)))
    if not ctx.is_main:
        _silence_print()
    return ctx, device


def _silence_print() -> None:
    """Route this process's plain prints to nowhere (errors on stderr still show)."""
    orig = builtins.print

    def quiet(*args, **kwargs):
        if kwargs.get("file") is sys.stderr:
            orig(*args, **kwargs)

    builtins.print = quiet


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: torch.nn.Module, ctx: DistContext, device: torch.device) -> torch.nn.Module:
    """DistributedDataParallel around ``model`` when there are several processes."""
    if not ctx.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [device.index] if device.type == "cuda" else None
    return DDP(model, device_ids=ids)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare model, whose state dict has no ``module.`` prefix (checkpoints work for any N)."""
    return model.module if hasattr(model, "module") and isinstance(model.module, torch.nn.Module) else model


def train_sampler(ds, ctx: DistContext, seed: int) -> DistributedSampler | None:
    """Shuffling sampler giving each rank its share; None when alone (fit keeps its own shuffle).

    It pads by repeating samples so every rank takes the same number of steps (DDP needs it).
    """
    if not ctx.enabled:
        return None
    return DistributedSampler(ds, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True, seed=seed)


class ShardSampler(Sampler[int]):
    """Indices rank, rank+N, ... in order, without padding: each evaluation image counts once."""

    def __init__(self, n: int, rank: int, world: int):
        self.idx = list(range(rank, n, world))

    def __iter__(self) -> Iterator[int]:
        return iter(self.idx)

    def __len__(self) -> int:
        return len(self.idx)


def eval_sampler(ds, ctx: DistContext) -> ShardSampler | None:
    return ShardSampler(len(ds), ctx.rank, ctx.world_size) if ctx.enabled else None


def gather_list(items: list, ctx: DistContext) -> list:
    """Every process's items (picklable), on every process, rank 0's first."""
    if not ctx.enabled:
        return list(items)
    parts: list = [None] * ctx.world_size
    dist.all_gather_object(parts, list(items))
    return [s for p in parts for s in p]


def gather_scores(scores: list[ImageScore], ctx: DistContext) -> list[ImageScore]:
    """Every process's image scores, on every process."""
    return gather_list(scores, ctx)


def reduce_summary(summary: dict, scores: list[ImageScore], ctx: DistContext) -> dict:
    """The summary over all processes: loss weighted by samples, metrics from all image scores."""
    if not ctx.enabled:
        return summary
    n = float(summary.get("samples", 0))
    loss = summary.get("loss", math.nan)
    t = torch.tensor([0.0 if n == 0 else loss * n, n], dtype=torch.float64)
    dist.all_reduce(t)
    total, count = t.tolist()
    out = dict(summary)
    out.update(summarize(gather_scores(scores, ctx)))
    out["loss"] = total / count if count else math.nan
    out["samples"] = int(count)
    return out


def rank0_decides(flag: bool, ctx: DistContext) -> bool:
    """Rank 0's ``flag`` on every process: a decision each rank would take on its own clock (stop now?)
    must be one, or the ranks that go on wait forever in the next all-reduce."""
    if not ctx.enabled:
        return flag
    box = [bool(flag)]
    dist.broadcast_object_list(box, src=0)
    return bool(box[0])


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()
