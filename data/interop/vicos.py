"""Read the ViCoS Towel Dataset (Tabernik et al., RA-L 2024) in the layout of its reference code.

``ROOT/bg=*/cloth=*/{rgb,depth,mask}/NAME.{jpg,npy,png}`` with ``ROOT/annotations.json``
mapping each image path relative to ROOT to ``{"points": [[x1, y1, x2, y2], ...], ...}``:
(x1, y1) a corner in full-resolution pixels (x = column), (x2, y2) a second point giving
the grasp direction. Depth ``.npy`` is millimetres; NaN, inf, <= 0 or > 10 m is no reading.
Masks are not used.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from data.files.errors import DatasetError
from data.files.images import read_raw_array, read_rgb
from data.files.labels import read_json_object
from data.files.layout import natural_key
from data.interop.common import Sample, positional_names

KINDS = ("rgb", "depth", "mask")
RGB_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_DEPTH_MM = 10_000.0


def vicos_depth_to_metres(arr: np.ndarray, path: str | Path = "<depth>") -> np.ndarray:
    """Millimetres (float or integer) to float32 metres, 0 where there is no reading."""
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 2:
        raise DatasetError(f"{path}: depth must be a 2-D image, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: unsupported depth dtype {arr.dtype}; expected millimetres")
    m = arr.astype(np.float32)  # float32 holds every uint16 and sub-mm steps exactly enough; half of float64's time
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(m) | (m <= 0) | (m > MAX_DEPTH_MM)
    m[bad] = 0.0
    m *= np.float32(0.001)
    return m


def load_annotations(root: Path) -> dict:
    path = root / "annotations.json"
    if not path.is_file():
        raise DatasetError(f"{path}: not found (the ViCoS layout keeps annotations.json next to the bg=*/ folders)")
    return read_json_object(path, "an object mapping image paths to annotations")


def parse_points(where: str, entry) -> tuple[np.ndarray, np.ndarray]:
    """Corners and direction points, (K, 2) (row, col) each, from one annotation entry."""
    if not isinstance(entry, dict):
        raise DatasetError(f"{where}: expected an object with 'points', got {type(entry).__name__}")
    pts = entry.get("points", [])
    if pts is None:
        pts = []
    if not isinstance(pts, list):
        raise DatasetError(f"{where}: 'points' must be a list of [x1, y1, x2, y2], got {type(pts).__name__}")
    corners, dirs = np.full((len(pts), 2), np.nan), np.full((len(pts), 2), np.nan)
    for k, p in enumerate(pts):
        ok = isinstance(p, list) and len(p) in (2, 4) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p)
        if not ok:
            raise DatasetError(f"{where}: points[{k}] must be [x1, y1, x2, y2] (or [x, y]) finite numbers, "
                               f"got {p!r}")
        corners[k] = (p[1], p[0])  # (x, y) -> (row, col)
        if len(p) == 4:
            dirs[k] = (p[3], p[2])
    return corners, dirs


def locate(root: Path, key: str) -> tuple[Path, Path | None, Path | None, dict[str, str]]:
    """Folder of an annotated image, its RGB and depth files, and its ``field=value`` path parts."""
    parts = Path(key).parts
    idx = next((i for i in range(len(parts) - 1, -1, -1) if parts[i] in KINDS), None)
    if idx is None or idx != len(parts) - 2:
        raise DatasetError(f"{root / 'annotations.json'}: entry {key!r}: expected a path like "
                           f"bg=X/cloth=Y/rgb/NAME.jpg (an rgb/, depth/ or mask/ folder before the file name)")
    base, stem = root.joinpath(*parts[:idx]), Path(parts[-1]).stem
    rgb = next((base / "rgb" / f"{stem}{s}" for s in RGB_SUFFIXES if (base / "rgb" / f"{stem}{s}").is_file()), None)
    depth = base / "depth" / f"{stem}.npy"
    fields = dict(p.split("=", 1) for p in parts[:idx] if "=" in p)
    return base, rgb, (depth if depth.is_file() else None), fields


def read_vicos(root: Path) -> list[Sample]:
    """Every annotated image of a ViCoS tree, in natural order of its path."""
    ann = load_annotations(root)
    out = []
    for key in sorted(ann, key=natural_key):
        where = f"{root / 'annotations.json'}: entry {key!r}"
        corners, dirs = parse_points(where, ann[key])
        base, rgb, depth, fields = locate(root, key)
        if rgb is None and depth is None:
            raise DatasetError(f"{where}: neither {base / 'rgb' / Path(key).stem}.jpg nor "
                               f"{base / 'depth' / Path(key).stem}.npy exists")
        out.append(Sample(key, positional_names(len(corners)), corners, dirs, _loader(depth, rgb), fields=fields))
    return out


def _loader(depth: Path | None, rgb: Path | None):
    def load():
        d = vicos_depth_to_metres(read_raw_array(depth), depth) if depth is not None else None
        return d, (read_rgb(rgb, crop=None) if rgb is not None else None)

    return load
