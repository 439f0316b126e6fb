"""A training campaign's state and arithmetic: many runs on whatever machine is lent, added up into one.

The state is one file small enough to commit (``STATE_FILE``, under 10 MB): the network's weights and their
exponential moving average in float16, the position in the campaign's stream of generated data, and the
compute spent so far. RMSprop's state is not kept: with its smoothing constant 0.99 it forgets a gradient's
square in about a hundred steps, so each run rebuilds it under a linear learning-rate warm-up of
``WARMUP_STEPS`` steps instead of committing another 3.4 MB of it.

The data is a stream of chunks. Chunk ``k`` is three generated sets with seeds from
:func:`data.synthetic.seeds.campaign_seed` (wide procedural, wide physics, report-profile procedural, in the
proportions of the shipped model's rounds), walked ``passes`` times in orders drawn from ``(seed, k, pass)``;
its samples are augmented as epoch ``k * passes + pass``, so a resumed run sees exactly what an uninterrupted one
would have.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

STATE_FORMAT = "towel-campaign/1"
STATE_FILE = "state.pth"
WARMUP_STEPS = 100  # RMSprop's square average (alpha 0.99) settles in about 1 / (1 - 0.99) steps


class CampaignError(Exception):
    """A campaign state that cannot be read or resumed, or flags that contradict it: one line."""


@dataclass
class CampaignSettings:
    """Everything that shapes the stream of training steps; fixed when a campaign starts."""

    lr: float = 1e-4
    ema_decay: float = 0.998  # a horizon of about 500 steps (2,000 samples at batch 4)
    batch_size: int = 4
    seed: int = 0
    passes: int = 2  # walks through each chunk (different augmentations): halves the generation cost
    chunk_wide: int = 800
    chunk_physics: int = 100
    chunk_report: int = 100
    # the shipped model's augmentations (docs/results.md, the wide recipe)
    rotate: float = 180.0
    scale_aug: float = 0.3
    warp_aug: float = 0.04
    noise_aug: float = 0.03
    stack_loss: str = "all"
    target: str = "label"  # the heatmaps peak on the labels (tape centroids) or the cloth tips (``--target``)
    tuning_num: int = 60  # samples per tuning row
    tuning_rows: str = ""  # comma-separated benchmark row keys (empty: every row)
    # compute and samples already in the initial weights (the shipped model's rounds, docs/results.md)
    init_core_hours: float = 0.0
    init_samples: int = 0
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict) -> CampaignSettings:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise CampaignError(f"campaign settings hold unknown keys {unknown} (written by a newer version?)")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def chunk_size(self) -> int:
        return self.chunk_wide + self.chunk_physics + self.chunk_report


@dataclass
class Position:
    """Where the stream stands: chunk, pass through it, and samples of that pass already trained on."""

    chunk: int = 0
    pass_: int = 0
    offset: int = 0

    def advance(self, n: int, chunk_size: int, passes: int) -> Position:
        """The position after ``n`` more samples (a step never spans two passes: see :func:`next_batch`)."""
        offset = self.offset + n
        if offset < chunk_size:
            return Position(self.chunk, self.pass_, offset)
        if self.pass_ + 1 < passes:
            return Position(self.chunk, self.pass_ + 1, 0)
        return Position(self.chunk + 1, 0, 0)

    def epoch(self, passes: int) -> int:
        """The augmentation epoch of this pass (augmentation is seeded by seed, epoch and sample)."""
        return self.chunk * passes + self.pass_


def pass_order(chunk_size: int, seed: int, chunk: int, pass_: int) -> np.ndarray:
    """The order in which one pass visits a chunk's samples."""
    return np.random.default_rng([seed, chunk, pass_]).permutation(chunk_size)


def next_batch(pos: Position, chunk_size: int, batch: int, seed: int) -> list[int]:
    """The sample indices of the step at ``pos``: the next ``batch`` of the pass's order, fewer at its end."""
    order = pass_order(chunk_size, seed, pos.chunk, pos.pass_)
    return [int(i) for i in order[pos.offset:pos.offset + batch]]


def warmup_lr(step_in_run: int, lr: float, warmup: int = WARMUP_STEPS) -> float:
    """Linear warm-up over a run's first ``warmup`` steps (the optimizer state starts empty each run)."""
    if warmup <= 0:
        return lr
    return lr * min(1.0, (step_in_run + 1) / warmup)


@torch.no_grad()
def ema_update(ema: dict[str, torch.Tensor], model: torch.nn.Module, decay: float) -> None:
    """``ema <- decay * ema + (1 - decay) * weights`` for parameters; buffers (BatchNorm's statistics, counters)
    are copied, as the average's BatchNorm must describe the activations of the weights it is used with."""
    params = dict(model.named_parameters())
    for name, value in model.state_dict().items():
        if name in params:
            ema[name].mul_(decay).add_(params[name].detach().float(), alpha=1.0 - decay)
        else:
            ema[name].copy_(value)


def pack(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """float16 for floating tensors: half the bytes of a commit. The weights' scale (|w| < 65504) fits, and a run
    rounds them once when it saves, a relative change of at most 2^-11."""
    return {k: v.detach().to(torch.float16) if v.is_floating_point() else v.detach().clone()
            for k, v in state_dict.items()}


def unpack(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}


def train_step(model: torch.nn.Module, opt: torch.optim.Optimizer, batch: dict, mem: torch.memory_format,
               precision: str, stack_loss: str = "all") -> float:
    """One optimizer step on a collated batch; the campaign's loop and the benchmark's throughput row run this.

    Unlike :func:`utils.training.epoch.train_one_epoch` it scores no peaks on the training batch: the campaign
    reads its progress from the tuning sets, not from augmented training images.
    """
    from utils.runtime import autocast
    from utils.training.epoch import heatmap_loss

    x = batch["image"].contiguous(memory_format=mem)
    with autocast(precision, torch.device("cpu")):
        outputs = model(x)
    loss = heatmap_loss(outputs, batch["target"], stack_loss)
    value = loss.detach().float().clone()
    if isinstance(model, torch.nn.parallel.DistributedDataParallel):
        # every rank must take the same branch (a rank that raised would leave the others waiting in backward),
        # and the loss worth logging is the whole batch's
        torch.distributed.all_reduce(value)
        value /= torch.distributed.get_world_size()
    if not torch.isfinite(value):
        raise FloatingPointError(f"training loss became {value.item()}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return value.item()
