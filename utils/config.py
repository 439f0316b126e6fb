"""One typed configuration for a run, its command-line flags, and what a checkpoint stores.

Every constant of the method (crop box, sigma, match radius, ...) has its default here
and is exposed as a flag; a checkpoint keeps the model and data parts so it alone
rebuilds its model and preprocessing.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, fields

from data.format import CANVAS, DEFAULT_CROP, FRAME_SHAPE, CropBox

MODEL_KEYS = ("channels", "depth", "stacks", "blocks", "features", "joints")
DATA_KEYS = ("crop", "input_size", "sigma", "channels", "depth", "depth_norm")


@dataclass
class Config:
    # data
    data_dir: str = "data/"
    depth: bool = True
    channels: str = "dec"
    depth_norm: str = "max"
    crop: str = str(DEFAULT_CROP)
    input_size: int = CANVAS
    sigma: float = 7.0
    rotate: float = 0.0
    scale_aug: float = 0.0
    warp_aug: float = 0.0
    noise_aug: float = 0.0
    augment: bool = True
    workers: int = 0
    max_samples: int = 0
    skip_bad: bool = False
    # model
    stacks: int = 2
    blocks: int = 1
    features: int = 256
    joints: int = 1
    pretrained: str = ""
    # training
    train: bool = True
    num_epochs: int = 200
    batch_size: int = 1
    lr: float = 5e-4
    lr_step: int = 30
    lr_gamma: float = 0.1
    stack_loss: str = "all"
    seed: int = 0
    ckpt: str = ""
    finetune: bool = False
    ckpt_dir: str = "checkpoints/"
    log_dir: str = "logs/"
    log_images: bool = True
    # evaluation
    val_data: bool = True
    save_imgs: bool = False
    output_dir: str = "output/"
    min_distance: float = 19.0
    peak_threshold: float = 0.1
    match_px: float = 8.0
    f1_px: float = 20.0
    threshold: float = 0.0
    # runtime
    device: str = "auto"
    precision: str = "auto"
    debug: bool = False

    def model_config(self) -> dict:
        return {k: getattr(self, k) for k in MODEL_KEYS}

    def data_config(self) -> dict:
        return {k: getattr(self, k) for k in DATA_KEYS}

    def to_dict(self) -> dict:
        return asdict(self)


def str2bool(v: str | bool) -> bool:
    """argparse type for True/False/yes/no/1/0."""
    if isinstance(v, bool):
        return v
    s = str(v).strip().lower()
    if s in ("true", "yes", "y", "1", "t", "on"):
        return True
    if s in ("false", "no", "n", "0", "f", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (True/False/yes/no/1/0), got {v!r}")


HELP = {
    "data_dir": "folder holding train_dataset/ and val_dataset/",
    "depth": "True: read depth (imageN.tif); False: read the RGB image (imageN.png)",
    "channels": "input channels from depth: dec (depth/edges/contours), depth (3 copies), "
                "conv (learned 1x1 convolution from 1 to 3)",
    "depth_norm": "depth to [0, 1]: max (divide by the maximum, the report's), height (height above a "
                  "table plane fitted in depth, 0..8 cm) or plane (the same above a plane fitted robustly in inverse "
                  "depth: exact for tilted cameras, ignores the floor and clutter)",
    "crop": "crop box of full 480x640 frames, top,left,height,width; 'none' keeps images as they are",
    "input_size": "side of the square network input; the 495 canvas is scaled to it",
    "sigma": "std of the target gaussians, in cropped-frame pixels",
    "rotate": "random rotation within +-DEG during training (0 = off)",
    "scale_aug": "random zoom by a factor in [1/(1+S), 1+S] during training (0 = off)",
    "warp_aug": "random perspective warp moving the image corners by up to this fraction of its size (0 = off)",
    "noise_aug": "random depth noise up to this std (normalised units), holes and blur during training (0 = off)",
    "augment": "flip / crop-and-rescale / rotation augmentation of the training split",
    "workers": "data loader worker processes",
    "max_samples": "use only the first N samples of each split (0 = all); for quick runs",
    "skip_bad": "check every sample before training and skip broken ones (a warning each, a count at "
                "the end) instead of stopping at the first",
    "stacks": "number of stacked hourglasses",
    "blocks": "residual blocks per hourglass stage",
    "features": "channels inside the hourglass",
    "joints": "heatmaps per stack before the corner head (16 with --pretrained MPII weights)",
    "pretrained": "MPII checkpoint in bearpaw/pytorch-pose hg_s2_b1 layout to start from",
    "train": "True trains, False evaluates --ckpt",
    "num_epochs": "number of training epochs",
    "batch_size": "samples per batch",
    "lr": "RMSprop learning rate",
    "lr_step": "divide the learning rate by 1/lr_gamma every this many epochs",
    "lr_gamma": "learning-rate factor at each step",
    "stack_loss": "all: sum the MSE of every stack's heatmap; last: only the last stack",
    "seed": "random seed (shuffling, augmentation, initialisation)",
    "ckpt": "checkpoint: resumed when training (unless --finetune), evaluated with --train False",
    "finetune": "with --ckpt while training: start from its weights with a fresh optimizer and epoch 0",
    "ckpt_dir": "where hg_ckpt_{epoch}.pth and best_ckpt/model.pth are written",
    "log_dir": "TensorBoard log folder",
    "log_images": "write input/target/prediction images to TensorBoard each epoch",
    "val_data": "True evaluates the validation split only, False both splits",
    "save_imgs": "write output/imageN.png: depth | network output | RGB with the top 4 peaks",
    "output_dir": "folder for --save_imgs pictures",
    "min_distance": "minimum distance between two peaks, cropped-frame pixels",
    "peak_threshold": "a peak must reach this fraction of the heatmap's maximum",
    "match_px": "a peak within this many cropped-frame pixels of a visible corner is a true positive",
    "f1_px": "radius, cropped-frame pixels, of the F1 line's one-to-one peak-corner assignment: a pair "
             "counts when strictly closer (the ViCoS benchmark uses 20 px)",
    "threshold": "F1 line: 0 reports the best of the score thresholds 0.01..0.99 (the ViCoS benchmark's "
                 "protocol) and the one it chose; a value in (0, 1) fixes it: a peak counts when its heatmap "
                 "value exceeds it (absolute; targets peak at 1.0)",
    "device": "auto (CUDA when present), cpu or cuda",
    "precision": "auto, fp32, bf16 or fp16 (autocast; bf16 uses channels_last on CPU)",
    "debug": "show full tracebacks",
}

CHOICES = {
    "channels": ("dec", "depth", "conv"),
    "depth_norm": ("max", "height", "plane"),
    "stack_loss": ("all", "last"),
    "device": ("auto", "cpu", "cuda"),
    "precision": ("auto", "fp32", "bf16", "fp16"),
}


class ConfigError(ValueError):
    """A flag is unknown, malformed or out of range; the message is one line and names the flag."""


class Parser(argparse.ArgumentParser):
    """An argparse parser that takes no abbreviated flags and raises :class:`ConfigError` instead of
    printing its usage and exiting: the caller prints the one line and exits 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        raise ConfigError(" ".join(str(message).split()))


def build_parser(description: str = "Corner detection of deformable fabric (stacked hourglass)"
                 ) -> argparse.ArgumentParser:
    """Parser with one flag per :class:`Config` field."""
    p = Parser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields(Config):
        default = f.default
        kw: dict = {"default": default, "help": HELP.get(f.name, f.name)}
        if isinstance(default, bool):
            # a bare `--debug` / `--skip_bad` means True; `--flag False` still works
            kw.update(type=str2bool, metavar="BOOL", nargs="?", const=True)
        elif isinstance(default, int):
            kw["type"] = int
        elif isinstance(default, float):
            kw["type"] = float
        else:
            kw["type"] = str
        if f.name in CHOICES:
            kw["choices"] = CHOICES[f.name]
        p.add_argument(f"--{f.name}", **kw)
    return p


def parse_config(argv: list[str] | None = None) -> tuple[Config, set[str]]:
    """Parse and check flags; also return the names the user set explicitly.

    Raises :class:`ConfigError` (one line naming the flag) for an unknown or abbreviated flag,
    a malformed value or one out of range.
    """
    parser = build_parser()
    ns = parser.parse_args(argv)
    # what was given is what a parse without defaults finds: the parser itself decides, so
    # `--flag=value`, a bare boolean flag and a value that starts with "--" are all counted right
    bare = build_parser()
    for a in bare._actions:
        a.default = argparse.SUPPRESS
    given = set(vars(bare.parse_args(argv)))
    cfg = Config(**vars(ns))
    validate_config(cfg)
    return cfg, given


def _fits_frame(crop: CropBox | None) -> bool:
    return crop is None or (crop.top + crop.height <= FRAME_SHAPE[0] and crop.left + crop.width <= FRAME_SHAPE[1])


_TYPE_WORDS = {bool: "True or False", int: "an integer", float: "a number", str: "a string"}


def _has_type(v, kind: type) -> bool:
    """``v`` fits a field whose default is of type ``kind`` (bool is not a number; an int is a float)."""
    if kind is bool or isinstance(v, bool):
        return kind is bool and isinstance(v, bool)
    if kind is float:
        return isinstance(v, (int, float))
    return isinstance(v, kind)


def validate_config(cfg: Config, origin: dict[str, str] | None = None) -> None:
    """Refuse a value the run cannot use, before any work is done: one line naming the flag.

    ``origin`` names where a value came from when not from the command line (e.g. a checkpoint).
    Training-only rules (BatchNorm's 1x1 level) apply when ``cfg.train``.
    """

    def bad(k: str, what: str) -> ConfigError:
        where = f" ({origin[k]})" if origin and k in origin else ""
        return ConfigError(f"--{k} {getattr(cfg, k)}{where}: {what}")

    for f in fields(Config):
        v = getattr(cfg, f.name)
        kind = type(f.default)
        if not _has_type(v, kind):
            raise bad(f.name, f"expected {_TYPE_WORDS[kind]}")
        if kind is float and not math.isfinite(v):
            raise bad(f.name, "must be a finite number")
        if f.name in CHOICES and v not in CHOICES[f.name]:
            raise bad(f.name, f"must be one of {', '.join(CHOICES[f.name])}")
    positive_ints = {"input_size": 64, "stacks": 1, "blocks": 1, "joints": 1, "batch_size": 1, "num_epochs": 1,
                     "lr_step": 1}
    for k, low in positive_ints.items():
        if getattr(cfg, k) < low:
            extra = ": the hourglass pools the input 64 times" if k == "input_size" else ""
            raise bad(k, f"must be at least {low}{extra}")
    for k in ("workers", "max_samples", "seed"):
        if getattr(cfg, k) < 0:
            raise bad(k, "must be 0 or more")
    if cfg.features < 8 or cfg.features % 2:
        raise bad("features", "must be an even number of at least 8 (each residual block halves it)")
    for k in ("lr", "min_distance", "match_px", "f1_px"):
        if getattr(cfg, k) <= 0:
            raise bad(k, "must be greater than 0")
    if not 0 < cfg.lr_gamma <= 1:
        raise bad("lr_gamma", "must be in (0, 1]: the learning rate is multiplied by it at each step")
    if cfg.sigma <= 0:
        raise bad("sigma", "must be greater than 0 (the std of the target gaussians: 0 makes them NaN, "
                           "a negative value all zero)")
    in_px = cfg.sigma * cfg.input_size / CANVAS
    if cfg.train and in_px < 0.5:  # in evaluation the targets only give the loss
        raise bad("sigma", f"is {in_px:.3g} pixels of the {cfg.input_size}-pixel network input, under half a pixel: "
                           f"the targets could miss the corners; use --sigma >= {0.5 * CANVAS / cfg.input_size:.3g} "
                           f"or a larger --input_size")
    if not 0 <= cfg.rotate <= 180:
        raise bad("rotate", "must be in [0, 180] degrees")
    if cfg.scale_aug < 0:
        raise bad("scale_aug", "must be 0 (off) or more")
    if not 0 <= cfg.warp_aug < 0.5:
        raise bad("warp_aug", "must be in [0, 0.5): at 0.5 of the size two image corners can meet")
    if not 0 <= cfg.noise_aug <= 1:
        raise bad("noise_aug", "must be in [0, 1] (normalised depth units)")
    if not 0 < cfg.peak_threshold <= 1:
        raise bad("peak_threshold", "must be in (0, 1]: a fraction of the heatmap's maximum")
    if not 0 <= cfg.threshold < 1:
        raise bad("threshold", "must be 0 (the best of 0.01..0.99) or in (0, 1)")
    try:
        crop = CropBox.parse(cfg.crop)
    except ValueError as e:
        raise ConfigError(str(e) + (f" ({origin['crop']})" if origin and "crop" in origin else "")) from e
    if not _fits_frame(crop):
        raise bad("crop", f"does not fit in a {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} frame (top+height <= "
                          f"{FRAME_SHAPE[0]}, left+width <= {FRAME_SHAPE[1]}); 'none' keeps images as they are")
    if cfg.train and cfg.batch_size == 1 and cfg.input_size < 128:
        raise ConfigError(f"--input_size {cfg.input_size} with --batch_size 1"
                          f"{' (' + origin['batch_size'] + ')' if origin and 'batch_size' in origin else ''} leaves "
                          f"the innermost hourglass level at 1x1, which BatchNorm cannot train on; use --input_size "
                          f">= 128 or --batch_size >= 2")


def flags_markdown() -> str:
    """The flag table of the README, made from the parser so it cannot drift."""
    rows = ["| flag | default | meaning |", "|---|---|---|"]
    for a in build_parser()._actions:
        if not a.option_strings or a.dest == "help":
            continue
        choices = f" ({'/'.join(a.choices)})" if a.choices else ""
        rows.append(f"| `{a.option_strings[0]}` | `{a.default}` | {a.help}{choices} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(flags_markdown())
