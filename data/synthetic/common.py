"""What the two synthetic profiles share (``data.synthetic.generate`` and ``data.synthetic.wide``): colours,
tape labels from a render, rounding of meta records. Its own module so that neither imports the other's
generator back (no import circle)."""

from __future__ import annotations

import numpy as np

from data.files.crop import DEFAULT_CROP
from data.files.labels import COLORS


def _low_sat_colour(rng: np.random.Generator, hue: tuple[float, float], sat: tuple[float, float],
                    val: tuple[float, float]) -> np.ndarray:
    """An RGB colour (0..255 floats) from HSV ranges (hue in degrees)."""
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(rng.uniform(*hue) / 360.0, rng.uniform(*sat), rng.uniform(*val))
    return np.array([r, g, b]) * 255.0


def labels_from_render(tape: np.ndarray, min_px: int, crop=DEFAULT_CROP) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (row, col) in crop pixels of each tape's seen pixels inside the crop; NaN when < min_px.

    Returns the (4, 2) labels and the (4,) pixel counts inside the crop.
    """
    win = tape[crop.top:crop.top + crop.height, crop.left:crop.left + crop.width]
    pts = np.full((4, 2), np.nan)
    counts = np.zeros(4, np.int64)
    for k in range(4):
        rr, cc = np.nonzero(win == k)
        counts[k] = len(rr)
        if len(rr) >= min_px:
            pts[k] = (rr.mean(), cc.mean())
    return pts, counts


def round_floats(obj):
    """Round floats in a nested structure so meta.json is compact and stable."""
    if isinstance(obj, float):
        return round(obj, 6)
    if isinstance(obj, dict):
        return {k: round_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [round_floats(v) for v in obj]
    if isinstance(obj, np.generic):
        return round_floats(obj.item())
    return obj


def corner_records(cloth, cam, rend, labels: np.ndarray, counts: np.ndarray, crop=DEFAULT_CROP) -> dict:
    """Per tape colour: the label, the geometric corner in crop pixels, the tape pixels seen in the crop,
    the pixels the tape would cover unoccluded, and the seen fraction (the meta record's ``corners``)."""
    from data.synthetic.approach import corner_approaches
    from data.synthetic.render import tape_footprint

    geo = cam.project(cloth.corners())[:, :2] - np.array([crop.top, crop.left])
    seen_full = np.array([np.count_nonzero(rend.tape == k) for k in range(4)])
    foot = np.array([tape_footprint(cloth, cam, k) for k in range(4)])
    approach = corner_approaches(cloth.verts, cam, (crop.top, crop.left))
    return {
        name: {
            "label": None if not np.isfinite(labels[k, 0]) else [round(float(v), 3) for v in labels[k]],
            "geometric": [round(float(v), 3) for v in geo[k]],
            "tape_px_in_crop": int(counts[k]),
            "tape_px_unoccluded": int(foot[k]),
            "seen_fraction": round(float(seen_full[k]) / foot[k], 4) if foot[k] else 0.0,
            "approach_deg": approach[k]["approach_deg"],
            "approach_xyz": approach[k]["approach_xyz"],
        }
        for k, name in enumerate(COLORS)
    }


SIDECAR_VERSION = 1  # the interop sidecar's (data/interop/common.py), with the generator's fields added


def sample_sidecar(corners: dict) -> dict:
    """``imageN.json`` of a generated sample: per corner its label, geometric tip and approach direction (what
    the report's CSV cannot hold; datasets without it load as before)."""
    return {"version": SIDECAR_VERSION, "source": "data.synthetic",
            "corners": [{"name": name, "point": rec["label"], "direction": None, "in_frame": rec["label"] is not None,
                         "tip": rec["geometric"], "approach_deg": rec["approach_deg"],
                         "approach_xyz": rec["approach_xyz"]} for name, rec in corners.items()]}
