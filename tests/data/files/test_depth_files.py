"""Depth files as other software writes them: every TIFF that OpenCV, Pillow and tifffile write by
default or with LZW, deflate or PackBits, and 16-bit PNG, load through read_depth to identical arrays.

The runtime requirements have no imagecodecs (80 MB): tifffile then cannot decode LZW, PackBits or the
floating-point predictor, and data/files/images.py decodes those with OpenCV's libtiff. Both paths are tested:
in this process (with whatever tifffile can do here) and in a child where imagecodecs cannot be imported.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from PIL import Image

from data.files.crop import FRAME_SHAPE
from data.files.errors import DatasetError
from data.files.images import _read_tiff_libtiff, read_depth, read_raw_array
from tests.helpers.cli import ROOT


def _frames() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    mm = rng.integers(400, 4000, FRAME_SHAPE).astype(np.uint16)
    mm[100:140, 200:260] = 0  # no reading
    m = mm.astype(np.float32) / 1000 + rng.normal(0, 1e-4, FRAME_SHAPE).astype(np.float32)
    m[100:140, 200:260] = np.nan
    return {"uint16": mm, "float32": m}


def _tifffile(arr, **kw) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, **kw)
    return buf.getvalue()


def _cv2(ext: str, arr, compression: int | None = None) -> bytes:
    params = [] if compression is None else [cv2.IMWRITE_TIFF_COMPRESSION, compression]
    ok, enc = cv2.imencode(ext, arr, params)
    assert ok
    return enc.tobytes()


def _pillow(fmt: str, arr, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt, **kw)
    return buf.getvalue()


# name -> (writer, dtypes it writes); the TIFF compression codes are libtiff's: 1 none, 5 LZW,
# 8 Adobe deflate, 32946 deflate, 32773 PackBits
VARIANTS = {
    "tifffile-default": (lambda a: _tifffile(a), ("uint16", "float32")),
    "tifffile-lzw": (lambda a: _tifffile(a, compression="lzw"), ("uint16", "float32")),
    "tifffile-lzw-predictor": (lambda a: _tifffile(a, compression="lzw", predictor=True), ("uint16", "float32")),
    "tifffile-deflate": (lambda a: _tifffile(a, compression="zlib"), ("uint16", "float32")),
    "tifffile-deflate-predictor": (lambda a: _tifffile(a, compression="zlib", predictor=True), ("uint16", "float32")),
    "tifffile-packbits": (lambda a: _tifffile(a, compression="packbits"), ("uint16", "float32")),
    "opencv-default": (lambda a: _cv2(".tif", a), ("uint16", "float32")),  # LZW for uint16
    "opencv-none": (lambda a: _cv2(".tif", a, 1), ("uint16", "float32")),
    "opencv-lzw": (lambda a: _cv2(".tif", a, 5), ("uint16", "float32")),
    "opencv-adobe-deflate": (lambda a: _cv2(".tif", a, 8), ("uint16", "float32")),
    "opencv-deflate": (lambda a: _cv2(".tif", a, 32946), ("uint16", "float32")),
    "opencv-packbits": (lambda a: _cv2(".tif", a, 32773), ("uint16", "float32")),
    "pillow-default": (lambda a: _pillow("TIFF", a), ("uint16", "float32")),
    "pillow-lzw": (lambda a: _pillow("TIFF", a, compression="tiff_lzw"), ("uint16", "float32")),
    "pillow-deflate": (lambda a: _pillow("TIFF", a, compression="tiff_deflate"), ("uint16", "float32")),
    "pillow-adobe-deflate": (lambda a: _pillow("TIFF", a, compression="tiff_adobe_deflate"), ("uint16", "float32")),
    "pillow-packbits": (lambda a: _pillow("TIFF", a, compression="packbits"), ("uint16", "float32")),
    "opencv-png16": (lambda a: _cv2(".png", a), ("uint16",)),
    "pillow-png16": (lambda a: _pillow("PNG", a), ("uint16",)),
}
CASES = [(name, dt) for name, (_, dts) in VARIANTS.items() for dt in dts]


def _write_all(d: Path) -> dict[str, tuple[Path, str]]:
    """Every variant into ``d``, plus the uncompressed tifffile reference of each dtype."""
    frames = _frames()
    out = {}
    for name, dt in CASES:
        ext = ".png" if "png" in name else ".tif"
        path = d / f"{name}-{dt}{ext}"
        path.write_bytes(VARIANTS[name][0](frames[dt]))
        out[f"{name}-{dt}"] = (path, dt)
    for dt, arr in frames.items():
        np.save(d / f"raw-{dt}.npy", arr)
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple[Path, dict[str, tuple[Path, str]]]:
    d = tmp_path_factory.mktemp("depth_files")
    return d, _write_all(d)


def _tiff_tags(path: Path) -> tuple[int, int]:
    with tifffile.TiffFile(path) as t:
        return int(t.pages[0].compression), int(t.pages[0].predictor)


def test_the_variants_are_what_they_are_named(written):
    """The writers really produce the compressions under test (OpenCV's default is LZW)."""
    _, files = written
    want = {"default": {1, 5}, "none": {1}, "lzw": {5}, "deflate": {8, 32946}, "packbits": {32773}}
    for key, (path, _) in files.items():
        if path.suffix != ".tif":
            continue
        comp, pred = _tiff_tags(path)
        kind = next(k for k in ("lzw", "packbits", "deflate", "none", "default") if k in key)
        assert comp in want[kind], (key, comp)
        assert (pred != 1) == ("predictor" in key or (key.startswith("opencv") and comp in (5, 8, 32946))), (key, pred)
    assert _tiff_tags(files["opencv-default-uint16"][0]) == (5, 2)  # what the report's capture code wrote


@pytest.mark.parametrize("name,dt", CASES)
def test_every_variant_loads_to_identical_arrays(written, name, dt):
    tmp_path, files = written
    path, _ = files[f"{name}-{dt}"]
    raw = np.load(tmp_path / f"raw-{dt}.npy")
    got = read_raw_array(path)
    assert got.dtype == raw.dtype and got.shape == raw.shape
    np.testing.assert_array_equal(got, raw)  # NaN == NaN here
    ref = read_depth(tmp_path / f"raw-{dt}.npy")
    out = read_depth(path)
    assert out.dtype == np.float32 and np.array_equal(out, ref)


@pytest.mark.parametrize("name,dt", [c for c in CASES if "png" not in c[0]])
def test_libtiff_fallback_decodes_every_tiff_variant(written, name, dt):
    """The decoder used where tifffile lacks the codec, on every variant, whatever imagecodecs does here."""
    tmp_path, files = written
    path, _ = files[f"{name}-{dt}"]
    with tifffile.TiffFile(path) as t:
        got = _read_tiff_libtiff(path, t.pages[0])
    np.testing.assert_array_equal(got, np.load(tmp_path / f"raw-{dt}.npy"))


CHILD = """
import json, sys
sys.modules["imagecodecs"] = None  # as after `pip install -r requirements.txt`: no imagecodecs
import numpy as np, tifffile
from data.files.errors import DatasetError
from data.files.images import read_depth
assert 5 not in tifffile.TIFF.DECOMPRESSORS, "tifffile decodes LZW: imagecodecs was imported"
files = json.loads(sys.argv[1])
bad = []
for key, (path, dt) in files.items():
    ref = read_depth(sys.argv[2] + f"/raw-{dt}.npy")
    try:
        ok = np.array_equal(read_depth(path), ref)
    except DatasetError as e:
        ok = str(e)
    if ok is not True:
        bad.append((key, ok))
try:
    read_depth(sys.argv[3])
    bad.append(("packbits+predictor", "loaded"))
except DatasetError as e:
    print("ERROR:", e)
print("BAD:", bad)
print("checked", len(files))
"""


def test_every_variant_loads_without_imagecodecs(written, tmp_path):
    d, files = written
    # PackBits with the floating-point predictor (tifffile's, not standard TIFF: libtiff ignores a predictor
    # there) needs imagecodecs: refused in one line rather than decoded wrong
    odd = tmp_path / "odd.tif"
    odd.write_bytes(_tifffile(_frames()["float32"], compression="packbits", predictor=True))
    arg = json.dumps({k: [str(p), dt] for k, (p, dt) in files.items()})
    p = subprocess.run([sys.executable, "-c", CHILD, arg, str(d), str(odd)], capture_output=True, text=True,
                       cwd=ROOT, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "BAD: []" in p.stdout and f"checked {len(CASES)}" in p.stdout, p.stdout
    err = next(line for line in p.stdout.splitlines() if line.startswith("ERROR:"))
    assert str(odd) in err and "PACKBITS" in err and "imagecodecs" in err, err


def test_undecodable_tiff_is_one_line_naming_the_file(tmp_path, monkeypatch):
    path = tmp_path / "x.tif"
    path.write_bytes(_cv2(".tif", _frames()["uint16"], 5))
    monkeypatch.setattr(cv2, "imdecode", lambda *a: None)
    with tifffile.TiffFile(path) as t, pytest.raises(DatasetError) as e:
        _read_tiff_libtiff(path, t.pages[0])
    assert str(path) in str(e.value) and "\n" not in str(e.value) and "LZW" in str(e.value)


@pytest.mark.parametrize("fake", [lambda buf, flags: np.zeros(FRAME_SHAPE, np.uint8),
                                  lambda buf, flags: np.zeros((10, 10), np.uint16)])
def test_fallback_refuses_a_decode_of_the_wrong_dtype_or_shape(tmp_path, monkeypatch, fake):
    path = tmp_path / "x.tif"
    path.write_bytes(_cv2(".tif", _frames()["uint16"], 5))
    monkeypatch.setattr(cv2, "imdecode", fake)
    with tifffile.TiffFile(path) as t, pytest.raises(DatasetError, match="cannot decode LZW TIFF of uint16"):
        _read_tiff_libtiff(path, t.pages[0])


def test_fallback_gives_rgb_tiffs_in_rgb_order(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (*FRAME_SHAPE, 3), dtype=np.uint8)
    path = tmp_path / "rgb.tif"
    path.write_bytes(_cv2(".tif", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), 5))  # OpenCV writes BGR as RGB TIFF
    with tifffile.TiffFile(path) as t:
        np.testing.assert_array_equal(_read_tiff_libtiff(path, t.pages[0]), rgb)
    np.testing.assert_array_equal(read_raw_array(path), rgb)


def test_fallback_refuses_a_file_far_larger_than_its_image(tmp_path):
    """OpenCV decodes from memory; a small image with gigabytes behind it is not read whole."""
    path = tmp_path / "x.tif"
    path.write_bytes(_cv2(".tif", np.ones((20, 30), np.uint16), 5) + b"\0" * (2 << 20))
    with tifffile.TiffFile(path) as t, pytest.raises(DatasetError, match="far larger than its first image"):
        _read_tiff_libtiff(path, t.pages[0])
