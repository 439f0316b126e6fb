"""A training campaign: many CPU runs, on whatever machine is lent, added up into one model and one curve.

``python -m utils.tools.campaign --minutes M [--init CKPT] [--state DIR] [--threads N]``

- The first run starts a campaign from ``--init`` (default the shipped model) and evaluates it: the curve's first
  point. Every later run resumes from ``DIR/state.pth`` (default ``checkpoints/campaign``: committed, under
  10 MB), so a campaign's state lives in git and any session goes on where the last one stopped.
- It trains until ``M`` minutes are used (an estimate of the closing evaluation kept back), on every core the
  machine lends (``--threads 0``), in bf16 where the CPU has native bf16 (fp32 master weights) and fp32
  elsewhere, on chunks of data generated as it goes from the campaign's seeds (``.cache/campaign``, never
  committed); every ``--save_every`` minutes and on Ctrl-C or SIGTERM it saves the state.
- It closes by evaluating the weights' moving average on the tuning sets (the benchmark's row definitions with
  seeds 80000 + row, used by no training or benchmark set) and the default dataset's validation split, and appends
  one line to ``results/campaign/curve.csv``; ``--plot`` redraws ``curve.png`` from it.
- ``--export PATH`` writes the state's averaged weights as a checkpoint that ``main.py`` and every tool read.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import io
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from data.synthetic.seeds import campaign_seed, tuning_seed
from utils.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from utils.training.campaign import (
    STATE_FILE,
    STATE_FORMAT,
    CampaignError,
    CampaignSettings,
    Position,
    ema_update,
    next_batch,
    pack,
    train_step,
    unpack,
    warmup_lr,
)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_STATE = ROOT / "checkpoints" / "campaign"
DEFAULT_WORK = ROOT / ".cache" / "campaign"
DEFAULT_TUNING = ROOT / ".cache" / "tuning"
DEFAULT_CURVE = ROOT / "results" / "campaign" / "curve.csv"
# what the shipped model (checkpoints/best_ckpt/model.pth at 5bf678d) had seen: docs/results.md. The first model
# (30 epochs of the default dataset's 312 samples) and the wide rounds (11 epochs of 7,272, then 6 of 10,272)
SHIPPED_CORE_HOURS = 3.5
SHIPPED_SAMPLES = 30 * 312 + 11 * 7272 + 6 * 10272
CURVE_FIELDS = ("date", "machine", "cpu_flags", "threads", "precision", "run_minutes", "core_hours", "samples_seen",
                "tuning_median_recall", "tuning_median_precision1", "tuning_worst_row", "tuning_worst_recall",
                "default_recall", "default_precision1", "weights", "commit", "tuning_sets")
EVAL_RESERVE_S = 300.0  # the closing evaluation's first estimate; later runs use the last one's measured time


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (generator workers)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def cpu_flags() -> str:
    """The flags that decide the training speed, among the CPU's."""
    from utils.runtime import cpu_info_field

    have = set((cpu_info_field("flags") or "").split())
    return " ".join(f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in have) or "-"


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# --- the state file -------------------------------------------------------------------------------------------
def save_state(path: Path, state: dict, model: torch.nn.Module, ema: dict) -> None:
    state = {**state, "weights": pack(model.state_dict()), "ema": pack(ema)}
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_state(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: torch raises many types
        raise CampaignError(f"{path}: not a readable campaign state ({' '.join(str(e).split())[:200]})") from e
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CampaignError(f"{path}: not a campaign state of format {STATE_FORMAT}")
    return state


def new_state(init: str, settings: CampaignSettings) -> dict:
    ckpt = read_checkpoint(init)
    for key in ("model_state_dict", "model_config", "data_config"):
        if key not in ckpt:
            raise CheckpointError(f"{init}: checkpoint has no {key}; a campaign starts from a trained model")
    return {"format": STATE_FORMAT, "settings": settings.to_dict(), "init": shown(init),
            "model_config": ckpt["model_config"], "data_config": {**ckpt["data_config"], "target": settings.target},
            "weights": pack(ckpt["model_state_dict"]), "ema": pack(ckpt["model_state_dict"]),
            "position": vars(Position()), "step": 0, "samples_seen": 0, "cpu_seconds": 0.0, "runs": [],
            "last_eval_s": EVAL_RESERVE_S}


def shown(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def checkpoint_payload(state: dict, weights: str = "ema") -> dict:
    """A checkpoint of the state's averaged (or raw) weights in fp32 that ``main.py`` evaluates or fine-tunes."""
    s = CampaignSettings.from_dict(state["settings"])
    cfg = {"train": {"batch_size": s.batch_size, "lr": s.lr, "seed": s.seed, "stack_loss": s.stack_loss},
           "data": {"rotate": s.rotate, "scale_aug": s.scale_aug, "warp_aug": s.warp_aug, "noise_aug": s.noise_aug}}
    return {"epoch": int(state["step"]), "model_state_dict": unpack(state[weights]),
            "model_config": state["model_config"], "data_config": {**state["data_config"], "target": s.target},
            "config": cfg,
            "history": [], "best_score": float("nan"), "loss": float("nan"),
            "campaign": {"samples_seen": total_samples(state), "core_hours": total_core_hours(state),
                         "weights": weights}}


def total_samples(state: dict) -> int:
    return int(state["settings"]["init_samples"]) + int(state["samples_seen"])


def total_core_hours(state: dict) -> float:
    return float(state["settings"]["init_core_hours"]) + float(state["cpu_seconds"]) / 3600.0


# --- the data -------------------------------------------------------------------------------------------------
def chunk_sets(settings: CampaignSettings, chunk: int) -> list[tuple[str, object]]:
    """Chunk ``chunk``'s generated sets: (folder name, generator parameters)."""
    from data.synthetic.generate import GenParams

    out = []
    for part, (name, num, engine, profile) in enumerate((("wide_proc", settings.chunk_wide, "procedural", "wide"),
                                                         ("wide_phys", settings.chunk_physics, "physics", "wide"),
                                                         ("rep_proc", settings.chunk_report, "procedural", "report"))):
        if num > 0:
            out.append((name, GenParams(num=num, seed=campaign_seed(chunk, part), engine=engine, profile=profile,
                                        val_fraction=0.0)))
    return out


def _complete(folder: Path, params) -> bool:
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("params") == json.loads(json.dumps(params.to_dict()))


def chunk_ready(work: Path, settings: CampaignSettings, chunk: int) -> bool:
    return all(_complete(work / f"chunk{chunk:05d}" / name, params) for name, params in chunk_sets(settings, chunk))


def chunk_folders(work: Path, settings: CampaignSettings, chunk: int) -> list[Path]:
    """The training folders of a chunk's sets, whether generated yet or not."""
    return [work / f"chunk{chunk:05d}" / name / "train_dataset" for name, _ in chunk_sets(settings, chunk)]


def ensure_chunk(work: Path, settings: CampaignSettings, chunk: int, workers: int) -> list[Path]:
    """The training folders of a chunk, generated now where they are not complete (an interrupted set resumes)."""
    from data.synthetic.generate import STATE_DIR, generate

    for name, params in chunk_sets(settings, chunk):
        folder = work / f"chunk{chunk:05d}" / name
        if not _complete(folder, params):
            resume = (folder / STATE_DIR / "run.json").is_file()
            print(f"campaign: generating chunk {chunk} {name} ({params.num} samples, seed {params.seed})", flush=True)
            generate(folder, params, workers=workers, force=not resume, resume=resume, progress=False)
    return chunk_folders(work, settings, chunk)


def drop_chunks_before(work: Path, chunk: int) -> None:
    """Chunks already trained on are never read again: their files go (the seeds make them again if needed)."""
    import shutil

    for d in work.glob("chunk*"):
        num = d.name[len("chunk"):]
        if num.isdigit() and int(num) < chunk:
            shutil.rmtree(d, ignore_errors=True)


def chunk_dataset(folders: list[Path], state: dict, settings: CampaignSettings):
    """The chunk's sets as one dataset, read with the checkpoint's preprocessing and the recipe's augmentations."""
    from torch.utils.data import ConcatDataset

    from data.samples.dataset import CornerDataset
    from utils.builders import data_config
    from utils.config import Config

    cfg = Config.of(**{**state["data_config"], "target": settings.target}, rotate=settings.rotate,
                    scale_aug=settings.scale_aug, warp_aug=settings.warp_aug, noise_aug=settings.noise_aug,
                    seed=settings.seed)
    parts = [CornerDataset(f, data_config(cfg, train=True)) for f in folders]
    return ConcatDataset(parts), parts


# --- a run ----------------------------------------------------------------------------------------------------
class Stop(Exception):
    pass


class Replica:
    """One training process's model, optimizer and data (every rank holds one): it trains on the share of a step
    it is given. In a group (``--procs``) the model is wrapped in DistributedDataParallel, which starts every rank
    from rank 0's weights and averages the gradients."""

    def __init__(self, spec: dict) -> None:
        from utils.builders import model_from_dict

        self.settings = CampaignSettings.from_dict(spec["settings"])
        self.work = Path(spec["work"])
        self.data_config = spec["data_config"]
        self.precision, self.mem = spec["precision"], spec["memory_format"]
        model = model_from_dict(spec["model_config"])
        if spec.get("weights") is not None:
            model.load_state_dict(unpack(spec["weights"]))
        self.module = model.to(memory_format=self.mem).train()
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            self.model = torch.nn.parallel.DistributedDataParallel(self.module, gradient_as_bucket_view=True)
        else:
            self.model = self.module
        self.opt = torch.optim.RMSprop(self.model.parameters(), lr=self.settings.lr)
        self._chunk, self._ds, self._parts = None, None, []

    def dataset(self, chunk: int, epoch: int):
        if chunk != self._chunk:
            self._ds, self._parts = chunk_dataset(chunk_folders(self.work, self.settings, chunk),
                                                  {"data_config": self.data_config}, self.settings)
            self._chunk = chunk
        for p in self._parts:
            p.set_epoch(epoch)
        return self._ds

    def step(self, chunk: int, epoch: int, lr: float, indices: list[int], batch: dict | None = None) -> float:
        """One step on ``indices`` of the chunk (read here) or on a ``batch`` already collated."""
        from data.samples.dataset import collate

        if batch is None:
            ds = self.dataset(chunk, epoch)
            batch = collate([ds[i] for i in indices])
        for g in self.opt.param_groups:
            g["lr"] = lr
        return train_step(self.model, self.opt, batch, self.mem, self.precision, self.settings.stack_loss)


def _replica_of(spec: dict) -> Replica:  # the followers' constructor (module level: spawn pickles it by name)
    return Replica(spec)


def procs_of(args, settings: CampaignSettings) -> int:
    procs = args.procs or cores()
    # equal shares of 2 or more: the averaged gradient is then the whole batch's, and BatchNorm has two samples
    if procs > 1 and (settings.batch_size % procs or settings.batch_size // procs < 2
                      or settings.chunk_size % settings.batch_size):
        raise CampaignError(f"--procs {procs}: each process takes an equal share of at least 2 samples of every "
                            f"batch; this campaign's batch of {settings.batch_size} over chunks of "
                            f"{settings.chunk_size} cannot be split {procs} ways (use --procs 1)")
    if procs > 1 and args.workers:
        raise CampaignError(f"--procs {procs} reads each process's samples in that process: give --workers 0")
    return procs


def train_run(args, state: dict, state_path: Path, t0: float) -> dict:
    """Train until the run's time is used; returns the state (saved)."""
    from torch.utils.data import DataLoader

    from data.samples.dataset import collate
    from utils.runtime import memory_format, resolve_precision
    from utils.training.ranks import Ranks

    settings = CampaignSettings.from_dict(state["settings"])
    procs = procs_of(args, settings)
    device = torch.device("cpu")
    precision = resolve_precision(args.precision, device)
    mem = torch.channels_last if args.channels_last else memory_format(precision, device)
    threads = torch.get_num_threads()
    spec = {"settings": state["settings"], "work": str(Path(args.work)), "data_config": state["data_config"],
            "precision": precision, "memory_format": mem, "model_config": state["model_config"]}
    group = None
    if procs > 1:
        torch.set_num_threads(1)  # one thread a process: they meet once a step, where threads meet every layer
        group = Ranks(procs, settings.batch_size, _replica_of, spec)
    cpu0 = cpu_seconds()

    def cpu_now() -> float:
        return cpu_seconds() + (group.live_cpu() if group else 0.0)

    try:
        replica = Replica({**spec, "weights": state["weights"]})
    except BaseException:
        if group:
            group.close()
        raise
    model = replica.module
    ema = {k: v.float() if v.is_floating_point() else v.clone() for k, v in unpack(state["ema"]).items()}
    pos = Position(**state["position"])
    budget = args.minutes * 60.0 - float(state.get("last_eval_s", EVAL_RESERVE_S)) * (1.0 if args.evaluate else 0.0)
    how = f"{procs} processes of 1 thread" if group else f"{threads} threads"
    run = {"start": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(), "threads":
           procs if group else threads, "procs": procs, "precision": precision, "samples": 0, "steps": 0,
           "from": vars(pos)}
    print(f"campaign: run from chunk {pos.chunk} pass {pos.pass_} sample {pos.offset}, {total_samples(state):,} "
          f"samples and {total_core_hours(state):.2f} core-hours so far; {how}, precision {precision}, "
          f"{args.minutes:g} min", flush=True)
    stopping = {"why": ""}

    def on_signal(signum, _frame):
        stopping["why"] = signal.Signals(signum).name
        raise Stop

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    last_save, step_in_run, losses = time.time(), 0, []
    # the state describes a batch boundary only once the optimizer has stepped: counters move after the step
    try:
        while time.time() - t0 < budget:
            ready = chunk_ready(Path(args.work), settings, pos.chunk)
            # generating a chunk that no step of this run would use is wasted: stop before it
            if not ready and time.time() - t0 + float(state.get("last_gen_s", 0.0)) + 60 > budget:
                break
            t_gen = time.time()
            ensure_chunk(Path(args.work), settings, pos.chunk, workers=cores())
            if not ready:  # the estimate the check above uses next time
                state["last_gen_s"] = time.time() - t_gen
            drop_chunks_before(Path(args.work), pos.chunk)
            chunk, epoch = pos.chunk, pos.epoch(settings.passes)
            ds = replica.dataset(chunk, epoch)
            if len(ds) != settings.chunk_size:
                raise CampaignError(f"chunk {chunk} holds {len(ds)} samples, not {settings.chunk_size}")
            order = next_batch(pos, settings.chunk_size, settings.chunk_size, settings.seed)
            if group:  # each process reads its own share of a batch
                steps = ((idx, None) for idx in (order[i:i + settings.batch_size]
                                                 for i in range(0, len(order), settings.batch_size)))
            else:
                # spawn: a forked worker inherits the locks of OpenCV's and OpenMP's thread pools (see the generator)
                loader = DataLoader(torch.utils.data.Subset(ds, order), batch_size=settings.batch_size,
                                    num_workers=args.workers, collate_fn=collate,
                                    prefetch_factor=4 if args.workers else None,
                                    multiprocessing_context="spawn" if args.workers else None)
                steps = ((None, b) for b in loader)
            this = (pos.chunk, pos.pass_)
            t_log = time.time()  # the rate of a loss line counts training steps only, not generation
            for idx, batch in steps:
                lr = warmup_lr(step_in_run, settings.lr)
                try:
                    if group:
                        loss = group.step(replica, chunk, epoch, lr, idx)
                    else:
                        loss = replica.step(chunk, epoch, lr, [], batch)
                except FloatingPointError as e:
                    raise FloatingPointError(f"campaign: {e} at step {state['step']}") from e
                ema_update(ema, model, settings.ema_decay)
                n = len(idx) if group else batch["image"].shape[0]
                pos = pos.advance(n, settings.chunk_size, settings.passes)
                state["step"] += 1
                state["samples_seen"] += n
                run["samples"] += n
                run["steps"] += 1
                step_in_run += 1
                losses.append(loss)
                if step_in_run % args.log_every == 0:
                    now = time.time()
                    rate = len(losses) * settings.batch_size / max(now - t_log, 1e-9)
                    print(f"campaign: step {state['step']} chunk {pos.chunk} loss {np.mean(losses):.5f} "
                          f"({rate:.2f} samples/s, {(now - t0) / 60:.1f} min)", flush=True)
                    t_log = now
                    state.setdefault("loss_log", []).append([int(state["step"]), float(np.mean(losses))])
                    losses = []
                if time.time() - last_save > args.save_every * 60:
                    if group:
                        group.sync_cpu()
                    _account(state, run, pos, cpu0, cpu_now())
                    cpu0 = cpu_now()
                    save_state(state_path, state, model, ema)
                    last_save = time.time()
                if args.max_steps and step_in_run >= args.max_steps:
                    budget = 0.0
                if time.time() - t0 >= budget or (pos.chunk, pos.pass_) != this:
                    break
    except Stop:
        print(f"campaign: {stopping['why']}: saving the state", file=sys.stderr, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if group:
            # joined, the followers' whole time is among the finished children's; cpu0 holds what the last sync
            # reported of it, so the difference counts the rest once
            group.close()
            torch.set_num_threads(threads)
        _account(state, run, pos, cpu0, cpu_now())
        run["end"] = datetime.datetime.now().isoformat(timespec="seconds")
        run["to"] = vars(pos)
        state["runs"].append(run)
        save_state(state_path, state, model, ema)
    state["weights"], state["ema"] = pack(model.state_dict()), pack(ema)
    print(f"campaign: saved {shown(state_path)}: {total_samples(state):,} samples, "
          f"{total_core_hours(state):.2f} core-hours ({run['samples']} samples this run)", flush=True)
    if stopping["why"]:
        raise KeyboardInterrupt
    return state


def _account(state: dict, run: dict, pos: Position, cpu0: float, cpu1: float) -> None:
    used = cpu1 - cpu0
    state["cpu_seconds"] = float(state["cpu_seconds"]) + used
    run["cpu_seconds"] = run.get("cpu_seconds", 0.0) + used
    state["position"] = vars(pos)


def machine() -> str:
    from utils.runtime import cpu_model

    return f"{cpu_model()} ({cores()} cores)"


# --- evaluation and the curve ---------------------------------------------------------------------------------
def tuning_sets(args, settings: CampaignSettings) -> tuple[list[tuple[object, Path, list[str]]], str]:
    """The tuning sets (generated where missing or made by other generator code) and a fingerprint of them and of
    the default split: points of the curve are comparable only where it is the same."""
    import hashlib

    from utils.tools import generalization as gb

    keys = [k for k in settings.tuning_rows.split(",") if k]
    sets, h = [], hashlib.sha256()
    for row in [gb.ROW_BY_KEY[k] for k in keys] if keys else gb.ROWS:
        folder, made = gb.ensure_row(row, settings.tuning_num, Path(args.tuning), workers=cores(),
                                     seed=tuning_seed(row.number))
        if made:
            print(f"campaign: generated the tuning set {row.key} ({settings.tuning_num} samples, seed "
                  f"{tuning_seed(row.number)})", flush=True)
        names, _ = gb.row_selection(row, folder)
        sets.append((row, folder, names))
        h.update(f"{row.key}={json.loads((folder / 'meta.json').read_text()).get('fingerprint')};".encode())
    meta = Path(args.data_dir) / "meta.json"
    if meta.is_file():
        try:
            h.update(f"default={json.loads(meta.read_text()).get('fingerprint')}".encode())
        except ValueError:
            pass
    return sets, h.hexdigest()[:12]


def evaluate_checkpoint(args, ckpt: Path, sets, label: str) -> dict:
    """Tuning median and worst row, and the default split, of one checkpoint (the campaign's scores)."""
    from utils.tools import generalization as gb

    col = gb.load_column(label, str(ckpt), "cpu", args.precision, 4)
    rows = []
    for row, folder, names in sets:
        res = gb.evaluate_folder(col, folder / "val_dataset", names=names)
        rows.append((row.key, res["recall"], res["precision1"]))
        print(f"campaign: {label} on tuning {row.key}: recall {res['recall']:.1f} 1-precision "
              f"{res['precision1']:.1f}", flush=True)
    summary = gb.column_summary(rows)
    out = {"tuning_median_recall": summary["median_recall"], "tuning_median_precision1":
           summary["median_precision1"], "tuning_worst_row": summary["worst_row"],
           "tuning_worst_recall": summary["worst_recall"], "rows": rows}
    default = Path(args.data_dir) / "val_dataset"
    if default.is_dir():
        res = gb.evaluate_folder(col, default)
        out["default_recall"], out["default_precision1"] = res["recall"], res["precision1"]
    else:
        print(f"campaign: {shown(default)} not found (bash data/get_dataset.sh makes it); its columns stay empty",
              file=sys.stderr)
        out["default_recall"] = out["default_precision1"] = float("nan")
    return out


def evaluate_state(args, state: dict, weights: str = "ema", sets=None, fingerprint: str = "") -> dict:
    if sets is None:
        sets, fingerprint = tuning_sets(args, CampaignSettings.from_dict(state["settings"]))
    ckpt = Path(args.work) / f"eval_{weights}.pth"
    save_checkpoint(ckpt, checkpoint_payload(state, weights))
    return {**evaluate_checkpoint(args, ckpt, sets, weights), "tuning_sets": fingerprint}


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def append_curve(path: Path, state: dict, scores: dict, run_minutes: float, weights: str,
                 at: tuple[float, int] | None = None) -> dict:
    """One curve line; ``at`` (core-hours, samples) scores earlier weights than the state's (a rebased start)."""
    last = state["runs"][-1] if state["runs"] else {}
    hours, samples = at if at is not None else (total_core_hours(state), total_samples(state))
    line = {"date": datetime.datetime.now().isoformat(timespec="minutes"), "machine": machine(),
            "cpu_flags": cpu_flags(), "threads": last.get("threads", torch.get_num_threads()),
            "precision": last.get("precision", ""), "run_minutes": f"{run_minutes:.1f}",
            # below 0.01 (a test's few steps on a fast CPU) three decimals would round it to zero
            "core_hours": f"{hours:.3f}" if hours >= 0.01 or hours == 0 else f"{hours:.6f}", "samples_seen": samples,
            **{k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in scores.items() if k in CURVE_FIELDS},
            "weights": weights, "commit": git_commit()}
    path.parent.mkdir(parents=True, exist_ok=True)
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=CURVE_FIELDS, lineterminator="\n", restval="")
    header = path.read_text().split("\n", 1)[0] if path.exists() else ""
    if header != ",".join(CURVE_FIELDS):  # new, or written with fewer columns: rewritten whole, atomically
        w.writeheader()
        w.writerows({k: v for k, v in r.items() if k in CURVE_FIELDS} for r in read_curve(path))
        w.writerow(line)
        atomic_write_bytes(path, text.getvalue().encode())
    else:
        w.writerow(line)
        with open(path, "a") as f:  # appending one whole line: a crash leaves the earlier lines intact
            f.write(text.getvalue())
    print(f"campaign: appended to {shown(path)}: " + ", ".join(f"{k} {line[k]}" for k in
          ("core_hours", "samples_seen", "tuning_median_recall", "tuning_worst_recall", "default_recall",
           "default_precision1")), flush=True)
    return line


def read_curve(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def curve_groups(rows: list[dict]) -> list[list[dict]]:
    """Consecutive curve lines scored on the same tuning sets (``tuning_sets``): only those compare."""
    groups: list[list[dict]] = []
    for r in rows:
        if groups and groups[-1][-1].get("tuning_sets", "") == r.get("tuning_sets", ""):
            groups[-1].append(r)
        else:
            groups.append([r])
    return groups


def plot_curve(csv_path: Path, png_path: Path) -> bool:
    """Tuning median and worst row against core-hours and samples seen (log axes); False without matplotlib."""
    rows = [r for r in read_curve(csv_path) if r.get("weights", "ema") == "ema"]
    if not rows:
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        print("matplotlib is not installed (pip install -r requirements-dev.txt); curve.png not drawn",
              file=sys.stderr)
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((axes[0], "core_hours", "core-hours of training"),
                           (axes[1], "samples_seen", "training samples seen")):
        groups = curve_groups(rows)
        for g, part in enumerate(groups):
            latest = g == len(groups) - 1  # earlier groups were scored on other tuning sets: drawn faint
            part = sorted(part, key=lambda r: float(r["core_hours"]))  # an earlier checkpoint may be rescored later
            x = [float(r[key]) for r in part]
            for c, (col, name, style) in enumerate((("tuning_median_recall", "tuning median recall", "o-"),
                                                    ("tuning_worst_recall", "tuning worst row", "s--"),
                                                    ("default_recall", "default split recall", "^:"))):
                y = [float(r[col]) if r.get(col) not in ("", None) else math.nan for r in part]
                ax.plot(x, y, style, color=f"C{c}", alpha=1.0 if latest else 0.3,
                        label=name if latest else None)
        xs = sorted({float(r[key]) for r in rows})
        # a start of zero (a new campaign from random weights; core-hours rounded to 0.000 after a few fast steps)
        # has no place on a log axis
        ax.set_xscale("log" if xs[0] > 0 else "linear")
        # a span of less than a decade has no major log ticks and overlapping minor labels: label the points
        ax.set_xticks(xs, [f"{v:,.4g}" for v in xs], rotation=45, fontsize=7)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("recall (%)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="center right", fontsize=8)
    fig.suptitle("training campaign: what more compute buys (faint: scored on earlier tuning sets)")
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(png_path, buf.getvalue())
    return True


# --- the command ----------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    d = CampaignSettings()
    ap = argparse.ArgumentParser(prog="python -m utils.tools.campaign", description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=0.0, help="length of this run, its closing evaluation included")
    ap.add_argument("--state", default=str(DEFAULT_STATE), help="folder of the campaign's state.pth (committed)")
    ap.add_argument("--init", default="", help="checkpoint a new campaign starts from (default: the shipped model)")
    ap.add_argument("--work", default=str(DEFAULT_WORK), help="generated chunks and evaluation files (not committed)")
    ap.add_argument("--tuning", default=str(DEFAULT_TUNING), help="folder of the generated tuning sets")
    ap.add_argument("--data_dir", default=str(ROOT / "data"), help="default dataset: its val split is scored")
    ap.add_argument("--curve", default=str(DEFAULT_CURVE), help="curve.csv to append to (curve.png beside it)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: every core the machine lends)")
    ap.add_argument("--procs", type=int, default=1,
                    help="training processes of one thread each, averaging their gradients (0: one per core); 1: "
                         "one process of --threads threads")
    ap.add_argument("--workers", type=int, default=1,
                    help="data loader processes (0: in the training process; 1 overlaps loading with the maths)")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                    help="auto: bf16 where the CPU has native bf16, else fp32")
    ap.add_argument("--channels_last", action=argparse.BooleanOptionalAction, default=True,
                    help="channels_last memory format (bf16 always uses it; in fp32 on 2 threads it measured faster)")
    ap.add_argument("--save_every", type=float, default=5.0, help="minutes between state saves")
    ap.add_argument("--log_every", type=int, default=50, help="steps between loss lines")
    ap.add_argument("--max_steps", type=int, default=0, help="end the run after this many steps (0: --minutes only)")
    ap.add_argument("--evaluate", action=argparse.BooleanOptionalAction, default=True,
                    help="close the run with the tuning evaluation and a curve line")
    ap.add_argument("--eval_raw", action="store_true", help="also score the raw (not averaged) weights")
    ap.add_argument("--export", default="", metavar="PATH", help="write the state's averaged weights as a checkpoint")
    ap.add_argument("--plot", action="store_true", help="only redraw curve.png from curve.csv")
    ap.add_argument("--score", action="store_true",
                    help="only score the state's averaged weights and append a curve line (a run that was stopped)")
    ap.add_argument("--score_checkpoint", default="", metavar="PATH",
                    help="with --score: score this earlier checkpoint of the campaign instead (e.g. its --init once "
                         "the tuning sets were regenerated), at --at")
    ap.add_argument("--at", default="", metavar="CORE_HOURS,SAMPLES",
                    help="with --score_checkpoint: the compute and samples that checkpoint had had")
    ap.add_argument("--lr", type=float, default=d.lr, help="a new campaign's RMSprop learning rate")
    ap.add_argument("--ema_decay", type=float, default=d.ema_decay, help="a new campaign's weight-average decay")
    ap.add_argument("--target", default=d.target, choices=("label", "tip"),
                    help="a new campaign's heatmap target: the labels (tape centroids) or the cloth tips (sidecars)")
    ap.add_argument("--batch_size", type=int, default=d.batch_size, help="a new campaign's batch size")
    ap.add_argument("--chunk", default=f"{d.chunk_wide},{d.chunk_physics},{d.chunk_report}", metavar="W,P,R",
                    help="a new campaign's chunk: wide procedural, wide physics and report-profile samples")
    ap.add_argument("--passes", type=int, default=d.passes, help="a new campaign's passes through each chunk")
    ap.add_argument("--tuning_num", type=int, default=d.tuning_num, help="a new campaign's samples per tuning row")
    ap.add_argument("--tuning_rows", default=d.tuning_rows, help="a new campaign's tuning rows (benchmark row keys, "
                                                                 "comma-separated; default every row)")
    return ap


# fixed when a campaign starts
NEW_ONLY = ("lr", "ema_decay", "batch_size", "chunk", "passes", "tuning_num", "tuning_rows", "target")


def settings_of(args) -> CampaignSettings:
    from utils.tools.generalization import ROW_BY_KEY

    try:
        w, p, r = (int(v) for v in args.chunk.split(","))
    except ValueError:
        raise CampaignError(f"--chunk {args.chunk}: expected three counts W,P,R (e.g. 800,100,100)") from None
    if min(w, p, r) < 0 or w + p + r < args.batch_size:
        raise CampaignError(f"--chunk {args.chunk}: counts must be >= 0 and add up to at least --batch_size")
    rows = [k for k in args.tuning_rows.split(",") if k]
    if bad := [k for k in rows if k not in ROW_BY_KEY]:
        raise CampaignError(f"--tuning_rows: unknown row {bad[0]!r} (rows: {', '.join(ROW_BY_KEY)})")
    for flag, v, lo in (("lr", args.lr, 0), ("batch_size", args.batch_size, 1), ("passes", args.passes, 1),
                        ("tuning_num", args.tuning_num, 1)):
        if not v >= lo or (flag == "lr" and v == 0):
            raise CampaignError(f"--{flag} {v}: must be {'> 0' if flag == 'lr' else f'>= {lo}'}")
    if not 0 <= args.ema_decay < 1:
        raise CampaignError(f"--ema_decay {args.ema_decay}: must be in [0, 1)")
    return CampaignSettings(lr=args.lr, ema_decay=args.ema_decay, batch_size=args.batch_size, passes=args.passes,
                            chunk_wide=w, chunk_physics=p, chunk_report=r, tuning_num=args.tuning_num,
                            tuning_rows=",".join(rows), target=args.target)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    curve, png = Path(args.curve), Path(args.curve).with_suffix(".png")
    state_path = Path(args.state) / STATE_FILE
    try:
        if args.plot:
            if not plot_curve(curve, png):
                raise CampaignError(f"{shown(curve)}: no curve lines to draw")
            print(f"wrote {shown(png)}")
            return 0
        if args.threads:
            torch.set_num_threads(args.threads)
        else:
            torch.set_num_threads(cores())
        if args.export:
            state = load_state(state_path)
            save_checkpoint(args.export, checkpoint_payload(state))
            print(f"wrote {args.export}: the averaged weights after {total_samples(state):,} samples, "
                  f"{total_core_hours(state):.2f} core-hours")
            return 0
        if args.score:  # a run cut short (SIGTERM, a session's end) is scored afterwards
            state = load_state(state_path)
            sets, fp = tuning_sets(args, CampaignSettings.from_dict(state["settings"]))
            if args.score_checkpoint:  # earlier weights of the campaign, scored again on today's sets
                at = _parse_at(args.at)
                read_checkpoint(args.score_checkpoint)  # a clear error for a missing or foreign file
                scores = evaluate_checkpoint(args, Path(args.score_checkpoint), sets, "earlier")
                append_curve(curve, state, {**scores, "tuning_sets": fp}, 0.0, "ema", at=at)
            else:
                append_curve(curve, state, evaluate_state(args, state, sets=sets, fingerprint=fp), 0.0, "ema")
            plot_curve(curve, png)
            return 0
        if args.minutes <= 0:
            raise CampaignError("--minutes M: how long this run may take (its closing evaluation included)")
        given = {a.split("=")[0][2:] for a in argv if a.startswith("--")}
        t_run = time.time()
        if state_path.exists():
            if args.init:
                raise CampaignError(f"{shown(state_path)}: a campaign is already there; resume it without --init, "
                                    f"or give another --state")
            if clash := sorted(given & set(NEW_ONLY)):
                raise CampaignError(f"--{clash[0]} is fixed when a campaign starts ({shown(state_path)} has its own)")
            state = load_state(state_path)
        else:
            init = args.init or str(ROOT / "checkpoints" / "best_ckpt" / "model.pth")
            settings = settings_of(args)
            if not args.init:
                settings.init_core_hours, settings.init_samples = SHIPPED_CORE_HOURS, SHIPPED_SAMPLES
            state = new_state(init, settings)
            state_path.parent.mkdir(parents=True, exist_ok=True)
            save_state(state_path, state, _model_of(state), unpack(state["ema"]))
            print(f"campaign: started {shown(state_path)} from {shown(init)}", flush=True)
            if args.evaluate:  # the curve's first point: the weights it starts from
                t_eval = time.time()
                append_curve(curve, state, evaluate_state(args, state), 0.0, "ema")
                state["last_eval_s"] = time.time() - t_eval
        start_ckpt = Path(args.work) / "start_ema.pth"  # this run's starting weights, should they need rescoring
        save_checkpoint(start_ckpt, checkpoint_payload(state))
        start_at = (total_core_hours(state), total_samples(state))
        state = train_run(args, state, state_path, t_run)
        if args.evaluate:
            t_eval = time.time()
            sets, fp = tuning_sets(args, CampaignSettings.from_dict(state["settings"]))
            earlier = read_curve(curve)
            if earlier and earlier[-1].get("tuning_sets") != fp:
                # the sets (or the default split) changed since the last line: its scores are not comparable, so
                # the weights this run started from are scored again on these sets first
                print(f"campaign: the tuning sets are not those of the last curve line ({fp}); scoring this run's "
                      f"starting weights on them first", flush=True)
                append_curve(curve, state, {**evaluate_checkpoint(args, start_ckpt, sets, "start"),
                                            "tuning_sets": fp}, 0.0, "ema", at=start_at)
            append_curve(curve, state, evaluate_state(args, state, sets=sets, fingerprint=fp),
                         (time.time() - t_run) / 60, "ema")
            if args.eval_raw:
                append_curve(curve, state, evaluate_state(args, state, "weights", sets, fp),
                             (time.time() - t_run) / 60, "raw")
            state["last_eval_s"] = time.time() - t_eval
            save_state(state_path, state, _model_of(state, "weights"), unpack(state["ema"]))
            plot_curve(curve, png)
    except KeyboardInterrupt:
        return 130
    except (CampaignError, CheckpointError, DatasetError, UserError, OSError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


def _parse_at(text: str) -> tuple[float, int]:
    try:
        hours, samples = text.split(",")
        return float(hours), int(samples)
    except ValueError:
        raise CampaignError(f"--at {text!r}: expected CORE_HOURS,SAMPLES (e.g. 3.5,150984)") from None


def _model_of(state: dict, key: str = "weights") -> torch.nn.Module:
    from utils.builders import model_from_dict

    m = model_from_dict(state["model_config"])
    m.load_state_dict(unpack(state[key]))
    return m


if __name__ == "__main__":
    sys.exit(main())
