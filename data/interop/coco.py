"""COCO keypoint files in and out (one category; ``keypoints`` as x, y, v triples, v = 0 invisible).

Coordinates: COCO x = column, y = row, in pixel indices like the rest of the project
(no half-pixel shift). Written files are ``OUT/{train,val}.json`` with images under
``OUT/{train,val}/``; each image entry adds ``depth_file_name`` (uint16 mm TIFF) and
``source``, each annotation ``directions`` (x, y, v triples of the grasp-direction
points) and ``sidecar`` (what ``imageN.json`` holds), so report -> coco -> report loses nothing.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError
from data.files.images import depth_to_metres, read_raw_array, read_rgb, write_depth_tif, write_rgb_png
from data.files.labels import COLORS, read_json_object
from data.interop.common import (
    SPLITS,
    ResizedSample,
    Sample,
    Stats,
    _progress,
    apply_sidecar,
    is_corner_name,
    make_sidecar,
    pad_names,
    plan_names,
    positional_names,
    refuse_overwrite,
    resize_sample,
    write_sources,
)

CATEGORY = {"id": 1, "name": "towel", "supercategory": "cloth"}
IMAGE_KEYS = {"id", "file_name", "width", "height", "depth_file_name", "source", "license", "coco_url",
              "flickr_url", "date_captured"}  # not grouping fields for --split_by


def _sidecar_names(side) -> list[str]:
    if isinstance(side, dict) and isinstance(side.get("corners"), list):
        return [c["name"] for c in side["corners"] if isinstance(c, dict) and isinstance(c.get("name"), str)]
    return []


# --- reading ------------------------------------------------------------------------------------
def _load_json(path: Path) -> dict:
    data = read_json_object(path, "a COCO object")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise DatasetError(f"{path}: no {key!r} list; not a COCO keypoint file")
    return data


def pick_category(path: Path, cats: list, name: str | None) -> dict:
    """The keypoint category to read: the only one with keypoints, or the one named."""
    for k, c in enumerate(cats):
        if not isinstance(c, dict) or "id" not in c:
            raise DatasetError(f"{path}: categories[{k}] has no 'id'")
    with_kp = [c for c in cats if isinstance(c.get("keypoints"), list) and c["keypoints"]]
    if name is not None:
        hit = [c for c in cats if c.get("name") == name]
        if not hit:
            raise DatasetError(f"{path}: no category named {name!r} (there are "
                               f"{', '.join(str(c.get('name')) for c in cats)})")
        return hit[0]
    if len(with_kp) == 1:
        return with_kp[0]
    if not with_kp:
        raise DatasetError(f"{path}: no category lists 'keypoints'; not a COCO keypoint file")
    raise DatasetError(f"{path}: {len(with_kp)} keypoint categories "
                       f"({', '.join(str(c.get('name')) for c in with_kp)}); choose one with --category")


def _triples(where: str, values, n: int | None) -> np.ndarray:
    """(K, 3) x, y, v from a flat list, checked."""
    if not isinstance(values, list) or len(values) % 3 or (n is not None and len(values) != 3 * n):
        want = f"{3 * n} numbers" if n is not None else "a multiple of 3 numbers"
        got = len(values) if isinstance(values, list) else type(values).__name__
        raise DatasetError(f"{where}: expected {want} (x, y, v per keypoint), got {got}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise DatasetError(f"{where}: keypoints must be finite numbers")
    arr = np.array(values, dtype=np.float64).reshape(-1, 3)
    if not np.isin(arr[:, 2], (0, 1, 2)).all():
        raise DatasetError(f"{where}: visibility v must be 0, 1 or 2")
    return arr


def _rowcol(trip: np.ndarray) -> np.ndarray:
    """(K, 2) (row, col); v = 0 -> NaN."""
    pts = trip[:, [1, 0]].copy()
    pts[trip[:, 2] == 0] = np.nan
    return pts


def read_coco_file(path: Path, category: str | None = None, split: str | None = None) -> list[Sample]:
    """Samples of one COCO keypoint file; image paths are relative to its folder."""
    data = _load_json(path)
    cat = pick_category(path, data["categories"], category)
    kp_names = [str(n).lower() for n in cat["keypoints"]]
    n_kp = len(kp_names)
    images: dict = {}
    for k, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            raise DatasetError(f"{path}: images[{k}] needs an 'id' and a 'file_name'")
        if im["id"] in images:
            raise DatasetError(f"{path}: images[{k}]: image id {im['id']!r} appears twice")
        images[im["id"]] = im
    anns: dict = {i: [] for i in images}
    for k, a in enumerate(data["annotations"]):
        where = f"{path}: annotations[{k}] (id {a.get('id')!r})" if isinstance(a, dict) else f"{path}: annotations[{k}]"
        if not isinstance(a, dict):
            raise DatasetError(f"{where}: not an object")
        if a.get("category_id") != cat["id"]:
            continue
        if a.get("image_id") not in images:
            raise DatasetError(f"{where}: image_id {a.get('image_id')!r} is not in 'images'")
        trip = _triples(f"{where}.keypoints", a.get("keypoints"), n_kp)
        dirs = (_triples(f"{where}.directions", a["directions"], n_kp) if "directions" in a
                else np.zeros((n_kp, 3)))
        anns[a["image_id"]].append((where, trip, dirs, a.get("sidecar")))
    root = path.parent
    out = []
    for iid, im in images.items():
        found = anns[iid]
        named = len(found) == 1 and all(is_corner_name(n) for n in kp_names) and len(set(kp_names)) == n_kp
        corners = np.vstack([_rowcol(t) for _, t, _, _ in found]) if found else np.zeros((0, 2))
        dirs = np.vstack([_rowcol(d) for _, _, d, _ in found]) if found else np.zeros((0, 2))
        names = kp_names if named else positional_names(len(corners))
        source, scale = f"{path.name}:{im['file_name']}", (1.0, 1.0)
        if len(found) == 1 and found[0][3] is not None:
            corners, side_dirs, s, scale = apply_sidecar(f"{found[0][0]}.sidecar", found[0][3], names, corners)
            dirs = np.where(np.isfinite(side_dirs), side_dirs, dirs)
            source = s or source
        else:
            source = str(im.get("source", source))
        # a shorter towel padded to the category's keypoint count: its unused cornerK rows carry nothing
        known = set(_sidecar_names(found[0][3])) if len(found) == 1 else set()
        keep = [i for i, n in enumerate(names) if n in COLORS or n in known
                or np.isfinite(corners[i]).all() or np.isfinite(dirs[i]).all()]
        names, corners, dirs = [names[i] for i in keep], corners[keep], dirs[keep]
        fields = {k: str(v) for k, v in im.items() if isinstance(v, (str, int)) and k not in IMAGE_KEYS}
        if isinstance(im.get("fields"), dict):
            fields.update({str(k): str(v) for k, v in im["fields"].items()})
        rgb_path = root / im["file_name"]
        depth_path = root / im["depth_file_name"] if isinstance(im.get("depth_file_name"), str) else None
        if depth_path is not None and depth_path == rgb_path:
            rgb_path = None  # a depth-only image: written with the depth as its COCO image
        out.append(Sample(source, names, corners, dirs, _loader(depth_path, rgb_path), fields=fields,
                          split=split, name=Path(im["file_name"]).stem, scale=scale))
    return out


def read_coco(src: Path, category: str | None = None) -> list[Sample]:
    """A COCO file, or a folder with ``train.json`` and/or ``val.json`` (their split is kept)."""
    if src.is_file():
        return read_coco_file(src, category)
    files = [(s, src / f"{s}.json") for s in SPLITS if (src / f"{s}.json").is_file()]
    if not files:
        raise DatasetError(f"{src}: no train.json or val.json in this folder (or pass the COCO .json file itself)")
    return [s for split, f in files for s in read_coco_file(f, category, split)]


def _loader(depth: Path | None, rgb: Path | None):
    def load():
        d = depth_to_metres(read_raw_array(depth), depth) if depth is not None else None
        return d, (read_rgb(rgb, crop=None) if rgb is not None else None)

    return load


# --- writing -------------------------------------------------------------------------------------
def _flat(pts: np.ndarray, visible: np.ndarray) -> list[float]:
    out: list[float] = []
    for (r, c), v in zip(pts, visible):
        out += [float(c), float(r), 2] if v else [0, 0, 0]
    return out


def annotation(prep: ResizedSample, source: str, n_kp: int, image_id: int) -> dict:
    """One COCO annotation (the whole towel) of a prepared sample, padded to ``n_kp`` keypoints."""
    inside = prep.in_frame
    pad = n_kp - len(prep.names)
    corners = np.vstack([prep.corners, np.full((pad, 2), np.nan)])
    dirs = np.vstack([prep.directions, np.full((pad, 2), np.nan)])
    vis = np.concatenate([inside, np.zeros(pad, bool)])
    dvis = np.isfinite(dirs).all(axis=1)
    h, w = prep.shape
    if vis.any():
        lo, hi = corners[vis].min(axis=0), corners[vis].max(axis=0)
        bbox = [float(lo[1]), float(lo[0]), float(hi[1] - lo[1]), float(hi[0] - lo[0])]
    else:
        bbox = [0.0, 0.0, float(w), float(h)]
    return {"id": image_id, "image_id": image_id, "category_id": CATEGORY["id"], "iscrowd": 0,
            "keypoints": _flat(corners, vis), "num_keypoints": int(vis.sum()), "bbox": bbox,
            "area": float(bbox[2] * bbox[3]), "directions": _flat(dirs, dvis),
            "sidecar": make_sidecar(source, prep)}


def write_coco(samples: list[Sample], out: Path, size, splits: list[str], force: bool = False,
               progress: bool = True) -> Stats:
    """Write ``out/{split}.json`` and the images under ``out/{split}/``."""
    names = plan_names(samples)
    planned = [out / sp / f"{n}{suf}" for n, sp in zip(names, splits) for suf in (".png", ".tif")]
    planned += [out / f"{sp}.json" for sp in set(splits)] + [out / "sources.csv"]
    refuse_overwrite(planned, force)
    # one keypoint list for the whole category: the longest sample's names
    k_max = max(max(len(pad_names(s.names, s.corners, s.directions)[0]) for s in samples), 4)
    kp_names = positional_names(k_max)
    docs = {sp: {"info": {"description": "towel corners converted by data.interop.convert", "version": "1"},
                 "licenses": [], "categories": [{**CATEGORY, "keypoints": kp_names, "skeleton": []}],
                 "images": [], "annotations": []} for sp in SPLITS}
    stats, rows, t0 = Stats(), [], time.perf_counter()
    for i, (s, name, sp) in enumerate(_progress(zip(samples, names, splits), len(samples), progress, "convert")):
        prep = resize_sample(s, size)
        prep.names, prep.corners, prep.directions = pad_names(prep.names, prep.corners, prep.directions)
        if prep.names != kp_names[:len(prep.names)]:
            raise DatasetError(f"{s.source}: corner names {prep.names} do not follow the label order "
                               f"{kp_names}; COCO needs one keypoint order")
        (out / sp).mkdir(parents=True, exist_ok=True)
        entry = {"id": i, "width": prep.shape[1], "height": prep.shape[0], "source": s.source}
        if prep.depth is not None:
            write_depth_tif(out / sp / f"{name}.tif", prep.depth, fmt=s.depth_fmt)
            entry["depth_file_name"] = f"{sp}/{name}.tif"
        if prep.rgb is not None:
            write_rgb_png(out / sp / f"{name}.png", prep.rgb, compress_level=1)
        entry["file_name"] = f"{sp}/{name}.png" if prep.rgb is not None else entry["depth_file_name"]
        entry.update({k: v for k, v in s.fields.items() if k not in entry})
        docs[sp]["images"].append(entry)
        docs[sp]["annotations"].append(annotation(prep, s.source, k_max, i))
        stats.add(sp, prep)
        rows.append((sp, name, s.source, *prep.shape, *prep.scale))
    for sp in sorted(set(splits)):
        atomic_write_bytes(out / f"{sp}.json", json.dumps(docs[sp], indent=1).encode())
    write_sources(out / "sources.csv", rows)
    stats.seconds = time.perf_counter() - t0
    return stats
