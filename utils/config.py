"""One typed configuration for a run, its command-line flags, and what a checkpoint stores.

A run's configuration is a :class:`Config` of typed sections (``cfg.data``, ``cfg.model``,
``cfg.train``, ``cfg.peaks``, ``cfg.eval``, ``cfg.run``). Each field is one flag: its name is the
flag's (flags stay flat: ``--lr``, not ``--train.lr``), its default the method's constant, and its
help, choices and checkpoint role live in the field's metadata, the one table the parser, the
README's flag table, the checks and the checkpoint reader all read. A checkpoint keeps the model
and data parts so it alone rebuilds its model and preprocessing.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import asdict, dataclass, field, fields

from data.files.camera import XTION_INTRINSICS
from data.files.crop import CANVAS, DEFAULT_CROP, FRAME_SHAPE, CropBox
from data.files.errors import UserError
from data.samples.targets import SIGMA
from utils.heatmaps.peaks import MIN_DISTANCE, PEAK_THRESHOLD
from utils.metrics.f1 import F1_PX
from utils.metrics.report import MATCH_PX


def opt(default, help: str, choices: tuple[str, ...] = (), stored: tuple[str, ...] = (),
        restore: bool = True, path: bool = False):
    """A flag: ``stored`` names the checkpoint dicts that keep it besides ``config`` (``model_config``,
    ``data_config``); ``restore`` False: resuming never takes it from the checkpoint (it belongs to one
    invocation, not to the training run); ``path``: compared as the path it names."""
    return field(default=default, metadata={"help": help, "choices": choices, "stored": stored,
                                            "restore": restore, "path": path})


@dataclass
class DataSettings:
    data_dir: str = opt("data/", "folder holding train_dataset/ and val_dataset/", path=True)
    depth: bool = opt(True, "True: read depth (imageN.tif); False: read the RGB image (imageN.png)",
                      stored=("model_config", "data_config"))
    channels: str = opt("dec", "input channels from depth: dec (depth/edges/contours), depth (3 copies), "
                               "conv (learned 1x1 convolution from 1 to 3)", choices=("dec", "depth", "conv"),
                        stored=("model_config", "data_config"))
    depth_norm: str = opt("max", "depth to [0, 1]: max (divide by the maximum, the report's), height (height above "
                                 "a table plane fitted in depth, 0..8 cm) or plane (the same above a plane fitted "
                                 "robustly in inverse depth: exact for tilted cameras, ignores the floor and clutter)",
                          choices=("max", "height", "plane"), stored=("data_config",))
    crop: str = opt(str(DEFAULT_CROP), "crop box of full 480x640 frames, top,left,height,width; 'none' keeps "
                                       "images as they are", stored=("data_config",))
    input_size: int = opt(CANVAS, "side of the square network input; the 495 canvas is scaled to it (given "
                                  "with --train False, it reads a checkpoint at another input)",
                          stored=("data_config",))
    sigma: float = opt(SIGMA, "std of the target gaussians, in cropped-frame pixels", stored=("data_config",))
    rotate: float = opt(0.0, "random rotation within +-DEG during training (0 = off)")
    scale_aug: float = opt(0.0, "random zoom by a factor in [1/(1+S), 1+S] during training (0 = off)")
    warp_aug: float = opt(0.0, "random perspective warp moving the image corners by up to this fraction of its "
                               "size (0 = off)")
    noise_aug: float = opt(0.0, "random depth noise up to this std (normalised units), holes and blur during "
                                "training (0 = off)")
    augment: bool = opt(True, "flip / crop-and-rescale / rotation augmentation of the training split")
    target: str = opt("label", "what the training heatmaps peak on: label (the CSVs' tape centroids, the "
                               "report's) or tip (the cloth's corner from the sidecars imageN.json; evaluation "
                               "still scores against the labels, moving the peaks by the tape's inset: "
                               "--tape_size)", choices=("label", "tip"), stored=("data_config",))
    workers: int = opt(0, "data loader worker processes", restore=False)
    max_samples: int = opt(0, "use only the first N samples of each split (0 = all); for quick runs")
    skip_bad: bool = opt(False, "check every sample before training and skip broken ones (a warning each, a count "
                                "at the end) instead of stopping at the first")


@dataclass
class ModelSettings:
    stacks: int = opt(2, "number of stacked hourglasses", stored=("model_config",))
    blocks: int = opt(1, "residual blocks per hourglass stage", stored=("model_config",))
    features: int = opt(256, "channels inside the hourglass", stored=("model_config",))
    joints: int = opt(1, "heatmaps per stack before the corner head (16 with --pretrained MPII weights)",
                      stored=("model_config",))
    pretrained: str = opt("", "MPII checkpoint in bearpaw/pytorch-pose hg_s2_b1 layout to start from", path=True)


@dataclass
class TrainSettings:
    num_epochs: int = opt(200, "number of training epochs")
    batch_size: int = opt(1, "samples per batch")
    lr: float = opt(5e-4, "RMSprop learning rate")
    lr_step: int = opt(30, "divide the learning rate by 1/lr_gamma every this many epochs")
    lr_gamma: float = opt(0.1, "learning-rate factor at each step")
    stack_loss: str = opt("all", "all: sum the MSE of every stack's heatmap; last: only the last stack",
                          choices=("all", "last"))
    seed: int = opt(0, "random seed (shuffling, augmentation, initialisation)")
    finetune: bool = opt(False, "with --ckpt while training: start from its weights with a fresh optimizer and "
                                "epoch 0", restore=False)
    ckpt_dir: str = opt("checkpoints/", "where hg_ckpt_{epoch}.pth and best_ckpt/model.pth are written", path=True)
    log_dir: str = opt("logs/", "TensorBoard log folder", path=True)
    log_images: bool = opt(True, "write input/target/prediction images to TensorBoard each epoch")
    epoch_samples: int = opt(0, "training samples per epoch (0 = the whole split): the epochs walk through a "
                                "shuffled order of the split this many at a time; shorter epochs for large sets "
                                "and finer --time_limit steps")
    time_limit: float = opt(0.0, "minutes: end the run after the last epoch that fits (each epoch's length "
                                 "taken as the longest so far), so that it ends inside a session or a lease "
                                 "(0 = none); resume with --ckpt", restore=False)


@dataclass
class PeakSettings:
    min_distance: float = opt(MIN_DISTANCE, "minimum distance between two peaks, cropped-frame pixels")
    peak_threshold: float = opt(PEAK_THRESHOLD, "a peak must reach this fraction of the heatmap's maximum")
    subpixel: bool = opt(True, "place each peak at the vertex of a parabola through its heatmap-grid neighbours "
                               "(utils/heatmaps/subpixel.py); False: the integer input pixel, as the report")


# threshold and f1_px only shape the F1 report line, which checkpoint selection does not use
@dataclass
class EvalSettings:
    val_data: bool = opt(True, "True evaluates the validation split only, False both splits", restore=False)
    save_imgs: bool = opt(False, "write output/imageN.png: depth | network output | RGB with the top 4 peaks",
                          restore=False)
    output_dir: str = opt("output/", "folder for --save_imgs pictures", restore=False)
    match_px: float = opt(MATCH_PX, "a peak within this many cropped-frame pixels of a visible corner is a true "
                                    "positive")
    f1_px: float = opt(F1_PX, "radius, cropped-frame pixels, of the F1 line's one-to-one peak-corner assignment: "
                              "a pair counts when strictly closer (the ViCoS benchmark uses 20 px)", restore=False)
    threshold: float = opt(0.0, "F1 line: 0 reports the best of the score thresholds 0.01..0.99 (the ViCoS "
                                "benchmark's protocol) and the one it chose; a value in (0, 1) fixes it: a peak "
                                "counts when its heatmap value exceeds it (absolute; targets peak at 1.0)",
                           restore=False)
    tape_size: float = opt(0.0, "side (mm) of the square tapes whose centroids the evaluated labels are: each "
                                "peak moves along its approach direction by the difference between that tape's "
                                "centroid inset and the one the checkpoint learned (utils/heatmaps/tip.py); 0: "
                                "the dataset's meta.json tape_range when it has one, else no move", restore=False)
    fx: float = opt(XTION_INTRINSICS[0], "focal length (px at 640x480) of the evaluated frames' camera: turns "
                                         "--tape_size's millimetres into pixels", restore=False)


@dataclass
class RunSettings:
    train: bool = opt(True, "True trains, False evaluates --ckpt", restore=False)
    ckpt: str = opt("", "checkpoint: resumed when training (unless --finetune), evaluated with --train False",
                    restore=False)
    device: str = opt("auto", "auto (CUDA when present), cpu or cuda", choices=("auto", "cpu", "cuda"),
                      restore=False)
    precision: str = opt("auto", "auto, fp32, bf16 or fp16 (autocast; bf16 uses channels_last on CPU)",
                         choices=("auto", "fp32", "bf16", "fp16"))
    debug: bool = opt(False, "show full tracebacks", restore=False)


# section name -> its settings class, in the order of the flag table
SECTIONS = {"data": DataSettings, "model": ModelSettings, "train": TrainSettings, "peaks": PeakSettings,
            "eval": EvalSettings, "run": RunSettings}


@dataclass
class Config:
    data: DataSettings = field(default_factory=DataSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    peaks: PeakSettings = field(default_factory=PeakSettings)
    eval: EvalSettings = field(default_factory=EvalSettings)
    run: RunSettings = field(default_factory=RunSettings)

    @classmethod
    def of(cls, **flags) -> Config:
        """A configuration from flag names (``Config.of(lr=1e-3, input_size=128)``); unknown names raise."""
        cfg = cls()
        for k, v in flags.items():
            cfg.set(k, v)
        return cfg

    def get(self, flag: str):
        return getattr(getattr(self, _section_of(flag)), flag)

    def set(self, flag: str, value) -> None:
        setattr(getattr(self, _section_of(flag)), flag, value)

    def flat(self) -> dict:
        """Every flag and its value, by flag name."""
        return {k: self.get(k) for k in FLAGS}

    def model_config(self) -> dict:
        return {k: self.get(k) for k in MODEL_KEYS}

    def data_config(self) -> dict:
        return {k: self.get(k) for k in DATA_KEYS}

    def to_dict(self) -> dict:
        """The stored form: one dict per section."""
        return asdict(self)


# flag name -> its field, derived from the sections (flag names are unique across them)
FLAGS = {f.name: (section, f) for section, kind in SECTIONS.items() for f in fields(kind)}
assert len(FLAGS) == sum(len(fields(k)) for k in SECTIONS.values()), "a flag name is in two sections"
MODEL_KEYS = ("channels", "depth", *(k for k, (s, f) in FLAGS.items() if s == "model" and
                                     "model_config" in f.metadata["stored"]))
DATA_KEYS = tuple(k for k, (_, f) in FLAGS.items() if "data_config" in f.metadata["stored"])
NOT_RESTORED = tuple(k for k, (_, f) in FLAGS.items() if not f.metadata["restore"])
PATH_KEYS = tuple(k for k, (_, f) in FLAGS.items() if f.metadata["path"])


def _section_of(flag: str) -> str:
    try:
        return FLAGS[flag][0]
    except KeyError:
        raise ConfigError(f"unknown setting {flag!r}") from None


def default_of(flag: str):
    return FLAGS[flag][1].default


def stored_flags(stored: dict, path: str | os.PathLike) -> dict:
    """A checkpoint's stored ``config`` as flag -> value: by sections, or flat (checkpoints before the
    sections). A key that is no setting is an error naming the file and the key, never silently dropped."""
    where = f"{path}: stored configuration"
    flat: dict = {}
    for k, v in stored.items():
        if k in SECTIONS and isinstance(v, dict):
            for kk, vv in v.items():
                if kk not in FLAGS or FLAGS[kk][0] != k:
                    raise ConfigError(f"{where} has an unknown setting {k}.{kk!s}")
                flat[kk] = vv
        elif k in FLAGS:
            flat[k] = v
        else:
            raise ConfigError(f"{where} has an unknown setting {k!r}")
    return flat


def check_stored_keys(stored: dict, allowed: tuple[str, ...], what: str, path: str | os.PathLike) -> None:
    """A checkpoint's ``model_config`` / ``data_config`` holds only the keys it may hold."""
    extra = [k for k in stored if k not in allowed]
    if extra:
        raise ConfigError(f"{path}: {what} has an unknown setting {extra[0]!r} (known: {', '.join(allowed)})")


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


class ConfigError(UserError):
    """A flag is unknown, malformed or out of range; the message is one line and names the flag."""


class Parser(argparse.ArgumentParser):
    """An argparse parser that takes no abbreviated flags and raises :class:`ConfigError` instead of
    printing its usage and exiting: the caller prints the one line and exits 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        raise ConfigError(" ".join(str(message).split()))


SECTION_TITLES = {"data": "data (files, samples, augmentation)", "model": "model (the network)",
                  "train": "training", "peaks": "peaks (heatmap -> corners)", "eval": "evaluation",
                  "run": "run (mode, checkpoint, device)"}


def build_parser(description: str = "Corner detection of deformable fabric (stacked hourglass)"
                 ) -> argparse.ArgumentParser:
    """Parser with one flag per setting, grouped by section in ``--help``."""
    p = Parser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    groups = {s: p.add_argument_group(SECTION_TITLES[s]) for s in SECTIONS}
    for name, (section, _) in FLAGS.items():
        groups[section].add_argument(f"--{name}", **flag_kwargs(name))
    return p


def flag_kwargs(name: str) -> dict:
    """``add_argument`` keywords of one setting's flag (type, default, help, choices), from its field: the same
    flag in another entry point (realtime.py's ``--crop``) is this one, not a copy that can drift."""
    f = FLAGS[name][1]
    default = f.default
    kw: dict = {"default": default, "help": f.metadata["help"]}
    if isinstance(default, bool):
        # a bare `--debug` / `--skip_bad` means True; `--flag False` still works
        kw.update(type=str2bool, metavar="BOOL", nargs="?", const=True)
    elif isinstance(default, int):
        kw["type"] = int
    elif isinstance(default, float):
        kw["type"] = float
    else:
        kw["type"] = str
    if f.metadata["choices"]:
        kw["choices"] = f.metadata["choices"]
    return kw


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
    cfg = Config.of(**vars(ns))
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
    Training-only rules (BatchNorm's 1x1 level) apply when ``cfg.run.train``.
    """
    v = cfg.flat()

    def bad(k: str, what: str) -> ConfigError:
        where = f" ({origin[k]})" if origin and k in origin else ""
        return ConfigError(f"--{k} {v[k]}{where}: {what}")

    for name, (_, f) in FLAGS.items():
        kind = type(f.default)
        if not _has_type(v[name], kind):
            raise bad(name, f"expected {_TYPE_WORDS[kind]}")
        if kind is float and not math.isfinite(v[name]):
            raise bad(name, "must be a finite number")
        choices = f.metadata["choices"]
        if choices and v[name] not in choices:
            raise bad(name, f"must be one of {', '.join(choices)}")
    positive_ints = {"input_size": 64, "stacks": 1, "blocks": 1, "joints": 1, "batch_size": 1, "num_epochs": 1,
                     "lr_step": 1}
    for k, low in positive_ints.items():
        if v[k] < low:
            extra = ": the hourglass pools the input 64 times" if k == "input_size" else ""
            raise bad(k, f"must be at least {low}{extra}")
    for k in ("workers", "max_samples", "seed", "epoch_samples"):
        if v[k] < 0:
            raise bad(k, "must be 0 or more")
    if v["features"] < 8 or v["features"] % 2:
        raise bad("features", "must be an even number of at least 8 (each residual block halves it)")
    if v["tape_size"] < 0:
        raise bad("tape_size", "must be 0 (the dataset's, or none) or a tape side in millimetres")
    for k in ("lr", "min_distance", "match_px", "f1_px", "fx"):
        if v[k] <= 0:
            raise bad(k, "must be greater than 0")
    if 0 < v["epoch_samples"] < v["batch_size"]:
        raise bad("epoch_samples", f"must be 0 (the whole split) or at least --batch_size ({v['batch_size']})")
    if v["time_limit"] < 0:
        raise bad("time_limit", "must be 0 (none) or more minutes")
    if not 0 < v["lr_gamma"] <= 1:
        raise bad("lr_gamma", "must be in (0, 1]: the learning rate is multiplied by it at each step")
    if v["sigma"] <= 0:
        raise bad("sigma", "must be greater than 0 (the std of the target gaussians: 0 makes them NaN, "
                           "a negative value all zero)")
    training, size = cfg.run.train, v["input_size"]
    in_px = v["sigma"] * size / CANVAS
    if training and in_px < 0.5:  # in evaluation the targets only give the loss
        raise bad("sigma", f"is {in_px:.3g} pixels of the {size}-pixel network input, under half a pixel: "
                           f"the targets could miss the corners; use --sigma >= {0.5 * CANVAS / size:.3g} "
                           f"or a larger --input_size")
    if not 0 <= v["rotate"] <= 180:
        raise bad("rotate", "must be in [0, 180] degrees")
    if v["scale_aug"] < 0:
        raise bad("scale_aug", "must be 0 (off) or more")
    if not 0 <= v["warp_aug"] < 0.5:
        raise bad("warp_aug", "must be in [0, 0.5): at 0.5 of the size two image corners can meet")
    if not 0 <= v["noise_aug"] <= 1:
        raise bad("noise_aug", "must be in [0, 1] (normalised depth units)")
    if not 0 < v["peak_threshold"] <= 1:
        raise bad("peak_threshold", "must be in (0, 1]: a fraction of the heatmap's maximum")
    if not 0 <= v["threshold"] < 1:
        raise bad("threshold", "must be 0 (the best of 0.01..0.99) or in (0, 1)")
    try:
        crop = CropBox.parse(v["crop"])
    except ValueError as e:
        raise ConfigError(str(e) + (f" ({origin['crop']})" if origin and "crop" in origin else "")) from e
    if not _fits_frame(crop):
        raise bad("crop", f"does not fit in a {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} frame (top+height <= "
                          f"{FRAME_SHAPE[0]}, left+width <= {FRAME_SHAPE[1]}); 'none' keeps images as they are")
    if training and v["batch_size"] == 1 and size < 128:
        raise ConfigError(f"--input_size {size} with --batch_size 1"
                          f"{' (' + origin['batch_size'] + ')' if origin and 'batch_size' in origin else ''} leaves "
                          f"the innermost hourglass level at 1x1, which BatchNorm cannot train on; use --input_size "
                          f">= 128 or --batch_size >= 2")


def flags_markdown() -> str:
    """The flag table of the README, made from the parser so it cannot drift."""
    rows = ["| flag | default | meaning |", "|---|---|---|"]
    for group in build_parser()._action_groups:
        if group.title not in SECTION_TITLES.values():
            continue
        rows.append(f"| **{group.title}** | | |")
        for a in group._group_actions:
            choices = f" ({'/'.join(a.choices)})" if a.choices else ""
            rows.append(f"| `{a.option_strings[0]}` | `{a.default}` | {a.help}{choices} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(flags_markdown())
