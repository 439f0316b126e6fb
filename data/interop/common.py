"""What the interop readers and writers share: sample records, resizing, naming, sidecars, splits, stats.

:mod:`data.interop.vicos`, :mod:`data.interop.coco` and the report's layout all read into :class:`Sample` records and
write through these helpers; :mod:`data.interop.convert` is the command line over them (this module imports
none of them, so there is no circle).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.crop import CANVAS
from data.files.errors import DatasetError, UserError
from data.files.images import depth_to_metres, read_raw_array, read_rgb, write_depth_tif, write_rgb_png
from data.files.labels import COLORS, EXTRA_CORNER, corner_names, format_corners_csv, parse_corners_csv
from data.files.layout import natural_key

SPLITS = ("train", "val")
SAMPLE_NAME = re.compile(r"^image\d+$")
SIDECAR_VERSION = 1
Loader = Callable[[], tuple["np.ndarray | None", "np.ndarray | None"]]  # depth (m, 0 = none), RGB uint8


@dataclass
class Sample:
    """One image of any source, before resizing."""

    source: str  # provenance for messages and sources.csv (path relative to the source root)
    names: list[str]  # corner names in label order (colours, then corner5, ...)
    corners: np.ndarray  # (K, 2) row, col in the source image; NaN = position unknown (invisible)
    directions: np.ndarray  # (K, 2) row, col of the point giving each corner's grasp direction; NaN = none
    load: Loader
    fields: dict[str, str] = field(default_factory=dict)  # e.g. {"bg": "2", "cloth": "7"} for --split_by
    split: str | None = None  # split the source already assigns (report folders, COCO train/val files)
    name: str | None = None  # sample name the source gives (imageN), kept when free
    scale: tuple[float, float] = (1.0, 1.0)  # this image's pixels per pixel of the original data (row, col)
    depth_fmt: str = "uint16"


@dataclass
class ResizedSample:
    """A sample resized to its output frame."""

    depth: np.ndarray | None
    rgb: np.ndarray | None
    names: list[str]
    corners: np.ndarray  # (K, 2) in the output frame, may lie outside it
    directions: np.ndarray
    shape: tuple[int, int]
    scale: tuple[float, float]

    @property
    def in_frame(self) -> np.ndarray:
        c = self.corners
        with np.errstate(invalid="ignore"):
            return (np.isfinite(c).all(axis=1) & (c[:, 0] >= 0) & (c[:, 0] < self.shape[0])
                    & (c[:, 1] >= 0) & (c[:, 1] < self.shape[1]))

    def label_points(self) -> np.ndarray:
        """Corners for the CSV: outside the frame -> invisible; never exactly (0, 0)."""
        pts = self.corners.copy()
        pts[~self.in_frame] = np.nan
        # The CSV reads "0,0" as invisible, so a real corner that rounds to the origin
        # is nudged by 0.01 px (far below the 0.5 px the conversion promises).
        origin = (np.round(pts[:, 0], 2) == 0) & (np.round(pts[:, 1], 2) == 0)
        pts[origin, 0] = 0.01
        return pts


# --- geometry -------------------------------------------------------------------------
def parse_size(text: str) -> str | tuple[int, int]:
    """``auto`` (longer side at most the 495 canvas), ``none`` (keep) or ``HxW``."""
    t = str(text).strip().lower()
    if t in ("auto", "none"):
        return t
    m = re.fullmatch(r"(\d+)\s*[x,]\s*(\d+)", t)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise UserError(f"--size expects auto, none or HxW (rows x columns, e.g. 279x495), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def target_shape(shape: Sequence[int], size: str | tuple[int, int]) -> tuple[int, int]:
    """Output (rows, cols) of an image of ``shape`` under ``--size``."""
    h, w = int(shape[0]), int(shape[1])
    if size == "none":
        return h, w
    if size == "auto":
        # The network's input is a 495 canvas: a larger image would be shrunk at every
        # load anyway, so shrink it once here; smaller images are kept as they are.
        s = min(1.0, CANVAS / max(h, w))
        return max(2, int(round(h * s))), max(2, int(round(w * s)))
    return size  # type: ignore[return-value]


def scale_points(pts: np.ndarray, src: Sequence[int], dst: Sequence[int]) -> np.ndarray:
    """Map (row, col) points from a ``src``-shaped image to the ``dst``-shaped resize of it."""
    s = np.array([dst[0] / src[0], dst[1] / src[1]], dtype=np.float64)
    return (np.asarray(pts, dtype=np.float64).reshape(-1, 2) + 0.5) * s - 0.5


def resize_depth(depth: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Nearest-neighbour (pixel-centre exact) resize: no invented depths between a reading and a hole."""
    from data.files.opencv import cv2

    if tuple(depth.shape[:2]) == tuple(shape):
        return depth
    return cv2.resize(depth, (int(shape[1]), int(shape[0])), interpolation=cv2.INTER_NEAREST_EXACT)


def resize_rgb(rgb: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    from data.files.opencv import cv2

    if tuple(rgb.shape[:2]) == tuple(shape):
        return rgb
    shrink = shape[0] * shape[1] < rgb.shape[0] * rgb.shape[1]
    return cv2.resize(rgb, (int(shape[1]), int(shape[0])), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_sample(sample: Sample, size: str | tuple[int, int]) -> ResizedSample:
    """Load a sample and resize it and its points to the output frame."""
    depth, rgb = sample.load()
    if depth is None and rgb is None:
        raise DatasetError(f"{sample.source}: neither a depth nor an RGB image")
    frame = tuple(rgb.shape[:2]) if rgb is not None else tuple(depth.shape[:2])  # points are in this frame
    if depth is not None and rgb is not None and depth.shape[:2] != frame:
        depth = resize_depth(depth, frame)
    out = target_shape(frame, size)
    corners = scale_points(sample.corners, frame, out)
    directions = scale_points(sample.directions, frame, out)
    scale = (sample.scale[0] * out[0] / frame[0], sample.scale[1] * out[1] / frame[1])
    return ResizedSample(resize_depth(depth, out) if depth is not None else None,
                    resize_rgb(rgb, out) if rgb is not None else None,
                    list(sample.names), corners, directions, (int(out[0]), int(out[1])), scale)


def pad_names(names: list[str], corners: np.ndarray, directions: np.ndarray
              ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Make sure the four colours exist (the report's CSV needs them), as invisible rows if absent."""
    names = list(names)
    corners = np.asarray(corners, np.float64).reshape(-1, 2)
    directions = np.asarray(directions, np.float64).reshape(-1, 2)
    missing = [c for c in COLORS if c not in names]
    if missing:
        names = names + missing
        nan = np.full((len(missing), 2), np.nan)
        corners, directions = np.vstack([corners, nan]), np.vstack([directions, nan])
    order = sorted(range(len(names)), key=lambda i: (COLORS.index(names[i]) if names[i] in COLORS
                                                    else int(names[i][len("corner"):]) - 1))
    return [names[i] for i in order], corners[order], directions[order]


def positional_names(k: int) -> list[str]:
    """Names of k corners listed in order: red, green, yellow, blue, corner5, ..."""
    return corner_names(max(0, k - len(COLORS)))[:max(k, 0)] if k >= len(COLORS) else list(COLORS[:k])


def is_corner_name(name: str) -> bool:
    return name in COLORS or bool(EXTRA_CORNER.match(name))


# --- sidecar --------------------------------------------------------------------------------
def _pt(p: np.ndarray) -> list[float] | None:
    return [float(p[0]), float(p[1])] if np.isfinite(p).all() else None


def make_sidecar(source: str, prep: ResizedSample) -> dict:
    """The ``imageN.json`` next to a sample: what the CSV cannot hold, in (row, col) output pixels."""
    inside = prep.in_frame
    return {
        "version": SIDECAR_VERSION,
        "source": source,
        "shape": list(prep.shape),
        "scale": [float(prep.scale[0]), float(prep.scale[1])],  # output pixels per original pixel
        "corners": [{"name": n, "point": _pt(c), "direction": _pt(d), "in_frame": bool(i)}
                    for n, c, d, i in zip(prep.names, prep.corners, prep.directions, inside)],
    }


def apply_sidecar(where: str, side: dict, names: list[str], corners: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, str | None, tuple[float, float]]:
    """Corners (CSV's visible ones kept, out-of-frame ones restored), directions, source, scale."""
    if not isinstance(side, dict) or not isinstance(side.get("corners"), list):
        raise DatasetError(f"{where}: sidecar must be an object with a 'corners' list")
    corners = np.array(corners, dtype=np.float64).reshape(-1, 2)
    directions = np.full_like(corners, np.nan)
    index = {n: i for i, n in enumerate(names)}
    for k, entry in enumerate(side["corners"]):
        if not isinstance(entry, dict) or entry.get("name") not in index:
            raise DatasetError(f"{where}: corners[{k}] names no corner of the label file ({entry!r:.80})")
        i = index[entry["name"]]
        for key in ("point", "direction"):
            v = entry.get(key)
            if v is not None and not (isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)):
                raise DatasetError(f"{where}: corners[{k}].{key} must be [row, col] or null, got {v!r}")
        if entry.get("direction") is not None:
            directions[i] = entry["direction"]
        p = entry.get("point")
        if p is None:
            continue
        if np.isfinite(corners[i]).all():
            # the label file wins (it may have been corrected by hand) unless it is just the
            # sidecar's point rounded to the CSV's 0.01 px (or nudged off the origin)
            if np.abs(corners[i] - p).max() <= 0.0101:
                corners[i] = p
        elif not entry.get("in_frame", True):
            corners[i] = p
    scale = side.get("scale", [1.0, 1.0])
    if not (isinstance(scale, list) and len(scale) == 2 and all(_is_num(x) and x > 0 for x in scale)):
        raise DatasetError(f"{where}: 'scale' must be two positive numbers, got {scale!r}")
    src = side.get("source")
    return corners, directions, (str(src) if src is not None else None), (float(scale[0]), float(scale[1]))


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# --- the report's layout as a source -----------------------------------------------------------
def read_report(src: Path) -> list[Sample]:
    """Samples of a folder with ``train_dataset``/``val_dataset`` (or one split folder itself)."""
    from data.files.layout import list_samples

    dirs = [(s, src / f"{s}_dataset") for s in SPLITS if (src / f"{s}_dataset").is_dir()]
    if not dirs:
        if not any(src.glob("*.csv")):
            raise DatasetError(f"{src}: no train_dataset/ or val_dataset/ folder and no imageN.csv in it")
        dirs = [(None, src)]
    out = []
    for split, d in dirs:
        for f in list_samples(d):
            names, pts = parse_corners_csv(_read_text(f.csv), f.csv, shape=None)
            side_path = f.csv.with_suffix(".json")
            directions, source, scale = np.full_like(pts, np.nan), str(f.csv.relative_to(src)), (1.0, 1.0)
            if side_path.is_file():
                try:
                    side = json.loads(_read_text(side_path))
                except json.JSONDecodeError as e:
                    raise DatasetError(f"{side_path}: not valid JSON ({e})") from e
                pts, directions, s, scale = apply_sidecar(str(side_path), side, names, pts)
                source = s or source
            fmt = "uint16"
            if f.depth is not None and f.depth.suffix.lower() in (".tif", ".tiff"):
                fmt = "float" if _tiff_is_float(f.depth) else "uint16"
            out.append(Sample(source, names, pts, directions, _report_loader(f.depth, f.rgb), split=split,
                              name=f.name, scale=scale, depth_fmt=fmt))
    return out


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e})") from e


def _tiff_is_float(path: Path) -> bool:
    import tifffile

    try:
        with tifffile.TiffFile(path) as t:
            return t.pages[0].dtype.kind == "f"
    except Exception:  # unreadable files are reported by the loader with a better message
        return False


def _report_loader(depth_path: Path | None, rgb_path: Path | None) -> Loader:
    def load():
        depth = depth_to_metres(read_raw_array(depth_path), depth_path) if depth_path else None
        rgb = read_rgb(rgb_path, crop=None) if rgb_path else None
        return depth, rgb

    return load


# --- splitting -------------------------------------------------------------------------------------
def assign_splits(samples: list[Sample], split: float | None, split_by: str | None = None,
                  val_groups: Sequence[str] | None = None, seed: int = 0) -> tuple[list[str], list[str]]:
    """Split of every sample, and the groups held out for validation (with ``split_by``).

    ``split_by FIELD`` keeps whole groups (towels, backgrounds) in one split, ``split``
    being the share of groups for training; otherwise the sources' own splits are kept
    when they all have one and ``split`` is not given, else a seeded ``split`` share trains.
    """
    ratio = 0.8 if split is None else split
    if not 0.0 <= ratio <= 1.0:
        raise UserError(f"--split must be in [0, 1], got {ratio}")
    rng = np.random.default_rng(seed)
    if split_by:
        for s in samples:
            if split_by not in s.fields:
                have = ", ".join(sorted(s.fields)) or "none"
                raise DatasetError(f"{s.source}: no field {split_by!r} for --split_by (fields here: {have})")
        groups = sorted({s.fields[split_by] for s in samples}, key=natural_key)
        if val_groups:
            unknown = [g for g in val_groups if g not in groups]
            if unknown:
                raise UserError(f"--val_groups {', '.join(unknown)}: no such {split_by} "
                                 f"(there are {', '.join(groups)})")
            held = list(val_groups)
        else:
            n_val = int(round((1.0 - ratio) * len(groups)))
            if 0 < ratio < 1 and len(groups) > 1:
                n_val = min(max(n_val, 1), len(groups) - 1)  # both splits get at least one group
            held = sorted((groups[i] for i in rng.permutation(len(groups))[:n_val]), key=natural_key)
        return ["val" if s.fields[split_by] in held else "train" for s in samples], held
    if split is None and samples and all(s.split in SPLITS for s in samples):
        return [str(s.split) for s in samples], []
    n_train = int(round(ratio * len(samples)))
    order = rng.permutation(len(samples))
    where = ["val"] * len(samples)
    for i in order[:n_train]:
        where[i] = "train"
    return where, []


def plan_names(samples: list[Sample]) -> list[str]:
    """Unique sample names: a source's ``imageN`` kept when free, the others numbered after."""
    used: set[str] = set()
    out: list[str | None] = [None] * len(samples)
    for i, s in enumerate(samples):
        if s.name and SAMPLE_NAME.match(s.name) and s.name not in used:
            out[i] = s.name
            used.add(s.name)
    n = 0
    for i in range(len(samples)):
        if out[i] is None:
            while f"image{n}" in used:
                n += 1
            out[i] = f"image{n}"
            used.add(f"image{n}")
    return [str(o) for o in out]


def refuse_overwrite(paths: list[Path], force: bool) -> None:
    """Stop before writing anything when an output file exists, unless ``--force``."""
    if force:
        return
    taken = [p for p in paths if p.exists()]
    if taken:
        more = f" and {len(taken) - 1} other files" if len(taken) > 1 else ""
        raise DatasetError(f"{taken[0]}{more}: already exist; nothing was written (pass --force to overwrite)")


# --- the report's layout as a target ---------------------------------------------------------
REPORT_SUFFIXES = (".tif", ".png", ".json", ".csv")  # the CSV last: a sample with a CSV is complete


@dataclass
class Stats:
    """What a conversion wrote."""

    counts: dict[str, int] = field(default_factory=lambda: {s: 0 for s in SPLITS})
    corners: int = 0
    outside: int = 0
    directions: int = 0
    no_depth: int = 0
    shapes: set = field(default_factory=set)
    scales: set = field(default_factory=set)
    held_out: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # labelling-tool images without any label
    seconds: float = 0.0

    def add(self, split: str, prep: ResizedSample) -> None:
        self.counts[split] += 1
        known = np.isfinite(prep.corners).all(axis=1)
        self.corners += int(known.sum())
        self.outside += int((known & ~prep.in_frame).sum())
        self.directions += int(np.isfinite(prep.directions).all(axis=1).sum())
        self.no_depth += int(prep.depth is None)
        self.shapes.add(prep.shape)
        self.scales.add((round(prep.scale[0], 6), round(prep.scale[1], 6)))


def _progress(items, total: int, show: bool, desc: str):
    from tqdm import tqdm

    return tqdm(items, total=total, disable=not show, desc=desc, unit="img", dynamic_ncols=True)


def write_report(samples: list[Sample], out: Path, size, splits: list[str], force: bool = False,
                 progress: bool = True) -> Stats:
    """Write the samples in the report's layout under ``out/{train,val}_dataset``."""
    names = plan_names(samples)
    folders = {s: out / f"{s}_dataset" for s in SPLITS}
    planned = [folders[sp] / f"{n}{suf}" for n, sp in zip(names, splits) for suf in REPORT_SUFFIXES]
    refuse_overwrite(planned + [out / "sources.csv"], force)
    for f in folders.values():
        f.mkdir(parents=True, exist_ok=True)
    if force:  # a name re-split into the other folder must not stay behind as a duplicate sample
        for n, sp in zip(names, splits):
            for other in SPLITS:
                if other != sp:
                    for suf in (*REPORT_SUFFIXES, ".tiff", ".npy"):
                        (folders[other] / f"{n}{suf}").unlink(missing_ok=True)
    mine = set(names)
    left = sum(1 for f in folders.values() for p in f.glob("*.csv") if p.stem not in mine)
    if left:
        print(f"warning: {left} samples in {out} were not written by this run and will be loaded with it; "
              f"convert into an empty --out to avoid mixing", file=sys.stderr)
    stats, rows, t0 = Stats(), [], time.perf_counter()
    for s, name, sp in _progress(zip(samples, names, splits), len(samples), progress, "convert"):
        prep = resize_sample(s, size)
        prep.names, prep.corners, prep.directions = pad_names(prep.names, prep.corners, prep.directions)
        d = folders[sp]
        for suf in (".tif", ".png"):
            stale = d / f"{name}{suf}"
            if stale.exists():  # with --force: an old image of another kind must not pair with new labels
                stale.unlink()
        if prep.depth is not None:
            write_depth_tif(d / f"{name}.tif", prep.depth, fmt=s.depth_fmt)
        if prep.rgb is not None:  # zlib level 1: the default level spends most of a conversion's time
            write_rgb_png(d / f"{name}.png", prep.rgb, compress_level=1)
        atomic_write_bytes(d / f"{name}.json", (json.dumps(make_sidecar(s.source, prep), indent=1) + "\n").encode())
        atomic_write_bytes(d / f"{name}.csv", format_corners_csv(prep.label_points(), prep.names).encode())
        stats.add(sp, prep)
        rows.append((sp, name, s.source, *prep.shape, *prep.scale))
    write_sources(out / "sources.csv", rows)
    stats.seconds = time.perf_counter() - t0
    return stats


def write_sources(path: Path, rows: list[tuple]) -> None:
    """``sources.csv``: split, name, source, height, width, scale_row, scale_col per sample."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(("split", "name", "source", "height", "width", "scale_row", "scale_col"))
    for r in rows:
        w.writerow((*r[:5], f"{r[5]:.8g}", f"{r[6]:.8g}"))
    atomic_write_bytes(path, buf.getvalue().encode())
