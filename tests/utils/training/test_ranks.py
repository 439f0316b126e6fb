"""Several one-thread training processes: the batch split, the header, and a real two-process group whose averaged
step equals one process's step on the whole batch."""

from __future__ import annotations

import json
import resource
from pathlib import Path

import pytest
import torch

from utils.training import ranks


def test_shares_cover_the_batch_in_order():
    assert [ranks.share(4, 2, r) for r in (0, 1)] == [slice(0, 2), slice(2, 4)]
    # 5 over 3: sizes 2, 2, 1, contiguous
    assert [ranks.share(5, 3, r) for r in range(3)] == [slice(0, 2), slice(2, 4), slice(4, 5)]
    items = list(range(10))
    for world in (1, 2, 3, 4):
        parts = [items[ranks.share(len(items), world, r)] for r in range(world)]
        assert sum(parts, []) == items and max(map(len, parts)) - min(map(len, parts)) <= 1
    with pytest.raises(ValueError):
        ranks.share(4, 2, 2)


def test_header_round_trip():
    h = ranks.header(ranks.STEP, 7, 15, 2.5e-5, [999, 0, 31], 4)
    assert h.shape == (ranks.HEAD + 4,) and h.dtype == torch.float64
    assert ranks.read_header(h) == (ranks.STEP, 7, 15, 2.5e-5, [999, 0, 31])
    assert ranks.read_header(ranks.header(ranks.STOP, 0, 0, 0.0, [], 4))[4] == []
    with pytest.raises(ValueError):
        ranks.header(ranks.STEP, 0, 0, 0.0, [1, 2, 3], 2)


class LinearReplica:
    """A least-squares step on fixed data, the same on every rank; each records the indices it trained on and
    burns a known amount of its own CPU time per step (so the group's CPU accounting has something to count)."""

    BURN_S = 0.05

    def __init__(self, spec: dict) -> None:
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(8, 3, generator=g)
        self.y = torch.randn(8, 1, generator=g)
        with torch.random.fork_rng():
            torch.manual_seed(1)
            self.module = torch.nn.Linear(3, 1)
        if torch.distributed.is_initialized():
            self.model = torch.nn.parallel.DistributedDataParallel(self.module)
            self.rank = torch.distributed.get_rank()
        else:
            self.model, self.rank = self.module, 0
        self.opt = torch.optim.SGD(self.model.parameters(), lr=0.1)
        self.log = Path(spec["log"]) / f"rank{self.rank}.jsonl"

    def step(self, chunk: int, epoch: int, lr: float, indices: list[int]) -> float:
        with self.log.open("a") as f:
            f.write(json.dumps([chunk, epoch, lr, indices]) + "\n")
        for g in self.opt.param_groups:
            g["lr"] = lr
        loss = torch.nn.functional.mse_loss(self.model(self.x[indices]), self.y[indices])
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        t0 = ranks.own_cpu_seconds()
        while ranks.own_cpu_seconds() - t0 < self.BURN_S:
            pass
        return loss.item()


def _make(spec: dict) -> LinearReplica:
    return LinearReplica(spec)


@pytest.mark.skipif(not ranks.ranks_supported(), reason="needs torch.distributed (gloo) on a POSIX system")
def test_two_processes_take_the_step_of_one(tmp_path):
    batches = [[0, 5, 2, 7], [1, 3, 6, 4]]
    single = LinearReplica({"log": str(tmp_path)})  # before the group: a plain model, no process group
    for b in batches:
        single.step(0, 0, 0.1, b)
    (tmp_path / "rank0.jsonl").unlink()
    with ranks.Ranks(2, 4, _make, {"log": str(tmp_path)}) as group:
        replica = LinearReplica({"log": str(tmp_path)})
        for k, b in enumerate(batches):
            group.step(replica, 3, 11 + k, 0.1, b)
        cpu = group.sync_cpu()
        assert cpu >= len(batches) * LinearReplica.BURN_S  # the follower's own time, reported while it runs
        assert group.live_cpu() == cpu
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert group.closed and group.live_cpu() == 0.0 and not torch.distributed.is_initialized()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # joined, the follower's time is among the finished children's
    assert (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime) >= cpu * 0.9
    # the gradients of the two halves, averaged, are the gradient of the whole batch's mean loss
    for a, b in zip(replica.module.parameters(), single.module.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    logs = {r: [json.loads(s) for s in (tmp_path / f"rank{r}.jsonl").read_text().splitlines()] for r in (0, 1)}
    assert logs[0] == [[3, 11, 0.1, [0, 5]], [3, 12, 0.1, [1, 3]]]
    assert logs[1] == [[3, 11, 0.1, [2, 7]], [3, 12, 0.1, [6, 4]]]
