"""Label files: the report's corner CSV (and the JSON annotation files of other formats).

Coordinate convention, used everywhere in the project: ``(row, col)``, 0-based
pixels, float; an invisible corner is the row ``(nan, nan)``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.crop import CROP_SHAPE
from data.files.errors import DatasetError

COLORS = ("red", "green", "yellow", "blue")  # fixed label order of the tapes
EXTRA_CORNER = re.compile(r"^corner([5-9]|[1-9][0-9]+)$")  # corner5, corner6, ...
MAX_LABEL_BYTES = 1 << 20  # a label file is a few short lines; a bigger file is not one
MAX_EXTRA_NAME = 16  # longest accepted cornerK name (int() of a huge K would fail or be slow)


# An invisible corner: "-,-", or the coordinates 0,0 or -1,-1 compared as numbers (so 0.0,0.0, 00,00 and
# -1.0,-1 are invisible too).
_INVISIBLE_POINTS = ((0.0, 0.0), (-1.0, -1.0))


def _is_invisible(r: str, c: str) -> bool:
    if (r, c) == ("-", "-"):
        return True
    return _is_number(r) and _is_number(c) and (float(r), float(c)) in _INVISIBLE_POINTS


def corner_names(extra: int = 0) -> list[str]:
    """Names in label order: the four tape colours, then corner5, corner6, ..."""
    return list(COLORS) + [f"corner{k}" for k in range(5, 5 + extra)]


def _name_order(name: str) -> int:
    if name in COLORS:
        return COLORS.index(name)
    return int(name[len("corner"):]) - 1


def parse_corners_csv(text: str, path: str | os.PathLike = "<csv>",
                      shape: Sequence[int] | None = CROP_SHAPE) -> tuple[list[str], np.ndarray]:
    """Parse a label CSV; return the names and an (N, 2) float array of (row, col).

    The four colours are required (in any order); ``cornerK`` rows are optional
    extra corners. Invisible corners are NaN. ``shape`` bounds the coordinates.
    """
    text = text.lstrip("\ufeff")
    rows: dict[str, tuple[float, float]] = {}
    for lineno, line in enumerate(io.StringIO(text, newline=None), start=1):
        line = line.strip()
        if not line:
            continue
        where = f"{path}:{lineno}"
        try:
            fields = [f.strip() for f in next(csv.reader([line]))]
        except csv.Error as e:  # e.g. a field over the csv module's size limit
            raise DatasetError(f"{where}: malformed CSV line ({e})") from e
        if len(fields) != 3:
            raise DatasetError(f"{where}: expected 3 columns color,row,col, got {len(fields)}: {line!r}")
        name, r, c = fields
        name = name.lower()
        if name not in COLORS and not (EXTRA_CORNER.match(name) and len(name) <= MAX_EXTRA_NAME):
            if lineno == 1 and not _is_number(r) and r not in ("-",):
                raise DatasetError(f"{where}: header lines are not allowed (found {line!r})")
            raise DatasetError(f"{where}: unknown corner name {fields[0]!r}; expected one of "
                               f"{', '.join(COLORS)} or cornerK (K >= 5)")
        if name in rows:
            raise DatasetError(f"{where}: corner {name!r} appears twice")
        if _is_invisible(r, c):
            rows[name] = (math.nan, math.nan)
            continue
        if not (_is_number(r) and _is_number(c)):
            raise DatasetError(f"{where}: row and col must be numbers (or 0,0 / -1,-1 / -,- for invisible), "
                               f"got {r!r},{c!r}")
        rv, cv = float(r), float(c)
        if not (math.isfinite(rv) and math.isfinite(cv)):
            raise DatasetError(f"{where}: coordinates must be finite, got {r!r},{c!r}")
        if shape is not None and not (0 <= rv < shape[0] and 0 <= cv < shape[1]):
            raise DatasetError(f"{where}: point ({r}, {c}) lies outside the {shape[0]}x{shape[1]} image")
        rows[name] = (rv, cv)
    missing = [c for c in COLORS if c not in rows]
    if missing:
        raise DatasetError(f"{path}: missing row for {', '.join(missing)} (each of {', '.join(COLORS)} is required)")
    names = sorted(rows, key=_name_order)
    pts = np.array([rows[n] for n in names], dtype=np.float64).reshape(-1, 2)
    return names, pts


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_json_object(path: str | os.PathLike, what: str) -> dict:
    """A JSON file holding one object; ``what`` names the expected content in the error."""
    import json

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot read it as JSON ({e})") from e
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected {what}, got {type(data).__name__}")
    return data


def read_corners_csv(path: str | os.PathLike, shape: Sequence[int] | None = CROP_SHAPE) -> tuple[list[str], np.ndarray]:
    """Read a label CSV file (see :func:`parse_corners_csv`)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_LABEL_BYTES + 1)  # bounded: never slurp a huge file by mistake
    except OSError as e:
        raise DatasetError(f"{path}: cannot read label file ({e.strerror or e})") from e
    if len(raw) > MAX_LABEL_BYTES:
        raise DatasetError(f"{path}: label file is larger than {MAX_LABEL_BYTES} bytes; not a corner CSV")
    # Windows tools may save UTF-16 with a byte-order mark; UTF-8 (with or without BOM) is the norm.
    enc = "utf-16" if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else "utf-8"
    try:
        text = raw.decode(enc)
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: label file is not {enc.upper()} text (byte {e.start})") from e
    if "\x00" in text:
        raise DatasetError(f"{path}: label file contains NUL bytes; not a CSV")
    return parse_corners_csv(text, path, shape)


def format_corners_csv(points: np.ndarray, names: Iterable[str] | None = None) -> str:
    """CSV text for (N, 2) points; NaN rows are written ``0,0`` as the original did."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    names = list(names) if names is not None else corner_names(max(0, len(points) - 4))
    lines = []
    for name, (r, c) in zip(names, points):
        if not (np.isfinite(r) and np.isfinite(c)):
            lines.append(f"{name},0,0")
        else:
            lines.append(f"{name},{_fmt(r)},{_fmt(c)}")
    return "\n".join(lines) + "\n"


def _fmt(v: float) -> str:
    v = round(float(v), 2)
    return str(int(v)) if v == int(v) else f"{v:.2f}".rstrip("0")


def write_corners_csv(path: str | os.PathLike, points: np.ndarray, names: Iterable[str] | None = None,
                      durable: bool = True) -> None:
    """Write a label CSV atomically."""
    atomic_write_bytes(path, format_corners_csv(points, names).encode(), durable)
