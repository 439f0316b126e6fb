"""One training epoch and one evaluation pass; both return dicts of numbers, printing is elsewhere."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from data.files.camera import XTION_INTRINSICS
from data.files.meta import label_tape_mm
from data.samples.angles import angle_difference_deg
from data.samples.letterbox import Letterbox
from data.samples.preprocess import HEIGHT_NORMS, HEIGHT_RANGE_M
from utils.heatmaps.approach import APPROACH_RADIUS, MIN_HEIGHT_M, approach_angles
from utils.heatmaps.peaks import MIN_DISTANCE, PEAK_THRESHOLD, find_peaks_torch
from utils.heatmaps.subpixel import refine_peaks
from utils.heatmaps.tip import LABEL_TAPE_MM, mm_to_px, move_outward, offsets_along, tape_shift_mm
from utils.metrics.report import MATCH_PX, ImageScore, match_pairs, score_image, summarize
from utils.runtime import autocast


@dataclass
class EvalSettings:
    min_distance: float = MIN_DISTANCE
    peak_threshold: float = PEAK_THRESHOLD
    match_px: float = MATCH_PX
    subpixel: bool = True
    approach: bool = False  # the input's channel 0 is the height above the table: approach directions readable
    # peaks move this far outward (mm on the table) along their approach direction before they are scored: the
    # checkpoint's label inset minus the evaluated labels' (utils/heatmaps/tip.py); 0 leaves them as found
    tape_shift_mm: float = 0.0
    fx: float = XTION_INTRINSICS[0]  # px: the evaluated frames' focal length where their meta.json gives none

    @classmethod
    def of(cls, cfg) -> EvalSettings:
        """From a run's configuration (``utils.config.Config``): its peak settings and match radius."""
        return cls(cfg.peaks.min_distance, cfg.peaks.peak_threshold, cfg.eval.match_px, cfg.peaks.subpixel,
                   bool(cfg.data.depth) and cfg.data.depth_norm in HEIGHT_NORMS, fx=cfg.eval.fx)


def heatmap_loss(outputs: list[torch.Tensor], target: torch.Tensor, stack_loss: str = "all") -> torch.Tensor:
    """MSE of each stack's heatmap against the target, summed over stacks (or the last only)."""
    used = outputs if stack_loss == "all" else outputs[-1:]
    return sum(F.mse_loss(o.float(), target) for o in used)


def peaks_in_image_frame(heatmaps: torch.Tensor, geoms: torch.Tensor, ev: EvalSettings
                         ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ranked peaks of a batch of last-stack heatmaps, in cropped-frame pixels.

    ``min_distance`` is given in cropped-frame pixels and scaled to the input here; with ``subpixel``
    each peak is refined between the heatmap's grid nodes (:func:`refine_peaks`) before mapping back. Peaks on
    the letterbox padding count, as in the report's evaluation, so a refined peak is not clamped to the image
    (the live detector, which drops them, clamps).
    """
    geo = [Letterbox.from_array(g.tolist()) for g in geoms]
    out: list = [None] * len(geo)
    scales = sorted({g.scale for g in geo})
    host = heatmaps.detach().float().cpu() if ev.subpixel else None  # one transfer for the batch
    for s in scales:
        idx = [i for i, g in enumerate(geo) if g.scale == s]
        found = find_peaks_torch(heatmaps[idx], ev.min_distance * s, ev.peak_threshold)
        for i, (pk, val) in zip(idx, found):
            if ev.subpixel:
                pk = refine_peaks(host[i].reshape(host.shape[-2:]).numpy(), pk)
            out[i] = (geo[i].to_image(pk), val)
    return out


def estimated_approach(height: np.ndarray, peaks_crop: np.ndarray, geo: Letterbox) -> np.ndarray:
    """Degrees of the approach direction read at each cropped-frame peak from the input's height channel
    (utils/heatmaps/approach.py); NaN where the cloth around it gives none. Letterboxing keeps angles."""
    at = geo.to_input(np.asarray(peaks_crop, dtype=np.float64).reshape(-1, 2))
    return approach_angles(height, at, APPROACH_RADIUS * geo.scale, MIN_HEIGHT_M / HEIGHT_RANGE_M)


def approach_errors(x: torch.Tensor, batch: dict, peaks: list, ev: EvalSettings) -> tuple[list[float], list[float]]:
    """For each matched corner whose true approach direction the sidecar gives: the angle (degrees) between the
    estimated and the true direction (NaN where none could be estimated), and the peak's offset from the label
    along the true direction (px, positive outward: utils/heatmaps/tip.py)."""
    errors, offsets = [], []
    height = x[:, 0].float().cpu().numpy()
    for i, ((pk, _), corners, truth) in enumerate(zip(peaks, batch["corners"], batch["approach"])):
        truth, corners = truth.numpy(), corners.numpy()
        pairs = [(p, c) for p, c in match_pairs(pk, corners, ev.match_px) if np.isfinite(truth[c])]
        if not pairs:
            continue
        pk = np.asarray(pk, dtype=np.float64).reshape(-1, 2)
        at = pk[[p for p, _ in pairs]]
        est = estimated_approach(height[i], at, Letterbox.from_array(batch["geom"][i].tolist()))
        # NaN where the cloth around the peak gives no direction: counted, so the median is not of the easy ones
        errors += [angle_difference_deg(e, truth[c]) if np.isfinite(e) else float("nan")
                   for e, (_, c) in zip(est, pairs)]
        cs = [c for _, c in pairs]
        offsets += offsets_along(at, corners[cs], truth[cs]).tolist()
    return errors, offsets


def data_tape_mm(ds, tape_size: float = 0.0) -> float:
    """The tape side (mm) of a dataset's labels: ``tape_size`` (``--tape_size``) if given, else its meta.json's
    ``tape_range`` (a generated dataset), else the report's 20-30 mm tapes (data/files/meta.py)."""
    if tape_size > 0:
        return float(tape_size)
    found = label_tape_mm(Path(ds.split_dir))
    return LABEL_TAPE_MM if found is None else found


def dataset_settings(ev: EvalSettings, ds, model_tape_mm: float, tape_size: float = 0.0) -> EvalSettings:
    """``ev`` for one dataset: its peaks move by the difference between the checkpoint's label inset and the
    dataset's (:func:`utils.heatmaps.tip.tape_shift_mm`), in pixels at each frame's own focal length where its
    meta.json records one (else ``ev.fx``)."""
    return replace(ev, tape_shift_mm=round(tape_shift_mm(model_tape_mm, data_tape_mm(ds, tape_size)), 6))


def shift_peaks(x: torch.Tensor, batch: dict, peaks: list, ev: EvalSettings) -> list:
    """Each image's peaks moved ``ev.tape_shift_mm`` outward along their estimated approach directions, in
    pixels at the frame's median depth and focal length (peaks without a direction, or frames without depth,
    stay)."""
    height = x[:, 0].float().cpu().numpy()
    fxs = batch.get("fx")
    out = []
    for i, (pk, val) in enumerate(peaks):
        pk = np.asarray(pk, dtype=np.float64).reshape(-1, 2)
        fx = float(fxs[i]) if fxs is not None and math.isfinite(float(fxs[i])) else ev.fx
        dist = mm_to_px(ev.tape_shift_mm, float(batch["z_m"][i]), fx) if "z_m" in batch else float("nan")
        if len(pk) and math.isfinite(dist):
            ang = estimated_approach(height[i], pk, Letterbox.from_array(batch["geom"][i].tolist()))
            pk = move_outward(pk, ang, dist)
        out.append((pk, val))
    return out


def score_batch(heatmaps: torch.Tensor, batch: dict, ev: EvalSettings) -> list[ImageScore]:
    peaks = peaks_in_image_frame(heatmaps, batch["geom"], ev)
    return [score_image(pk, c.numpy(), ev.match_px) for (pk, _), c in zip(peaks, batch["corners"])]


def optimizer_step(loss: torch.Tensor, optimizer: torch.optim.Optimizer, scaler=None) -> None:
    """Backward and step, through the gradient scaler when fp16 needs one."""
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()


def _to_device(batch: dict, device: torch.device, mem_format: torch.memory_format):
    x = batch["image"].to(device, non_blocking=True).contiguous(memory_format=mem_format)
    return x, batch["target"].to(device, non_blocking=True)


def train_one_epoch(model: torch.nn.Module, loader, optimizer: torch.optim.Optimizer, device: torch.device,
                    precision: str, stack_loss: str, ev: EvalSettings, epoch: int, scaler=None,
                    mem_format: torch.memory_format = torch.contiguous_format, show_progress: bool = True,
                    max_grad_norm: float | None = None, keep_scores: bool = False) -> dict:
    """Train one epoch; metrics come from the (augmented) training batches, as the original did.

    ``keep_scores`` adds the per-image scores under ``scores`` (to reduce them over processes).
    """
    model.train()
    total, count, scores = 0.0, 0, []
    bar = tqdm(loader, desc=f"Epoch {epoch}", leave=False, disable=not show_progress, dynamic_ncols=True)
    for batch in bar:
        x, target = _to_device(batch, device, mem_format)
        with autocast(precision, device):
            outputs = model(x)
        loss = heatmap_loss(outputs, target, stack_loss)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {loss.item()} at epoch {epoch}; "
                                     "lower --lr or use --precision fp32")
        optimizer_step(loss, optimizer, scaler)
        n = x.shape[0]
        total += loss.item() * n
        count += n
        scores += score_batch(outputs[-1].detach().float().cpu(), batch, ev)
        bar.set_postfix(loss=f"{total / count:.4f}")
    bar.close()
    out = {"loss": total / max(count, 1), "samples": count, **summarize(scores)}
    if keep_scores:
        out["scores"] = scores
    return out


@dataclass
class EvalResult:
    summary: dict
    scores: list[ImageScore] = field(default_factory=list)
    peaks: list = field(default_factory=list)  # per image: (peaks in crop frame, values)
    heatmaps: list = field(default_factory=list)  # per image: last heatmap (input frame), when kept
    corners: list = field(default_factory=list)  # per image: (K, 2) corners in crop frame, NaN = invisible
    approach_errors: list = field(default_factory=list)  # degrees, per matched corner with a known approach
    approach_offsets: list = field(default_factory=list)  # px outward of the label, the same corners


@torch.no_grad()
def evaluate(model: torch.nn.Module, loader, device: torch.device, precision: str, stack_loss: str,
             ev: EvalSettings, keep_heatmaps: bool = False, show_progress: bool = True,
             mem_format: torch.memory_format = torch.contiguous_format, desc: str = "eval") -> EvalResult:
    """Loss and the report's metrics over a loader (no augmentation expected)."""
    model.eval()
    total, count = 0.0, 0
    res = EvalResult(summary={})
    for batch in tqdm(loader, desc=desc, leave=False, disable=not show_progress, dynamic_ncols=True):
        x, target = _to_device(batch, device, mem_format)
        with autocast(precision, device):
            outputs = model(x)
        loss = heatmap_loss(outputs, target, stack_loss)
        total += loss.item() * x.shape[0]
        count += x.shape[0]
        heat = outputs[-1].float().cpu()
        peaks = peaks_in_image_frame(heat, batch["geom"], ev)
        if ev.tape_shift_mm and ev.approach:
            peaks = shift_peaks(x, batch, peaks, ev)
        res.peaks += peaks
        res.corners += [c.numpy() for c in batch["corners"]]
        res.scores += [score_image(pk, c.numpy(), ev.match_px) for (pk, _), c in zip(peaks, batch["corners"])]
        if ev.approach and "approach" in batch:
            errors, offsets = approach_errors(x, batch, peaks, ev)
            res.approach_errors += errors
            res.approach_offsets += offsets
        if keep_heatmaps:
            res.heatmaps += [h[0].numpy() for h in heat]
    res.summary = {"loss": total / count if count else math.nan, "samples": count, **summarize(res.scores)}
    return res
