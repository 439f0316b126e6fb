"""What a generated dataset's meta.json says about its frames beyond the report's files: the tapes its labels
are the centroids of, and each frame's camera. A dataset without meta.json (captured, converted) says nothing."""

from __future__ import annotations

import json
from pathlib import Path

SPLITS = {"train_dataset": "train", "val_dataset": "val"}


def _read(split_dir: Path) -> dict:
    try:
        meta = json.loads((Path(split_dir).parent / "meta.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def label_tape_mm(split_dir: Path) -> float | None:
    """The centre of the tape sides (``tape_range``, metres; for the wide profile only an overridden one: its
    default is the generators' 20-30 mm, utils/heatmaps/tip.py ``LABEL_TAPE_MM``) in the meta.json beside a split
    folder, in mm; None where it records none."""
    params = _read(split_dir).get("params")
    if not isinstance(params, dict):
        return None
    rng = params.get("tape_range")
    if params.get("profile") == "wide":  # its own ranges; meta.json records the ones overridden
        wide = params.get("wide") if isinstance(params.get("wide"), dict) else {}
        rng = wide.get("tape_range")
    if (isinstance(rng, list) and len(rng) == 2 and all(isinstance(v, (int, float)) for v in rng)
            and min(rng) >= 0):
        return 500.0 * (float(rng[0]) + float(rng[1]))
    return None


def frame_fx(split_dir: Path) -> dict[str, float]:
    """Each frame's focal length (px at 640x480) by sample name (``imageN``), for the frames of this split that
    the meta.json records a camera for."""
    split = SPLITS.get(Path(split_dir).name)
    out = {}
    for s in _read(split_dir).get("samples") or []:
        try:
            if split is not None and s.get("split", split) != split:
                continue
            fx = float(s["camera"]["fx"])
            if fx > 0:
                out[f"image{int(s['index'])}"] = fx
        except (KeyError, TypeError, ValueError, AttributeError):
            continue
    return out
