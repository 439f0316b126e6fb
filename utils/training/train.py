"""The training run: epochs, per-epoch evaluation, log lines, TensorBoard and checkpoints."""

from __future__ import annotations

import functools
import math
import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from data.files.atomic import remove_stale_temps
from data.files.layout import natural_key
from utils.builders import (
    apply_checkpoint_config,
    check_sizes,
    load_pretrained_file,
    make_dataset,
    make_loader,
    model_from_config,
    override_schedule,
    restore_training_settings,
)
from utils.checkpoint import CheckpointError, load_model_state, read_checkpoint, save_checkpoint
from utils.config import Config, ConfigError
from utils.heatmaps.tip import checkpoint_tape_mm
from utils.metrics.f1 import f1_at, format_f1_line
from utils.metrics.report import format_report_line, precisions
from utils.runtime import emulated_bf16_warning, memory_format, needs_grad_scaler, pick_device, resolve_precision
from utils.training import distributed as ddp
from utils.training.epoch import EvalSettings, dataset_settings, evaluate, train_one_epoch
from utils.training.sampling import EpochSubsetSampler


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def best_score(summary: dict) -> float:
    """Validation score that selects best_ckpt: mean of recall and 1-precision (NaN counts as 0)."""
    r, p1 = summary.get("recall", math.nan), summary.get("precision1", math.nan)
    return (0.0 if math.isnan(r) else r) / 2 + (0.0 if math.isnan(p1) else p1) / 2


def should_stop_for_time(elapsed_s: float, longest_epoch_s: float, limit_min: float) -> bool:
    """True when one more epoch as long as the longest so far would end past ``limit_min`` (0: never)."""
    return limit_min > 0 and elapsed_s + longest_epoch_s > limit_min * 60.0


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
        self.pending: tuple[dict, bool] | None = None  # an epoch whose files are being written
        self.last: Path | None = None  # newest complete periodic checkpoint of this run
        for d in (self.dir, self.dir / "best_ckpt"):
            remove_stale_temps(d)  # temp files of killed runs; the checkpoints themselves are whole

    def adopt(self, resumed_from: str, start: int) -> None:
        """Resuming from this folder: its checkpoints before ``start`` and best_ckpt count as this run's."""
        if Path(resumed_from).resolve().parent not in (self.dir.resolve(), (self.dir / "best_ckpt").resolve()):
            return
        found = []
        for p in self.dir.glob("hg_ckpt_*.pth"):
            e = p.stem[len("hg_ckpt_"):]
            if e.isdigit() and int(e) < start:
                found.append((int(e), p))
        self.periodic = [p for _, p in sorted(found)]
        self.mine.update(self.periodic)
        self.mine.add(self.dir / "best_ckpt" / "model.pth")
        self.last = self.periodic[-1] if self.periodic else Path(resumed_from)

    def save_epoch(self, payload: dict, improved: bool) -> Path:
        """Write an epoch's checkpoint, best_ckpt first: a crash between the two then redoes the epoch."""
        self.pending = (payload, improved)
        try:
            if improved:
                self.save("best_ckpt/model.pth", payload)
            path = self.save(f"hg_ckpt_{payload['epoch']}.pth", payload, periodic=True)
        except OSError as e:
            keep = f"; {self.last} is intact" if self.last else ""
            raise OSError(f"checkpoint of epoch {payload['epoch']} could not be written ({e}){keep}") from e
        self.pending, self.last = None, path
        return path

    def save_on_interrupt(self, resumed_from: str) -> None:
        """Ctrl-C: finish the last completed epoch's checkpoint if it was being written, and say where it is."""
        try:  # a second Ctrl-C must not cut this write short (only the main thread may set handlers)
            old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:
            old = None
        try:
            if self.pending is not None:
                self.save_epoch(*self.pending)
            if self.last is not None:
                print(f"interrupted: the last completed epoch is saved in {self.last}; "
                      f"resume with --ckpt {self.last}", file=sys.stderr)
            elif resumed_from:
                print(f"interrupted before an epoch completed; resume again with --ckpt {resumed_from}",
                      file=sys.stderr)
            else:
                print("interrupted before the first epoch completed; no checkpoint written", file=sys.stderr)
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)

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


def _tb_guard(fn):
    """TensorBoard method wrapper: skip when off or broken; keep the first failure in ``self.error``."""

    @functools.wraps(fn)
    def call(self, *args, **kwargs):
        if self.w is None or self.error is not None:
            return None
        try:
            self.check_alive()  # before queueing: a write into a removed folder fails in a thread
            return fn(self, *args, **kwargs)
        except Exception as e:  # the async event writer re-raises its thread's error here
            self.error = e
            return None

    return call


def _quiet_writer_threads() -> None:
    """Keep the event writer thread's traceback off stderr: its error is re-raised (and reported) in fit."""
    from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread

    previous = threading.excepthook
    if getattr(previous, "_corners_quiet", False):
        return

    def hook(args):
        if not isinstance(args.thread, _AsyncWriterThread):
            previous(args)

    hook._corners_quiet = True
    threading.excepthook = hook


class TensorBoard:
    """Optional TensorBoard writer; a failure to write stops the run with a clear error.

    A write failure (disk full, log folder removed) is kept in ``error`` and the writer goes quiet;
    ``fit`` saves the epoch's checkpoint first, then stops with that error.
    """

    def __init__(self, log_dir: str, enabled: bool):
        self.w = None
        self.log_dir = log_dir
        self.error: Exception | None = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            try:
                self.w = SummaryWriter(log_dir=log_dir)
            except Exception as e:  # tensorboard's gfile raises its own types
                raise OSError(f"cannot create the TensorBoard log in {log_dir} ({e})") from e
            _quiet_writer_threads()

    @_tb_guard
    def scalars(self, split: str, m: dict, epoch: int) -> None:
        if self.w is None:
            return
        self.w.add_scalar(f"loss/{split}", m["loss"], epoch)
        self.w.add_scalar(f"recall/{split}", m["recall"], epoch)
        for n, v in enumerate(precisions(m), start=1):
            self.w.add_scalar(f"precision{n}/{split}", v, epoch)

    @_tb_guard
    def histograms(self, model, epoch: int) -> None:
        if self.w is None:
            return
        for name, p in model.named_parameters():
            self.w.add_histogram(f"param/{name}", p.detach().float().cpu(), epoch)
            if p.grad is not None:
                self.w.add_histogram(f"grad/{name}", p.grad.detach().float().cpu(), epoch)

    @_tb_guard
    def images(self, x: np.ndarray, target: np.ndarray, pred: np.ndarray, epoch: int) -> None:
        if self.w is None:
            return
        from utils.visualize import input_preview

        self.w.add_image("input", input_preview(x)[None], epoch)
        self.w.add_image("target", np.clip(target, 0, 1)[None], epoch)
        self.w.add_image("prediction", np.clip(pred, 0, 1)[None], epoch)

    @_tb_guard
    def flush(self) -> None:
        if self.w is not None:
            self.w.flush()
            self.check_alive()

    def check_alive(self) -> None:
        """Raise if the log folder or event file was removed: writes there would be lost or fail later."""
        event_file = getattr(getattr(self.w.file_writer, "event_writer", None), "_file_name", None)
        if not Path(self.log_dir).is_dir() or (event_file and not Path(os.fsdecode(event_file)).exists()):
            raise OSError(f"the TensorBoard log {os.fsdecode(event_file or self.log_dir)} was removed during the run")

    def close(self) -> None:
        if self.w is not None:
            try:
                self.w.close()
            except Exception:  # a broken writer was already reported; do not mask that error
                pass


def fit(cfg: Config, given: set[str], keep_ckpts: int = 5, show_progress: bool = True,
        stop_after: int | None = None) -> dict:
    """Train per ``cfg``; return the history and the best validation metrics.

    ``stop_after`` ends the run after that many epochs of this process (for tests).
    """
    t_start = time.time()  # --time_limit counts the datasets' and model's setup too, not only the epochs
    ckpt, origin = None, {}
    if cfg.train.finetune and not cfg.run.ckpt:
        raise ConfigError("--finetune True needs --ckpt (the checkpoint whose weights it starts from)")
    if cfg.train.finetune:
        best = Path(cfg.train.ckpt_dir) / "best_ckpt" / "model.pth"
        if best.exists() and best.resolve() == Path(cfg.run.ckpt).resolve():
            other = "checkpoints/mine"
            if Path(other).resolve() == Path(cfg.train.ckpt_dir).resolve():
                other = f"{Path(cfg.train.ckpt_dir)}-finetuned"
            raise ConfigError(f"fine-tuning {cfg.run.ckpt} would put this run's best checkpoint in its place "
                              f"(--ckpt_dir {cfg.train.ckpt_dir}; it would be kept aside as model.prev1.pth); pass "
                              f"a --ckpt_dir of its own, e.g. --ckpt_dir {other}")
    if cfg.run.ckpt:
        ckpt = read_checkpoint(cfg.run.ckpt)
        apply_checkpoint_config(cfg, cfg.run.ckpt, ckpt, given)
        if not cfg.train.finetune:  # resuming continues the checkpoint's run: all its training settings
            origin = restore_training_settings(cfg, cfg.run.ckpt, ckpt, given)
    check_sizes(cfg, origin)  # after the checkpoint's settings are in: they decide the sizes
    device = pick_device(cfg.run.device)
    # under torchrun: join the process group; only rank 0 prints, logs and writes checkpoints
    dctx, device = ddp.init_distributed(device)
    show_progress = show_progress and dctx.is_main
    precision = resolve_precision(cfg.run.precision, device)
    if dctx.is_main and (note := emulated_bf16_warning(precision, device)):
        print(note, file=sys.stderr)
    seed_everything(cfg.train.seed)
    train_ds = make_dataset(cfg, "train", train=True)
    val_ds = make_dataset(cfg, "val", train=False)
    model = model_from_config(cfg)
    if cfg.model.pretrained and ckpt is None:
        missing = load_pretrained_file(model, cfg.model.pretrained)
        print(f"loaded MPII weights from {cfg.model.pretrained} ({len(missing)} tensors left at initialisation)")
    mem = memory_format(precision, device)
    model = model.to(device).to(memory_format=mem)
    optimizer = torch.optim.RMSprop(model.parameters(), lr=cfg.train.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.train.lr_step, gamma=cfg.train.lr_gamma)
    scaler = torch.amp.GradScaler("cuda") if needs_grad_scaler(precision, device) else None
    start, best, history = 0, -math.inf, []
    if ckpt is not None:
        if "model_state_dict" not in ckpt:
            raise CheckpointError(f"{cfg.run.ckpt}: checkpoint has no model_state_dict")
        load_model_state(model, cfg.run.ckpt, ckpt["model_state_dict"])
        if not cfg.train.finetune:
            try:
                optimizer.load_state_dict(ckpt["optimizer_state_dict"])
                scheduler.load_state_dict(ckpt["scheduler_state_dict"])
                if scaler is not None and ckpt.get("scaler_state_dict"):
                    scaler.load_state_dict(ckpt["scaler_state_dict"])
            except (KeyError, ValueError) as e:
                raise CheckpointError(f"{cfg.run.ckpt}: cannot resume the optimizer/schedule ({e}); "
                                      f"use --finetune True to start from its weights only") from e
            override_schedule(optimizer, scheduler, cfg, given)
            start = int(ckpt["epoch"]) + 1
            best = float(ckpt.get("best_score", -math.inf))
            history = list(ckpt.get("history", []))
            if isinstance(ckpt.get("torch_rng_state"), torch.Tensor):
                torch.set_rng_state(ckpt["torch_rng_state"])
            print(f"resuming from {cfg.run.ckpt} at epoch {start}")
            if start >= cfg.train.num_epochs:
                print(f"note: the run's last epoch (--num_epochs {cfg.train.num_epochs}) is done; nothing to train "
                      f"(give a larger --num_epochs to continue)")
        else:
            print(f"fine-tuning from the weights of {cfg.run.ckpt} with a fresh optimizer")
    if not cfg.data.skip_bad and start < cfg.train.num_epochs:
        # (--skip_bad read every sample already) a broken validation file fails now, not after an epoch
        val_ds.verify(progress=show_progress and len(val_ds) > 200, desc="checking")
    # a --target tip model's peaks are scored against the labels: moved in by the tapes' inset, as evaluation does
    ev = dataset_settings(EvalSettings.of(cfg), val_ds, checkpoint_tape_mm({"target": cfg.data.target}),
                          cfg.eval.tape_size)
    # `net` trains (DDP when several processes); `model` is the bare module that is saved and evaluated
    net = ddp.wrap_model(model, dctx, device)
    writer = CheckpointWriter(cfg.train.ckpt_dir, keep_ckpts)
    if ckpt is not None and not cfg.train.finetune:
        writer.adopt(cfg.run.ckpt, start)
    elif dctx.is_main and (others := sorted(writer.dir.glob("hg_ckpt_*.pth"), key=lambda p: natural_key(p.name))):
        print(f"note: {writer.dir} holds {len(others)} checkpoint(s) of another run ({others[0].name} .. "
              f"{others[-1].name}); this run writes beside them, a file of the same name kept aside as .prevN "
              f"(use a new --ckpt_dir to keep runs apart)")
    tb = TensorBoard(cfg.train.log_dir, enabled=bool(cfg.train.log_dir) and dctx.is_main)
    shuffle_gen = torch.Generator()
    dist_sampler = ddp.train_sampler(train_ds, dctx, cfg.train.seed)
    val_loader = make_loader(val_ds, cfg, shuffle=False, device=device, sampler=ddp.eval_sampler(val_ds, dctx))
    print(f"training on {len(train_ds)} samples, validating on {len(val_ds)}; device {device}, "
          f"precision {precision}, input {cfg.data.input_size}px, channels {cfg.data.channels}")
    done, longest = 0, 0.0
    try:
        for epoch in range(start, cfg.train.num_epochs):
            t0 = time.time()
            train_ds.set_epoch(epoch)
            shuffle_gen.manual_seed(cfg.train.seed * 1_000_003 + epoch)
            if dist_sampler is not None:
                dist_sampler.set_epoch(epoch)
            sampler = dist_sampler
            if sampler is None and 0 < cfg.train.epoch_samples < len(train_ds):
                sampler = EpochSubsetSampler(len(train_ds), cfg.train.epoch_samples, epoch, cfg.train.seed)
            loader = make_loader(train_ds, cfg, shuffle=True, device=device, generator=shuffle_gen,
                                 sampler=sampler, train=True)
            tm = train_one_epoch(net, loader, optimizer, device, precision, cfg.train.stack_loss, ev, epoch,
                                 scaler=scaler, mem_format=mem, show_progress=show_progress,
                                 keep_scores=dctx.enabled)
            tm = ddp.reduce_summary(tm, tm.pop("scores", []), dctx)
            scheduler.step()
            vres = evaluate(model, val_loader, device, precision, cfg.train.stack_loss, ev,
                            show_progress=show_progress, mem_format=mem, desc="val")
            vm = vres.summary = ddp.reduce_summary(vres.summary, vres.scores, dctx)
            if dctx.enabled:  # every process's validation images, for the F1 line
                vres.peaks, vres.corners = ddp.gather_list(vres.peaks, dctx), ddp.gather_list(vres.corners, dctx)
            print(train_log_lines(epoch, tm))
            print(format_report_line(vm))
            ev_cfg = cfg.eval
            print(format_f1_line(f1_at(vres.peaks, vres.corners, ev_cfg.threshold, ev_cfg.f1_px), ev_cfg.f1_px))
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
            if cfg.train.log_images and len(val_ds):
                _log_example(tb, model, val_ds, device, precision, mem, epoch)
            tb.flush()
            improved = score > best
            best = max(best, score)
            payload = make_payload(epoch, model, optimizer, scheduler, scaler, cfg, tm["loss"], best, history)
            path = writer.save_epoch(payload, improved) if dctx.is_main else None
            if improved and dctx.is_main:
                print(f"saved {path} and {writer.dir / 'best_ckpt' / 'model.pth'} (val score {score:.3f})")
            if tb.error is not None:  # stop rather than train on without logs; this epoch is saved
                raise OSError(f"TensorBoard logging to {cfg.train.log_dir} failed at epoch {epoch} ({tb.error}); "
                              f"stopped after saving {path}; resume with --ckpt {path}")
            done += 1
            if stop_after is not None and done >= stop_after:
                break
            longest = max(longest, time.time() - t0)
            stop = should_stop_for_time(time.time() - t_start, longest, cfg.train.time_limit)
            if epoch + 1 < cfg.train.num_epochs and ddp.rank0_decides(stop, dctx):
                print(f"time limit: stopping after epoch {epoch} ({(time.time() - t_start) / 60:.1f} of "
                      f"{cfg.train.time_limit:g} min used, the longest epoch took {longest / 60:.1f} min); "
                      f"resume with --ckpt {path if dctx.is_main else ''}".rstrip())
                break
    except KeyboardInterrupt:
        if dctx.is_main:
            writer.save_on_interrupt(cfg.run.ckpt)
        raise
    finally:
        tb.close()
        ddp.cleanup_distributed()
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
