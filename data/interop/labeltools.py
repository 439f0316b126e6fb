"""What the CVAT and Label Studio readers share: label names to tape colours, finding the frames, pixel origins.

A labelling tool knows nothing of tapes: a lab names the four corner labels as it likes, and the
report's CSV needs them as ``red, green, yellow, blue``. :class:`LabelMap` is that mapping (the
colour names themselves and ``corner1``..``corner4`` by default, ``--labels`` otherwise); any other
label stops the conversion with the file and the label named, since a silently dropped label is a
corner the network would learn to miss.

Both tools place (0, 0) at the top-left corner of the image, so the centre of pixel (row r, col c)
is at (r + 0.5, c + 0.5); the project's labels are pixel indices (a tape centroid is the mean of its
pixels' indices), hence ``--pixel_origin corner`` subtracts half a pixel. ``center`` keeps the
coordinates as written, for exports made by scripts that use pixel indices.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data.files.errors import DatasetError, UserError
from data.files.images import depth_to_metres, read_raw_array, read_rgb
from data.files.labels import COLORS
from data.interop.coco import _load_json, _triples, pick_category
from data.interop.common import Sample

PIXEL_ORIGINS = ("corner", "center")
DEPTH_SUFFIXES = (".tif", ".tiff", ".npy")
# Label Studio stores an upload as /data/upload/<project>/<8 hex>-<original name>
UPLOAD_PREFIX = re.compile(r"^[0-9a-f]{8}-")


def shift_of(pixel_origin: str) -> float:
    """What to add to a tool's coordinate to get a pixel index."""
    if pixel_origin not in PIXEL_ORIGINS:
        raise UserError(f"--pixel_origin must be one of {', '.join(PIXEL_ORIGINS)}, got {pixel_origin!r}")
    return -0.5 if pixel_origin == "corner" else 0.0


@dataclass(frozen=True)
class LabelMap:
    """Tool label (case and surrounding spaces ignored) -> tape colour."""

    to_color: dict[str, str]

    @classmethod
    def parse(cls, text: str | None) -> LabelMap:
        """``None``: colours and corner1..4; ``A,B,C,D``: in colour order; ``A=red,B=green,...``: explicit."""
        if not text:
            default = {c: c for c in COLORS}
            default.update({f"corner{i + 1}": c for i, c in enumerate(COLORS)})
            return cls(default)
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if all("=" in p for p in parts):
            pairs = [tuple(s.strip() for s in p.split("=", 1)) for p in parts]
        elif not any("=" in p for p in parts) and len(parts) == len(COLORS):
            pairs = list(zip(parts, COLORS))
        else:
            raise UserError(f"--labels expects four tool labels in the order {','.join(COLORS)} "
                            f"(e.g. tl,tr,br,bl) or LABEL=COLOUR pairs, got {text!r}")
        out: dict[str, str] = {}
        for label, color in pairs:
            if color.lower() not in COLORS:
                raise UserError(f"--labels {text!r}: {color!r} is not a tape colour ({', '.join(COLORS)})")
            key = label.lower()
            if key in out:
                raise UserError(f"--labels {text!r}: label {label!r} is given twice")
            out[key] = color.lower()
        if len(set(out.values())) != len(out):
            raise UserError(f"--labels {text!r}: two labels map to one colour")
        return cls(out)

    def color(self, label: str, where: str) -> str:
        c = self.to_color.get(str(label).strip().lower())
        if c is None:
            known = ", ".join(sorted(self.to_color))
            raise DatasetError(f"{where}: unknown label {label!r} (known: {known}); name the tool's corner labels "
                               f"with --labels, e.g. --labels {label},B,C,D")
        return c


class Corners:
    """One image's corners as they are read, refusing a second towel."""

    def __init__(self, where: str):
        self.where = where
        self.points = np.full((len(COLORS), 2), np.nan)
        self.seen: set[str] = set()

    def add(self, color: str, row: float | None, col: float | None, label: str) -> None:
        """A labelled corner; ``row is None``: labelled as not visible (occluded, outside)."""
        if color in self.seen:
            raise DatasetError(f"{self.where}: two points labelled {label!r} ({color}); one towel per image "
                               f"(split an image with two towels into two images, or crop it)")
        self.seen.add(color)
        if row is not None and col is not None:
            self.points[COLORS.index(color)] = (row, col)

    @property
    def empty(self) -> bool:
        return not self.seen


def frame_roots(export: Path, images: Path | None) -> list[Path]:
    """Where the labelled frames may lie: ``--images``, else beside the export and the tools' own layouts."""
    if images is not None:
        if not images.is_dir():
            raise DatasetError(f"{images}: --images is not a folder")
        return [images]
    base = export.parent
    # CVAT's COCO zip: annotations/x.json beside images/<subset>/; Label Studio's COCO zip: result.json beside images/
    roots = [base, base / "images", base.parent / "images", base.parent]
    roots += sorted(p for p in (base.parent / "images").glob("*") if p.is_dir()) if (base.parent / "images").is_dir() \
        else []
    return [r for r in dict.fromkeys(roots) if r.is_dir()]


def find_frame(name: str, roots: Sequence[Path]) -> Path | None:
    """The file a tool calls ``name`` (a path, URL or upload name), looked up under ``roots``."""
    name = name.split("?d=")[-1]  # Label Studio's local-files URLs carry the path in ?d=
    rel = Path(name.replace("\\", "/").lstrip("/"))
    base = rel.name
    candidates = [rel, Path(base)]
    stripped = UPLOAD_PREFIX.sub("", base)
    if stripped != base:
        candidates.append(Path(stripped))
    for root in roots:
        for c in candidates:
            p = root / c
            if p.is_file():
                return p
    return None


def depth_beside(frame: Path) -> Path | None:
    """The depth image of a labelled frame: the frame itself when it is one, else a same-stem TIFF or .npy."""
    if frame.suffix.lower() in DEPTH_SUFFIXES:
        return frame
    for suf in DEPTH_SUFFIXES:
        for stem in dict.fromkeys((frame.stem, UPLOAD_PREFIX.sub("", frame.stem))):
            p = frame.with_name(stem + suf)
            if p.is_file():
                return p
    return None


def frame_loader(frame: Path, size: tuple[int, int] | None, where: str):
    """Loader of a labelled frame and its depth; ``size`` (width, height) as the export declares it."""
    depth_path = depth_beside(frame)
    rgb_path = None if depth_path == frame else frame

    def load():
        depth = depth_to_metres(read_raw_array(depth_path), depth_path) if depth_path is not None else None
        rgb = read_rgb(rgb_path, crop=None) if rgb_path is not None else None
        shape = (rgb if rgb is not None else depth).shape[:2]
        if size is not None and size[0] and size[1] and (shape[1], shape[0]) != tuple(size):
            raise DatasetError(f"{where}: the export says {size[0]}x{size[1]} (width x height) but "
                               f"{rgb_path or depth_path} is {shape[1]}x{shape[0]}; the labels would not fit it")
        return depth, rgb

    return load


def make_sample(export: Path, image_name: str, corners: Corners, shift: float, roots: Sequence[Path],
                size: tuple[int, int] | None) -> Sample:
    where = f"{export}: image {image_name!r}"
    frame = find_frame(image_name, roots)
    if frame is None:
        looked = ", ".join(str(r) for r in roots) or str(export.parent)
        raise DatasetError(f"{where}: frame not found (looked in {looked}); give its folder with --images")
    pts = corners.points + shift
    return Sample(f"{export.name}:{image_name}", list(COLORS), pts, np.full_like(pts, np.nan),
                  frame_loader(frame, size, where), name=UPLOAD_PREFIX.sub("", frame.stem))


def check_loadable(samples: Sequence[Sample], progress: bool = True) -> None:
    """Load every frame once before anything is written: a bad file stops the run with nothing half-written."""
    from tqdm import tqdm

    for s in tqdm(samples, disable=not progress, desc="check", unit="img", dynamic_ncols=True):
        s.load()


def read_tool_coco(path: Path, labels: LabelMap, shift: float, images: Path | None = None,
                   category: str | None = None) -> tuple[list[Sample], list[str]]:
    """A COCO keypoint export of a labelling tool: one towel per image, ``v`` 1 (occluded) written invisible,
    coordinates in the tool's convention; also the images without an annotation (skipped)."""
    data = _load_json(path)
    cat = pick_category(path, data["categories"], category)
    kp_names = [str(n) for n in cat["keypoints"]]
    colors = [labels.color(n, f"{path}: category {cat.get('name')!r}") for n in kp_names]
    if len(set(colors)) != len(colors):
        raise DatasetError(f"{path}: category {cat.get('name')!r} maps two keypoints to one colour ({kp_names})")
    images_by_id = {}
    for k, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            raise DatasetError(f"{path}: images[{k}] needs an 'id' and a 'file_name'")
        images_by_id[im["id"]] = im
    towels: dict = {}
    for k, a in enumerate(data["annotations"]):
        if not isinstance(a, dict) or a.get("category_id") != cat["id"]:
            continue
        where = f"{path}: annotations[{k}]"
        im = images_by_id.get(a.get("image_id"))
        if im is None:
            raise DatasetError(f"{where}: image_id {a.get('image_id')!r} is not in 'images'")
        if a["image_id"] in towels:
            raise DatasetError(f"{path}: image {im['file_name']!r} has two {cat.get('name')!r} annotations; "
                               f"one towel per image")
        towels[a["image_id"]] = _triples(f"{where}.keypoints", a.get("keypoints"), len(kp_names))
    roots = frame_roots(path, images)
    samples, skipped = [], []
    for iid, im in images_by_id.items():
        if iid not in towels:
            skipped.append(im["file_name"])
            continue
        where = f"{path}: image {im['file_name']!r}"
        corners = Corners(where)
        for (x, y, v), color, name in zip(towels[iid], colors, kp_names):
            if v == 0:  # both tools write an absent point as 0, 0, 0: not a label at all
                continue
            corners.add(color, y if v == 2 else None, x if v == 2 else None, name)
        size = (int(im["width"]), int(im["height"])) if im.get("width") and im.get("height") else None
        samples.append(make_sample(path, im["file_name"], corners, shift, roots, size))
    return samples, skipped
