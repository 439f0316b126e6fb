"""Colour-tape annotation: centroids, absence, occlusion, noise, CLI and accuracy script."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from data.capture import annotate, annotate_accuracy
from data.capture.annotate import DEFAULT_COLORS, annotate_rgb, default_colors, estimate_table, load_colors
from data.capture.annotate_accuracy import TABLES, measure_tables
from data.files.crop import DEFAULT_CROP
from data.files.errors import DatasetError
from data.files.images import write_rgb_png
from data.files.labels import COLORS, read_corners_csv, write_corners_csv
from tests.helpers.scenes import TAPE_RGB, draw_scene


def test_finds_each_tape_at_its_centroid():
    tapes = {"red": (70, 90, 10), "green": (80, 270, 12), "yellow": (220, 100, 9), "blue": (200, 400, 11)}
    img, labels = draw_scene(tapes=tapes)
    got = annotate_rgb(img)
    assert got.shape == (4, 2) and got.dtype == np.float64
    np.testing.assert_allclose(got, labels, atol=1e-9)


def test_absent_colours_are_nan():
    img, _ = draw_scene(tapes={"green": (100, 100, 10)})
    got = annotate_rgb(img)
    assert np.isfinite(got[1]).all()
    assert np.isnan(got[[0, 2, 3]]).all()
    assert np.isnan(annotate_rgb(draw_scene(tapes={})[0])).all()


@pytest.mark.parametrize("red", [(215, 30, 35), (220, 45, 20), (200, 20, 60)])
def test_red_on_both_sides_of_hue_zero(red):
    img, labels = draw_scene(tapes={"red": (50, 50, 10)})
    img[50:60, 50:60] = red
    hue = int(cv2.cvtColor(img[55:56, 55:56], cv2.COLOR_RGB2HSV)[0, 0, 0])
    assert hue <= 8 or hue >= 165  # the parameters cover both ends of the hue circle
    np.testing.assert_allclose(annotate_rgb(img)[0], labels[0], atol=1e-9)


def test_partly_hidden_tape_uses_visible_pixels():
    # A towel fold covers most of the blue tape: the label is the visible part's centroid.
    img, labels = draw_scene(tapes={"blue": (100, 200, 12)}, occluders=[(100, 200, 112, 208)])
    got = annotate_rgb(img)
    np.testing.assert_allclose(got[3], labels[3], atol=1e-9)
    assert labels[3, 1] == pytest.approx(209.5)


def test_fully_hidden_tape_not_reported():
    img, labels = draw_scene(tapes={"yellow": (100, 200, 10)}, occluders=[(95, 195, 115, 215)])
    assert np.isnan(labels[2]).all()
    assert np.isnan(annotate_rgb(img)).all()


def test_specks_below_min_area_are_ignored():
    img, labels = draw_scene(tapes={"red": (150, 150, 10)})
    for r, c in [(20, 20), (250, 450), (10, 300)]:
        img[r:r + 2, c:c + 2] = TAPE_RGB["red"]  # 4 px: removed by opening and the area floor
    calls: list[tuple[str, int]] = []
    got = annotate_rgb(img, on_multiple=lambda c, n: calls.append((c, n)))
    np.testing.assert_allclose(got[0], labels[0], atol=1e-9)
    assert calls == []


def test_several_blobs_take_largest_and_warn():
    img, labels = draw_scene(tapes={"green": (150, 150, 12)})
    img[30:37, 30:37] = TAPE_RGB["green"]  # smaller second piece of green tape
    calls: list[tuple[str, int]] = []
    got = annotate_rgb(img, on_multiple=lambda c, n: calls.append((c, n)))
    np.testing.assert_allclose(got[1], labels[1], atol=1e-9)
    assert calls == [("green", 2)]


def test_tape_in_shadow_still_found():
    tapes = {"red": (70, 90, 10), "green": (80, 270, 12), "yellow": (220, 100, 9), "blue": (200, 400, 11)}
    shade = dict.fromkeys(COLORS, 0.55)
    img, labels = draw_scene(tapes=tapes, shade=shade)
    np.testing.assert_allclose(annotate_rgb(img), labels, atol=1e-9)


def test_towel_and_background_never_match():
    rng = np.random.default_rng(0)
    img, _ = draw_scene(tapes={})
    # Grey-ish texture with lighting variation: low saturation everywhere.
    noise = rng.normal(0, 6, img.shape)
    img = np.clip(img.astype(float) * rng.uniform(0.4, 1.2) + noise, 0, 255).astype(np.uint8)
    assert np.isnan(annotate_rgb(img)).all()


def test_blurred_edges_stay_within_tolerance():
    tapes = {"red": (70, 90, 10), "green": (80, 270, 12), "yellow": (220, 100, 9), "blue": (200, 400, 11)}
    img, labels = draw_scene(tapes=tapes)
    img = cv2.GaussianBlur(img, (5, 5), 1.0)
    assert np.max(np.hypot(*(annotate_rgb(img) - labels).T)) < 1.0


# --- tables whose own colour is orange-yellow ------------------------------------------
HONEY_OAK = (196, 150, 70)  # hue 38 degrees, saturation 0.64: inside the old yellow range
KRAFT = (190, 152, 100)  # paperboard, hue 35 degrees, saturation 0.47


@pytest.mark.parametrize("table", [HONEY_OAK, KRAFT])
def test_yellow_tape_on_a_yellowish_table(table):
    rng = np.random.default_rng(3)
    tapes = {"red": (70, 90, 10), "green": (80, 270, 12), "yellow": (220, 100, 9), "blue": (200, 400, 11)}
    img, labels = draw_scene(tapes=tapes, table=table)
    noisy = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    top = estimate_table(hsv)
    assert top is not None and top.mask(hsv)[0, 0] and not top.mask(hsv)[224, 104]  # table, not the tape
    assert np.max(np.hypot(*(annotate_rgb(noisy) - labels).T)) < 0.2
    # the yellow tape folded under: nothing yellow is reported, however much of the table there is
    hidden, _ = draw_scene(tapes={k: v for k, v in tapes.items() if k != "yellow"}, table=table)
    hidden = np.clip(hidden + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    got = annotate_rgb(hidden)
    assert np.isnan(got[2]).all() and np.isfinite(got[[0, 1, 3]]).all()


def test_grey_frame_has_no_table_to_exclude():
    img, _ = draw_scene(tapes={}, table=(128, 128, 128))
    assert estimate_table(cv2.cvtColor(img, cv2.COLOR_RGB2HSV)) is None


def test_few_specks_do_not_make_a_tape():
    # 5 yellow pixels round a hole: closing fills the hole to a 6 px blob, but only 5 are yellow (< MIN_AREA)
    img, _ = draw_scene(tapes={}, towel=None, table=(128, 128, 128))
    for r, c in [(99, 100), (100, 99), (100, 101), (101, 100), (101, 101)]:
        img[r, c] = TAPE_RGB["yellow"]
    assert np.isnan(annotate_rgb(img)).all()


@pytest.mark.parametrize("table", list(TABLES))
def test_rendered_towels_on_each_table_colour(table):
    """Issue 14: on brown (paperboard), grey, white and wood tables the annotation finds >= 95% of the
    visible tapes within 2 px and reports at most 2% of the hidden ones (60 rendered frames each)."""
    acc = measure_tables(60, [table])[table]
    assert acc.images == 60 and acc.hidden >= 20 and acc.visible >= 150
    assert acc.share >= 0.95, (table, acc.within, acc.visible, acc.worst[:5])
    assert acc.false_reports <= 0.02 * acc.hidden, (table, acc.false_reports, acc.hidden, acc.worst[:5])


def test_tables_cli(capsys):
    assert annotate_accuracy.main(["--tables", "2", "--table", "wood", "--table", "white"]) == 0
    out = capsys.readouterr().out
    assert "wood table:" in out and "white table:" in out and "brown" not in out and "PASS" in out
    with pytest.raises(SystemExit):
        annotate_accuracy.main([])


@settings(max_examples=25, deadline=None)
@given(r=st.integers(0, 290), c=st.integers(0, 480), s=st.integers(5, 16), k=st.integers(0, 3))
def test_property_square_anywhere(r, c, s, k):
    name = COLORS[k]
    img, labels = draw_scene(tapes={name: (r, c, s)}, towel=None)
    got = annotate_rgb(img)
    np.testing.assert_allclose(got[k], labels[k], atol=1e-9)
    assert np.isnan(np.delete(got, k, axis=0)).all()


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        annotate_rgb(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError):
        annotate_rgb(np.zeros((10, 10, 3), np.float32))


def test_custom_colour_table(tmp_path):
    # A lab with magenta tape instead of blue swaps just that entry.
    table = default_colors()
    table["blue"] = {"ranges": [[[140, 100, 60], [165, 255, 255]]], "min_area": 10}
    path = tmp_path / "colors.json"
    path.write_text(json.dumps(table))
    colors = load_colors(path)
    img, _ = draw_scene(tapes={})
    img[100:110, 100:110] = (220, 40, 200)
    assert np.isnan(annotate_rgb(img)[3]).all()
    np.testing.assert_allclose(annotate_rgb(img, colors)[3], (104.5, 104.5))
    assert DEFAULT_COLORS["blue"]["ranges"][0][0][0] == 95  # default table untouched


@pytest.mark.parametrize("bad", ['{"red": {}}', "[1, 2]", "not json",
                                 json.dumps({c: {"ranges": [[[0, 0, 0], [200, 255, 255]]]} for c in COLORS})])
def test_bad_colour_table(tmp_path, bad):
    path = tmp_path / "c.json"
    path.write_text(bad)
    with pytest.raises(DatasetError, match="c.json"):
        load_colors(path)


# --- CLI -------------------------------------------------------------------------
def full_frame_scene() -> tuple[np.ndarray, np.ndarray]:
    """A 480x640 frame with all four tapes inside the crop; labels in crop coordinates."""
    tapes = {"red": (120, 150, 10), "green": (130, 450, 11), "yellow": (330, 160, 9), "blue": (340, 500, 12)}
    img, labels = draw_scene((480, 640), tapes=tapes, towel=(110, 140, 360, 520))
    return img, labels - (DEFAULT_CROP.top, DEFAULT_CROP.left)


def test_cli_full_frames_force_preview(tmp_path, capsys):
    full, labels = full_frame_scene()
    write_rgb_png(tmp_path / "image0_rgb.png", full)
    crop, crop_labels = draw_scene(tapes={"red": (20, 20, 10)})
    write_rgb_png(tmp_path / "image1.png", crop)
    write_rgb_png(tmp_path / "image2.png", draw_scene(tapes={})[0])
    assert annotate.main([str(tmp_path), "--preview"]) == 0
    out = capsys.readouterr().out
    assert "0: 1" in out and "1: 1" in out and "4: 1" in out
    _, pts = read_corners_csv(tmp_path / "image0.csv")
    np.testing.assert_allclose(pts, labels, atol=0.01)
    _, pts = read_corners_csv(tmp_path / "image1.csv")
    np.testing.assert_allclose(pts, crop_labels, atol=0.01)
    assert (tmp_path / "preview" / "image0_annotated.png").is_file()  # not beside the samples: no unlabelled image
    assert not list(tmp_path.glob("*_annotated.png"))
    # A second run does not overwrite without --force.
    write_corners_csv(tmp_path / "image1.csv", np.full((4, 2), np.nan))
    assert annotate.main([str(tmp_path)]) == 0
    assert "exists" in capsys.readouterr().out
    assert np.isnan(read_corners_csv(tmp_path / "image1.csv")[1]).all()
    assert annotate.main([str(tmp_path), "--force"]) == 0
    np.testing.assert_allclose(read_corners_csv(tmp_path / "image1.csv")[1], crop_labels, atol=0.01)


def test_cli_warns_on_several_blobs(tmp_path, capsys):
    img, _ = draw_scene(tapes={"yellow": (100, 100, 12)})
    img[200:208, 300:308] = TAPE_RGB["yellow"]
    write_rgb_png(tmp_path / "image7.png", img)
    assert annotate.main([str(tmp_path), "--out", str(tmp_path / "labels")]) == 0
    out = capsys.readouterr().out
    assert "image7.png" in out and "yellow" in out and "warning" in out
    assert (tmp_path / "labels" / "image7.csv").is_file()


def test_cli_errors(tmp_path, capsys):
    assert annotate.main([str(tmp_path)]) == 2
    assert "no imageN.png" in capsys.readouterr().err
    assert annotate.main([str(tmp_path / "missing")]) == 2


def test_accuracy_script(tmp_path, capsys):
    rng = np.random.default_rng(1)
    for split in ("train_dataset", "val_dataset"):
        (tmp_path / split).mkdir()
        for n in range(4):
            tapes = {c: (int(rng.integers(0, 290)), int(rng.integers(0, 480)), int(rng.integers(6, 14)))
                     for c in COLORS if rng.random() < 0.8}
            img, labels = draw_scene(tapes=tapes, towel=None)
            write_rgb_png(tmp_path / split / f"image{n}.png", img)
            write_corners_csv(tmp_path / split / f"image{n}.csv", labels)
    assert annotate_accuracy.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "100.00%" in out and "falsely reported: 0" in out and "PASS" in out
    # A wrong label makes it fail and shows up in the worst cases.
    labels = read_corners_csv(tmp_path / "val_dataset" / "image0.csv")[1]
    labels[np.isnan(labels)] = 5.0
    labels += 3.0
    write_corners_csv(tmp_path / "val_dataset" / "image0.csv", labels)
    assert annotate_accuracy.main([str(tmp_path), "--target", "1.0"]) == 1
    assert "image0.png" in capsys.readouterr().out


def test_accuracy_script_empty(tmp_path: Path):
    assert annotate_accuracy.main([str(tmp_path)]) == 2


def test_printed_table_round_trips(tmp_path, capsys):
    assert annotate.main(["--print-colors"]) == 0
    path = tmp_path / "colors.json"
    path.write_text(capsys.readouterr().out)
    img, _ = draw_scene(tapes={"red": (120, 150, 10)})
    write_rgb_png(tmp_path / "image3.png", img)
    assert load_colors(path) == {k: {"ranges": v["ranges"], "min_area": float(v["min_area"])}
                                 for k, v in DEFAULT_COLORS.items()}
    assert annotate.main([str(tmp_path), "--colors", str(path)]) == 0
    assert np.isfinite(read_corners_csv(tmp_path / "image3.csv")[1][0]).all()


def test_print_colors_into_a_closed_pipe_is_quiet():
    """`... | head`: the reader is gone before the table is written (its end of the pipe closed first)."""
    import os
    import subprocess
    import sys

    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        r = subprocess.run([sys.executable, "-m", "data.capture.annotate", "--print-colors"], stdout=write_end,
                           stderr=subprocess.PIPE, text=True, timeout=120, cwd=Path(__file__).resolve().parents[3])
    finally:
        os.close(write_end)
    assert r.returncode == 0 and r.stderr == "", r.stderr
