"""The optional ``imageN.json`` beside a sample: what the report's CSV cannot hold (corners' approach directions).

Written by the generator (data/synthetic/common.py ``sample_sidecar``) and the converters (data/interop); a
dataset without sidecars loads as before, and its approach metrics are skipped.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from data.files.errors import DatasetError


def _entries(csv_path: Path, names: list[str]):
    """(index in ``names``, entry) of each sidecar corner named in the label file; nothing without a sidecar."""
    side = Path(csv_path).with_suffix(".json")
    if not side.is_file():
        return
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{side}: not a readable sidecar ({e})") from e
    index = {n: i for i, n in enumerate(names)}
    for entry in data.get("corners", []) if isinstance(data, dict) else []:
        if isinstance(entry, dict) and entry.get("name") in index:
            yield index[entry["name"]], entry


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_approach(csv_path: Path, names: list[str]) -> np.ndarray:
    """Per corner of the label file (``names`` in its order): the approach direction in degrees (image,
    counter-clockwise from +column), NaN where the sidecar gives none or there is no sidecar."""
    out = np.full(len(names), np.nan)
    for i, entry in _entries(csv_path, names):
        if _number(a := entry.get("approach_deg")):
            out[i] = float(a)
    return out


def read_tips(csv_path: Path, names: list[str]) -> np.ndarray:
    """Per corner of the label file: the cloth's tip (row, col; the label's frame), NaN where the sidecar gives
    none or there is no sidecar."""
    out = np.full((len(names), 2), np.nan)
    for i, entry in _entries(csv_path, names):
        t = entry.get("tip")
        if isinstance(t, list) and len(t) == 2 and all(_number(v) for v in t):
            out[i] = [float(t[0]), float(t[1])]
    return out
