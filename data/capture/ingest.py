"""Turn real captures into dataset samples: a ROS bag or a folder of capture files.

``python -m data.capture.ingest SRC --out DATA_DIR`` pairs depth with RGB, crops both to
the loader's crop box, annotates the corners from the tape colours and writes
``imageN.tif``, ``imageN.png`` and ``imageN.csv`` into ``DATA_DIR/train_dataset``
and ``DATA_DIR/val_dataset``. Existing samples are never overwritten.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data.capture.annotate import annotate_rgb, draw_preview, load_colors
from data.capture.rosbag import choose_topics, iter_bag_frames, open_reader
from data.files.crop import DEFAULT_CROP, FRAME_SHAPE, CropBox, crop_frame
from data.files.errors import DatasetError, UserError
from data.files.images import DEPTH_SUFFIXES, depth_to_metres, read_raw_array, read_rgb, write_depth_tif, write_rgb_png
from data.files.labels import COLORS, read_corners_csv, write_corners_csv
from data.files.layout import highest_sample_number, natural_key

SPLITS = ("train_dataset", "val_dataset")
CAPTURE_RGB = re.compile(r"^image(\d+)_rgb\.png$", re.IGNORECASE)
SPLIT_BLOCK = 20  # split is exact within each block of 20 consecutive samples


@dataclass
class Capture:
    """One registered depth + RGB full frame (or crop) to turn into a sample."""

    name: str  # where it came from, for messages
    depth_m: np.ndarray  # float32 metres, 0 = none
    rgb: np.ndarray  # uint8 RGB
    depth_fmt: str  # "uint16" or "float": how to store it
    labels: np.ndarray | None = None  # (4, 2) labels in the crop, from a source CSV


# --- sources ------------------------------------------------------------------------
def iter_capture_folder(src: Path, use_csv: bool = False, crop: CropBox | None = DEFAULT_CROP) -> Iterator[Capture]:
    """Captures from ``imageN_rgb.png`` + ``imageN_depth.*`` (+ ``imageN.csv``) files, in natural order."""
    rgbs = sorted((p for p in src.iterdir() if CAPTURE_RGB.match(p.name)), key=lambda p: natural_key(p.name))
    if not rgbs:
        raise DatasetError(f"{src}: no imageN_rgb.png files (the capture script's naming)")
    for rgb_path in rgbs:
        stem = rgb_path.name[: -len("_rgb.png")]
        depth_path = next((src / f"{stem}_depth{s}" for s in DEPTH_SUFFIXES if (src / f"{stem}_depth{s}").is_file()),
                          None)
        if depth_path is None:
            print(f"warning: {rgb_path.name}: no {stem}_depth.png/.tif, skipped", file=sys.stderr)
            continue
        # read_raw_array sniffs the content, so a float32 TIFF saved as .png also reads.
        raw = read_raw_array(depth_path)
        depth = depth_to_metres(raw, depth_path)
        rgb = read_rgb(rgb_path, crop=None)
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"{rgb_path}: RGB is {rgb.shape[:2]} but {depth_path.name} is {depth.shape}")
        labels = None
        csv_path = src / f"{stem}.csv"
        if use_csv and csv_path.is_file():
            labels = source_labels(csv_path, depth.shape, crop)
        yield Capture(rgb_path.name, depth, rgb, "uint16" if raw.dtype == np.uint16 else "float", labels)


def source_labels(csv_path: Path, shape: tuple[int, ...], crop: CropBox | None) -> np.ndarray:
    """Labels from a capture CSV, moved into the crop when the capture is a full frame.

    The capture script labelled the full frame, so its coordinates are shifted by
    the crop offset; corners that fall outside the crop become invisible.
    """
    _, pts = read_corners_csv(csv_path, shape=shape[:2])
    pts = pts[: len(COLORS)].copy()
    if crop is not None and tuple(shape[:2]) == FRAME_SHAPE:
        pts -= (crop.top, crop.left)
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < crop.height) & (pts[:, 1] >= 0) & (pts[:, 1] < crop.width)
        pts[~inside] = np.nan
    return pts


def iter_capture_bag(src: Path, depth_topic: str | None, rgb_topic: str | None, max_dt: float,
                     every: int, stats: dict[str, int]) -> Iterator[Capture]:
    """Captures from a ROS 1 or ROS 2 bag (see ``data.capture.rosbag``)."""
    with open_reader(src) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
    dtopic, ctopic = choose_topics(topics, depth_topic, rgb_topic, str(src))
    if ctopic is None:
        raise DatasetError(f"{src}: RGB topic /camera/rgb/image_rect_color is not in the bag and is needed to "
                           f"annotate; its topics: {', '.join(sorted(topics))} (name one with --rgb_topic)")
    for f in iter_bag_frames(src, dtopic, ctopic, max_dt=max_dt, every=every, stats=stats):
        assert f.rgb is not None  # an RGB topic was chosen, so every pair has one
        fmt = "float" if f.depth_raw.dtype == np.float32 else "uint16"
        yield Capture(f"{src.name}@{f.t:.6f}s", f.depth_m, f.rgb, fmt)


def is_bag(src: Path) -> bool:
    """A ROS 1 ``.bag`` file, a ROS 2 bag folder (metadata.yaml) or its ``.db3``/``.mcap`` file."""
    if src.is_file():
        return src.suffix in (".bag", ".db3", ".mcap")
    return (src / "metadata.yaml").is_file()


# --- numbering and split ---------------------------------------------------------------
def highest_index(out: Path) -> int:
    """Highest N of any ``imageN*`` file in the split folders; -1 if none."""
    return highest_sample_number(*(out / split for split in SPLITS))


def is_taken(out: Path, n: int) -> bool:
    """Whether any file of sample N exists in either split folder."""
    return any(p.exists() for split in SPLITS
               for p in ((out / split / f"image{n}{s}") for s in (".tif", ".tiff", ".png", ".csv", ".npy")))


def split_of(k: int, split: float, seed: int) -> str:
    """Split folder of the k-th written sample: seeded and exact per block of ``SPLIT_BLOCK``."""
    block, pos = divmod(k, SPLIT_BLOCK)
    order = np.random.default_rng([seed, block]).permutation(SPLIT_BLOCK)
    n_train = round(split * SPLIT_BLOCK)
    return SPLITS[0] if order[pos] < n_train else SPLITS[1]


# --- writing -----------------------------------------------------------------------------
def write_sample(folder: Path, n: int, depth_m: np.ndarray, rgb: np.ndarray, corners: np.ndarray,
                 depth_fmt: str) -> None:
    """Write sample N; the CSV goes last so a sample with a CSV is complete."""
    folder.mkdir(parents=True, exist_ok=True)
    write_depth_tif(folder / f"image{n}.tif", depth_m, fmt=depth_fmt)
    write_rgb_png(folder / f"image{n}.png", rgb)
    write_corners_csv(folder / f"image{n}.csv", corners)


STAGING_PREFIX = ".ingest-staging-"  # + PID + random; a dot-folder, which no loader reads


def _remove_stale_staging(folder: Path) -> None:
    """Staging folders of ingests that were killed (their PID is gone): never finished, so never data."""
    for d in folder.glob(f"{STAGING_PREFIX}*"):
        pid = d.name[len(STAGING_PREFIX):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _claim(src: Path, dst: Path) -> None:
    """Put ``src`` at ``dst`` only if ``dst`` does not exist (a hard link refuses an existing name, so a sample
    another ingest wrote meanwhile is never replaced); FileExistsError otherwise."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise
    except OSError:  # a filesystem without hard links: check, then copy (a small window, as before staging)
        if dst.exists():
            raise FileExistsError(dst) from None
        shutil.copy2(src, dst)


def ingest(captures: Iterator[Capture], out: Path, split: float = 0.8, start: int | None = None,
           seed: int = 0, crop: CropBox | None = DEFAULT_CROP, colors: dict | None = None,
           preview: bool = False, progress: bool = False) -> dict[str, int]:
    """Crop, annotate and write every capture; return counts per split and per corners found.

    All or nothing: samples are written to a staging folder inside each split folder, and put in place only
    once every capture has been read: depth and RGB files first, then the CSVs (a CSV makes a sample). A
    capture that fails, or an interrupt, removes what was put in place, so ``out`` is left as it was, and a
    rerun after fixing the input writes each sample once. A number another process took meanwhile is skipped.
    """
    from tqdm import tqdm

    if not 0.0 <= split <= 1.0:
        raise UserError(f"--split must be in [0, 1], got {split}")
    n = start if start is not None else highest_index(out) + 1
    counts = {SPLITS[0]: 0, SPLITS[1]: 0}
    hist = [0] * (len(COLORS) + 1)
    made = [d for d in (out, *(out / s for s in SPLITS), out / "preview") if not d.exists()]  # removed on failure
    stages: dict[str, Path] = {}
    staged: list[tuple[str, int]] = []
    placed: list[Path] = []
    ok = False
    try:
        for name in SPLITS:
            (out / name).mkdir(parents=True, exist_ok=True)
            _remove_stale_staging(out / name)
            stages[name] = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=out / name))
        for k, cap in enumerate(tqdm(captures, desc="ingest", unit="frame", disable=not progress,
                                     dynamic_ncols=True)):
            depth = np.ascontiguousarray(crop_frame(cap.depth_m, crop, cap.name))
            rgb = np.ascontiguousarray(crop_frame(cap.rgb, crop, cap.name))

            def warn(color: str, count: int, _name: str = cap.name) -> None:
                print(f"warning: {_name}: {count} {color} blobs; using the largest", file=sys.stderr)

            corners = cap.labels if cap.labels is not None else annotate_rgb(rgb, colors, on_multiple=warn)
            name = split_of(k, split, seed)
            m = len(staged)  # the staging number; the final one is chosen when it is put in place
            write_sample(stages[name], m, depth, rgb, corners, cap.depth_fmt)
            if preview:
                write_rgb_png(stages[name] / f"image{m}_annotated.png", draw_preview(rgb, corners))
            staged.append((name, m))
            counts[name] += 1
            hist[int(np.isfinite(corners[:, 0]).sum())] += 1
        final: list[tuple[str, int, int]] = []
        for name, m in staged:  # depth and RGB of every sample first, each under the next free number
            while True:
                while is_taken(out, n):  # with --start inside an existing range: skip, never overwrite
                    n += 1
                tif = out / name / f"image{n}.tif"
                try:
                    _claim(stages[name] / f"image{m}.tif", tif)
                    placed.append(tif)
                    _claim(stages[name] / f"image{m}.png", out / name / f"image{n}.png")
                    placed.append(out / name / f"image{n}.png")
                    break
                except FileExistsError:  # another ingest took this number meanwhile: leave its files alone
                    if placed and placed[-1] == tif:
                        placed.pop().unlink()
                    n += 1
            final.append((name, m, n))
            n += 1
        for name, m, f in final:  # then the CSVs: each one completes its sample
            _claim(stages[name] / f"image{m}.csv", out / name / f"image{f}.csv")
            placed.append(out / name / f"image{f}.csv")
        ok = True
        if preview:  # pictures for looking at, not samples: after the samples are whole
            (out / "preview").mkdir(exist_ok=True)
            for name, m, f in final:
                os.replace(stages[name] / f"image{m}_annotated.png", out / "preview" / f"image{f}_annotated.png")
    finally:
        if not ok:  # a failed capture, a full disk, Ctrl-C: take back what was put in place
            for p in reversed(placed):
                p.unlink(missing_ok=True)
        for d in stages.values():
            shutil.rmtree(d, ignore_errors=True)
        if not ok:
            for d in reversed(made):
                with contextlib.suppress(OSError):
                    d.rmdir()  # only if empty: ours, made for this run
    counts.update({f"corners_{i}": h for i, h in enumerate(hist)})
    return counts


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m data.capture.ingest", description=__doc__.split("\n")[0])
    ap.add_argument("src", type=Path, help="ROS 1 .bag, ROS 2 bag folder (.db3/.mcap), or capture folder")
    ap.add_argument("--out", type=Path, required=True, help="dataset folder (gets train_dataset/, val_dataset/)")
    ap.add_argument("--split", type=float, default=0.8, help="share of samples for training (default 0.8)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the train/val split")
    ap.add_argument("--start", type=int, default=None, help="first sample number (default: after the highest)")
    ap.add_argument("--depth_topic", default=None, help="depth topic (default: hw_registered or sw_registered)")
    ap.add_argument("--rgb_topic", default=None, help="RGB topic (default /camera/rgb/image_rect_color)")
    ap.add_argument("--max_dt", type=float, default=1 / 60, help="max depth-RGB time gap in s (default 1/60)")
    ap.add_argument("--every", type=int, default=1, help="keep every K-th pair (default 1)")
    ap.add_argument("--crop", default=str(DEFAULT_CROP), help="crop box top,left,height,width or 'none'")
    ap.add_argument("--colors", type=Path, default=None, help="JSON colour table for the annotation")
    ap.add_argument("--use_csv", action="store_true",
                    help="capture folder: keep its imageN.csv labels (full-frame coordinates) instead of annotating")
    ap.add_argument("--preview", action="store_true", help="write DATA_DIR/preview/imageN_annotated.png")
    args = ap.parse_args(argv)
    try:
        crop = CropBox.parse(args.crop)
        colors = load_colors(args.colors) if args.colors else None
        if args.start is not None and args.start < 0:
            raise UserError("--start must be >= 0")
        if args.every < 1:
            raise UserError("--every must be >= 1")
        stats: dict[str, int] = {}
        if is_bag(args.src):
            caps = iter_capture_bag(args.src, args.depth_topic, args.rgb_topic, args.max_dt, args.every, stats)
        elif args.src.is_dir():
            caps = iter_capture_folder(args.src, args.use_csv, crop)
        else:
            raise DatasetError(f"{args.src}: neither a ROS bag nor a folder of capture files")
        counts = ingest(caps, args.out, args.split, args.start, args.seed, crop, colors, args.preview,
                        progress=sys.stderr.isatty())
    except (DatasetError, ValueError, OSError) as e:
        print(f"error: {' '.join(str(e).split())} (nothing written to {args.out})", file=sys.stderr)
        return 2
    if stats:
        print(f"bag: {stats['depth']} depth, {stats['rgb']} RGB frames; {stats['paired']} pairs within "
              f"{args.max_dt:.4f} s, {stats['dropped']} dropped, {stats['yielded']} kept (every {args.every})")
    print(f"wrote {counts[SPLITS[0]]} train, {counts[SPLITS[1]]} val samples to {args.out}; corners found: "
          + ", ".join(f"{i}: {counts[f'corners_{i}']}" for i in range(len(COLORS) + 1)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
