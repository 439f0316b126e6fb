"""The evaluation's approach figure: estimated directions against the generator's, on matched corners."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from data.synthetic.generate import GenParams, generate
from utils.metrics.calibration import approach_summary, format_grasp_line
from utils.tools import generalization as gb

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"


@pytest.fixture(scope="module")
def towels(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("approach")
    generate(out, GenParams(num=8, seed=4321, engine="procedural", profile="wide", val_fraction=1.0), progress=False)
    return out / "val_dataset"


def _errors(folder: Path) -> list[float]:
    col = gb.load_column("t", str(SHIPPED), "cpu", "fp32", 4)
    return col.evaluator.run(col.evaluator.dataset(folder), show_progress=False).approach_errors


def test_the_shipped_model_reads_the_approach_of_its_corners(towels):
    err = _errors(towels)
    s = approach_summary(err)
    assert s["approach_matched"] >= 8 and s["approach_estimated"] >= 0.6 * s["approach_matched"]
    assert s["approach_median_deg"] < 20.0


def test_a_flipped_truth_reads_as_flipped(towels, tmp_path):
    # the same frames with every stored direction turned by 180 degrees: the errors must turn too
    flipped = tmp_path / "flipped"
    flipped.mkdir()
    for f in towels.iterdir():
        if f.suffix == ".json":
            side = json.loads(f.read_text())
            for c in side["corners"]:
                if c["approach_deg"] is not None:
                    c["approach_deg"] = c["approach_deg"] + 180.0
            (flipped / f.name).write_text(json.dumps(side))
        else:
            (flipped / f.name).symlink_to(f)
    a, b = np.array(_errors(towels)), np.array(_errors(flipped))
    ok = np.isfinite(a)
    np.testing.assert_allclose(a[ok] + b[ok], 180.0, atol=1e-6)


def test_the_line_says_when_there_is_nothing_to_measure():
    line = format_grasp_line(approach_summary([]), {"ece": float("nan"), "ece_peaks": 0})
    assert line.startswith(" * Approach(deg): - ") and "\t * Calibration: none" in line
    line = format_grasp_line(approach_summary([10.0, float("nan"), 30.0, 20.0]), {"ece": 0.0412, "ece_peaks": 99})
    assert line == (" * Approach(deg): median error 20.0 over 3 of 4 matched corners\t * Calibration: ECE 0.041 "
                    "over 99 peaks (p within 8 px of a corner)")


def test_the_live_detector_gives_the_same_directions(towels):
    from data.files.images import read_depth
    from data.files.labels import read_corners_csv
    from data.files.sidecar import read_approach
    from data.samples.angles import angle_difference_deg
    from utils.live.inference import CornerDetector

    det = CornerDetector.from_checkpoint(SHIPPED, precision="fp32")  # full frames in, crop-frame corners out
    errs = []
    for csv in sorted(towels.glob("image*.csv")):
        names, labels = read_corners_csv(csv, shape=None)
        truth = read_approach(csv, names)
        res = det.detect(read_depth(csv.with_suffix(".tif"), crop=None))
        for c in res.corners:
            if c.approach_xyz is not None:  # on the table: orthogonal to its normal, a unit vector
                assert abs(np.dot(c.approach_xyz, res.table_normal)) < 1e-6
                assert np.linalg.norm(c.approach_xyz) == pytest.approx(1.0, abs=1e-6)
            d = np.hypot(*(labels - np.array(c.crop_rc)).T)
            j = int(np.nanargmin(d)) if np.isfinite(d).any() else -1
            if j >= 0 and d[j] <= 8 and np.isfinite(truth[j]) and c.approach_deg is not None:
                errs.append(angle_difference_deg(c.approach_deg, truth[j]))
    assert len(errs) >= 6 and np.median(errs) < 20.0


def test_the_approach_tool_writes_rows_and_the_default_split(towels, tmp_path):
    from utils.tools import approach

    data = towels.parent
    out = tmp_path / "out"
    assert approach.main(["--rows", "clutter=on", "--num", "2", "--cache", str(tmp_path / "rows"), "--data_dir",
                          str(data), "--out", str(out), "--tape_num", "3"]) == 0
    res = json.loads((out / "approach.json").read_text())
    # the tape rows: labels at 8-12 mm and 35-45 mm tapes, scored as found and with the tape declared
    assert [t["row"] for t in res["tapes"]] == ["tape=8-12mm", "tape=35-45mm"]
    for t in res["tapes"]:
        assert t["as_found"]["images"] == t["declared"]["images"] == 3
    assert "| tapes 8-12 mm | 3 |" in (out / "approach.md").read_text()
    assert [r["row"] for r in res["rows"]] == ["clutter=on"] and res["default_split"]["images"] == 8
    direct = approach_summary(_errors(towels))
    assert res["default_split"]["approach_median_deg"] == pytest.approx(direct["approach_median_deg"], nan_ok=True)
    assert "| clutter=on | 2 |" in (out / "approach.md").read_text()


def test_the_line_gives_the_peaks_offset_along_the_approach():
    line = format_grasp_line(approach_summary([10.0, 20.0], [-3.0, -1.0, float("nan")]), {"ece": 0.0, "ece_peaks": 0})
    assert line.startswith(" * Approach(deg): median error 15.0 over 2 of 2 matched corners, peaks 2.0 px inside "
                           "the labels along it (median)\t")
    assert ", peaks 1.5 px outside" in format_grasp_line(approach_summary([5.0], [1.5]), {"ece": 0.0, "ece_peaks": 0})


def test_a_datasets_tape_size_and_cameras_come_from_its_meta(tmp_path):
    from data.files.meta import frame_fx
    from data.files.meta import label_tape_mm as dataset_tape_mm

    def meta(params) -> Path:
        d = tmp_path / str(len(list(tmp_path.iterdir())))
        (d / "val_dataset").mkdir(parents=True)
        (d / "meta.json").write_text(json.dumps({"params": params}))
        return d / "val_dataset"

    assert dataset_tape_mm(meta({"profile": "report", "tape_range": [0.01, 0.02]})) == pytest.approx(15.0)
    assert dataset_tape_mm(meta({"profile": "wide", "tape_range": [0.02, 0.03],
                                 "wide": {"tape_range": [0.008, 0.012]}})) == pytest.approx(10.0)
    assert dataset_tape_mm(meta({"profile": "wide", "tape_range": [0.5, 0.5], "wide": {}})) is None  # the default
    assert dataset_tape_mm(meta({"profile": "report"})) is None
    assert dataset_tape_mm(tmp_path / "nowhere" / "val_dataset") is None
    d = tmp_path / "cams"
    (d / "val_dataset").mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"samples": [
        {"index": 3, "split": "val", "camera": {"fx": 400.0}}, {"index": 4, "split": "train", "camera": {"fx": 500.0}},
        {"index": 5, "split": "val", "camera": {}}]}))
    assert frame_fx(d / "val_dataset") == {"image3": 400.0} and frame_fx(d / "train_dataset") == {"image4": 500.0}
    assert frame_fx(tmp_path / "nowhere" / "val_dataset") == {}


@pytest.fixture(scope="module")
def small_tapes(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tapes")
    generate(out, GenParams(num=10, seed=4322, engine="procedural", profile="wide", val_fraction=1.0,
                            wide={"tape_range": [0.008, 0.012], "fx_range": [570.3422, 570.3422]}), progress=False)
    return out / "val_dataset"


def test_declaring_the_labels_tape_moves_the_peaks_onto_them(small_tapes):
    from utils.heatmaps.tip import mm_to_px, tape_shift_mm

    col = gb.load_column("t", str(SHIPPED), "cpu", "fp32", 4)
    ev = col.evaluator
    ds = ev.dataset(small_tapes)
    assert ev.data_tape_mm(ds) == pytest.approx(10.0) and ev.settings_for(ds).tape_shift_mm > 0
    ev.cfg.set("tape_size", 25.0)  # the checkpoint's own tape: the peaks stay where the network puts them
    found = ev.run(ds, show_progress=False)
    ev.cfg.set("tape_size", 0.0)  # the dataset's (meta.json): 10 mm
    moved = ev.run(ds, show_progress=False)
    before = approach_summary(found.approach_errors, found.approach_offsets)["approach_offset_px"]
    after = approach_summary(moved.approach_errors, moved.approach_offsets)["approach_offset_px"]
    # the network learned 25 mm tapes: against 10 mm labels its peaks sit inside them; moved, they sit on them
    assert before < -2.0 and abs(after) < abs(before) - 1.5
    # each peak moved by the shift in pixels at its frame's depth, or not at all where no direction was read
    z = np.array([ds[i]["z_m"] for i in range(len(ds))])
    assert all(ds[i]["fx"] == 570.3422 for i in range(len(ds)))  # each frame's camera, from the meta.json
    for i, ((a, _), (b, _)) in enumerate(zip(found.peaks, moved.peaks)):
        d = np.hypot(*(np.asarray(b) - np.asarray(a)).T)
        want = mm_to_px(tape_shift_mm(25.0, 10.0), z[i], 570.3422)
        assert np.all(np.isclose(d, want, atol=1e-6) | (d == 0)) and (d > 0).any()
    # the approach tool's two columns are these two passes
    from utils.tools.approach import tape_figures

    figs = tape_figures(ev, small_tapes)
    assert figs["as_found"]["approach_offset_px"] == pytest.approx(before)
    assert figs["declared"]["approach_offset_px"] == pytest.approx(after)


def test_each_frame_moves_by_its_own_focal_length(tmp_path):
    # two frames alike but for the camera's fx in the meta.json: the move in pixels scales with it
    from utils.training.epoch import EvalSettings, shift_peaks

    x = torch.zeros(2, 3, 64, 64)
    x[:, 0, :, :32] = 1.0  # cloth on the left half: the outward direction at the edge points right (+column)
    geom = torch.tensor([[1.0, 0.0, 0.0, 64.0]] * 2, dtype=torch.float64)  # scale 1, no offset, input 64
    batch = {"geom": geom, "z_m": torch.tensor([1.0, 1.0], dtype=torch.float64),
             "fx": torch.tensor([500.0, float("nan")], dtype=torch.float64)}
    peaks = [(np.array([[32.0, 32.0]]), np.array([1.0]))] * 2
    ev = EvalSettings(approach=True, tape_shift_mm=10.0, fx=250.0)
    (a, _), (b, _) = shift_peaks(x, batch, peaks, ev)
    np.testing.assert_allclose(a, [[32.0, 37.0]], atol=1e-6)  # 10 mm at 1 m, fx 500: 5 px
    np.testing.assert_allclose(b, [[32.0, 34.5]], atol=1e-6)  # no fx recorded: --fx's 250 px
