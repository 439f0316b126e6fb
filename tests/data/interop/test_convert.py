"""data.interop.convert: ViCoS layout and COCO keypoints into the report's layout and back, then training on it."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from data.files.errors import DatasetError
from data.files.images import read_raw_array, read_rgb, write_rgb_png
from data.files.labels import COLORS, corner_names, read_corners_csv
from data.files.layout import list_samples
from data.interop import convert
from data.interop.coco import read_coco

SRC_SHAPE = (120, 160)  # full-resolution frame of the tiny ViCoS tree
OUT_SIZE = (60, 80)  # --size: exactly half, so expected points are easy to state
SCALE = 0.5


def towel_rgb(rng: np.random.Generator) -> np.ndarray:
    rgb = np.full((*SRC_SHAPE, 3), 90, np.uint8)
    rgb[30:90, 40:120] = rng.integers(150, 255, 3)
    return rgb


def vicos_depth(kind: str) -> np.ndarray:
    """Millimetres with the two encodings of 'no reading' the published .npy files use."""
    if kind == "float":
        d = np.full(SRC_SHAPE, 800.0, np.float32)
        d[0:4, 0:4] = np.nan
        d[0:4, 4:8] = np.inf
        d[4:8, 0:4] = -5.0
        d[4:8, 4:8] = 12_000.0  # beyond 10 m
        return d
    d = np.full(SRC_SHAPE, 800, np.uint16)
    d[0:8, 0:8] = 0
    return d


def make_vicos(root: Path) -> dict:
    """2 backgrounds x 2 towels x 2 images; one image has five corners, one a corner outside the frame."""
    rng = np.random.default_rng(0)
    ann = {}
    k = 0
    for bg in (1, 2):
        for cloth in ("a", "b"):
            base = root / f"bg={bg}" / f"cloth={cloth}"
            for sub in ("rgb", "depth", "mask"):
                (base / sub).mkdir(parents=True, exist_ok=True)
            for j in range(2):
                name = f"{j:04d}"
                ok = cv2.imwrite(str(base / "rgb" / f"{name}.jpg"), towel_rgb(rng)[:, :, ::-1])
                assert ok
                np.save(base / "depth" / f"{name}.npy", vicos_depth("float" if k % 2 == 0 else "uint16"))
                cv2.imwrite(str(base / "mask" / f"{name}.png"), np.zeros(SRC_SHAPE, np.uint8))
                pts = [[40.0 + k, 30.0, 50.0 + k, 35.0], [119.0, 30.5, 110.0, 40.0],
                       [119.25, 89.0, 111.0, 80.0], [40.0, 89.75, 48.0, 80.0]]
                if k == 1:
                    pts.append([80.0, 60.0, 85.0, 66.0])  # a fifth corner
                if k == 2:
                    pts[3] = [-3.0, 89.0, 5.0, 85.0]  # outside the frame
                if k == 3:
                    pts = pts[:2]  # only two corners annotated
                ann[f"bg={bg}/cloth={cloth}/rgb/{name}.jpg"] = {"points": pts, "cloth_id": cloth}
                k += 1
    (root / "annotations.json").write_text(json.dumps(ann))
    return ann


def expected(x: float, y: float) -> np.ndarray:
    """(row, col) of a source (x, y) after the half-size resize."""
    return (np.array([y, x]) + 0.5) * SCALE - 0.5


# The pixel-centre resize and naive scaling (p * SCALE) differ by 0.5 * (1 - SCALE) = 0.25 px here;
# the sidecar keeps full precision, the CSV 2 decimals (and a corner at the origin is nudged by 0.01 px).
TOL = 0.02


def read_sources(out: Path) -> dict[str, dict]:
    with open(out / "sources.csv", newline="") as f:
        return {r["source"]: r for r in csv.DictReader(f)}


def run(*args: str) -> int:
    return convert.main([*map(str, args), "--no_progress"])


@pytest.fixture(scope="module")
def vicos(tmp_path_factory) -> tuple[Path, dict, Path]:
    root = tmp_path_factory.mktemp("vicos")
    ann = make_vicos(root)
    out = tmp_path_factory.mktemp("report")
    assert run(root, "--from", "vicos", "--to", "report", "--out", out, "--size", "60x80") == 0
    return root, ann, out


def test_vicos_corners_directions_depth(vicos, capsys):
    root, ann, out = vicos
    sources = read_sources(out)
    assert set(sources) == set(ann)
    n_outside = 0
    for key, entry in ann.items():
        row = sources[key]
        d = out / f"{row['split']}_dataset"
        names, pts = read_corners_csv(d / f"{row['name']}.csv", shape=OUT_SIZE)  # the loader's own check
        side = json.loads((d / f"{row['name']}.json").read_text())
        assert side["source"] == key and side["shape"] == list(OUT_SIZE)
        assert side["scale"] == [SCALE, SCALE] and float(row["scale_row"]) == SCALE
        src_pts = entry["points"]
        assert len(names) == max(4, len(src_pts))
        for i, (x1, y1, x2, y2) in enumerate(src_pts):
            want, want_dir = expected(x1, y1), expected(x2, y2)
            c = side["corners"][i]
            assert c["name"] == names[i] == corner_names(1)[i]
            assert np.abs(np.array(c["point"]) - want).max() <= TOL
            assert np.abs(np.array(c["direction"]) - want_dir).max() <= TOL
            inside = 0 <= want[0] < OUT_SIZE[0] and 0 <= want[1] < OUT_SIZE[1]
            assert c["in_frame"] == inside
            if inside:
                assert np.abs(pts[i] - want).max() <= TOL
            else:
                assert np.isnan(pts[i]).all()  # the CSV cannot hold it; the sidecar keeps it
                n_outside += 1
        for i in range(len(src_pts), len(names)):
            assert np.isnan(pts[i]).all() and side["corners"][i]["point"] is None
        depth = read_raw_array(d / f"{row['name']}.tif")
        assert depth.dtype == np.uint16 and depth.shape == OUT_SIZE
        assert (depth[:4, :4] == 0).all() and (depth[4:] == 800).all()
        assert read_rgb(d / f"{row['name']}.png", crop=None).shape == (*OUT_SIZE, 3)
    assert n_outside == 1
    five = [r for k, r in sources.items() if len(ann[k]["points"]) == 5][0]
    text = (out / f"{five['split']}_dataset" / f"{five['name']}.csv").read_text()
    assert re.search(r"^corner5,", text, re.M)
    assert sum(r["split"] == "train" for r in sources.values()) == 6  # 0.8 of 8, rounded


def test_cli_prints_rate_and_refuses_overwrite(tmp_path, capsys):
    root = tmp_path / "vicos"
    make_vicos(root)
    out = tmp_path / "out"
    assert run(root, "--from", "vicos", "--to", "report", "--out", out) == 0
    text = capsys.readouterr().out
    assert re.search(r"wrote 6 train, 2 val samples .* \([\d.]+ samples/s\)", text)
    assert "--crop none" in text  # --size auto keeps these small frames as they are
    before = (out / "train_dataset" / "image0.csv").stat().st_mtime_ns
    assert run(root, "--from", "vicos", "--to", "report", "--out", out) == 2
    err = capsys.readouterr().err
    assert "already exist" in err and "--force" in err
    assert (out / "train_dataset" / "image0.csv").stat().st_mtime_ns == before
    assert run(root, "--from", "vicos", "--to", "report", "--out", out, "--force", "--split_by", "cloth") == 0
    assert len(list(out.glob("*_dataset/*.csv"))) == 8  # re-split names left no copy in the other split


def test_split_by_cloth_keeps_whole_towels_out(tmp_path):
    root = tmp_path / "vicos"
    make_vicos(root)
    out = tmp_path / "out"
    stats = convert.convert(root, "vicos", "report", out, split_by="cloth", progress=False)
    assert len(stats.held_out) == 1
    held = stats.held_out[0]
    for key, row in read_sources(out).items():
        assert (row["split"] == "val") == (f"cloth={held}/" in key)
    stats = convert.convert(root, "vicos", "report", tmp_path / "bg", split_by="bg", val_groups=["2"],
                            progress=False)
    assert stats.held_out == ["2"] and stats.counts == {"train": 4, "val": 4}
    with pytest.raises(DatasetError, match="no field 'towel'"):
        convert.convert(root, "vicos", "report", tmp_path / "x", split_by="towel", progress=False)


def test_errors_name_file_and_entry(tmp_path):
    root = tmp_path / "vicos"
    ann = make_vicos(root)
    key = sorted(ann)[2]
    ann[key]["points"][1] = [1.0, "two", 3.0, 4.0]
    (root / "annotations.json").write_text(json.dumps(ann))
    with pytest.raises(DatasetError) as e:
        convert.convert(root, "vicos", "report", tmp_path / "out", progress=False)
    assert "annotations.json" in str(e.value) and key in str(e.value) and "points[1]" in str(e.value)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.csv"))
    coco = tmp_path / "bad.json"
    coco.write_text(json.dumps({"images": [{"id": 1, "file_name": "a.png"}], "categories": [
        {"id": 1, "name": "towel", "keypoints": ["a", "b"]}], "annotations": [
        {"id": 7, "image_id": 1, "category_id": 1, "keypoints": [1, 2, 2]}]}))
    with pytest.raises(DatasetError, match=r"bad.json: annotations\[0\] \(id 7\).keypoints: expected 6 numbers"):
        read_coco(coco)


def make_coco(root: Path) -> Path:
    """A foreign COCO file: own keypoint names, v = 1 and v = 0, jpg images, a second towel."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for n in ("a", "b"):
        write_rgb_png(root / f"{n}.png", towel_rgb(rng))
    doc = {
        "images": [{"id": 10, "file_name": "a.png", "width": 160, "height": 120, "cloth": "t1"},
                   {"id": 11, "file_name": "b.png", "width": 160, "height": 120, "cloth": "t2"}],
        "categories": [{"id": 3, "name": "cloth", "keypoints": ["k1", "k2", "k3", "k4"], "skeleton": []}],
        "annotations": [
            {"id": 1, "image_id": 10, "category_id": 3, "keypoints": [10, 20, 2, 30.5, 40.25, 1, 0, 0, 0, 150, 100, 2]},
            {"id": 2, "image_id": 11, "category_id": 3, "keypoints": [5, 6, 2, 7, 8, 2, 9, 10, 2, 11, 12, 2]},
            {"id": 3, "image_id": 11, "category_id": 3, "keypoints": [50, 60, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0]},
        ],
    }
    path = root / "keypoints.json"
    path.write_text(json.dumps(doc))
    return path


def test_coco_to_report(tmp_path):
    path = make_coco(tmp_path / "coco")
    out = tmp_path / "out"
    stats = convert.convert(path, "coco", "report", out, size="none", split_by="cloth", val_groups=["t2"],
                            progress=False)
    assert stats.counts == {"train": 1, "val": 1} and stats.no_depth == 2
    names, pts = read_corners_csv(out / "train_dataset" / "image0.csv", shape=None)
    assert names == list(COLORS)
    np.testing.assert_allclose(pts, [[20, 10], [40.25, 30.5], [np.nan, np.nan], [100, 150]])
    names, pts = read_corners_csv(out / "val_dataset" / "image1.csv", shape=None)
    assert names == corner_names(1)  # two towels: their corners in order, empty extra rows dropped
    np.testing.assert_allclose(pts, [[6, 5], [8, 7], [10, 9], [12, 11], [60, 50]])
    assert read_sources(out)["keypoints.json:a.png"]["name"] == "image0"


def test_round_trip_report_coco_report_is_lossless(vicos, tmp_path):
    _, _, report = vicos
    coco = tmp_path / "coco"
    back = tmp_path / "back"
    convert.convert(report, "report", "coco", coco, size="none", progress=False)
    doc = json.loads((coco / "train.json").read_text())
    assert doc["categories"][0]["keypoints"] == corner_names(1)
    ann = doc["annotations"][0]
    assert len(ann["keypoints"]) == 15 and set(ann["keypoints"][2::3]) <= {0, 2} and len(ann["directions"]) == 15
    assert all("depth_file_name" in im and im["file_name"].endswith(".png") for im in doc["images"])
    convert.convert(coco, "coco", "report", back, size="none", progress=False)
    for split in ("train", "val"):
        a, b = list_samples(report / f"{split}_dataset"), list_samples(back / f"{split}_dataset")
        assert [f.name for f in a] == [f.name for f in b]
        for fa, fb in zip(a, b):
            assert fa.csv.read_text() == fb.csv.read_text()
            assert json.loads(fa.csv.with_suffix(".json").read_text()) == json.loads(
                fb.csv.with_suffix(".json").read_text())
            np.testing.assert_array_equal(read_raw_array(fa.depth), read_raw_array(fb.depth))
            np.testing.assert_array_equal(read_rgb(fa.rgb, crop=None), read_rgb(fb.rgb, crop=None))
    assert read_sources(report) == read_sources(back)


def test_train_one_epoch_then_evaluate_prints_f1(vicos, tmp_path, capsys):
    from utils.config import parse_config
    from utils.training.evaluate import run_evaluation
    from utils.training.train import fit

    _, _, report = vicos
    argv = ["--data_dir", str(report), "--crop", "none", "--features", "16", "--stacks", "1", "--input_size", "64",
            "--num_epochs", "1", "--ckpt_dir", str(tmp_path / "ck"), "--log_dir", "", "--log_images", "False",
            "--device", "cpu", "--precision", "fp32", "--batch_size", "4"]
    cfg, given = parse_config(argv)
    fit(cfg, given, show_progress=False)
    lines = capsys.readouterr().out.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(" * Recall(%)"))
    assert lines[i + 1].startswith(" * F1@20px (ViCoS: per-image mean, best threshold ")
    cfg, given = parse_config(argv + ["--train", "False", "--ckpt", str(tmp_path / "ck" / "hg_ckpt_0.pth"),
                                      "--f1_px", "5", "--threshold", "0"])
    res = run_evaluation(cfg, given, show_progress=False)
    lines = capsys.readouterr().out.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(" * Recall(%)"))
    assert lines[i + 1].startswith(" * F1@5px (ViCoS: per-image mean, best threshold ")
    # whatever threshold the sweep chose, TP + FN is the number of visible corners of the split
    assert res["val"]["tp"] + res["val"]["fn"] == sum(
        int(np.isfinite(read_corners_csv(f.csv, shape=None)[1]).all(axis=1).sum())
        for f in list_samples(report / "val_dataset"))
