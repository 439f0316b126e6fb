"""The report's on-disk sample format: constants, CSV labels, depth and RGB files.

Coordinate convention, used everywhere in the project: ``(row, col)``, 0-based
pixels, float; an invisible corner is the row ``(nan, nan)``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import re
import sys
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# --- constants (the one place for each) -------------------------------------
FRAME_SHAPE = (480, 640)  # Xtion frame, rows x cols
COLORS = ("red", "green", "yellow", "blue")  # fixed label order of the tapes
EXTRA_CORNER = re.compile(r"^corner([5-9]|[1-9][0-9]+)$")  # corner5, corner6, ...
CANVAS = 495  # side of the report's padded square input
MAX_PIXELS = 4096 * 4096  # images above this are refused before decoding
MAX_LABEL_BYTES = 1 << 20  # a label file is a few short lines; a bigger file is not one
MAX_EXTRA_NAME = 16  # longest accepted cornerK name (int() of a huge K would fail or be slow)
DEPTH_SUFFIXES = (".tif", ".tiff", ".png", ".npy")


class DatasetError(Exception):
    """A dataset file is missing, unreadable or malformed; the message names it."""


@dataclass(frozen=True)
class CropBox:
    """Crop window of a full camera frame, in frame pixels."""

    top: int = 88
    left: int = 72
    height: int = 304
    width: int = 496

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @classmethod
    def parse(cls, text: str | None) -> CropBox | None:
        """Parse ``top,left,height,width``; ``none`` means no crop at all."""
        if text is None or str(text).lower() == "none":
            return None
        parts = str(text).split(",")
        if len(parts) != 4 or not all(p.strip().lstrip("-").isdigit() for p in parts):
            raise ValueError(f"--crop expects top,left,height,width (4 integers), got {text!r}")
        top, left, height, width = (int(p) for p in parts)
        if top < 0 or left < 0 or height <= 0 or width <= 0:
            raise ValueError(f"--crop values must be non-negative with positive size, got {text!r}")
        return cls(top, left, height, width)

    def __str__(self) -> str:
        return f"{self.top},{self.left},{self.height},{self.width}"


DEFAULT_CROP = CropBox()
CROP_SHAPE = DEFAULT_CROP.shape


def natural_key(text: str) -> list:
    """Sort key putting image2 before image10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


# --- CSV labels ---------------------------------------------------------------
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


# --- images -------------------------------------------------------------------
def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = True) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    ``durable=False`` skips the fsync: still atomic against a killed process, for bulk writers
    (the synthetic generator) that sync once at the end instead of once per file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            if KILL_AT_WRITE_ENV in os.environ:
                _test_kill_point(f, data)
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:  # disk full, folder removed, Ctrl-C: leave no partial temp file behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}") from e
        raise


# Test hook (tests/utils/training/test_kill_resume.py): with CORNERS_TEST_KILL_AT_WRITE=N the process SIGKILLs itself
# in the middle of its Nth atomic_write_bytes, after half of the data reached the file.
KILL_AT_WRITE_ENV = "CORNERS_TEST_KILL_AT_WRITE"
_writes_seen = 0


def _test_kill_point(f, data: bytes) -> None:
    global _writes_seen
    _writes_seen += 1
    if _writes_seen == int(os.environ[KILL_AT_WRITE_ENV]):
        f.write(data[:len(data) // 2])
        f.flush()
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _check_pixels(path, shape) -> None:
    shape = tuple(int(s) for s in shape)
    n = math.prod(shape)
    plane = math.prod(shape[:2]) if len(shape) >= 2 else n
    # The plane and the element count are both bounded: a 3-D header of small planes can still be huge.
    if plane > MAX_PIXELS or n > MAX_PIXELS * 4:
        raise DatasetError(f"{path}: image of shape {shape} exceeds the size limit "
                           f"({MAX_PIXELS} pixels); refusing to decode it")


def _read_npy(path: Path) -> np.ndarray:
    """A .npy array; the header's shape and the file's length are checked before any data is read."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            shape, dtype = None, None  # newer header versions: np.load validates them below
        offset = f.tell()
    if shape is not None:
        if dtype.hasobject:
            raise DatasetError(f"{path}: .npy holds Python objects ({dtype}); refusing to unpickle them")
        _check_pixels(path, shape)
        need = offset + math.prod(shape) * dtype.itemsize
        if path.stat().st_size < need:
            raise DatasetError(f"{path}: .npy file is truncated ({path.stat().st_size} of {need} bytes)")
    arr = np.load(path, mmap_mode="r", allow_pickle=False)
    _check_pixels(path, arr.shape)
    return np.array(arr)


def _read_tiff(path: Path) -> np.ndarray:
    import tifffile

    with tifffile.TiffFile(path) as tif:
        if not tif.pages:
            raise DatasetError(f"{path}: TIFF has no image")
        page = tif.pages[0]
        _check_pixels(path, page.shape)
        # tifffile pads missing strip data with zeros; a short file must not pass as a valid image.
        ends = [o + c for o, c in zip(getattr(page, "dataoffsets", ()), getattr(page, "databytecounts", ()))]
        if ends and max(ends) > path.stat().st_size:
            raise DatasetError(f"{path}: TIFF is truncated (image data ends at byte {max(ends)}, "
                               f"file has {path.stat().st_size})")
        if int(page.compression) in tifffile.TIFF.DECOMPRESSORS and (
                int(page.predictor) == 1 or int(page.predictor) in tifffile.TIFF.UNPREDICTORS):
            return page.asarray()
        # tifffile decodes LZW (OpenCV's default), PackBits and the floating-point predictor only with the
        # optional imagecodecs package (80 MB); OpenCV's libtiff decodes these standard forms as fast.
        return _read_tiff_libtiff(path, page)


# TIFF compressions libtiff (in OpenCV) decodes: none, LZW, Adobe deflate, deflate, PackBits; the
# predictors (2 horizontal, 3 floating point) only with LZW and deflate, as the TIFF specification has them.
_LIBTIFF_COMPRESSIONS = {1: (1,), 5: (1, 2, 3), 8: (1, 2, 3), 32946: (1, 2, 3), 32773: (1,)}


def _read_tiff_libtiff(path: Path, page) -> np.ndarray:
    """Decode the first page with OpenCV's libtiff; the result must have the shape and dtype of the header."""
    import cv2

    comp, pred = int(page.compression), int(page.predictor)
    if pred not in _LIBTIFF_COMPRESSIONS.get(comp, ()):
        raise DatasetError(f"{path}: TIFF compression {_tag_name(page.compression)} with predictor "
                           f"{_tag_name(page.predictor)} needs the optional 'imagecodecs' package "
                           f"(pip install imagecodecs)")
    want = np.dtype(page.dtype).newbyteorder("=")
    raw = math.prod(page.shape) * want.itemsize
    if path.stat().st_size > 4 * raw + (1 << 20):  # OpenCV decodes from memory: the whole file is read
        raise DatasetError(f"{path}: TIFF file ({path.stat().st_size} bytes) is far larger than its first image "
                           f"({raw} bytes); refusing to read it")
    log_level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # libtiff's warnings would garble the line
    try:
        arr = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(log_level)
    if arr is not None and arr.ndim == 3 and arr.shape[2] in (3, 4):
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB if arr.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    if arr is None or arr.shape != tuple(page.shape) or arr.dtype != want:
        got = "nothing" if arr is None else f"{arr.dtype} {arr.shape}"
        raise DatasetError(f"{path}: cannot decode {_tag_name(page.compression)} TIFF of {want} {tuple(page.shape)} "
                           f"(OpenCV gave {got}); installing the 'imagecodecs' package may help")
    return arr


def _tag_name(value) -> str:
    return getattr(value, "name", str(value))


def read_raw_array(path: str | os.PathLike) -> np.ndarray:
    """Decode a TIFF, PNG or .npy file to a numpy array, refusing huge images first."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror or e})") from e
    if not head:
        raise DatasetError(f"{path}: file is empty")
    tiff_log = logging.getLogger("tifffile")
    level = tiff_log.level
    try:
        # Decoder warnings (tifffile's log, Pillow's bomb warning) would garble the one-line error.
        tiff_log.setLevel(logging.CRITICAL)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return _decode(path, head)
    except DatasetError:
        raise
    except MemoryError as e:
        raise DatasetError(f"{path}: image too large to decode") from e
    except Exception as e:  # decoders raise many types; all mean "unreadable"
        if type(e).__name__ == "DecompressionBombError":  # Pillow's own check of the header's size
            raise DatasetError(f"{path}: image exceeds the size limit ({MAX_PIXELS} pixels); "
                               f"refusing to decode it") from e
        raise DatasetError(f"{path}: cannot decode image ({type(e).__name__}: {' '.join(str(e).split())[:200]})") from e
    finally:
        tiff_log.setLevel(level)


# Formats a depth or RGB capture comes in; other Pillow plugins (TGA has no magic bytes) would
# "recognise" random bytes and run exotic decoders.
_PIL_FORMATS = ("PNG", "JPEG", "BMP", "TIFF", "PPM")


def _decode(path: Path, head: bytes) -> np.ndarray:
    if head.startswith(b"\x93NUMPY"):
        return _read_npy(path)
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _read_tiff(path)
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = MAX_PIXELS
    with Image.open(path, formats=_PIL_FORMATS) as im:
        _check_pixels(path, (im.height, im.width, len(im.getbands())))
        if im.mode in ("I;16", "I;16B", "I;16L"):
            return np.array(im, dtype=np.uint16)
        if im.mode == "P":
            im = im.convert("RGB")
        return np.array(im)


def depth_to_metres(arr: np.ndarray, path: str | os.PathLike = "<depth>") -> np.ndarray:
    """Depth in metres (float32) with 0 where there is no reading.

    uint16 is millimetres with 0 = no reading (software registration); float32
    or float64 is metres with NaN, inf or <= 0 = no reading (hardware registration).
    """
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.dtype.byteorder not in ("=", "|"):  # big-endian .npy/.tif from other machines
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.ndim != 2:
        raise DatasetError(f"{path}: depth must be a single-channel 2-D image, got shape {arr.shape}")
    if arr.shape[0] < 2 or arr.shape[1] < 2:
        raise DatasetError(f"{path}: depth image of shape {arr.shape} is too small")
    if arr.dtype == np.uint16:
        out = arr.astype(np.float32) / 1000.0
    elif arr.dtype in (np.float32, np.float64):
        with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 range becomes inf
            out = arr.astype(np.float32)
            bad = ~np.isfinite(out) | (out <= 0) | (out > 1e4)
        out[bad] = 0.0
    else:
        raise DatasetError(f"{path}: unsupported depth dtype {arr.dtype}; expected uint16 millimetres "
                           f"or float32/float64 metres")
    return out


def crop_frame(arr: np.ndarray, crop: CropBox | None, path: str | os.PathLike = "<image>") -> np.ndarray:
    """Crop a full frame with ``crop``; an image already of the crop's size passes through."""
    if crop is None:
        return arr
    h, w = arr.shape[:2]
    if (h, w) == crop.shape:
        return arr
    if h >= crop.top + crop.height and w >= crop.left + crop.width and (h, w) == FRAME_SHAPE:
        return arr[crop.top:crop.top + crop.height, crop.left:crop.left + crop.width]
    if h >= crop.top + crop.height and w >= crop.left + crop.width and (h, w) != FRAME_SHAPE:
        raise DatasetError(f"{path}: image is {h}x{w}; expected a {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} frame "
                           f"or a {crop.height}x{crop.width} crop (use --crop none for other sizes)")
    raise DatasetError(f"{path}: image is {h}x{w}, smaller than the crop box {crop} "
                       f"(expected {FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} or {crop.height}x{crop.width})")


def read_depth(path: str | os.PathLike, crop: CropBox | None = DEFAULT_CROP) -> np.ndarray:
    """Read a depth file, crop it, and return metres (float32, 0 = no reading)."""
    arr = read_raw_array(path)
    depth = crop_frame(depth_to_metres(arr, path), crop, path)
    if not np.any(depth > 0):
        raise DatasetError(f"{path}: depth image has no valid pixel")
    return np.ascontiguousarray(depth)


def read_rgb(path: str | os.PathLike, crop: CropBox | None = DEFAULT_CROP) -> np.ndarray:
    """Read an RGB image (uint8, HxWx3), cropped like the depth."""
    arr = read_raw_array(path)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise DatasetError(f"{path}: RGB image must be HxWx3, got shape {arr.shape}")
    if arr.dtype == np.uint16:
        arr = (arr >> 8).astype(np.uint8)
    if arr.dtype != np.uint8:
        raise DatasetError(f"{path}: RGB image must be 8-bit, got {arr.dtype}")
    return np.ascontiguousarray(crop_frame(arr[:, :, :3], crop, path))


def write_depth_tif(path: str | os.PathLike, depth_m: np.ndarray, fmt: str = "uint16", durable: bool = True) -> None:
    """Write depth in metres as uint16 mm (0 = none) or float32 m (NaN = none) TIFF, atomically."""
    import tifffile

    if fmt == "uint16":
        mm = np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
        arr = np.clip(mm, 0, 65535).astype(np.uint16)
    elif fmt == "float":
        arr = depth_m.astype(np.float32).copy()
        arr[~(arr > 0)] = np.nan
    else:
        raise ValueError(f"unknown depth format {fmt!r}")
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr)
    atomic_write_bytes(path, buf.getvalue(), durable)


def write_rgb_png(path: str | os.PathLike, rgb: np.ndarray, *, compress_level: int = 6) -> None:
    """Write an RGB uint8 image as PNG, atomically (``compress_level`` 0..9, zlib's speed/size trade)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG", compress_level=compress_level)
    atomic_write_bytes(path, buf.getvalue())


# --- the samples of a split folder -------------------------------------------------
DEPTH_NAMES = ("{}.tif", "{}.tiff", "{}.npy", "{}_depth.tif", "{}_depth.png", "{}_depth.npy")
RGB_NAMES = ("{}.png", "{}_rgb.png")


@dataclass(frozen=True)
class SampleFiles:
    name: str
    csv: Path
    depth: Path | None
    rgb: Path | None


def list_samples(split_dir: str | os.PathLike) -> list[SampleFiles]:
    """The samples of a split folder, matched by stem, in natural order."""
    d = Path(split_dir)
    if not d.is_dir():
        raise DatasetError(f"{d}: dataset folder not found")
    out = []
    for label in sorted(d.glob("*.csv"), key=lambda p: natural_key(p.name)):
        stem = label.stem
        depth = next((d / n.format(stem) for n in DEPTH_NAMES if (d / n.format(stem)).is_file()), None)
        rgb = next((d / n.format(stem) for n in RGB_NAMES if (d / n.format(stem)).is_file()), None)
        out.append(SampleFiles(stem, label, depth, rgb))
    unlabelled = _unlabelled_samples(d, {s.name for s in out})
    if not out:
        extra = f" ({len(unlabelled)} with images but no CSV)" if unlabelled else ""
        raise DatasetError(f"{d}: no samples (imageN.csv with imageN.tif / imageN.png) found{extra}")
    if unlabelled:
        print(f"warning: {d}: {len(unlabelled)} image(s) have no label CSV beside them and are not used: "
              f"{', '.join(unlabelled[:3])}{', ...' if len(unlabelled) > 3 else ''}", file=sys.stderr)
    return out


def _unlabelled_samples(d: Path, labelled: set[str]) -> list[str]:
    """Stems of the depth or RGB files (any name form above) that have no CSV, in natural order."""
    forms = [n.format("") for n in (*DEPTH_NAMES, *RGB_NAMES)]  # ".tif", "_depth.png", ...
    stems = set()
    for p in d.iterdir():
        if p.name.startswith(".") or not p.is_file():
            continue  # hidden and temporary files
        cands = [p.name[:-len(f)] for f in forms if p.name.endswith(f) and len(p.name) > len(f)]
        if cands and not any(c in labelled for c in cands):
            stems.add(min(cands, key=len))
    return sorted(stems, key=natural_key)



# --- dataset fingerprint --------------------------------------------------------
FINGERPRINT_SPLITS = ("train_dataset", "val_dataset")


def fingerprint_manifest(root: str | os.PathLike) -> str:
    """What :func:`dataset_fingerprint` hashes: one ``sha256sum`` line per sample file, in a fixed order.

    The order: split (train_dataset, then val_dataset; a missing or empty split folder is skipped), then the
    samples as the loader lists them (label CSVs in natural order of their stem: image2 before image10),
    then each sample's depth file (imageN.tif), RGB file (imageN.png) and labels (imageN.csv). A line is
    ``<SHA-256 of the file in hex>  <split>/<file name>``, exactly as ``sha256sum`` prints it.
    """
    import hashlib

    root = Path(root)
    splits = [s for s in FINGERPRINT_SPLITS if (root / s).is_dir()]
    if not splits:
        raise DatasetError(f"{root}: no {' or '.join(FINGERPRINT_SPLITS)} folder to fingerprint")
    lines = []
    for split in splits:
        if not any((root / split).glob("*.csv")):
            continue  # an empty split has no sample files (list_samples would refuse it)
        for sample in list_samples(root / split):
            for f in (sample.depth, sample.rgb, sample.csv):
                if f is None:
                    continue
                h = hashlib.sha256()
                try:
                    with open(f, "rb") as fh:
                        for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                            h.update(block)
                except OSError as e:
                    raise DatasetError(f"{f}: cannot read ({e.strerror or e})") from e
                lines.append(f"{h.hexdigest()}  {split}/{f.name}\n")
    return "".join(lines)


def dataset_fingerprint(root: str | os.PathLike) -> str:
    """SHA-256 (hex) of :func:`fingerprint_manifest`: changes when any byte of any sample file changes.

    The same as ``cd ROOT && sha256sum FILE... | sha256sum`` over the files in the manifest's order.
    """
    import hashlib

    return hashlib.sha256(fingerprint_manifest(root).encode()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    import argparse
    import hashlib
    import sys

    # `python -m data.files.format` runs this file as __main__; data.samples.dataset raises the DatasetError
    # of data.files.format, the module
    from data.files import format as fmt

    ap = argparse.ArgumentParser(prog="python -m data.files.format", description="Dataset files: fingerprint.")
    ap.add_argument("--fingerprint", metavar="DIR", required=True,
                    help="print the SHA-256 fingerprint of the dataset in DIR (train_dataset/, val_dataset/)")
    ap.add_argument("--manifest", action="store_true",
                    help="first print the sha256sum lines of the files it is computed from")
    args = ap.parse_args(argv)
    try:
        manifest = fmt.fingerprint_manifest(args.fingerprint)
    except fmt.DatasetError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    if args.manifest:
        print(manifest, end="")
    print(hashlib.sha256(manifest.encode()).hexdigest())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
