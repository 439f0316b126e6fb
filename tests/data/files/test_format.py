"""The on-disk format: CSV labels, both depth encodings, the crop."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import tifffile
from PIL import Image

from data.files.crop import CROP_SHAPE, DEFAULT_CROP, CropBox, crop_frame
from data.files.errors import DatasetError
from data.files.images import read_depth, read_rgb
from data.files.labels import format_corners_csv, parse_corners_csv, read_corners_csv
from data.files.layout import natural_key
from tests.helpers.cli import ROOT


def test_csv_any_order_fixed_output_order():
    names, pts = parse_corners_csv("blue,10,20\nred,1,2\nyellow,5,6\ngreen,3,4\n")
    assert names == ["red", "green", "yellow", "blue"]
    np.testing.assert_array_equal(pts, [[1, 2], [3, 4], [5, 6], [10, 20]])


@pytest.mark.parametrize("invisible", ["0,0", "-1,-1", "-,-", "0.0,0.0", "00,00", "-1.0,-1", "0,0.000", "-0,0",
                                       "-1,-1.00", "0e0,0", " 0.0 , 0 "])
def test_csv_all_invisible_spellings(invisible):
    """0,0 and -1,-1 are compared as numbers: every spelling of them means invisible."""
    _, pts = parse_corners_csv(f"red,{invisible}\ngreen,3,4\nyellow,5.5,6.25\nblue,{invisible}\n")
    assert np.isnan(pts[0]).all() and np.isnan(pts[3]).all()
    np.testing.assert_array_equal(pts[1:3], [[3, 4], [5.5, 6.25]])


@pytest.mark.parametrize("point,want", [("0.01,0", [0.01, 0]), ("0,0.5", [0, 0.5]), ("0,1", [0, 1])])
def test_csv_points_near_the_origin_stay_visible(point, want):
    _, pts = parse_corners_csv(f"red,{point}\ngreen,3,4\nyellow,5,6\nblue,7,8\n")
    np.testing.assert_array_equal(pts[0], want)


@pytest.mark.parametrize("point", ["-1,0", "0,-1", "-1.0,-2"])
def test_csv_half_invisible_is_outside_the_image(point, tmp_path):
    with pytest.raises(DatasetError, match=r":1: point .* lies outside"):
        parse_corners_csv(f"red,{point}\ngreen,3,4\nyellow,5,6\nblue,7,8\n", tmp_path / "x.csv")


def test_csv_bom_crlf_and_blank_lines_parse():
    _, pts = parse_corners_csv("\ufeffred,1,2\r\n\r\ngreen,3,4\r\nyellow,0,0\r\nblue,7,8\r\n")
    np.testing.assert_array_equal(pts[[0, 1, 3]], [[1, 2], [3, 4], [7, 8]])


def test_csv_extra_corners():
    names, pts = parse_corners_csv("red,1,2\ngreen,3,4\nyellow,5,6\nblue,7,8\ncorner6,11,12\ncorner5,9,10\n")
    assert names[4:] == ["corner5", "corner6"]
    np.testing.assert_array_equal(pts[4:], [[9, 10], [11, 12]])


@pytest.mark.parametrize("text,needle", [
    ("color,row,col\nred,1,2\ngreen,3,4\nyellow,5,6\nblue,7,8\n", ":1: header"),
    ("red,1,2,3\ngreen,3,4\nyellow,5,6\nblue,7,8\n", ":1: expected 3 columns"),
    ("red,1,2\ngreen,x,4\nyellow,5,6\nblue,7,8\n", ":2: row and col must be numbers"),
    ("red,1,2\ngreen,3,4\npurple,5,6\nblue,7,8\n", ":3: unknown corner name"),
    ("red,1,2\ngreen,3,4\nred,5,6\nblue,7,8\n", ":3: corner 'red' appears twice"),
    ("red,1,2\ngreen,3,4\nyellow,304,6\nblue,7,8\n", ":3: point (304, 6) lies outside"),
    ("red,1,2\ngreen,3,4\nyellow,5,-3\nblue,7,8\n", ":3: point (5, -3) lies outside"),
    ("red,1,2\ngreen,3,4\nyellow,nan,6\nblue,7,8\n", ":3: coordinates must be finite"),
    ("red,1,2\ngreen,3,4\nyellow,5,6\n", "missing row for blue"),
])
def test_csv_errors_name_file_and_line(text, needle, tmp_path):
    p = tmp_path / "image7.csv"
    p.write_text(text)
    with pytest.raises(DatasetError) as e:
        read_corners_csv(p)
    assert str(p) in str(e.value)
    assert needle in str(e.value)


def test_csv_round_trip():
    pts = np.array([[1.25, 2], [np.nan, np.nan], [100, 300.5], [303, 495]])
    _, back = parse_corners_csv(format_corners_csv(pts))
    np.testing.assert_allclose(back, pts)
    assert format_corners_csv(pts).splitlines()[1] == "green,0,0"


def test_natural_order():
    assert sorted(["image10", "image2", "image1"], key=natural_key) == ["image1", "image2", "image10"]


def test_uint16_millimetres_with_zero_invalid(tmp_path):
    mm = np.full(CROP_SHAPE, 1000, np.uint16)
    mm[5, 5] = 0
    mm[6, 6] = 1250
    tifffile.imwrite(tmp_path / "d.tif", mm)
    d = read_depth(tmp_path / "d.tif")
    assert d.dtype == np.float32
    assert d[5, 5] == 0 and d[0, 0] == pytest.approx(1.0) and d[6, 6] == pytest.approx(1.25)


def test_uint16_png_depth(tmp_path):
    mm = np.full(CROP_SHAPE, 900, np.uint16)
    Image.fromarray(mm).save(tmp_path / "d.png")
    assert read_depth(tmp_path / "d.png")[0, 0] == pytest.approx(0.9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_float_metres_with_nan_inf_zero_invalid(tmp_path, dtype):
    m = np.full(CROP_SHAPE, 1.1, dtype)
    m[0, 0], m[0, 1], m[0, 2], m[0, 3] = np.nan, np.inf, 0.0, -1.0
    tifffile.imwrite(tmp_path / "d.tif", m)
    np.save(tmp_path / "d.npy", m)
    for p in ("d.tif", "d.npy"):
        d = read_depth(tmp_path / p)
        assert (d[0, :4] == 0).all() and d[1, 1] == pytest.approx(1.1)


def test_format_detected_by_content_not_extension(tmp_path):
    m = np.full(CROP_SHAPE, 0.8, np.float32)
    tifffile.imwrite(tmp_path / "d.png", m)  # a float TIFF with a .png name
    assert read_depth(tmp_path / "d.png")[3, 3] == pytest.approx(0.8)


def test_depth_without_valid_pixel_is_an_error(tmp_path):
    tifffile.imwrite(tmp_path / "d.tif", np.zeros(CROP_SHAPE, np.uint16))
    with pytest.raises(DatasetError, match="no valid pixel"):
        read_depth(tmp_path / "d.tif")


def test_unsupported_depth_dtype(tmp_path):
    tifffile.imwrite(tmp_path / "d.tif", np.ones(CROP_SHAPE, np.int8))
    with pytest.raises(DatasetError, match="unsupported depth dtype"):
        read_depth(tmp_path / "d.tif")


def test_crop_full_frame_and_pass_through():
    frame = np.arange(480 * 640).reshape(480, 640)
    c = crop_frame(frame, DEFAULT_CROP)
    assert c.shape == (304, 496)
    assert c[0, 0] == frame[88, 72] and c[-1, -1] == frame[88 + 303, 72 + 495]
    same = np.zeros((304, 496))
    assert crop_frame(same, DEFAULT_CROP) is same
    with pytest.raises(DatasetError, match="expected a 480x640 frame"):
        crop_frame(np.zeros((500, 700)), DEFAULT_CROP)
    assert crop_frame(np.zeros((50, 70)), None).shape == (50, 70)


def test_crop_box_parse():
    assert CropBox.parse("0,0,480,640") == CropBox(0, 0, 480, 640)
    assert CropBox.parse("none") is None
    with pytest.raises(ValueError):
        CropBox.parse("1,2,3")


def test_read_rgb_crops_full_frames(tmp_path):
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[88, 72] = (255, 0, 0)
    Image.fromarray(rgb).save(tmp_path / "i.png")
    out = read_rgb(tmp_path / "i.png")
    assert out.shape == (304, 496, 3) and tuple(out[0, 0]) == (255, 0, 0)


def test_reading_labels_does_not_load_opencv(tmp_path):
    """OpenCV (and its thread pool) is loaded where images are decoded, not by importing data or a label parser:
    a fresh interpreter reads a CSV and lists a split, and cv2 is still not imported."""
    (tmp_path / "image1.csv").write_text("red,1,2\ngreen,3,4\nyellow,5,6\nblue,7,8\n")
    code = ("import sys, data, data.files.labels, data.files.layout; "
            f"names, _ = data.files.labels.read_corners_csv({str(tmp_path / 'image1.csv')!r}); "
            f"samples = data.files.layout.list_samples({str(tmp_path)!r}); "
            "print(names, len(samples), 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.split("\n")[0] == "['red', 'green', 'yellow', 'blue'] 1 False"


@pytest.mark.parametrize("kw", [{}, {"compress_level": 1}, {"compress_level": 1, "fast": True, "durable": False}])
def test_one_png_writer_for_every_speed_is_lossless(tmp_path, kw):
    """The tiny datasets, the converters and the generator all write through write_rgb_png: every setting reads
    back the same pixels, in RGB order."""
    from data.files.images import write_rgb_png

    rgb = np.random.default_rng(0).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    write_rgb_png(tmp_path / "x.png", rgb, **kw)
    np.testing.assert_array_equal(np.array(Image.open(tmp_path / "x.png")), rgb)
    assert [p.name for p in tmp_path.iterdir()] == ["x.png"]  # no temp file left


def test_highest_sample_number_reads_every_name_form(tmp_path):
    from data.files.layout import highest_sample_number

    for name in ("image3.tif", "image12_rgb.png", "image7_annotated.png", "notes.txt", "image.csv"):
        (tmp_path / name).write_bytes(b"")
    assert highest_sample_number(tmp_path, tmp_path / "missing") == 12
    assert highest_sample_number(tmp_path / "missing") == -1
