"""The training run: epochs, per-epoch evaluation, log lines, TensorBoard and checkpoints."""

from __future__ import annotations

import math
import random
import time
from pathlib import Path

import numpy as np
import torch

from models.hourglass import load_pretrained
from utils.checkpoint import CheckpointError, load_model_state, read_checkpoint, save_checkpoint
from utils.config import Config
from utils.engine import EvalSettings, evaluate, train_one_epoch
from utils.metrics import format_report_line, precisions
from utils.runtime import memory_format, needs_grad_scaler, pick_device, resolve_precision
from utils.setup import apply_checkpoint_config, make_dataset, make_loader, model_from_config


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def best_score(summary: dict) -> float:
    """Validation score that selects best_ckpt: mean of recall and 1-precision (NaN counts as 0)."""
    r, p1 = summary.get("recall", math.nan), summary.get("precision1", math.nan)
    return (0.0 if math.isnan(r) else r) / 2 + (0.0 if math.isnan(p1) else p1) / 2


def train_log_lines(epoch: int, m: dict) -> str:
    """The original's training log (one epoch)."""
    p = ", ".join(f"{v:.3f}" for v in precisions(m))
    return (f"Epoch: [{epoch}] [{m['samples']}/{m['samples']}] Loss.avg: {m['loss']:.4f}\t"
            f"Recall(%): {m['recall']:.3f}\nPrecision num. corners (%): ({p})")


class CheckpointWriter:
    """Writes this run's checkpoints; a file left by another run is renamed aside, never lost."""

    def __init__(self, ckpt_dir: str, keep: int):
        self.dir = Path(ckpt_dir)
        self.keep = keep
        self.mine: set[Path] = set()
        self.periodic: list[Path] = []

    def _claim(self, path: Path) -> None:
        if path in self.mine or not path.exists():
            self.mine.add(path)
            return
        k = 1
        while (aside := path.with_name(f"{path.stem}.prev{k}{path.suffix}")).exists():
            k += 1
        path.rename(aside)
        print(f"note: {path} was left by an earlier run; kept it as {aside}")
        self.mine.add(path)

    def save(self, name: str, payload: dict, periodic: bool = False) -> Path:
        path = self.dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        self._claim(path)
        save_checkpoint(path, payload)
        if periodic:
            self.periodic.append(path)
            while self.keep > 0 and len(self.periodic) > self.keep:
                old = self.periodic.pop(0)
                if old.exists():
                    old.unlink()
        return path


def make_payload(epoch: int, model, optimizer, scheduler, scaler, cfg: Config, loss: float, best: float,
                 history: list) -> dict:
    return {
        "epoch": epoch,
        "model_state_dict": model.state_dict(),
        "optimizer_state_dict": optimizer.state_dict(),
        "scheduler_state_dict": scheduler.state_dict(),
        "scaler_state_dict": scaler.state_dict() if scaler is not None else None,
        "loss": loss,
        "best_score": best,
        "history": history,
        "torch_rng_state": torch.get_rng_state(),
        "model_config": cfg.model_config(),
        "data_config": cfg.data_config(),
        "config": cfg.to_dict(),
    }


class TensorBoard:
    """Optional TensorBoard writer; a failure to write stops the run with a clear error."""

    def __init__(self, log_dir: str, enabled: bool):
        self.w = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.w = SummaryWriter(log_dir=log_dir)

    def scalars(self, split: str, m: dict, epoch: int) -> None:
        if self.w is None:
            return
        self.w.add_scalar(f"loss/{split}", m["loss"], epoch)
        self.w.add_scalar(f"recall/{split}", m["recall"], epoch)
        for n, v in enumerate(precisions(m), start=1):
            self.w.add_scalar(f"precision{n}/{split}", v, epoch)

    def histograms(self, model, epoch: int) -> None:
        if self.w is None:
            return
        for name, p in model.named_parameters():
            self.w.add_histogram(f"param/{name}", p.detach().float().cpu(), epoch)
            if p.grad is not None:
                self.w.add_histogram(f"grad/{name}", p.grad.detach().float().cpu(), epoch)

    def images(self, x: np.ndarray, target: np.ndarray, pred: np.ndarray, epoch: int) -> None:
        if self.w is None:
            return
        from utils.visualize import input_preview

        self.w.add_image("input", input_preview(x)[None], epoch)
        self.w.add_image("target", np.clip(target, 0, 1)[None], epoch)
        self.w.add_image("prediction", np.clip(pred, 0, 1)[None], epoch)

    def flush(self) -> None:
        if self.w is not None:
            self.w.flush()

    def close(self) -> None:
        if self.w is not None:
            self.w.close()


def fit(cfg: Config, given: set[str], keep_ckpts: int = 5, show_progress: bool = True,
        stop_after: int | None = None) -> dict:
    """Train per ``cfg``; return the history and the best validation metrics.

    ``stop_after`` ends the run after that many epochs of this process (for tests).
    """
    device = pick_device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    ckpt = None
    if cfg.ckpt:
        ckpt = read_checkpoint(cfg.ckpt)
        apply_checkpoint_config(cfg, cfg.ckpt, ckpt, given)
    seed_everything(cfg.seed)
    train_ds = make_dataset(cfg, "train", train=True)
    val_ds = make_dataset(cfg, "val", train=False)
    model = model_from_config(cfg)
    if cfg.pretrained and ckpt is None:
        missing = load_pretrained(model, cfg.pretrained)
        print(f"loaded MPII weights from {cfg.pretrained} ({len(missing)} tensors left at initialisation)")
    mem = memory_format(precision, device)
    model = model.to(device).to(memory_format=mem)
    optimizer = torch.optim.RMSprop(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    scaler = torch.amp.GradScaler("cuda") if needs_grad_scaler(precision, device) else None
    start, best, history = 0, -math.inf, []
    if ckpt is not None:
        if "model_state_dict" not in ckpt:
            raise CheckpointError(f"{cfg.ckpt}: checkpoint has no model_state_dict")
        load_model_state(model, cfg.ckpt, ckpt["model_state_dict"])
        if not cfg.finetune:
            try:
                optimizer.load_state_dict(ckpt["optimizer_state_dict"])
                scheduler.load_state_dict(ckpt["scheduler_state_dict"])
                if scaler is not None and ckpt.get("scaler_state_dict"):
                    scaler.load_state_dict(ckpt["scaler_state_dict"])
            except (KeyError, ValueError) as e:
                raise CheckpointError(f"{cfg.ckpt}: cannot resume the optimizer/schedule ({e}); "
                                      f"use --finetune True to start from its weights only") from e
            start = int(ckpt["epoch"]) + 1
            best = float(ckpt.get("best_score", -math.inf))
            history = list(ckpt.get("history", []))
            if isinstance(ckpt.get("torch_rng_state"), torch.Tensor):
                torch.set_rng_state(ckpt["torch_rng_state"])
            print(f"resuming from {cfg.ckpt} at epoch {start}")
        else:
            print(f"fine-tuning from the weights of {cfg.ckpt} with a fresh optimizer")
    ev = EvalSettings(cfg.min_distance, cfg.peak_threshold, cfg.match_px)
    writer = CheckpointWriter(cfg.ckpt_dir, keep_ckpts)
    tb = TensorBoard(cfg.log_dir, enabled=bool(cfg.log_dir))
    shuffle_gen = torch.Generator()
    val_loader = make_loader(val_ds, cfg, shuffle=False, device=device)
    print(f"training on {len(train_ds)} samples, validating on {len(val_ds)}; device {device}, "
          f"precision {precision}, input {cfg.input_size}px, channels {cfg.channels}")
    done = 0
    try:
        for epoch in range(start, cfg.num_epochs):
            t0 = time.time()
            train_ds.set_epoch(epoch)
            shuffle_gen.manual_seed(cfg.seed * 1_000_003 + epoch)
            loader = make_loader(train_ds, cfg, shuffle=True, device=device, generator=shuffle_gen)
            tm = train_one_epoch(model, loader, optimizer, device, precision, cfg.stack_loss, ev, epoch,
                                 scaler=scaler, mem_format=mem, show_progress=show_progress)
            scheduler.step()
            vres = evaluate(model, val_loader, device, precision, cfg.stack_loss, ev,
                            show_progress=show_progress, mem_format=mem, desc="val")
            vm = vres.summary
            print(train_log_lines(epoch, tm))
            print(format_report_line(vm))
            score = best_score(vm)
            row = {"epoch": epoch, "train_loss": tm["loss"], "val_loss": vm["loss"], "lr": scheduler.get_last_lr()[0],
                   "seconds": time.time() - t0, **{f"train_{k}": tm[k] for k in ("recall", "precision1",
                                                                                 "precision2", "precision3",
                                                                                 "precision4")},
                   **{f"val_{k}": vm[k] for k in ("recall", "precision1", "precision2", "precision3",
                                                 "precision4")}}
            history.append(row)
            tb.scalars("train", tm, epoch)
            tb.scalars("val", vm, epoch)
            tb.histograms(model, epoch)
            if cfg.log_images and len(val_ds):
                _log_example(tb, model, val_ds, device, precision, mem, epoch)
            tb.flush()
            improved = score > best
            best = max(best, score)
            payload = make_payload(epoch, model, optimizer, scheduler, scaler, cfg, tm["loss"], best, history)
            path = writer.save(f"hg_ckpt_{epoch}.pth", payload, periodic=True)
            if improved:
                writer.save("best_ckpt/model.pth", payload)
                print(f"saved {path} and best_ckpt/model.pth (val score {score:.3f})")
            done += 1
            if stop_after is not None and done >= stop_after:
                break
    finally:
        tb.close()
    return {"history": history, "best_score": best}


@torch.no_grad()
def _log_example(tb: TensorBoard, model, ds, device, precision, mem, epoch: int) -> None:
    from utils.runtime import autocast

    model.eval()
    s = ds[0]
    x = s["image"][None].to(device).contiguous(memory_format=mem)
    with autocast(precision, device):
        pred = model(x)[-1].float().cpu()[0, 0].numpy()
    tb.images(s["image"].numpy(), s["target"][0].numpy(), pred, epoch)
