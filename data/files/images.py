"""Image files: depth (TIFF, PNG, .npy) and RGB, decoded with bounds checked before decoding, and written."""

from __future__ import annotations

import io
import logging
import math
import os
import warnings
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.crop import DEFAULT_CROP, CropBox, crop_frame
from data.files.errors import DatasetError

MAX_PIXELS = 4096 * 4096  # images above this are refused before decoding
DEPTH_SUFFIXES = (".tif", ".tiff", ".png", ".npy")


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
    from data.files.opencv import cv2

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


def write_rgb_png(path: str | os.PathLike, rgb: np.ndarray, *, compress_level: int = 6, fast: bool = False,
                  durable: bool = True) -> None:
    """Write an RGB uint8 image as PNG, atomically (``compress_level`` 0..9, zlib's speed/size trade).

    ``fast`` adds the "up" filter and Huffman-only coding, for bulk writers: at level 1, measured here 7.5 ms and
    498 KB for a 480x640 frame against 22 ms and 550 KB with the default filter and strategy.
    """
    from data.files.opencv import cv2

    opts = [cv2.IMWRITE_PNG_COMPRESSION, compress_level]
    if fast:
        opts += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
        if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # recent OpenCV (5.1 here); older ones keep the default filter
            opts += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2BGR), opts)
    if not ok:
        raise OSError(f"{path}: could not encode the PNG")
    atomic_write_bytes(path, buf.tobytes(), durable)

