"""Accuracy of the colour-tape annotation against a labelled dataset, or on rendered tables.

``python -m data.capture.annotate_accuracy DIR`` runs ``annotate_rgb`` on every
``imageN.png`` in ``DIR/train_dataset`` and ``DIR/val_dataset`` and compares the
result with ``imageN.csv``: the share of visible tapes found within the
tolerance, and how many hidden tapes were falsely reported.

``python -m data.capture.annotate_accuracy --tables 60`` renders that many towel frames
(the synthetic generator's procedural towels, camera and shading) on each table
colour of ``TABLES`` and reports the same numbers per table.
"""

from __future__ import annotations

import argparse
import colorsys
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.capture.annotate import annotate_rgb, load_colors
from data.files.crop import DEFAULT_CROP, CropBox
from data.files.errors import DatasetError
from data.files.images import read_rgb
from data.files.labels import COLORS, read_corners_csv
from data.files.layout import natural_key

SAMPLE_PNG = re.compile(r"^image\d+\.png$", re.IGNORECASE)

# Table tops to test the annotation on: HSV ranges (hue in degrees, saturation and value 0..1)
# a frame's table colour is drawn from. Brown is paperboard or cardboard (the report's
# background); wood runs from pale pine to honey oak, the most saturated and the closest in
# hue to the yellow tape.
TABLES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "brown": ((28.0, 42.0), (0.30, 0.50), (0.45, 0.75)),
    "grey": ((0.0, 360.0), (0.0, 0.06), (0.30, 0.70)),
    "white": ((0.0, 360.0), (0.0, 0.05), (0.82, 0.97)),
    "wood": ((22.0, 42.0), (0.40, 0.65), (0.40, 0.85)),
}
MIN_TAPE_PX = 6  # tape pixels in the crop that make a corner visible (the generator's rule)


@dataclass
class Accuracy:
    """Counts of a comparison; ``worst`` holds (error px, image, colour) of the misses."""

    images: int = 0
    visible: int = 0
    within: int = 0
    missed: int = 0  # visible but not found at all
    hidden: int = 0
    false_reports: int = 0
    errors: list[float] = field(default_factory=list)
    worst: list[tuple[float, str, str]] = field(default_factory=list)

    @property
    def share(self) -> float:
        return self.within / self.visible if self.visible else float("nan")


def _hsv_colour(rng: np.random.Generator, hsv: tuple[tuple[float, float], ...]) -> np.ndarray:
    h, s, v = (rng.uniform(*r) for r in hsv)
    return np.array(colorsys.hsv_to_rgb(h / 360.0 % 1.0, s, v)) * 255.0


def table_frame(table: str, rng: np.random.Generator, crop: CropBox = DEFAULT_CROP
                ) -> tuple[np.ndarray, np.ndarray]:
    """One rendered towel on a ``table``-coloured top: cropped RGB (uint8) and its (4, 2) labels (NaN = hidden).

    The towel, camera, lighting and noise are drawn as the synthetic generator draws them
    (procedural towel states); only the table colour comes from ``TABLES[table]``.
    """
    from data.synthetic.cloth import place
    from data.synthetic.procedural import make_state
    from data.synthetic.render import Camera, render, shade_rgb

    kind = str(rng.choice(["flat", "fold1", "fold2", "crumple"], p=[0.08, 0.35, 0.12, 0.45]))
    length, width, tape = rng.uniform(0.45, 0.55), rng.uniform(0.31, 0.39), rng.uniform(0.02, 0.03)
    tilt = np.radians(rng.normal(0, 2.5, 2))
    cam = Camera.looking_down(570.0, 570.0, np.array([0.0, 0.0, 1.6 + rng.uniform(-0.03, 0.03)]),
                              float(tilt[0]), float(tilt[1]))
    target = (crop.top + crop.height * rng.uniform(0.36, 0.64), crop.left + crop.width * rng.uniform(0.30, 0.70))
    ray = np.array([(target[1] - cam.cx) / cam.fx, (target[0] - cam.cy) / cam.fy, 1.0]) @ cam.rot
    centre = cam.centre[:2] + ray[:2] * (-cam.centre[2] / ray[2])
    cloth = make_state(kind, length, width, tape, rng, 0.01)
    yaw = float(np.radians(rng.normal(0, 6.0)) + math.pi * rng.integers(0, 2))
    cloth.verts = place(cloth.verts, yaw, (float(centre[0]), float(centre[1])))
    cloth.tape_back = tuple(bool(b) for b in rng.uniform(size=4) < 0.5)
    rend = render(cloth, cam)
    towel = _hsv_colour(rng, ((0.0, 360.0), (0.0, 0.22), (0.55, 0.95)))
    light = np.array([rng.normal(0, 0.35), rng.normal(0, 0.35), 1.0])
    rgb = shade_rgb(rend, towel, _hsv_colour(rng, TABLES[table]), light / np.linalg.norm(light),
                    float(rng.uniform(0.3, 0.5)), rng, float(rng.uniform(1.5, 4.0)))
    win = (slice(crop.top, crop.top + crop.height), slice(crop.left, crop.left + crop.width))
    labels = np.full((len(COLORS), 2), np.nan)
    for k in range(len(COLORS)):
        rr, cc = np.nonzero(rend.tape[win] == k)
        if rr.size >= MIN_TAPE_PX:
            labels[k] = rr.mean(), cc.mean()
    return np.ascontiguousarray(rgb[win]), labels


def _score(acc: Accuracy, found: np.ndarray, labels: np.ndarray, tol: float, where: str) -> None:
    """Add one image's comparison to ``acc``."""
    acc.images += 1
    for i, name in enumerate(COLORS):
        lab, got = labels[i], found[i]
        if not np.isfinite(lab[0]):
            acc.hidden += 1
            if np.isfinite(got[0]):
                acc.false_reports += 1
                acc.worst.append((float("inf"), where, f"{name} (hidden, reported)"))
            continue
        acc.visible += 1
        if not np.isfinite(got[0]):
            acc.missed += 1
            acc.worst.append((float("inf"), where, f"{name} (missed)"))
            continue
        err = float(np.hypot(*(got - lab)))
        acc.errors.append(err)
        if err <= tol:
            acc.within += 1
        else:
            acc.worst.append((err, where, name))


def measure_tables(frames: int, tables: list[str] | None = None, tol: float = 2.0, colors: dict | None = None,
                   seed: int = 0) -> dict[str, Accuracy]:
    """Annotation accuracy on ``frames`` rendered frames per table colour (frame i of table t: seed (seed, t, i))."""
    out = {}
    for t, name in enumerate(TABLES):
        if tables is not None and name not in tables:
            continue
        acc = Accuracy()
        for i in range(frames):
            rgb, labels = table_frame(name, np.random.default_rng([seed, t, i]))
            _score(acc, annotate_rgb(rgb, colors), labels, tol, f"{name} frame {i}")
        acc.worst.sort(reverse=True)
        out[name] = acc
    return out


def measure(root: Path, tol: float = 2.0, colors: dict | None = None,
            crop: CropBox | None = DEFAULT_CROP) -> Accuracy:
    """Compare the annotation with the labels of every sample under ``root``'s split folders."""
    acc = Accuracy()
    folders = [root / s for s in ("train_dataset", "val_dataset") if (root / s).is_dir()] or [root]
    for folder in folders:
        for png in sorted((p for p in folder.iterdir() if SAMPLE_PNG.match(p.name)), key=lambda p: natural_key(p.name)):
            csv = png.with_suffix(".csv")
            if not csv.is_file():
                continue
            # Full frames are cropped like the loader does; labels are in the crop.
            rgb = read_rgb(png, crop)
            _, labels = read_corners_csv(csv, shape=rgb.shape[:2])
            _score(acc, annotate_rgb(rgb, colors), labels, tol, str(png))
    if acc.images == 0:
        raise DatasetError(f"{root}: no imageN.png with imageN.csv in train_dataset/ or val_dataset/")
    acc.worst.sort(reverse=True)
    return acc


def _report(acc: Accuracy, tol: float, show: int, indent: str = "") -> None:
    errs = np.array(acc.errors) if acc.errors else np.array([np.nan])
    false_share = acc.false_reports / acc.hidden if acc.hidden else 0.0
    print(f"{indent}images: {acc.images}; visible tapes: {acc.visible}; hidden tapes: {acc.hidden}")
    print(f"{indent}visible tapes found within {tol:g} px: {acc.within}/{acc.visible} = {100 * acc.share:.2f}%"
          f" (missed entirely: {acc.missed}; error median {np.median(errs):.3f} px, max {np.max(errs):.3f} px)")
    print(f"{indent}hidden tapes falsely reported: {acc.false_reports} ({100 * false_share:.2f}%)")
    for err, img, name in acc.worst[:show]:
        print(f"{indent}  {img}: {name}" + ("" if np.isinf(err) else f" off by {err:.2f} px"))


def main(argv: list[str] | None = None) -> int:
    """CLI: print the accuracy; exit 1 when it misses the target (>= 95% within tol, no false reports
    on a dataset, at most 2% of the hidden tapes on rendered tables)."""
    ap = argparse.ArgumentParser(prog="python -m data.capture.annotate_accuracy", description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path, nargs="?", help="dataset folder with train_dataset/ and val_dataset/")
    ap.add_argument("--tables", type=int, default=0, metavar="N",
                    help=f"instead of DIR: render N frames on each table colour ({', '.join(TABLES)})")
    ap.add_argument("--table", action="append", choices=list(TABLES),
                    help="with --tables: only this table (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="with --tables: seed of the rendered frames")
    ap.add_argument("--tol", type=float, default=2.0, help="distance in px that counts as found (default 2)")
    ap.add_argument("--colors", type=Path, default=None, help="JSON colour table to test")
    ap.add_argument("--target", type=float, default=0.95, help="share needed within tol (default 0.95)")
    ap.add_argument("--max_false", type=float, default=None,
                    help="share of hidden tapes that may be reported (default 0 on DIR, 0.02 with --tables)")
    ap.add_argument("--show", type=int, default=10, help="list this many worst cases")
    args = ap.parse_args(argv)
    if (args.dir is None) == (args.tables <= 0):
        ap.error("give a dataset folder DIR or --tables N (not both)")
    max_false = args.max_false if args.max_false is not None else (0.02 if args.tables > 0 else 0.0)
    try:
        colors = load_colors(args.colors) if args.colors else None
        if args.tables > 0:
            results = measure_tables(args.tables, args.table, args.tol, colors, args.seed)
        else:
            results = {"": measure(args.dir, args.tol, colors)}
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ok = True
    for name, acc in results.items():
        if name:
            print(f"{name} table:")
        _report(acc, args.tol, args.show, "  " if name else "")
        ok &= acc.share >= args.target and acc.false_reports <= max_false * acc.hidden
    print("PASS" if ok else "FAIL", f"(target: >= {100 * args.target:g}% within {args.tol:g} px, "
          + (f"at most {100 * max_false:g}% of hidden tapes reported)" if max_false else "0 false reports)"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
