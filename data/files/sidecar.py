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


def read_approach(csv_path: Path, names: list[str]) -> np.ndarray:
    """Per corner of the label file (``names`` in its order): the approach direction in degrees (image,
    counter-clockwise from +column), NaN where the sidecar gives none or there is no sidecar."""
    out = np.full(len(names), np.nan)
    side = Path(csv_path).with_suffix(".json")
    if not side.is_file():
        return out
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{side}: not a readable sidecar ({e})") from e
    index = {n: i for i, n in enumerate(names)}
    for entry in data.get("corners", []) if isinstance(data, dict) else []:
        if not isinstance(entry, dict) or entry.get("name") not in index:
            continue
        a = entry.get("approach_deg")
        if isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a):
            out[index[entry["name"]]] = float(a)
    return out
