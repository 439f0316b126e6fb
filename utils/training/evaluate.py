"""Evaluate a checkpoint on the dataset splits; optionally write the output pictures."""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from data.samples.dataset import CornerDataset
from utils.builders import data_config, load_for_inference, make_dataset, make_loader
from utils.config import DATA_KEYS, MODEL_KEYS, Config, validate_config
from utils.heatmaps.tip import LABEL_TAPE_MM, checkpoint_tape_mm
from utils.metrics.calibration import approach_summary, calibration_summary, format_grasp_line
from utils.metrics.f1 import f1_at, format_f1_line
from utils.metrics.report import format_report_line
from utils.runtime import emulated_bf16_warning, memory_format, pick_device, resolve_precision
from utils.training.epoch import EvalResult, EvalSettings, data_tape_mm, dataset_settings, evaluate
from utils.visualize import heatmap_to_image_frame, output_panel


def save_pictures(ds, result, out_dir: str, split: str) -> int:
    """Write ``out_dir/imageN.png`` (depth | output | RGB with top-4 peaks) for every sample."""
    from data.files.opencv import cv2

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    warned = False
    for i, f in enumerate(ds.files):
        p = ds.preprocessed(i)  # the frame the network saw: cropped, normalised, trimmed
        depth01, corners, rgb = p.depth01, p.corners, p.rgb
        if ds.cfg.depth and f.rgb is not None:
            try:
                from data.files.images import read_rgb

                rgb = read_rgb(f.rgb, ds.cfg.crop)
            except (DatasetError, OSError) as e:  # a broken RGB must not stop the pictures (e names the file)
                print(f"warning: {e}; the third panel shows depth", file=sys.stderr)
                rgb = None
        if rgb is None and not warned and f.rgb is None:
            print(f"warning: no RGB image for {f.name} (and maybe others) in {ds.split_dir}; "
                  f"the third panel shows depth", file=sys.stderr)
            warned = True
        shape = p.shape
        heat = heatmap_to_image_frame(result.heatmaps[i], p.geom, shape)
        if rgb is not None:
            rgb = rgb[:shape[0], :shape[1]]
        pic = output_panel(depth01, heat, rgb, result.peaks[i][0], corners)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"could not encode the picture for {f.name}")
        name = f"{f.name}.png" if split == "val" else f"{split}_{f.name}.png"
        atomic_write_bytes(out / name, buf.tobytes())
    return len(ds.files)


@dataclass
class Evaluator:
    """A checkpoint's model on its device, with the checkpoint's preprocessing (``cfg`` took its data config)."""

    cfg: Config
    model: torch.nn.Module
    device: torch.device
    precision: str
    mem: torch.memory_format
    ev: EvalSettings
    calibration: dict | None = None  # the checkpoint's peak calibration (utils/metrics/calibration.py)
    model_tape_mm: float = LABEL_TAPE_MM  # the tape side of the labels it learned (utils/heatmaps/tip.py)

    def dataset(self, folder: str | Path) -> CornerDataset:
        """A folder in the report's layout (imageN.csv with imageN.tif), read as the checkpoint was trained."""
        return CornerDataset(folder, data_config(self.cfg, train=False))

    def data_tape_mm(self, ds: CornerDataset) -> float:
        """The tape side (mm) of a dataset's labels (:func:`utils.training.epoch.data_tape_mm`)."""
        return data_tape_mm(ds, self.cfg.eval.tape_size)

    def settings_for(self, ds: CornerDataset) -> EvalSettings:
        return dataset_settings(self.ev, ds, self.model_tape_mm, self.cfg.eval.tape_size)

    def run(self, ds: CornerDataset, keep_heatmaps: bool = False, show_progress: bool = True,
            desc: str = "val", move_peaks: bool = True) -> EvalResult:
        """``move_peaks`` False: the peaks where the network puts them, whatever the tapes (no tape shift)."""
        loader = make_loader(ds, self.cfg, shuffle=False, device=self.device)
        ev = self.settings_for(ds) if move_peaks else replace(self.ev, tape_shift_mm=0.0)
        return evaluate(self.model, loader, self.device, self.precision, self.cfg.train.stack_loss, ev,
                        keep_heatmaps=keep_heatmaps, show_progress=show_progress, mem_format=self.mem, desc=desc)


def load_evaluator(cfg: Config, given: set[str]) -> Evaluator:
    """The model of ``cfg.run.ckpt`` on the device and precision ``cfg`` asks for; ``cfg`` takes its settings."""
    model, ckpt = load_for_inference(cfg.run.ckpt, cfg, given)
    validate_config(cfg, {k: f"from {cfg.run.ckpt}" for k in (*MODEL_KEYS, *DATA_KEYS) if k not in given})
    device = pick_device(cfg.run.device)
    precision = resolve_precision(cfg.run.precision, device)
    if note := emulated_bf16_warning(precision, device):
        print(note, file=sys.stderr)
    mem = memory_format(precision, device)
    model = model.to(device).to(memory_format=mem)
    return Evaluator(cfg, model, device, precision, mem, EvalSettings.of(cfg), ckpt.get("calibration"),
                     checkpoint_tape_mm(ckpt.get("data_config") or {}))


def run_evaluation(cfg: Config, given: set[str], show_progress: bool = True) -> dict:
    """Evaluate ``cfg.run.ckpt`` on the validation split (and the training split with --val_data False)."""
    if not cfg.run.ckpt:
        raise UserError("--train False needs --ckpt PATH (e.g. checkpoints/best_ckpt/model.pth)")
    evaluator = load_evaluator(cfg, given)
    precision = evaluator.precision
    splits = ["val"] if cfg.eval.val_data else ["train", "val"]
    results = {}
    for split in splits:
        ds = make_dataset(cfg, split, train=False)
        res = evaluator.run(ds, keep_heatmaps=cfg.eval.save_imgs, show_progress=show_progress, desc=split)
        if cfg.eval.tape_size > 0 and not evaluator.ev.approach:
            print(f"warning: --tape_size {cfg.eval.tape_size:g} moves peaks along approach directions, which "
                  f"{cfg.run.ckpt} cannot read (its input has no height channel: --depth_norm plane or height); "
                  f"the peaks stay where they are", file=sys.stderr)
        shift = evaluator.settings_for(ds).tape_shift_mm if evaluator.ev.approach else 0.0
        moved = (f", labels at {evaluator.data_tape_mm(ds):g} mm tapes: peaks moved {abs(shift):.1f} mm "
                 f"{'outward' if shift > 0 else 'inward'}") if shift else ""
        print(f"{split} ({len(ds)} images, precision {precision}{moved}):")
        print(format_report_line(res.summary))
        f1 = f1_at(res.peaks, res.corners, cfg.eval.threshold, cfg.eval.f1_px)
        print(format_f1_line(f1, cfg.eval.f1_px))
        calib = calibration_summary(evaluator.calibration, res.peaks, res.corners)
        approach = approach_summary(res.approach_errors, res.approach_offsets)
        print(format_grasp_line(approach, calib))
        results[split] = {**res.summary, **f1, **calib, **approach}
        if cfg.eval.save_imgs:
            n = save_pictures(ds, res, cfg.eval.output_dir, split)
            print(f"wrote {n} pictures to {cfg.eval.output_dir}")
    return results
