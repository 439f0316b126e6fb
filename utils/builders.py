"""Building runs from a configuration: datasets, loaders, model, and checkpoints' configurations."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from data.files.crop import CropBox
from data.files.errors import DatasetError
from data.samples.channels import input_channels
from data.samples.dataset import CornerDataset, DataConfig, collate
from models.hourglass import StackedHourglass, build_model
from models.pretrained import PretrainedError, load_pretrained
from utils.checkpoint import CheckpointError, check_config, load_model_state, read_checkpoint
from utils.config import (  # noqa: F401 (NOT_RESTORED is also read from here)
    DATA_KEYS,
    FLAGS,
    MODEL_KEYS,
    NOT_RESTORED,
    PATH_KEYS,
    Config,
    ConfigError,
    DataSettings,
    check_stored_keys,
    stored_flags,
    validate_config,
)


def data_config(cfg: Config, train: bool) -> DataConfig:
    d = cfg.data
    try:
        crop = CropBox.parse(d.crop)
    except ValueError as e:
        raise DatasetError(str(e)) from e
    return DataConfig(crop=crop, input_size=d.input_size, sigma=d.sigma, channels=d.channels,
                      depth=d.depth, augment=train and d.augment, rotate=d.rotate, seed=cfg.train.seed,
                      depth_norm=d.depth_norm, scale_aug=d.scale_aug, warp_aug=d.warp_aug,
                      noise_aug=d.noise_aug, target=d.target if train else "label")


def split_dir(cfg: Config, split: str) -> Path:
    root = Path(cfg.data.data_dir)
    if not root.is_dir():
        default = root == Path(DataSettings().data_dir)  # the default dataset, not yet generated
        raise DatasetError(f"{root}: data folder not found ("
                           + ("generate it with `bash data/get_dataset.sh` or pass --data_dir)" if default
                              else "check --data_dir)"))
    d = root / f"{split}_dataset"
    if not d.is_dir():
        raise DatasetError(f"{d}: split folder not found (expected {root}/train_dataset and {root}/val_dataset)")
    return d


def make_dataset(cfg: Config, split: str, train: bool) -> CornerDataset:
    return CornerDataset(split_dir(cfg, split), data_config(cfg, train), max_samples=cfg.data.max_samples,
                         skip_bad=cfg.data.skip_bad)


def make_loader(ds: CornerDataset, cfg: Config, shuffle: bool, device: torch.device,
                generator: torch.Generator | None = None, sampler=None, train: bool = False) -> DataLoader:
    # BatchNorm cannot train on a lone sample whose innermost hourglass level is 1x1
    bs = cfg.train.batch_size
    n = len(sampler) if sampler is not None else len(ds)  # what one pass yields (a subset, a rank's share)
    lone_last = train and bs > 1 and n % bs == 1 and cfg.data.input_size < 128
    return DataLoader(ds, batch_size=bs, shuffle=shuffle if sampler is None else False,
                      sampler=sampler, num_workers=cfg.data.workers, collate_fn=collate,
                      pin_memory=device.type == "cuda", generator=generator,
                      persistent_workers=False, drop_last=lone_last)


def check_sizes(cfg: Config, origin: dict[str, str] | None = None) -> None:
    """Refuse settings the network cannot train with, before any work is done (one line naming the flag)."""
    validate_config(cfg, origin)
    if cfg.run.train and cfg.train.epoch_samples and env_rank()[2] > 1:
        raise ConfigError("--epoch_samples is not supported with several processes (torchrun): each process "
                          "shards the whole split")


def model_from_dict(model_config: dict) -> StackedHourglass:
    """The network of a model configuration dict (``Config.model_config()``, or a checkpoint's)."""
    cin = input_channels(model_config["channels"]) if model_config.get("depth", True) else 3
    return build_model(model_config, cin)


def model_from_config(cfg: Config) -> StackedHourglass:
    if cfg.model.pretrained and cfg.model.joints != 16:  # the MPII weights' head has 16 heatmaps
        cfg.model.joints = 16
    return model_from_dict(cfg.model_config())


def load_pretrained_file(model: StackedHourglass, path: str) -> list[str]:
    """MPII weights (bearpaw ``hg_s2_b1`` layout) from ``path`` into ``model``; the missing keys."""
    try:
        return load_pretrained(model, read_checkpoint(path), str(path))
    except PretrainedError as e:
        raise CheckpointError(str(e)) from e


def apply_checkpoint_config(cfg: Config, ckpt_path: str, ckpt: dict, given: set[str]) -> None:
    """Take the model and data settings a checkpoint was trained with, unless the user set them.

    A model setting the user gave that differs from the checkpoint's is an error.
    """
    stored_model = ckpt.get("model_config")
    if not isinstance(stored_model, dict):
        raise CheckpointError(f"{ckpt_path}: checkpoint has no model configuration "
                              f"(not written by this project?)")
    stored_data = ckpt.get("data_config", {}) or {}
    check_stored_keys(stored_model, MODEL_KEYS, "model_config", ckpt_path)
    if isinstance(stored_data, dict):
        check_stored_keys(stored_data, DATA_KEYS, "data_config", ckpt_path)
    check_config(ckpt_path, stored_model, cfg.model_config(), given)
    for k in MODEL_KEYS:
        if k in stored_model:
            cfg.set(k, stored_model[k])
    differ = []
    for k in DATA_KEYS:
        if k in stored_data and k not in given:
            cfg.set(k, stored_data[k])
        elif k in stored_data and not _same_setting(k, cfg.get(k), stored_data[k]):
            differ.append(f"--{k} {cfg.get(k)} (checkpoint: {stored_data[k]})")
    if differ and cfg.run.train and cfg.train.finetune:  # its weights were trained on the checkpoint's input
        print(f"note: fine-tuning {ckpt_path} with " + ", ".join(differ) + ", as given")


def restore_training_settings(cfg: Config, ckpt_path: str, ckpt: dict, given: set[str]) -> dict[str, str]:
    """Resuming: take every training setting the checkpoint's run used that the user did not give again.

    Settings given explicitly win; when one differs from the checkpoint's, one line says so. Not given,
    ``--ckpt_dir`` is the resumed checkpoint's folder (the one above, for ``best_ckpt/model.pth``). Returns
    where each restored value came from (for error messages). A checkpoint without stored settings
    (an older format) keeps the flags as given, and a line says so.
    """
    stored = ckpt.get("config")
    if not isinstance(stored, dict):
        print(f"note: {ckpt_path} stores no training settings (older format); resuming with the flags given "
              f"and their defaults")
        return {}
    stored = stored_flags(stored, ckpt_path)
    origin, differ = {}, []
    for k, (_, f) in FLAGS.items():
        if k in NOT_RESTORED or k not in stored:
            continue
        v = stored[k]
        if k == "ckpt_dir":  # the run goes on beside the checkpoint it resumes, wherever that now lies
            folder = Path(ckpt_path).parent
            v = str(folder.parent if folder.name == "best_ckpt" else folder)
        if isinstance(f.default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if k in given:
            if not _same_setting(k, cfg.get(k), v):
                differ.append(f"--{k} {cfg.get(k)} (checkpoint: {v})")
        else:
            cfg.set(k, v)
            origin[k] = f"from {ckpt_path}"
    if differ:
        print(f"note: resuming {ckpt_path} with " + ", ".join(differ) + ", as given")
    return origin


def _same_setting(k: str, a, b) -> bool:
    """Equal values; folders and files compare as the paths they name (``ck/`` is ``./ck``)."""
    if k in PATH_KEYS and a and b:
        return Path(a).resolve() == Path(b).resolve()
    return a == b


def override_schedule(optimizer, scheduler, cfg: Config, given: set[str]) -> None:
    """Resuming with --lr, --lr_step or --lr_gamma given: the restored schedule continues with them.

    The optimizer and schedule states carry the checkpoint's values; the learning rate becomes what
    StepLR would give at this epoch had the run used the given ones from the start.
    """
    if not {"lr", "lr_step", "lr_gamma"} & given:
        return
    t = cfg.train
    scheduler.step_size, scheduler.gamma = t.lr_step, t.lr_gamma
    if "lr" in given:
        scheduler.base_lrs = [t.lr] * len(optimizer.param_groups)
    for g, base in zip(optimizer.param_groups, scheduler.base_lrs):
        g["initial_lr"] = base
        g["lr"] = base * t.lr_gamma ** (max(scheduler.last_epoch, 0) // t.lr_step)
    scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]


def load_for_inference(ckpt_path: str, cfg: Config, given: set[str]) -> tuple[StackedHourglass, dict]:
    """Model with a checkpoint's weights, and the checkpoint; ``cfg`` takes its settings."""
    ckpt = read_checkpoint(ckpt_path)
    apply_checkpoint_config(cfg, ckpt_path, ckpt, given)
    if "model_state_dict" not in ckpt:
        raise CheckpointError(f"{ckpt_path}: checkpoint has no model_state_dict")
    model = model_from_dict(cfg.model_config())
    load_model_state(model, ckpt_path, ckpt["model_state_dict"])
    return model, ckpt


def env_rank() -> tuple[int, int, int]:
    """(rank, local rank, world size) from torchrun's environment."""
    return (int(os.environ.get("RANK", 0)), int(os.environ.get("LOCAL_RANK", 0)),
            int(os.environ.get("WORLD_SIZE", 1)))
