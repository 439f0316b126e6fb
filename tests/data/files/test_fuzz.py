"""Property-based tests: every label, image or checkpoint file either loads or raises the project's error.

The property is the same throughout: a reader returns a well-formed result, or raises
``DatasetError`` / ``CheckpointError`` whose message names the file; never another
exception type, never a hang, never a gigantic allocation.
"""

from __future__ import annotations

import io
import math
import struct
import tempfile
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from data.files.crop import CROP_SHAPE
from data.files.errors import DatasetError
from data.files.images import read_depth, read_raw_array, read_rgb
from data.files.labels import COLORS, read_corners_csv
from tests.helpers.headers import tiff_header
from utils.checkpoint import CheckpointError, read_checkpoint

# Modest example counts keep the file well under a minute on two shared cores.
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_TMP = Path(tempfile.mkdtemp(prefix="fuzz_"))  # hypothesis reuses one folder; a fixture would be per test


def _write(name: str, data: bytes) -> Path:
    p = _TMP / name
    p.write_bytes(data)
    return p


def _load_or_error(fn, path: Path, *args):
    """Call a reader; return its result, or None after checking the error is ours and names the file."""
    try:
        return fn(path, *args)
    except (DatasetError, CheckpointError) as e:
        assert str(path) in str(e), f"error does not name the file: {e}"
        assert "\n" not in str(e), f"error is not one line: {e!r}"
        return None


# --- CSV labels -----------------------------------------------------------------------
@FUZZ
@given(st.text(max_size=400))
def test_csv_random_text(text):
    out = _load_or_error(read_corners_csv, _write("t.csv", text.encode("utf-8", "surrogatepass")))
    if out is not None:
        names, pts = out
        assert pts.shape == (len(names), 2) and set(COLORS) <= set(names)


@FUZZ
@given(st.binary(max_size=400))
def test_csv_random_bytes(data):
    _load_or_error(read_corners_csv, _write("b.csv", data))


_coord = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**30, 10**30).map(str),
    st.integers(0, 303).map(str),
    st.sampled_from(["0", "-1", "-", "nan", "inf", "1e400", "", "abc", "12.5"]),
)


@st.composite
def label_files(draw):
    """A label CSV built row by row, with the expected outcome computed independently."""
    names = draw(st.permutations(list(COLORS)))
    if draw(st.booleans()):
        names = names + [f"corner{k}" for k in range(5, 5 + draw(st.integers(0, 2)))]
    if draw(st.booleans()) and len(names) > 1:
        names = names[:-1] if draw(st.booleans()) else names + [names[0]]  # missing or duplicate row
    rows, ok, seen = [], True, set()
    for n in names:
        r, c = draw(_coord), draw(_coord)
        rows.append(f"{draw(st.sampled_from([n, n.upper(), ' ' + n]))},{r} , {c}")
        if n in seen:
            ok = False
        seen.add(n)
        if (r, c) in (("0", "0"), ("-1", "-1"), ("-", "-")):
            continue
        try:
            rv, cv = float(r), float(c)
        except ValueError:
            ok = False
            continue
        if not (math.isfinite(rv) and math.isfinite(cv) and 0 <= rv < CROP_SHAPE[0] and 0 <= cv < CROP_SHAPE[1]):
            ok = False
    ok = ok and set(COLORS) <= seen
    eol = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = eol.join(rows) + draw(st.sampled_from(["", eol, eol + eol]))
    bom = draw(st.sampled_from([b"", b"\xef\xbb\xbf"]))
    data = bom + text.encode() if draw(st.booleans()) or bom else text.encode("utf-16")
    return data, ok, len(set(names))


@FUZZ
@given(label_files())
def test_csv_structured(case):
    """BOMs, CRLF / CR line endings, any case and order parse; bad numbers or rows are a DatasetError."""
    data, ok, n = case
    path = _write("s.csv", data)
    out = _load_or_error(read_corners_csv, path)
    assert (out is not None) == ok, (data, out)
    if ok:
        assert out[1].shape == (n, 2)


@FUZZ
@given(st.integers(0, 3), st.sampled_from(["red", "corner", "red,1", "red,1,2,3", "red,x,2", "red,nan,3",
                                           "red,1e999,1", 'red,"' + "9" * 200000 + '",1', "corner" + "9" * 5000 +
                                           ",1,1"]))
def test_csv_bad_line_is_named(lineno, bad):
    """A broken line's error names the file and that line."""
    lines = ["red,10,10", "green,10,20", "yellow,20,20", "blue,20,10"]
    lines.insert(lineno, bad)
    path = _write("l.csv", "\r\n".join(lines).encode())
    with pytest.raises(DatasetError) as e:
        read_corners_csv(path)
    assert f"{path}:{lineno + 1}:" in str(e.value)


def test_csv_huge_file_refused():
    path = _write("huge.csv", b"red,1,1\n" * 200_000)
    with pytest.raises(DatasetError, match="larger than"):
        read_corners_csv(path)


# --- images ---------------------------------------------------------------------------
def _good_files() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    depth = (rng.random(CROP_SHAPE) * 2000 + 500).astype(np.uint16)
    out = {}
    buf = io.BytesIO()
    tifffile.imwrite(buf, depth)
    out["u16.tif"] = buf.getvalue()
    buf = io.BytesIO()
    tifffile.imwrite(buf, depth.astype(np.float32) / 1000, compression="zlib")
    out["f32z.tif"] = buf.getvalue()
    buf = io.BytesIO()
    np.save(buf, depth)
    out["u16.npy"] = buf.getvalue()
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(depth).save(buf, format="PNG")
    out["u16.png"] = buf.getvalue()
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, CROP_SHAPE + (3,), dtype=np.uint8)).save(buf, format="PNG")
    out["rgb.png"] = buf.getvalue()
    return out


GOOD = _good_files()


def _check_depth(path: Path) -> None:
    out = _load_or_error(read_depth, path)
    if out is not None:
        assert out.dtype == np.float32 and out.ndim == 2 and np.all(np.isfinite(out)) and np.any(out > 0)


def _check_rgb(path: Path) -> None:
    out = _load_or_error(read_rgb, path)
    if out is not None:
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3


@FUZZ
@given(st.sampled_from([b"", b"II*\x00", b"MM\x00*", b"\x89PNG\r\n\x1a\n", b"\x93NUMPY\x01\x00", b"BM", b"P5\n"]),
       st.binary(max_size=600))
def test_image_random_bytes(magic, body):
    path = _write("r.tif", magic + body)
    _check_depth(path)
    _check_rgb(path)


@FUZZ
@given(st.sampled_from(sorted(GOOD)), st.data())
def test_image_truncated_or_flipped(name, data):
    """Any prefix of a good file, or one with a corrupted byte, loads or is a DatasetError."""
    raw = GOOD[name]
    cut = data.draw(st.integers(0, len(raw)))
    blob = bytearray(raw[:cut])
    if blob and data.draw(st.booleans()):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] ^= data.draw(st.integers(1, 255))
    path = _write(name, bytes(blob))
    _check_depth(path)
    _check_rgb(path)


@pytest.mark.parametrize("name", sorted(GOOD))
def test_image_truncated_never_loads(name):
    """A file cut short must not pass as an image (e.g. zero-padded by the decoder)."""
    raw = GOOD[name]
    path = _write("cut_" + name, raw[: len(raw) * 2 // 3])
    with pytest.raises(DatasetError):
        read_raw_array(path)


DTYPES = ["int8", "uint8", "int16", "uint16", ">u2", "int32", "float16", "float32", ">f4", "float64", "bool",
          "complex64"]
SHAPES = [(1, 1), (1, 5), (2, 2), (5,), (0, 4), (3, 4, 5), (304, 496), (304, 496, 1), (304, 496, 3), (480, 640)]


@FEW
@given(st.sampled_from(DTYPES), st.sampled_from(SHAPES), st.sampled_from(["random", "zero", "nan", "inf", "huge"]),
       st.sampled_from(["npy", "tif", "png"]))
def test_image_dtypes_shapes(dtype, shape, fill, fmt):
    """Wrong dtypes (int8, float16, ...), shapes (1 px, 3-D) and all-invalid depth: loaded right or refused."""
    dt = np.dtype(dtype)
    rng = np.random.default_rng(1)
    if dt.kind in "fc":
        arr = {"random": rng.random(shape) * 3 + 0.2, "zero": np.zeros(shape), "nan": np.full(shape, np.nan),
               "inf": np.full(shape, np.inf), "huge": np.full(shape, 1e300)}[fill]
        with np.errstate(over="ignore"):
            arr = arr.astype(dt)
    elif dt.kind == "b":
        arr = rng.random(shape) > 0.5
    else:
        info = np.iinfo(dt)
        lo = max(info.min, 0) if fill != "random" else info.min
        arr = (np.zeros(shape, dt) if fill == "zero" else rng.integers(lo, info.max, shape, endpoint=True)).astype(dt)
    buf = io.BytesIO()
    try:
        if fmt == "npy":
            np.save(buf, arr)
        elif fmt == "tif":
            tifffile.imwrite(buf, arr)
        else:
            from PIL import Image

            Image.fromarray(arr).save(buf, format="PNG")
    except Exception:
        return  # the writer cannot make this file; nothing to read
    path = _write(f"a.{fmt}", buf.getvalue())
    _check_depth(path)
    _check_rgb(path)
    native = arr.astype(arr.dtype.newbyteorder("=")) if arr.dtype.byteorder not in "=|" else arr
    if native.dtype == np.uint16 and native.shape == (304, 496) and np.any(native) and fmt != "png":
        assert np.allclose(read_depth(path), native / 1000.0)  # a valid depth must load, big-endian included


def _png_header(width: int, height: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(
        b"IEND", b"")


def _npy_header(shape) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<u2", "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\x00" * 16


@pytest.mark.parametrize("make", [tiff_header, _png_header])
def test_huge_header_refused_before_decoding(make):
    path = _write("big.img", make(10000, 10000))
    tracemalloc.start()
    try:
        with pytest.raises(DatasetError, match="size limit"):
            read_raw_array(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20, f"{peak} bytes allocated for a refused image"


@pytest.mark.parametrize("shape", [(10000, 10000), (3, 10000, 10000), (10**12,), (300, 300)])
def test_npy_header_checked(shape):
    path = _write("big.npy", _npy_header(shape))
    with pytest.raises(DatasetError, match="size limit|truncated"):
        read_raw_array(path)


def test_npy_object_refused():
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    path = _write("obj.npy", buf.getvalue())
    with pytest.raises(DatasetError, match="objects"):
        read_raw_array(path)


# --- checkpoints ----------------------------------------------------------------------
def _checkpoint_bytes() -> bytes:
    buf = io.BytesIO()
    torch.save({"format_version": 1, "epoch": 0, "model_state_dict": {"w": torch.arange(300.0)},
                "model_config": {"features": 16}}, buf)
    return buf.getvalue()


CKPT = _checkpoint_bytes()


@FUZZ
@given(st.data())
def test_checkpoint_truncated_or_foreign(data):
    """Truncated checkpoints and random files give a CheckpointError naming the file."""
    if data.draw(st.booleans()):
        blob = CKPT[: data.draw(st.integers(0, len(CKPT) - 1))]
    else:
        blob = data.draw(st.binary(max_size=300))
    path = _write("c.pth", blob)
    out = _load_or_error(read_checkpoint, path)
    assert out is None or isinstance(out, dict)
