"""Epochs shorter than the training split: each epoch takes the next N samples of a shuffled order."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Sampler


def epoch_indices(total: int, per_epoch: int, epoch: int, seed: int) -> list[int]:
    """The samples of ``epoch`` when each takes ``per_epoch`` of ``total``.

    The epochs walk through a shuffled order of the whole split, ``per_epoch`` at a time, and a new order
    begins where one ends (order ``c`` is a permutation drawn from ``(seed, c)``): each pass through an order
    shows every sample once, an epoch repeats a sample only where it spans the end of one order and the
    start of the next (or when ``per_epoch`` > ``total``), and an epoch's samples depend only on its number
    (a resumed run draws the same ones).
    """
    if total <= 0 or per_epoch <= 0:
        return []
    start = epoch * per_epoch
    out: list[int] = []
    while len(out) < per_epoch:
        cycle, offset = divmod(start + len(out), total)
        order = np.random.default_rng([seed, cycle]).permutation(total)
        out.extend(int(i) for i in order[offset:offset + per_epoch - len(out)])
    return out


class EpochSubsetSampler(Sampler[int]):
    """:func:`epoch_indices` of one epoch, as a DataLoader sampler."""

    def __init__(self, total: int, per_epoch: int, epoch: int, seed: int):
        self.idx = epoch_indices(total, per_epoch, epoch, seed)

    def __iter__(self):
        return iter(self.idx)

    def __len__(self) -> int:
        return len(self.idx)
