"""Real-time detector: preprocessing parity, exact corners/depth/3-D via an injected heatmap, sources, CLI, ONNX."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import realtime
from data.files.crop import DEFAULT_CROP, FRAME_SHAPE
from data.files.errors import DatasetError, UserError
from data.files.images import read_depth, write_depth_tif, write_rgb_png
from data.samples.dataset import CornerDataset, DataConfig
from data.samples.targets import gaussian_heatmap
from data.synthetic.tiny import write_dataset
from tests.helpers.bags import scenario, write_bag
from tests.helpers.checkpoints import tiny_checkpoint
from utils.live import sources
from utils.live.inference import (
    CornerDetector,
    InputSpec,
    LatencyLog,
    backproject,
    detection_record,
    parse_intrinsics,
    prepare,
    window_median_depth,
)

OFF = (DEFAULT_CROP.top, DEFAULT_CROP.left)
SUMMARY = re.compile(r"^(\d+) frames; preprocess p50 [\d.]+ ms p95 [\d.]+ ms; network p50 [\d.]+ ms p95 [\d.]+ ms; "
                     r"peaks p50 [\d.]+ ms p95 [\d.]+ ms; total p50 [\d.]+ ms p95 [\d.]+ ms; \d+\.\d fps$")


@pytest.fixture(scope="module")
def onnx_model(tiny_ckpt, tmp_path_factory) -> Path:
    from utils.live.export import main as export_main

    out = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    assert export_main(["--ckpt", str(tiny_ckpt), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    sw, _ = scenario(hw=False)
    hw, _ = scenario(hw=True)
    out = {"ros1": root / "sw.bag", "ros2": root / "hw_db3"}
    write_bag(out["ros1"], 1, sw, camera_info=True)
    write_bag(out["ros2"], 2, hw)
    return out


def full_frame(crop_img: np.ndarray, fill: float = 0.0) -> np.ndarray:
    out = np.full(FRAME_SHAPE + crop_img.shape[2:], fill, dtype=crop_img.dtype)
    out[OFF[0]:OFF[0] + crop_img.shape[0], OFF[1]:OFF[1] + crop_img.shape[1]] = crop_img
    return out


# --- pure functions --------------------------------------------------------------------
def test_window_median_depth_and_backprojection():
    d = np.zeros((10, 10), np.float32)
    d[0:3, 0:3] = [[1.0, 2.0, 0.0], [3.0, 0.0, np.nan], [4.0, 5.0, 6.0]]
    assert window_median_depth(d, (1.2, 0.8), radius=1) == pytest.approx(3.5)  # clipped window, 0/NaN skipped
    assert window_median_depth(d, (8, 8), radius=1) is None
    x, y, z = backproject((240.0, 400.0), 2.0, (500.0, 400.0, 320.0, 200.0))
    assert (x, y, z) == pytest.approx((0.32, 0.2, 2.0))
    assert parse_intrinsics("1,2,3,4") == (1.0, 2.0, 3.0, 4.0)
    with pytest.raises(ValueError, match="fx,fy,cx,cy"):
        parse_intrinsics("1,2,3")


@pytest.mark.parametrize("channels", ["dec", "conv"])
def test_preprocessing_equals_the_dataset(tmp_path, channels):
    write_dataset(tmp_path, n_train=2, n_val=0)
    split = tmp_path / "train_dataset"
    ds = CornerDataset(split, DataConfig(crop=DEFAULT_CROP, input_size=64, channels=channels))
    spec = InputSpec(DEFAULT_CROP, 64, channels)
    for i in range(len(ds)):
        want = ds[i]["image"]
        depth = read_depth(split / f"image{i}.tif", crop=None)
        for d in (depth, full_frame(depth)):  # a cropped file and a full 480x640 frame
            p = prepare(d, None, spec)
            assert p.x.shape == (1, *want.shape)
            torch.testing.assert_close(p.x[0], want, rtol=0, atol=0)
            np.testing.assert_array_equal(p.geom.as_array(), ds[i]["geom"].numpy())


def test_calibrated_probability_per_corner_and_min_p():
    from utils.metrics.calibration import calibration_record, probability

    spec = InputSpec(DEFAULT_CROP, 495, "dec")
    crop_pts = np.array([[50.0, 100.0], [200.0, 300.0], [150.0, 450.0]])
    scores = [1.0, 0.6, 0.35]
    heat = np.zeros((495, 495), np.float32)
    for p, s in zip(crop_pts, scores):
        np.maximum(heat, s * gaussian_heatmap(p[None] + (95, 0), heat.shape, 7.0), out=heat)

    def net(x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(heat)[None, None]

    rec = calibration_record(np.array([4.0, -2.0, 1.0]), -2.5, "test", 100)
    depth = np.full(FRAME_SHAPE, 1.25, np.float32)
    det = CornerDetector(spec, net, threshold=0.3, calibration=rec)
    got = [c.p for c in det.detect(depth).corners]
    want = probability(rec, np.array([c.score for c in det.detect(depth).corners]))
    assert got == pytest.approx(list(want), abs=1e-6) and got[0] > got[1] > got[2]
    assert json.loads(json.dumps(detection_record(0, 0.0, det.detect(depth).corners)))["corners"][1]["p"] == \
        pytest.approx(round(want[1], 3))
    cut = (want[1] + want[2]) / 2
    kept = CornerDetector(spec, net, threshold=0.3, calibration=rec, min_p=cut).detect(depth).corners
    assert [c.p for c in kept] == pytest.approx(list(want[:2]), abs=1e-6)  # the third is under --min_p
    with pytest.raises(UserError, match="no peak calibration"):
        CornerDetector(spec, net, min_p=0.5)


# --- exact values through the heatmap seam ------------------------------------------------
def test_injected_heatmap_gives_expected_pixels_depth_and_points():
    spec = InputSpec(DEFAULT_CROP, 495, "dec")  # 304x495 sits at rows 95..398 of the input, scale 1
    crop_pts = np.array([[50.0, 100.0], [200.0, 300.0], [150.0, 450.0], [250.0, 40.0]])
    scores = [1.0, 0.9, 0.8, 0.2]  # the last is below the 0.3 threshold
    heat = np.zeros((495, 495), np.float32)
    for p, s in zip(crop_pts, scores):
        np.maximum(heat, s * gaussian_heatmap(p[None] + (95, 0), heat.shape, 7.0), out=heat)
    seen = []

    def net(x: torch.Tensor) -> torch.Tensor:
        seen.append(tuple(x.shape))
        return torch.from_numpy(heat)[None, None]

    depth = np.full(FRAME_SHAPE, 1.25, np.float32)
    r, c = 50 + OFF[0], 100 + OFF[1]
    win = np.arange(25, dtype=np.float32).reshape(5, 5) * 0.01 + 0.8
    win[0, 0] = win[4, 4] = 0.0  # missing readings are left out of the median
    depth[r - 2:r + 3, c - 2:c + 3] = win
    r3, c3 = 150 + OFF[0], 450 + OFF[1]
    depth[r3 - 2:r3 + 3, c3 - 2:c3 + 3] = 0.0  # no depth under the third corner
    intr = (500.0, 510.0, 320.0, 240.0)
    det = CornerDetector(spec, net, threshold=0.3, intrinsics=intr)
    res = det.detect(depth)
    assert seen == [(1, 3, 495, 495)]
    rec = json.loads(json.dumps(detection_record(7, 1700000000.5, res.corners)))
    assert rec["frame"] == 7 and rec["t"] == 1700000000.5
    cs = rec["corners"]
    assert len(cs) == 3 and [c["score"] for c in cs] == pytest.approx(scores[:3], abs=1e-4)
    for got, p in zip(cs, crop_pts):
        assert got["crop_rc"] == pytest.approx(list(p))
        assert got["frame_rc"] == pytest.approx([p[0] + OFF[0], p[1] + OFF[1]])
    z0 = float(np.median(win[win > 0]))
    assert cs[0]["depth_m"] == pytest.approx(z0, abs=1e-4)
    assert cs[1]["depth_m"] == pytest.approx(1.25)
    for got in cs[:2]:
        fr, z = got["frame_rc"], got["depth_m"]
        assert got["xyz_m"] == pytest.approx([(fr[1] - 320) * z / 500, (fr[0] - 240) * z / 510, z], abs=1e-4)
        assert got["xyz_m"][2] == got["depth_m"]
    assert cs[2]["depth_m"] is None and cs[2]["xyz_m"] is None
    assert set(cs[0]) == {"score", "crop_rc", "frame_rc", "depth_m", "xyz_m", "p", "approach_deg", "approach_xyz",
                       "tip_xyz", "grasp_xyz"}
    assert cs[0]["grasp_xyz"] == cs[0]["xyz_m"] and cs[0]["tip_xyz"] is None  # dec input: no approach direction
    assert cs[0]["p"] is None  # this checkpoint has no calibration
    # at most max_corners, best first; nothing when the peak is under the threshold
    assert len(CornerDetector(spec, net, threshold=0.1, max_corners=2).detect(depth).corners) == 2
    assert len(CornerDetector(spec, net, threshold=0.1).detect(depth).corners) == 4
    assert CornerDetector(spec, net, threshold=1.5).detect(depth).corners == []
    assert set(res.timings) == {"preprocess", "network", "peaks"}


def test_frame_without_valid_depth_gives_no_error():
    spec = InputSpec(DEFAULT_CROP, 64, "dec")
    det = CornerDetector(spec, lambda x: torch.zeros(1, 1, 64, 64))
    res = det.detect(np.zeros(FRAME_SHAPE, np.float32))
    assert res.corners == [] and bool(torch.isfinite(res.prepared.x).all())  # no division by a zero maximum


# --- sources ------------------------------------------------------------------------------
def test_folder_source_dataset_layout(tmp_path):
    write_dataset(tmp_path, n_train=2, n_val=1)
    src = sources.open_source(str(tmp_path))
    frames = list(src)
    assert [f.name for f in frames] == ["image0", "image1", "image0"]  # train, then val
    assert all(f.rgb is not None and f.rgb.shape[:2] == f.depth_m.shape == DEFAULT_CROP.shape for f in frames)
    np.testing.assert_array_equal(frames[2].depth_m, read_depth(tmp_path / "val_dataset" / "image0.tif", None))
    assert len(list(sources.open_source(str(tmp_path / "val_dataset")))) == 1


def test_folder_source_a_broken_rgb_is_a_warning_and_a_frame_without_it(tmp_path, capsys):
    write_dataset(tmp_path, n_train=0, n_val=2)
    png = tmp_path / "val_dataset" / "image0.png"
    png.write_bytes(png.read_bytes()[:200])
    frames = list(sources.open_source(str(tmp_path)))
    assert [f.rgb is None for f in frames] == [True, False]  # the frame is kept, its depth read
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {png}: ") and err[0].endswith("; showing depth"), err


def test_folder_source_depth_images_in_natural_order(tmp_path):
    for i in (10, 2, 1):
        write_depth_tif(tmp_path / f"image{i}_depth.tif", np.full(FRAME_SHAPE, 0.5 + i / 100, np.float32))
    write_rgb_png(tmp_path / "image2_rgb.png", np.zeros(FRAME_SHAPE + (3,), np.uint8))
    write_rgb_png(tmp_path / "image2_annotated.png", np.zeros((8, 8, 3), np.uint8))
    frames = list(sources.open_source(str(tmp_path)))
    assert [f.name for f in frames] == ["image1", "image2", "image10"]
    assert [f.rgb is not None for f in frames] == [False, True, False]
    assert frames[2].depth_m[0, 0] == pytest.approx(0.6, abs=1e-3)
    (tmp_path / "empty").mkdir()
    with pytest.raises(sources.SourceError, match="no depth images"):
        sources.open_source(str(tmp_path / "empty"))
    with pytest.raises(sources.SourceError, match="folder not found"):
        sources.open_source(str(tmp_path / "missing"))


@pytest.mark.parametrize("name", ["ros1", "ros2"])
def test_bag_source(bags, name):
    src = sources.open_source(f"rosbag:{bags[name]}")
    frames = list(src)
    assert [round(f.t, 6) for f in frames] == [100.0, 100.1, 100.2, 100.4, 100.5]  # as the ingest pairs them
    assert all(f.depth_m.shape == FRAME_SHAPE and f.rgb.shape == FRAME_SHAPE + (3,) for f in frames)
    assert frames[1].depth_m[100, 100] == pytest.approx(0.81, abs=1e-3)
    if name == "ros1":
        assert src.intrinsics == pytest.approx((570.3, 570.1, 319.5, 239.5))
    else:
        assert src.intrinsics is None


def _write_video(path: Path, levels: list[int]) -> Path:
    for codec in ("FFV1", "MJPG"):  # lossless when this build has it
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), 5.0, (64, 48))
        if w.isOpened():
            break
    for g in levels:
        w.write(np.full((48, 64, 3), g, np.uint8))
    w.release()
    return path


def test_fake_camera_through_a_video_file(tmp_path):
    video = _write_video(tmp_path / "depth.avi", [100, 120, 140])
    frames = list(sources.open_source(f"camera:{video}", depth_scale=0.01))
    assert len(frames) == 3 and all(f.rgb is None for f in frames)
    assert [float(np.median(f.depth_m)) for f in frames] == pytest.approx([1.0, 1.2, 1.4], abs=0.03)


class FakeOpenNI:
    """Stands in for cv2.VideoCapture(N, CAP_OPENNI2): two grabs of depth (mm) and BGR."""

    def __init__(self) -> None:
        self.left = 2

    def get(self, prop: int) -> float:
        return 525.0 if prop == cv2.CAP_PROP_OPENNI_FOCAL_LENGTH else 0.0

    def grab(self) -> bool:
        self.left -= 1
        return self.left >= 0

    def retrieve(self, image, flag: int):
        if flag == cv2.CAP_OPENNI_DEPTH_MAP:
            return True, np.full(FRAME_SHAPE, 900, np.uint16)
        bgr = np.zeros(FRAME_SHAPE + (3,), np.uint8)
        bgr[..., 0] = 255  # blue in BGR
        return True, bgr

    def release(self) -> None:
        pass


def test_openni_camera_reading_and_missing_backend(monkeypatch):
    src = sources.CameraSource(FakeOpenNI(), openni=True, name="0")
    frames = list(src)
    assert len(frames) == 2 and src.intrinsics == (525.0, 525.0, 319.5, 239.5)
    assert frames[0].depth_m[0, 0] == pytest.approx(0.9) and tuple(frames[0].rgb[0, 0]) == (0, 0, 255)
    monkeypatch.setattr(sources, "has_openni2", lambda: False)
    with pytest.raises(sources.SourceError, match="OpenNI2"):
        sources.open_source("camera:0")


def test_ros_without_ros_gives_clear_message_and_exit_2(tiny_ckpt, monkeypatch, capsys):
    from data.capture import record as capture

    monkeypatch.setattr(capture, "ros_flavour", lambda: None)
    assert realtime.main(["--ckpt", str(tiny_ckpt), "--source", "ros", "--display", "off"]) == 2
    err = capsys.readouterr().err
    assert "rospy" in err and "rclpy" in err and "rosbag:PATH" in err and "Traceback" not in err


# --- the CLI --------------------------------------------------------------------------------
def test_cli_bag_to_jsonl_video_and_frames(tiny_ckpt, bags, tmp_path, capsys):
    out = tmp_path / "out.jsonl"
    video, pics = tmp_path / "out.mp4", tmp_path / "pics"
    rc = realtime.main(["--ckpt", str(tiny_ckpt), "--source", f"rosbag:{bags['ros1']}", "--threshold", "0.01",
                        "--jsonl", str(out), "--video", str(video), "--frames", str(pics), "--display", "off",
                        "--compare", str(tiny_ckpt)])
    assert rc == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["frame"] for x in lines] == list(range(5))
    assert lines[0]["t"] == pytest.approx(100.0)
    assert any(x["corners"] for x in lines)
    for x in lines:
        assert x["compare_corners"] == x["corners"]  # the same model twice
        for c in x["corners"]:
            assert c["frame_rc"] == pytest.approx([c["crop_rc"][0] + OFF[0], c["crop_rc"][1] + OFF[1]], abs=0.02)
            assert c["xyz_m"][2] == c["depth_m"]
            fx, fy, cx, cy = 570.3, 570.1, 319.5, 239.5  # from the bag's camera_info
            assert c["xyz_m"][0] == pytest.approx((c["frame_rc"][1] - cx) * c["depth_m"] / fx, abs=2e-4)
            assert c["xyz_m"][1] == pytest.approx((c["frame_rc"][0] - cy) * c["depth_m"] / fy, abs=2e-4)
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    m = SUMMARY.match(summary)
    assert m and m.group(1) == "5", summary
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 5
    assert sorted(p.name for p in pics.iterdir()) == [f"frame_{i:06d}.png" for i in range(5)]


def test_cli_folder_stdout_and_intrinsics_flag(tiny_ckpt, tmp_path, capsys):
    write_dataset(tmp_path / "d", n_train=2, n_val=0)
    rc = realtime.main(["--ckpt", str(tiny_ckpt), "--source", str(tmp_path / "d"), "--threshold", "0.01",
                        "--intrinsics", "600,600,320,240", "--display", "off", "--max_frames", "1"])
    assert rc == 0
    cap = capsys.readouterr()
    lines = [json.loads(x) for x in cap.out.splitlines()]
    assert len(lines) == 1 and SUMMARY.match(cap.err.strip().splitlines()[-1])
    for c in lines[0]["corners"]:
        assert c["xyz_m"][1] == pytest.approx((c["frame_rc"][0] - 240) * c["depth_m"] / 600, abs=2e-4)
    assert realtime.main(["--ckpt", str(tmp_path / "nope.pth"), "--source", str(tmp_path / "d")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_input_size_flag_runs_the_network_at_that_size(tiny_ckpt, tmp_path, capsys, monkeypatch):
    frame = np.full(FRAME_SHAPE, 1.0, np.float32)
    frame[200:300, 250:400] -= 0.05
    own = CornerDetector.from_checkpoint(tiny_ckpt, threshold=1e-3)
    big = CornerDetector.from_checkpoint(tiny_ckpt, threshold=1e-3, input_size=128)
    assert own.spec.input_size == 64 and big.spec.input_size == 128
    assert big.spec == dataclasses.replace(own.spec, input_size=128)  # nothing else of the preprocessing moves
    a, b = own.detect(frame), big.detect(frame)
    assert a.heat.shape[-2:] == (64, 64) and b.heat.shape[-2:] == (128, 128)
    assert b.corners
    for c in b.corners:  # mapped back through the 128-pixel letterbox: inside the crop, in frame pixels
        r, col = c.frame_rc
        assert DEFAULT_CROP.top <= r < DEFAULT_CROP.top + DEFAULT_CROP.height
        assert DEFAULT_CROP.left <= col < DEFAULT_CROP.left + DEFAULT_CROP.width
    write_dataset(tmp_path / "d", n_train=1, n_val=0)
    base = ["--ckpt", str(tiny_ckpt), "--source", str(tmp_path / "d"), "--display", "off", "--max_frames", "1"]
    assert realtime.main([*base, "--input_size", "128"]) == 0
    assert "input 128 px" in capsys.readouterr().err
    assert realtime.main([*base, "--input_size", "64"]) == 0  # its own size: the training-only checks stay out
    assert "input 64 px" in capsys.readouterr().err
    for bad, why in (("32", "at least 64"), ("abc", "invalid int value")):
        assert realtime.main([*base, "--input_size", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and "input_size" in err[0] and why in err[0], err
    # --compare is read at the same size
    seen = []
    real = CornerDetector.from_checkpoint.__func__

    def spy(cls, ckpt, **kw):
        det = real(cls, ckpt, **kw)
        seen.append(det.spec.input_size)
        return det

    monkeypatch.setattr(CornerDetector, "from_checkpoint", classmethod(spy))
    assert realtime.main([*base, "--input_size", "128", "--compare", str(tiny_ckpt)]) == 0
    assert seen == [128, 128]
    monkeypatch.undo()
    capsys.readouterr()
    # an ONNX graph is exported at one size: the detector at another refuses it, naming the flag
    from utils.live.export import main as export_main

    onnx128 = tmp_path / "m128.onnx"
    assert export_main(["--ckpt", str(tiny_ckpt), "--out", str(onnx128), "--input_size", "128"]) == 0
    capsys.readouterr()
    onnx64 = tmp_path / "m64.onnx"  # its own size given explicitly: below 128, which only training refuses
    assert export_main(["--ckpt", str(tiny_ckpt), "--out", str(onnx64), "--input_size", "64", "--no_verify"]) == 0
    o64 = CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=onnx64, threshold=1e-3)
    assert float((o64.detect(frame).heat - a.heat).abs().max()) < 1e-4
    ob = CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=onnx128, threshold=1e-3,
                                        input_size=128)
    assert float((ob.detect(frame).heat - b.heat).abs().max()) < 1e-4
    with pytest.raises(DatasetError, match="same --input_size"):
        CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=onnx128)


# --- fast inference: ONNX and bf16 -------------------------------------------------------------
def test_onnx_heatmap_and_peaks_match_torch(tiny_ckpt, onnx_model):
    import onnxruntime as ort

    from utils.live.export import LastHeatmap
    from utils.live.inference import load_checkpoint_model

    model, spec = load_checkpoint_model(tiny_ckpt)
    rng = np.random.default_rng(0)
    frames = [np.full(FRAME_SHAPE, 1.0, np.float32) + rng.normal(0, 0.01, FRAME_SHAPE).astype(np.float32)
              for _ in range(2)]
    frames[1][200:300, 250:400] -= 0.05
    x = torch.cat([torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(1))]
                  + [prepare(d, None, spec).x for d in frames])  # batch 3: the batch axis is dynamic
    sess = ort.InferenceSession(str(onnx_model), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"input": x.numpy()})[0]
    with torch.inference_mode():
        ref = LastHeatmap(model.eval())(x).numpy()
    assert got.shape == ref.shape == (3, 1, 64, 64)
    assert float(np.abs(got - ref).max()) < 1e-4
    kw = {"threshold": 1e-3, "min_distance": 19.0}
    dt = CornerDetector.from_checkpoint(tiny_ckpt, **kw)
    do = CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=onnx_model, **kw)
    found = 0
    for d in frames:
        a, b = dt.detect(d), do.detect(d)
        pa, _ = dt.peaks(a.heat, a.prepared.geom)
        pb, _ = do.peaks(b.heat, b.prepared.geom)
        assert len(pa) == len(pb)
        for p in pa:  # input-frame pixels
            assert np.abs(pb - p).max(axis=1).min() <= 1
        found += len(pa)
    assert found > 0


def test_onnx_backend_gives_the_same_calibrated_p(tmp_path, tiny_ckpt, onnx_model):
    from utils.checkpoint import read_checkpoint, save_checkpoint
    from utils.metrics.calibration import calibration_record

    calibrated = tmp_path / "calibrated.pth"
    ck = read_checkpoint(tiny_ckpt)
    save_checkpoint(calibrated, {k: v for k, v in ck.items() if k != "format_version"}
                    | {"calibration": calibration_record(np.array([3.0, -1.0, 0.5]), -1.0, "test", 10)})
    frame = np.full(FRAME_SHAPE, 1.0, np.float32)
    frame[200:300, 250:400] -= 0.05
    kw = {"threshold": 1e-3, "min_distance": 19.0}
    a = CornerDetector.from_checkpoint(calibrated, **kw).detect(frame).corners
    b = CornerDetector.from_checkpoint(calibrated, backend="onnx", onnx_path=onnx_model, **kw).detect(frame).corners
    assert a and len(a) == len(b) and all(c.p is not None for c in a)
    assert [c.p for c in b] == pytest.approx([c.p for c in a], abs=1e-3)


def test_onnx_backend_refuses_a_mismatched_model(tmp_path, onnx_model):
    other = tiny_checkpoint(tmp_path / "conv.pth", channels="conv")
    with pytest.raises(Exception, match="ONNX input"):
        CornerDetector.from_checkpoint(other, backend="onnx", onnx_path=onnx_model)
    assert realtime.main(["--ckpt", str(other), "--source", str(tmp_path), "--backend", "onnx"]) == 2


def test_onnx_backend_refuses_an_export_of_other_weights(tmp_path, tiny_ckpt, onnx_model):
    other = tiny_checkpoint(tmp_path / "other.pth", seed=7)  # same architecture and input, other weights
    with pytest.raises(DatasetError, match=rf"exported from other weights \({re.escape(str(tiny_ckpt))}\) than "
                                           rf"{re.escape(str(other))}; export it from this checkpoint"):
        CornerDetector.from_checkpoint(other, backend="onnx", onnx_path=onnx_model)
    det = CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=onnx_model)  # its own: accepted
    assert det.name == str(tiny_ckpt)
    # the same weights shipped in float16 are still the weights of that export
    from utils.tools.ship import ship

    ship(str(tiny_ckpt), str(tmp_path / "fp16.pth"), fp16=True)
    CornerDetector.from_checkpoint(tmp_path / "fp16.pth", backend="onnx", onnx_path=onnx_model)


def test_bf16_precision_runs_close_to_fp32(tiny_ckpt, device, monkeypatch):
    """--precision bf16 against fp32 on one frame, on every machine. A CPU without native bf16 would run fp32 instead
    (choose_precision: emulated bf16 is slower), so the test keeps bf16 there: emulated, slower, rounded the same."""
    from utils import runtime

    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: True)
    depth = np.full(FRAME_SHAPE, 1.0, np.float32)
    depth[200:300, 250:400] = 0.95
    a = CornerDetector.from_checkpoint(tiny_ckpt, precision="fp32", device=device.type).detect(depth).heat.cpu()
    b = CornerDetector.from_checkpoint(tiny_ckpt, precision="bf16", device=device.type).detect(depth).heat.cpu()
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    # bf16's 8 mantissa bits moved the tiny model's heatmap by 2.3% of its maximum (autocast, emulated, on an AVX2
    # EPYC); 5% allows for other CPUs' kernels, and a wrong path is off by far more
    assert float((a - b).abs().max()) < 0.05 * float(a.abs().max()) + 1e-3
    assert not torch.equal(a, b)  # bf16 really ran: not the fp32 model compared with itself


@pytest.mark.skipif(not (shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")),
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_network_matches_eager_heatmaps_and_corners(tiny_ckpt, tmp_path, monkeypatch):
    """torch.compile of the folded model (fp32): same heatmaps within 1e-4, same corners."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))  # no cache from other runs
    depth = np.full(FRAME_SHAPE, 1.0, np.float32)
    depth[200:300, 250:400] = 0.95
    kw = {"threshold": 1e-3, "min_distance": 19.0}
    real_compile, compiled = torch.compile, []

    def spy(model, **options):  # the compiled detector must really go through torch.compile
        compiled.append(model)
        return real_compile(model, **options)

    monkeypatch.setattr(torch, "compile", spy)
    eager = CornerDetector.from_checkpoint(tiny_ckpt, precision="fp32", **kw)
    assert compiled == []
    comp = CornerDetector.from_checkpoint(tiny_ckpt, precision="fp32", compile=True, **kw)
    assert len(compiled) == 1
    for d in (depth, depth[::-1].copy()):
        a, b = eager.detect(d), comp.detect(d)
        assert b.heat.dtype == torch.float32
        assert float((a.heat - b.heat).abs().max()) < 1e-4
        ca, cb = [c.crop_rc for c in a.corners], [c.crop_rc for c in b.corners]
        assert len(ca) == len(cb) > 0
        # within one input pixel (the corners are in crop pixels: 495 / 64 = 7.7 of them at input 64)
        assert np.abs(np.array(ca) - np.array(cb)).max() <= 1 / a.prepared.geom.scale + 1e-9
    with pytest.raises(ValueError, match="--compile applies to --backend torch"):
        CornerDetector.from_checkpoint(tiny_ckpt, backend="onnx", onnx_path=tmp_path / "x.onnx", compile=True)


def test_compile_failure_is_a_clear_error(tiny_ckpt, tmp_path, monkeypatch, capsys):
    def broken_compile(model, **kw):
        def fails(*a, **k):
            raise OSError("no working C++ compiler found")
        return fails
    monkeypatch.setattr(torch, "compile", broken_compile)
    write_depth_tif(tmp_path / "image0.tif", np.full(FRAME_SHAPE, 1.0, np.float32))
    assert realtime.main(["--ckpt", str(tiny_ckpt), "--source", str(tmp_path), "--compile", "--display", "off"]) == 2
    err = capsys.readouterr().err
    assert "--compile: torch.compile failed (OSError: no working C++ compiler found)" in err
    assert "run without --compile" in err


def test_latency_log_summary_line():
    log = LatencyLog()
    for k in range(4):
        log.add({"preprocess": 0.001 * k, "network": 0.01, "peaks": 0.002})
    line = log.summary(wall_s=2.0)
    assert SUMMARY.match(line) and line.endswith("2.0 fps") and "network p50 10.0 ms" in line


def test_grasp_points_go_out_to_the_tip_and_back_in_by_the_inset():
    from utils.live.inference import grasp_points

    xyz, d = (0.1, 0.2, 1.0), (0.6, 0.8, 0.0)  # a unit approach direction on the table
    tip, grasp = grasp_points(xyz, d, 0.02, 0.005)
    np.testing.assert_allclose(tip, (0.112, 0.216, 1.0))
    np.testing.assert_allclose(grasp, (0.109, 0.212, 1.0))
    tip, grasp = grasp_points(xyz, d, 0.02, 0.02)
    assert grasp == xyz  # the default inset: the detected point itself, exactly
    assert grasp_points(xyz, None, 0.02, 0.0) == (None, xyz)  # no direction: no tip, the point as detected
    assert grasp_points(xyz, None, 0.0, 0.01) == (xyz, xyz)  # a model of the tips found the tip itself
    assert grasp_points(None, d, 0.02, 0.0) == (None, None)


def test_a_tip_model_puts_its_default_grasp_points_a_25_mm_tape_inside(tiny_ckpt, tmp_path):
    import torch

    from utils.live.inference import CornerDetector

    ck = torch.load(tiny_ckpt, weights_only=True)
    det = CornerDetector.from_checkpoint(tiny_ckpt)
    assert det.label_inset_m == det.grasp_inset_m == pytest.approx(0.025 / np.sqrt(2))
    ck["data_config"] = {**ck["data_config"], "target": "tip"}
    path = tmp_path / "tip.pth"
    torch.save(ck, path)
    det = CornerDetector.from_checkpoint(path)  # the report's geometry: a 25 mm tape's centroid inside the tip
    assert det.label_inset_m == 0.0 and det.grasp_inset_m == pytest.approx(0.025 / np.sqrt(2))
    det = CornerDetector.from_checkpoint(path, grasp_inset_mm=4.0)
    assert det.label_inset_m == 0.0 and det.grasp_inset_m == pytest.approx(0.004)
