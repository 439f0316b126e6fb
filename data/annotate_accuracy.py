"""Accuracy of the colour-tape annotation against a labelled dataset.

``python -m data.annotate_accuracy DIR`` runs ``annotate_rgb`` on every
``imageN.png`` in ``DIR/train_dataset`` and ``DIR/val_dataset`` and compares the
result with ``imageN.csv``: the share of visible tapes found within the
tolerance, and how many hidden tapes were falsely reported.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.annotate import annotate_rgb, load_colors
from data.format import (
    COLORS,
    DEFAULT_CROP,
    CropBox,
    DatasetError,
    natural_key,
    read_corners_csv,
    read_rgb,
)

SAMPLE_PNG = re.compile(r"^image\d+\.png$", re.IGNORECASE)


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
            found = annotate_rgb(rgb, colors)
            acc.images += 1
            for i, name in enumerate(COLORS):
                lab, got = labels[i], found[i]
                if not np.isfinite(lab[0]):
                    acc.hidden += 1
                    if np.isfinite(got[0]):
                        acc.false_reports += 1
                        acc.worst.append((float("inf"), str(png), f"{name} (hidden, reported)"))
                    continue
                acc.visible += 1
                if not np.isfinite(got[0]):
                    acc.missed += 1
                    acc.worst.append((float("inf"), str(png), f"{name} (missed)"))
                    continue
                err = float(np.hypot(*(got - lab)))
                acc.errors.append(err)
                if err <= tol:
                    acc.within += 1
                else:
                    acc.worst.append((err, str(png), name))
    if acc.images == 0:
        raise DatasetError(f"{root}: no imageN.png with imageN.csv in train_dataset/ or val_dataset/")
    acc.worst.sort(reverse=True)
    return acc


def main(argv: list[str] | None = None) -> int:
    """CLI: print the accuracy; exit 1 when it misses the target (>= 95% within tol, 0 false reports)."""
    ap = argparse.ArgumentParser(prog="python -m data.annotate_accuracy", description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path, help="dataset folder with train_dataset/ and val_dataset/")
    ap.add_argument("--tol", type=float, default=2.0, help="distance in px that counts as found (default 2)")
    ap.add_argument("--colors", type=Path, default=None, help="JSON colour table to test")
    ap.add_argument("--target", type=float, default=0.95, help="share needed within tol (default 0.95)")
    ap.add_argument("--show", type=int, default=10, help="list this many worst cases")
    args = ap.parse_args(argv)
    try:
        acc = measure(args.dir, args.tol, load_colors(args.colors) if args.colors else None)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    errs = np.array(acc.errors) if acc.errors else np.array([np.nan])
    print(f"images: {acc.images}; visible tapes: {acc.visible}; hidden tapes: {acc.hidden}")
    print(f"visible tapes found within {args.tol:g} px: {acc.within}/{acc.visible} = {100 * acc.share:.2f}%"
          f" (missed entirely: {acc.missed}; error median {np.median(errs):.3f} px, max {np.max(errs):.3f} px)")
    print(f"hidden tapes falsely reported: {acc.false_reports}")
    for err, img, name in acc.worst[: args.show]:
        print(f"  {img}: {name}" + ("" if np.isinf(err) else f" off by {err:.2f} px"))
    ok = acc.share >= args.target and acc.false_reports == 0
    print("PASS" if ok else "FAIL", f"(target: >= {100 * args.target:g}% within {args.tol:g} px, 0 false reports)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
