"""Several one-thread training processes on one CPU, driven step by step by the first (rank 0).

On the 2-core machines this project trains on, two processes of one thread each, averaging their gradients
(DistributedDataParallel over gloo), did more steps per second than one process of two threads
(results/campaign/throughput.md): a convolution's threads wait on each other many times a step, while two
processes only meet once, to add their gradients up.

Rank 0 decides everything (which samples, the learning rate, when to save or stop) and sends it to the others as
one small float64 tensor per step, the *header*: ``[command, chunk, epoch, lr, n, index_0 .. index_{n-1}]``. Each
rank then trains on its share of the ``n`` indices (:func:`share`), so the processes together take exactly the
step one process would take on the whole batch, except that BatchNorm normalises each share by its own statistics.
The followers report their CPU time when asked (:data:`SYNC`), so that the compute a run spent is counted even
while they are still running.
"""

from __future__ import annotations

import datetime
import os
import resource
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
import torch.distributed as dist

STEP, SYNC, STOP = 0.0, 1.0, 2.0
HEAD = 5  # command, chunk, epoch, lr, n
TIMEOUT = datetime.timedelta(minutes=30)  # a chunk is generated while the followers wait: minutes, not hours


def share(n: int, world: int, rank: int) -> slice:
    """The part of a batch of ``n`` that ``rank`` trains on: contiguous, sizes differing by at most one."""
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is not in a group of {world}")
    base, extra = divmod(n, world)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (1 if rank < extra else 0))


def header(command: float, chunk: int, epoch: int, lr: float, indices, size: int) -> torch.Tensor:
    """The tensor rank 0 broadcasts before each command (``size`` indices long, whatever the batch)."""
    idx = [int(i) for i in indices]
    if len(idx) > size:
        raise ValueError(f"a batch of {len(idx)} does not fit a header of {size} indices")
    h = torch.zeros(HEAD + size, dtype=torch.float64)
    h[:HEAD] = torch.tensor([command, chunk, epoch, lr, len(idx)], dtype=torch.float64)
    if idx:
        h[HEAD:HEAD + len(idx)] = torch.tensor(idx, dtype=torch.float64)
    return h


def read_header(h: torch.Tensor) -> tuple[float, int, int, float, list[int]]:
    command, chunk, epoch, lr, n = h[:HEAD].tolist()
    return command, int(chunk), int(epoch), float(lr), [int(i) for i in h[HEAD:HEAD + int(n)].tolist()]


def own_cpu_seconds() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    return s.ru_utime + s.ru_stime


def _follower(rank: int, world: int, store: str, size: int, make_replica: Callable, spec: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group; rank 0 stops us
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world, timeout=TIMEOUT)
    try:
        replica = make_replica(spec)
        h = torch.zeros(HEAD + size, dtype=torch.float64)
        while True:
            dist.broadcast(h, 0)
            command, chunk, epoch, lr, idx = read_header(h)
            if command == STEP:
                replica.step(chunk, epoch, lr, idx[share(len(idx), world, rank)])
            else:
                dist.all_reduce(torch.tensor([own_cpu_seconds()], dtype=torch.float64))
                if command == STOP:
                    break
    finally:
        dist.destroy_process_group()


class Ranks:
    """Rank 0's side: starts ``world - 1`` followers that each build ``make_replica(spec)`` (a picklable,
    importable callable; the replica's ``step(chunk, epoch, lr, indices) -> loss`` runs one share of a step), joins
    the group, and drives them. ``size``: the most indices a step carries."""

    def __init__(self, world: int, size: int, make_replica: Callable, spec: dict) -> None:
        import multiprocessing as mp

        if world < 2:
            raise ValueError(f"a group of {world} process needs no followers")
        self.world, self.size = world, size
        self._dir = tempfile.TemporaryDirectory(prefix="towel-ranks-")
        store = str(Path(self._dir.name) / "store")
        ctx = mp.get_context("spawn")  # forking would copy OpenMP's and OpenCV's thread-pool locks
        self.procs = [ctx.Process(target=_follower, args=(r, world, store, size, make_replica, spec), daemon=True,
                                  name=f"towel-rank{r}") for r in range(1, world)]
        for p in self.procs:
            p.start()
        dist.init_process_group("gloo", init_method=f"file://{store}", rank=0, world_size=world, timeout=TIMEOUT)
        self.follower_cpu = 0.0  # the followers' CPU seconds at the last sync (they are not finished children yet)
        self.closed = False

    def step(self, replica, chunk: int, epoch: int, lr: float, indices) -> float:
        dist.broadcast(header(STEP, chunk, epoch, lr, indices, self.size), 0)
        return replica.step(chunk, epoch, lr, list(indices)[share(len(indices), self.world, 0)])

    def sync_cpu(self, command: float = SYNC) -> float:
        """The followers' CPU seconds so far (their sum)."""
        dist.broadcast(header(command, 0, 0, 0.0, [], self.size), 0)
        t = torch.zeros(1, dtype=torch.float64)
        dist.all_reduce(t)
        self.follower_cpu = float(t.item())
        return self.follower_cpu

    def live_cpu(self) -> float:
        """What to add to this process's :func:`resource.getrusage` figures: the followers' last reported CPU while
        they run; nothing once they are joined (their time is then among the finished children's)."""
        return 0.0 if self.closed else self.follower_cpu

    def close(self) -> None:
        """Stop the followers and leave the group; safe to call twice. A follower that does not stop is killed."""
        if self.closed:
            return
        try:
            if all(p.is_alive() for p in self.procs):
                self.sync_cpu(STOP)
        finally:
            for p in self.procs:
                p.join(timeout=60)
                if p.is_alive():
                    p.kill()
                    p.join()
            self.closed = True
            if dist.is_initialized():
                dist.destroy_process_group()
            self._dir.cleanup()

    def __enter__(self) -> Ranks:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def ranks_supported() -> bool:
    return dist.is_available() and os.name == "posix"
