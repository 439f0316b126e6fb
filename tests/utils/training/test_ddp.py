"""Training with two gloo processes under torchrun equals one process taking the same steps.

What is exactly comparable: DDP with per-process batch 1 on 2 processes averages the
gradients of two single-sample forward passes, each normalised by its own BatchNorm
statistics. A single process with batch 2 would normalise over both samples and is NOT
the same computation. The single-process equivalent is gradient accumulation over the
same two micro-batches of 1 (global batch 2), which this test runs as the reference.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.data.distributed import DistributedSampler

from tests.helpers.cli import ROOT
from utils.builders import make_dataset, model_from_config
from utils.checkpoint import read_checkpoint
from utils.config import parse_config
from utils.training.epoch import heatmap_loss
from utils.training.train import fit, seed_everything

N_TRAIN = 4


def _args(data: Path, ck: Path, epochs: int, ckpt: str = "") -> list[str]:
    a = ["--data_dir", str(data), "--ckpt_dir", str(ck), "--log_dir", "", "--log_images", "False",
         "--input_size", "128", "--features", "16", "--stacks", "2", "--batch_size", "1",
         "--num_epochs", str(epochs), "--precision", "fp32", "--device", "cpu", "--workers", "0", "--seed", "3"]
    return a + (["--ckpt", ckpt] if ckpt else [])


def _torchrun(args: list[str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "main.py"), *args]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # only rank 0 prints the epoch's log line
    assert r.stdout.count("Loss.avg") == 1, r.stdout


def _reference_epoch(args: list[str]) -> tuple[float, dict]:
    """One process, one epoch: each step accumulates the gradients of 2 micro-batches of 1."""
    cfg, _ = parse_config(args)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same kernels' summation order as the 1-thread workers
    try:
        seed_everything(cfg.train.seed)
        ds = make_dataset(cfg, "train", train=True)
        model = model_from_config(cfg)
        opt = torch.optim.RMSprop(model.parameters(), lr=cfg.train.lr)
        ds.set_epoch(0)
        sampler = DistributedSampler(ds, num_replicas=1, rank=0, shuffle=True, seed=cfg.train.seed)
        sampler.set_epoch(0)
        order = list(sampler)  # the permutation the 2 ranks split as order[0::2], order[1::2]
        model.train()
        losses = []
        for k in range(0, len(order), 2):
            opt.zero_grad(set_to_none=True)
            for i in order[k:k + 2]:
                s = ds[i]
                loss = heatmap_loss(model(s["image"][None]), s["target"][None], cfg.train.stack_loss)
                (loss / 2).backward()  # DDP averages over the 2 processes
                losses.append(loss.item())
            opt.step()
    finally:
        torch.set_num_threads(threads)
    return sum(losses) / len(losses), {k: v.detach().clone() for k, v in model.named_parameters()}


def test_two_processes_match_one_and_checkpoints_move_between_them(tmp_path: Path, tiny_dataset) -> None:
    data = tiny_dataset(n_train=N_TRAIN, n_val=2, seed=5)
    ck = tmp_path / "ck"
    _torchrun(_args(data, ck, epochs=1))
    c0 = read_checkpoint(ck / "hg_ckpt_0.pth")
    assert not any(k.startswith("module.") for k in c0["model_state_dict"])  # loads without DDP

    loss, params = _reference_epoch(_args(data, ck, epochs=1))
    assert abs(c0["loss"] - loss) < 1e-5, (c0["loss"], loss)
    for name, p in params.items():
        assert torch.allclose(c0["model_state_dict"][name], p, atol=1e-5), name
    assert c0["history"][0]["train_loss"] == pytest.approx(loss, abs=1e-5)

    # 2 processes -> 1: resume the DDP checkpoint in this process
    cfg, given = parse_config(_args(data, ck, epochs=2, ckpt=str(ck / "hg_ckpt_0.pth")))
    out = fit(cfg, given, show_progress=False)
    assert [r["epoch"] for r in out["history"]] == [0, 1]
    # 1 -> 2 processes: resume the single-process checkpoint under torchrun
    _torchrun(_args(data, ck, epochs=3, ckpt=str(ck / "hg_ckpt_1.pth")))
    c2 = read_checkpoint(ck / "hg_ckpt_2.pth")
    assert c2["epoch"] == 2 and [r["epoch"] for r in c2["history"]] == [0, 1, 2]


def _decide(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    from utils.training.distributed import DistContext, rank0_decides

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        # each rank's own clock says otherwise: rank 0 would stop, rank 1 would go on
        got = rank0_decides(rank == 0, DistContext(rank, rank, 2))
        Path(out, f"rank{rank}").write_text(str(got))
    finally:
        dist.destroy_process_group()


def test_the_time_limit_decision_is_rank_0s_on_every_process(tmp_path: Path) -> None:
    import torch.multiprocessing as mp

    from utils.training.distributed import DistContext, rank0_decides

    assert rank0_decides(True, DistContext()) is True and rank0_decides(False, DistContext()) is False  # alone
    mp.spawn(_decide, args=(f"file://{tmp_path / 'rendezvous'}", str(tmp_path)), nprocs=2, join=True)
    # without the broadcast rank 1 would train on and wait forever in the next all-reduce
    assert [(tmp_path / f"rank{r}").read_text() for r in (0, 1)] == ["True", "True"]
