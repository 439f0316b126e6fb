"""Convert corner datasets: the ViCoS Towel Dataset layout, COCO keypoints, labelling-tool exports, the report's layout.

``python -m data.interop.convert SRC --from vicos|coco|cvat|labelstudio|report --to report|coco --out DIR
[--size auto|none|HxW] [--split 0.8 | --split_by FIELD] [--force]``; for ``cvat`` and ``labelstudio`` also
``[--images DIR] [--labels A,B,C,D] [--pixel_origin corner|center]`` (see docs/labelling.md).

Every source is read into :class:`Sample` records (corners and grasp-direction points in
the source image's pixels, loaders for its depth and RGB), resized, split, and written.
The report's layout gets ``imageN.tif`` (uint16 mm), ``imageN.png``, ``imageN.csv`` and a
sidecar ``imageN.json`` (directions, corners outside the frame, provenance) per sample,
and ``DIR/sources.csv``. Points map between sizes by pixel centres:
``new = (old + 0.5) * scale - 0.5``, the convention of ``cv2.resize``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from data.files.crop import CANVAS
from data.files.errors import DatasetError, UserError
from data.interop.common import (
    Sample,
    Stats,
    assign_splits,
    parse_size,
    read_report,
    write_report,
)

TOOLS = ("cvat", "labelstudio")


@dataclass
class ToolOptions:
    """How a labelling tool's export is read."""

    images: Path | None = None  # folder of the labelled frames (default: beside the export)
    labels: str | None = None  # --labels
    pixel_origin: str = "corner"


# --- command line ----------------------------------------------------------------------------------
def read_source(kind: str, src: Path, category: str | None = None, tool: ToolOptions | None = None
                ) -> tuple[list[Sample], list[str]]:
    """The samples of ``src`` and the names of labelled-tool images skipped for having no label."""
    if kind in TOOLS:
        from data.interop.labeltools import LabelMap, shift_of

        tool = tool or ToolOptions()
        labels, shift = LabelMap.parse(tool.labels), shift_of(tool.pixel_origin)
        if kind == "cvat":
            from data.interop.cvat import read_cvat

            return read_cvat(src, labels, shift, tool.images, category)
        from data.interop.labelstudio import read_labelstudio

        return read_labelstudio(src, labels, shift, tool.images, category)
    return _read_dataset(kind, src, category), []


def _read_dataset(kind: str, src: Path, category: str | None) -> list[Sample]:
    if kind == "vicos":
        from data.interop.vicos import read_vicos

        return read_vicos(src)
    if kind == "coco":
        from data.interop.coco import read_coco

        return read_coco(src, category)
    return read_report(src)


def convert(src: Path, src_kind: str, dst_kind: str, out: Path, size: str = "auto", split: float | None = None,
            split_by: str | None = None, val_groups: Sequence[str] | None = None, seed: int = 0,
            force: bool = False, category: str | None = None, progress: bool = True,
            tool: ToolOptions | None = None) -> Stats:
    """Read ``src`` (``vicos``, ``coco``, ``cvat``, ``labelstudio`` or ``report``) and write ``out`` (``report``
    or ``coco``)."""
    size_v = parse_size(size)
    if not src.exists():
        raise DatasetError(f"{src}: not found")
    if out.resolve() == (src if src.is_dir() else src.parent).resolve():
        raise UserError(f"--out {out} is the source folder; write the conversion somewhere else")
    samples, skipped = read_source(src_kind, src, category, tool)
    if not samples:
        raise DatasetError(f"{src}: no samples found" + (f" ({len(skipped)} images without a label)" if skipped
                                                        else ""))
    if src_kind in TOOLS:
        from data.interop.labeltools import check_loadable

        check_loadable(samples, progress)
    splits, held = assign_splits(samples, split, split_by, val_groups, seed)
    out.mkdir(parents=True, exist_ok=True)
    if dst_kind == "coco":
        from data.interop.coco import write_coco

        stats = write_coco(samples, out, size_v, splits, force, progress)
    else:
        stats = write_report(samples, out, size_v, splits, force, progress)
    stats.held_out = held
    stats.skipped = skipped
    return stats


def summary_lines(stats: Stats, out: Path, split_by: str | None) -> list[str]:
    """What the command prints at the end."""
    n = sum(stats.counts.values())
    rate = n / stats.seconds if stats.seconds > 0 else float("inf")
    lines = [f"wrote {stats.counts['train']} train, {stats.counts['val']} val samples to {out} "
             f"in {stats.seconds:.1f} s ({rate:.1f} samples/s)",
             f"corners: {stats.corners} with a position ({stats.outside} outside the frame, written invisible "
             f"and kept in the sidecar), {stats.directions} with a grasp direction"]
    if stats.skipped:
        shown = ", ".join(stats.skipped[:3]) + (", ..." if len(stats.skipped) > 3 else "")
        lines.append(f"skipped {len(stats.skipped)} images without any corner label ({shown}): label them, or leave "
                     f"them out on purpose")
    if split_by:
        lines.append(f"held out for validation by {split_by}: {', '.join(stats.held_out) or 'none'}")
    if stats.no_depth:
        lines.append(f"note: {stats.no_depth} samples have no depth image; train on them with --depth False")
    shapes = sorted(stats.shapes)
    if len(shapes) == 1:
        lines.append(f"image size {shapes[0][0]}x{shapes[0][1]}; train with --crop none")
    if len(stats.scales) == 1:
        (sr, sc), = stats.scales
        if abs(sr - sc) < 1e-3:
            lines.append(f"scale {sr:.4g} output px per source px: a radius of 20 source px is --f1_px {20 * sr:.4g}")
    return lines


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m data.interop.convert", description=__doc__.split("\n")[0])
    ap.add_argument("src", type=Path, help="ViCoS root (with annotations.json), COCO .json file or folder "
                                           "with train.json/val.json, or a dataset in the report's layout")
    ap.add_argument("--from", dest="src_kind", required=True, choices=("vicos", "coco", *TOOLS, "report"),
                    help="cvat: 'CVAT for images 1.1' XML or 'COCO Keypoints 1.0'; labelstudio: its JSON or COCO "
                         "export")
    ap.add_argument("--to", dest="dst_kind", required=True, choices=("report", "coco"))
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--size", default=None,
                    help=f"output HxW, 'none' (keep) or 'auto' (shrink so the longer side is at most the {CANVAS} "
                         "canvas, aspect kept); default auto, and none for cvat/labelstudio (a camera's own frames, "
                         "cropped by training)")
    ap.add_argument("--split", type=float, default=None,
                    help="share for training (default 0.8; sources with their own train/val keep it unless given)")
    ap.add_argument("--split_by", default=None,
                    help="keep whole groups of this field (vicos: cloth or bg) out of training; "
                         "--split is then the share of groups")
    ap.add_argument("--val_groups", default=None, help="with --split_by: comma-separated groups for validation")
    ap.add_argument("--seed", type=int, default=0, help="seed of the split")
    ap.add_argument("--category", default=None, help="coco: the keypoint category to read (when several)")
    ap.add_argument("--images", type=Path, default=None,
                    help="cvat/labelstudio: folder of the labelled frames, a depth TIFF beside each "
                         "(default: beside the export)")
    ap.add_argument("--labels", default=None,
                    help="cvat/labelstudio: the tool's four corner labels in the order red,green,yellow,blue "
                         "(e.g. tl,tr,br,bl) or LABEL=COLOUR pairs (default: the colour names or corner1..corner4)")
    ap.add_argument("--pixel_origin", default="corner", choices=("corner", "center"),
                    help="cvat/labelstudio: where the tool puts (0, 0): the top-left pixel's corner (both tools) "
                         "or its centre")
    ap.add_argument("--force", action="store_true", help="overwrite existing output files")
    ap.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        groups = [g.strip() for g in args.val_groups.split(",") if g.strip()] if args.val_groups else None
        if groups and not args.split_by:
            raise UserError("--val_groups needs --split_by")
        if args.src_kind not in TOOLS and (args.images or args.labels):
            raise UserError("--images and --labels are for --from cvat or labelstudio")
        size = args.size or ("none" if args.src_kind in TOOLS else "auto")
        stats = convert(args.src, args.src_kind, args.dst_kind, args.out, size, args.split, args.split_by,
                        groups, args.seed, args.force, args.category, progress=not args.no_progress,
                        tool=ToolOptions(args.images, args.labels, args.pixel_origin))
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in summary_lines(stats, args.out, args.split_by):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
