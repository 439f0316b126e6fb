"""Colour-tape annotation: find the red, green, yellow and blue tape in RGB images.

The report labelled its towels by segmenting each tape colour in HSV and taking
the centre of the segment as the corner. ``annotate_rgb`` does that for one
(cropped) image; ``python -m data.capture.annotate SRC`` writes ``imageN.csv`` for a
folder of captures.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data.files.crop import DEFAULT_CROP, CropBox
from data.files.errors import DatasetError
from data.files.images import read_rgb, write_rgb_png
from data.files.labels import COLORS, write_corners_csv
from data.files.layout import natural_key
from data.files.opencv import cv2

MIN_AREA = 6  # px; the synthetic generator labels tapes down to 6 visible px

# One table for every threshold, replaceable with --colors FILE (same JSON shape).
# Hue is OpenCV's 0..179; each range is [[h_lo, s_lo, v_lo], [h_hi, s_hi, v_hi]],
# and a colour's mask is the union of its ranges (red needs two: it wraps at 0/180).
# Saturation floors are high so that the grey towel and paperboard never pass;
# value floors are low because tape in the towel's shadow still keeps its hue.
# Yellow starts at hue 20 (40 degrees) and saturation 130: brown paperboard and wood
# (hue 22-42 degrees, saturation up to 0.5-0.65) lie just below; the yellow tape is at
# 50-60 degrees and 0.8+. The per-frame table exclusion (below) is the main guard.
DEFAULT_COLORS: dict[str, dict[str, Any]] = {
    "red": {"ranges": [[[0, 110, 50], [8, 255, 255]], [[165, 110, 50], [179, 255, 255]]], "min_area": MIN_AREA},
    "green": {"ranges": [[[40, 90, 40], [85, 255, 255]]], "min_area": MIN_AREA},
    "yellow": {"ranges": [[[20, 130, 80], [34, 255, 255]]], "min_area": MIN_AREA},
    "blue": {"ranges": [[[95, 110, 40], [130, 255, 255]]], "min_area": MIN_AREA},
}
MORPH_KERNEL = 3  # px; opening removes specks, closing fills holes left by glare

# The table. A brown (paperboard) or wooden top is itself an orange-yellow of saturation
# 0.3-0.65, inside the yellow range; so the table's colour is estimated from each frame and
# pixels of that colour are no tape's. The estimate is the densest (hue, saturation) cell of
# the frame, refined to the median and spread of the pixels around it; a pixel is table-like
# when its hue and saturation both lie within TABLE_SPREADS robust deviations of the table's.
TABLE_SPREADS = 5.0
TABLE_MIN_TOL = (4.0, 16.0)  # hue (OpenCV units), saturation: the narrowest table envelope
TABLE_MAX_TOL = (12.0, 48.0)  # and the widest, so a noisy estimate never swallows a tape
TABLE_MIN_SAT = 40  # a table less saturated than this matches no tape range: nothing to exclude
TABLE_MIN_SHARE = 0.15  # the densest colour must cover this share of the frame to be the table

RGB_NAME = re.compile(r"^image(\d+)(?:_rgb)?\.png$", re.IGNORECASE)


def load_colors(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read and validate a colour table JSON (same shape as ``DEFAULT_COLORS``)."""
    try:
        table = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read colour table ({e})") from e
    return validate_colors(table, str(path))


def validate_colors(table: Any, where: str = "<colors>") -> dict[str, dict[str, Any]]:
    """Check a colour table; return it with defaults filled in for missing ``min_area``."""
    if not isinstance(table, dict):
        raise DatasetError(f"{where}: colour table must be a JSON object keyed by colour name")
    missing = [c for c in COLORS if c not in table]
    if missing:
        raise DatasetError(f"{where}: colour table lacks {', '.join(missing)}")
    out: dict[str, dict[str, Any]] = {}
    for name in COLORS:
        entry = table[name]
        if not isinstance(entry, dict) or not isinstance(entry.get("ranges"), list) or not entry["ranges"]:
            raise DatasetError(f"{where}: {name!r} needs a non-empty 'ranges' list of [[h,s,v],[h,s,v]]")
        ranges = []
        for rng in entry["ranges"]:
            arr = np.asarray(rng, dtype=float)
            if arr.shape != (2, 3) or np.any(arr < 0) or np.any(arr > 255) or np.any(arr[:, 0] > 179):
                raise DatasetError(f"{where}: {name!r} range {rng!r} must be [[h,s,v],[h,s,v]] "
                                   f"with h in 0..179 and s, v in 0..255")
            ranges.append(arr.astype(int).tolist())
        area = entry.get("min_area", DEFAULT_COLORS[name]["min_area"])
        if not isinstance(area, (int, float)) or area < 1:
            raise DatasetError(f"{where}: {name!r} min_area must be a positive number")
        out[name] = {"ranges": ranges, "min_area": float(area)}
    return out


def color_mask(hsv: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    """Binary (0/255) mask of the pixels inside any of ``spec``'s HSV ranges."""
    mask = np.zeros(hsv.shape[:2], np.uint8)
    for lo, hi in spec["ranges"]:
        mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    return mask


@dataclass(frozen=True)
class TableColour:
    """The table's colour in a frame: hue (OpenCV 0..179) and saturation (0..255), and their tolerances."""

    hue: float
    sat: float
    hue_tol: float
    sat_tol: float

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """Boolean mask of the table-like pixels of an HSV image."""
        h = hsv[..., 0].astype(np.float32)
        dh = np.abs((h - self.hue + 90.0) % 180.0 - 90.0)
        ds = np.abs(hsv[..., 1].astype(np.float32) - self.sat)
        return (dh <= self.hue_tol) & (ds <= self.sat_tol)


def _circ(h: np.ndarray, centre: float) -> np.ndarray:
    """Hue differences ``h - centre`` wrapped into -90..90 (OpenCV hue units)."""
    return (h - centre + 90.0) % 180.0 - 90.0


def estimate_table(hsv: np.ndarray) -> TableColour | None:
    """The table's colour from the frame's densest (hue, saturation) cell, or None where it is too grey to matter.

    Only pixels bright enough to have a hue count (value >= 40). The pixels within the widest
    tolerance of the cell's centre give a median, twice (the second time about the first median);
    those about the final median give the robust spread (1.4826 MAD) that sets the envelope.
    """
    px = hsv[::2, ::2].reshape(-1, 3)
    px = px[px[:, 2] >= 40]
    if len(px) < 100:
        return None
    h, sat = px[:, 0].astype(np.float32), px[:, 1].astype(np.float32)
    hist, _, _ = np.histogram2d(h, sat, bins=(30, 32), range=((0, 180), (0, 256)))
    hist = hist + np.roll(hist, 1, 0) + np.roll(hist, -1, 0)  # hue wraps; 3 cells wide
    hi, si = np.unravel_index(np.argmax(hist), hist.shape)
    hue0, sat0 = (hi + 0.5) * 6.0, (si + 0.5) * 8.0
    if sat0 < TABLE_MIN_SAT:
        return None
    near = (np.abs(_circ(h, hue0)) <= TABLE_MAX_TOL[0]) & (np.abs(sat - sat0) <= TABLE_MAX_TOL[1])
    if near.mean() < TABLE_MIN_SHARE:
        return None
    for _ in range(2):  # median, then again about the refined centre
        dh = _circ(h[near], hue0)
        hue0 = float((hue0 + np.median(dh)) % 180.0)
        sat0 = float(np.median(sat[near]))
        near = (np.abs(_circ(h, hue0)) <= TABLE_MAX_TOL[0]) & (np.abs(sat - sat0) <= TABLE_MAX_TOL[1])
    dh, ds = _circ(h[near], hue0), sat[near] - sat0
    mad_h = 1.4826 * float(np.median(np.abs(dh - np.median(dh))))
    mad_s = 1.4826 * float(np.median(np.abs(ds - np.median(ds))))
    tol_h = float(np.clip(TABLE_SPREADS * mad_h, TABLE_MIN_TOL[0], TABLE_MAX_TOL[0]))
    tol_s = float(np.clip(TABLE_SPREADS * mad_s, TABLE_MIN_TOL[1], TABLE_MAX_TOL[1]))
    return TableColour(hue0, sat0, tol_h, tol_s)


def find_blob(mask: np.ndarray, min_area: float) -> tuple[np.ndarray | None, int]:
    """Centroid (row, col) of the largest cleaned blob of ``mask`` and the number of blobs kept.

    The blob is chosen on the cleaned mask, but its centroid is taken over the
    raw mask pixels near it: opening and closing shift the centre of small or
    thin (partly hidden) pieces of tape, the raw pixels do not. A blob's area is
    its count of raw mask pixels, so closing cannot grow a few scattered specks
    (or a tape showing fewer pixels than the labels' rule) into a blob.
    """
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (MORPH_KERNEL, MORPH_KERNEL))
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    clean = cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel), cv2.MORPH_CLOSE, kernel)
    raw = mask > 0
    for candidate in (clean, closed):
        # Opening erases a thin sliver of tape peeking out from under a fold; when
        # nothing survives it, the closed-only mask (same area floor) is tried.
        n, labels = cv2.connectedComponents(candidate, connectivity=8)
        area = np.bincount(labels[raw], minlength=n)
        keep = np.flatnonzero(area[1:] >= min_area) + 1
        if keep.size:
            break
    else:
        return None, 0
    best = keep[np.argmax(area[keep])]
    blob = (labels == best).astype(np.uint8)
    near = cv2.dilate(blob, kernel) > 0
    rows, cols = np.nonzero(near & (mask > 0))
    if rows.size == 0:  # closing alone made the blob; fall back to its own pixels
        rows, cols = np.nonzero(blob)
    return np.array([rows.mean(), cols.mean()]), int(keep.size)


def annotate_rgb(rgb: np.ndarray, colors: dict | None = None,
                 on_multiple: Callable[[str, int], None] | None = None) -> np.ndarray:
    """Corners (4, 2) float64 (row, col) in ``COLORS`` order from an RGB uint8 image; NaN = absent.

    Pixels of the table's own colour (``estimate_table``) are no tape's, whatever the ranges say.
    ``on_multiple(color, n)`` is called when a colour has several blobs above the
    minimum area (the largest one is used).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3 or rgb.dtype != np.uint8:
        raise ValueError(f"annotate_rgb expects an HxWx3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
    table = DEFAULT_COLORS if colors is None else colors
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, :3]), cv2.COLOR_RGB2HSV)
    top = estimate_table(hsv)
    table_like = None if top is None else top.mask(hsv)
    out = np.full((len(COLORS), 2), np.nan)
    for i, name in enumerate(COLORS):
        spec = table[name]
        mask = color_mask(hsv, spec)
        if table_like is not None:
            mask[table_like] = 0
        centre, count = find_blob(mask, spec.get("min_area", 1))
        if centre is not None:
            out[i] = centre
        if count > 1 and on_multiple is not None:
            on_multiple(name, count)
    return out


# --- preview --------------------------------------------------------------------
PREVIEW_BGR = {"red": (0, 0, 255), "green": (0, 255, 0), "yellow": (0, 255, 255), "blue": (255, 0, 0)}


def draw_preview(rgb: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Copy of ``rgb`` with a circle (and colour initial) at each found corner."""
    img = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    for name, (r, c) in zip(COLORS, corners):
        if not np.isfinite(r):
            continue
        centre = (round(float(c)), round(float(r)))
        # White ring under the coloured one so the circle shows on the tape itself.
        cv2.circle(img, centre, 9, (255, 255, 255), 3)
        cv2.circle(img, centre, 9, PREVIEW_BGR[name], 1)
        cv2.putText(img, name[0].upper(), (centre[0] + 11, centre[1] + 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, PREVIEW_BGR[name], 1, cv2.LINE_AA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --- folder CLI -------------------------------------------------------------------
def find_rgb_images(src: Path) -> list[tuple[str, Path]]:
    """(stem ``imageN``, path) of each RGB image in ``src``; ``imageN.png`` wins over ``imageN_rgb.png``."""
    found: dict[str, Path] = {}
    for p in sorted(src.iterdir(), key=lambda q: natural_key(q.name)):
        m = RGB_NAME.match(p.name)
        if not m or not p.is_file():
            continue
        stem = f"image{m.group(1)}"
        if stem not in found or not p.stem.lower().endswith("_rgb"):
            found[stem] = p
    return sorted(found.items(), key=lambda kv: natural_key(kv[0]))


def annotate_folder(src: Path, out: Path, colors: dict | None = None, preview: bool = False,
                    force: bool = False, crop: CropBox | None = DEFAULT_CROP,
                    log: Callable[[str], None] = print, progress: bool = False) -> list[int]:
    """Annotate every RGB image in ``src`` into ``out``; return counts of images with 0..4 corners."""
    from tqdm import tqdm

    images = find_rgb_images(src)
    if not images:
        raise DatasetError(f"{src}: no imageN.png or imageN_rgb.png files")
    out.mkdir(parents=True, exist_ok=True)
    hist = [0] * (len(COLORS) + 1)
    skipped = 0
    for stem, path in tqdm(images, desc="annotate", unit="image", disable=not progress, dynamic_ncols=True):
        csv_path = out / f"{stem}.csv"
        if csv_path.exists() and not force:
            log(f"{csv_path}: exists, skipped (use --force to overwrite)")
            skipped += 1
            continue
        rgb = read_rgb(path, crop)

        def warn(color: str, n: int, _name: str = path.name) -> None:
            log(f"warning: {_name}: {n} {color} blobs; using the largest")

        corners = annotate_rgb(rgb, colors, on_multiple=warn)
        write_corners_csv(csv_path, corners)
        if preview:  # a folder of its own: beside the samples, a preview would be taken for an unlabelled image
            (out / "preview").mkdir(exist_ok=True)
            write_rgb_png(out / "preview" / f"{stem}_annotated.png", draw_preview(rgb, corners))
        hist[int(np.isfinite(corners[:, 0]).sum())] += 1
    done = sum(hist)
    log(f"annotated {done} image(s), skipped {skipped}; corners found: "
        + ", ".join(f"{k}: {hist[k]}" for k in range(len(hist))))
    return hist


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m data.capture.annotate", description=__doc__.split("\n")[0])
    ap.add_argument("src", type=Path, nargs="?", help="folder of imageN.png or imageN_rgb.png files")
    ap.add_argument("--out", type=Path, default=None, help="where to write imageN.csv (default: SRC)")
    ap.add_argument("--preview", action="store_true", help="also write preview/imageN_annotated.png")
    ap.add_argument("--force", action="store_true", help="overwrite existing CSV files")
    ap.add_argument("--colors", type=Path, default=None, help="JSON colour table replacing DEFAULT_COLORS")
    ap.add_argument("--crop", default=str(DEFAULT_CROP),
                    help="crop box top,left,height,width for full frames, or 'none' (default %(default)s)")
    ap.add_argument("--print-colors", action="store_true", help="print the default colour table as JSON and exit")
    args = ap.parse_args(argv)
    if args.print_colors:
        try:
            print(json.dumps(DEFAULT_COLORS, indent=1), flush=True)
        except BrokenPipeError:  # `... | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 0
    if args.src is None:
        ap.error("SRC is required")
    try:
        crop = CropBox.parse(args.crop)
        colors = load_colors(args.colors) if args.colors else None
        if not args.src.is_dir():
            raise DatasetError(f"{args.src}: not a folder")
        annotate_folder(args.src, args.out or args.src, colors, args.preview, args.force, crop,
                        progress=sys.stderr.isatty())
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def default_colors() -> dict[str, dict[str, Any]]:
    """A deep copy of ``DEFAULT_COLORS`` to edit without touching the module's table."""
    return copy.deepcopy(DEFAULT_COLORS)


if __name__ == "__main__":
    sys.exit(main())
