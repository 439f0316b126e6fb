"""ROS bag decoding/pairing, ingest into train/val samples, and the capture tool's fallbacks."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from data.capture import ingest
from data.capture import record as capture
from data.capture.annotate import annotate_rgb, draw_preview
from data.capture.rosbag import (
    HW_DEPTH_TOPIC,
    SW_DEPTH_TOPIC,
    decode_image,
    iter_bag_frames,
    read_camera_info,
)
from data.files.crop import DEFAULT_CROP
from data.files.errors import DatasetError
from data.files.images import read_raw_array, read_rgb, write_depth_tif, write_rgb_png
from data.files.labels import read_corners_csv
from tests.helpers.bags import frame, make_msg, scenario, write_bag


# --- decoding ---------------------------------------------------------------------
@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 6])
@pytest.mark.parametrize("enc,dtype,ch", [("16UC1", np.uint16, 1), ("mono16", np.uint16, 1),
                                           ("32FC1", np.float32, 1), ("rgb8", np.uint8, 3),
                                           ("bgr8", np.uint8, 3), ("mono8", np.uint8, 1)])
def test_decode_image(enc, dtype, ch, pad, big):
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(0)
    shape = (5, 7) if ch == 1 else (5, 7, 3)
    arr = (rng.uniform(0, 3, shape) if dtype == np.float32 else rng.integers(0, 255, shape)).astype(dtype)
    msg = make_msg(get_typestore(Stores.ROS2_HUMBLE), 2, 1.0, arr, enc, big=big, pad=pad)
    out = decode_image(msg)
    assert out.dtype == np.dtype(dtype) and out.dtype.isnative
    np.testing.assert_array_equal(out, arr[:, :, ::-1] if enc == "bgr8" else arr)


def test_decode_image_errors():
    msg = SimpleNamespace(encoding="yuv422", height=2, width=2, step=4, is_bigendian=0, data=np.zeros(8, np.uint8))
    with pytest.raises(DatasetError, match="yuv422"):
        decode_image(msg)
    msg = SimpleNamespace(encoding="16UC1", height=4, width=4, step=8, is_bigendian=0, data=np.zeros(10, np.uint8))
    with pytest.raises(DatasetError, match="data bytes"):
        decode_image(msg)
    msg = SimpleNamespace(encoding="16UC1", height=4, width=4, step=6, is_bigendian=0, data=np.zeros(32, np.uint8))
    with pytest.raises(DatasetError, match="step"):
        decode_image(msg)


# --- bag reading --------------------------------------------------------------------
@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    sw, _ = scenario(hw=False)
    hw, _ = scenario(hw=True)
    out = {"ros1_sw": root / "sw.bag", "ros2_hw": root / "hw_db3", "ros2_sw_mcap": root / "sw_mcap"}
    write_bag(out["ros1_sw"], 1, sw, camera_info=True)
    write_bag(out["ros2_hw"], 2, hw, camera_info=True)
    write_bag(out["ros2_sw_mcap"], 2, sw, storage="mcap")
    return out


@pytest.mark.parametrize("name", ["ros1_sw", "ros2_hw", "ros2_sw_mcap"])
def test_iter_bag_frames_pairs_and_decodes(bags, name):
    stats: dict[str, int] = {}
    frames = list(iter_bag_frames(bags[name], stats=stats))
    hw = name == "ros2_hw"
    assert [round(f.t, 6) for f in frames] == [100.0, 100.1, 100.2, 100.4, 100.5]  # frame 3 dropped
    assert stats == {"depth": 6, "rgb": 7, "paired": 5, "dropped": 1, "yielded": 5}
    for f in frames:
        i = round((f.t - 100.0) / 0.1)
        rgb, depth, _ = frame(i)
        assert f.rgb_t == pytest.approx(f.t + 0.004)  # the nearer RGB, not frame 1's decoy
        np.testing.assert_array_equal(f.rgb, rgb)  # rgb8 and bgr8 both come out as RGB
        assert f.encoding == ("32FC1" if hw else "16UC1")
        assert f.depth_raw.dtype == (np.float32 if hw else np.uint16)
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (480, 640)
        np.testing.assert_allclose(f.depth_m, depth, atol=1e-3 if not hw else 1e-6)
        assert np.all(f.depth_m[:5] == 0)
        if hw:
            assert np.isnan(f.depth_raw[:5]).all()


def test_iter_bag_frames_every_and_max_dt(bags):
    frames = list(iter_bag_frames(bags["ros1_sw"], every=2))
    assert [round(f.t, 6) for f in frames] == [100.0, 100.2, 100.5]
    frames = list(iter_bag_frames(bags["ros1_sw"], max_dt=0.05))
    assert len(frames) == 6
    frames = list(iter_bag_frames(bags["ros1_sw"], max_dt=0.001))
    assert frames == []


def test_topic_errors(tmp_path, bags):
    path = tmp_path / "other.bag"
    write_bag(path, 1, [("/some/image", 1.0, np.zeros((4, 4), np.uint16), "16UC1")])
    with pytest.raises(DatasetError, match="/some/image"):
        list(iter_bag_frames(path))
    with pytest.raises(DatasetError, match="not in the bag"):
        list(iter_bag_frames(bags["ros1_sw"], depth_topic=HW_DEPTH_TOPIC))
    # A named depth topic without RGB gives depth-only frames (what a live detector needs).
    frames = list(iter_bag_frames(path, depth_topic="/some/image"))
    assert len(frames) == 1 and frames[0].rgb is None
    with pytest.raises(DatasetError, match="not found"):
        list(iter_bag_frames(tmp_path / "missing.bag"))


def test_read_camera_info(bags):
    for name in ("ros1_sw", "ros2_hw"):
        fx, fy, cx, cy = read_camera_info(bags[name])
        assert (fx, fy, cx, cy) == pytest.approx((570.3, 570.1, 319.5, 239.5))
    assert read_camera_info(bags["ros2_sw_mcap"]) is None


# --- ingest -------------------------------------------------------------------------
def samples(out: Path) -> dict[int, Path]:
    return {int(p.stem[5:]): p.parent for s in ingest.SPLITS if (out / s).is_dir()
            for p in (out / s).glob("image*.csv")}


@pytest.mark.parametrize("name", ["ros1_sw", "ros2_hw", "ros2_sw_mcap"])
def test_ingest_bag(bags, tmp_path, name, capsys):
    out = tmp_path / "data"
    assert ingest.main([str(bags[name]), "--out", str(out), "--split", "0.6"]) == 0
    log = capsys.readouterr().out
    assert "1 dropped" in log and "wrote" in log
    found = samples(out)
    assert sorted(found) == [0, 1, 2, 3, 4]
    hw = name == "ros2_hw"
    for n, folder in found.items():
        i = [0, 1, 2, 4, 5][n]
        rgb, depth, labels = frame(i)
        raw = read_raw_array(folder / f"image{n}.tif")
        assert raw.shape == DEFAULT_CROP.shape
        assert raw.dtype == (np.float32 if hw else np.uint16)
        exp = depth[88:392, 72:568]
        np.testing.assert_allclose(raw / (1 if hw else 1000), exp, atol=1e-3)
        np.testing.assert_array_equal(read_rgb(folder / f"image{n}.png"), rgb[88:392, 72:568])
        _, pts = read_corners_csv(folder / f"image{n}.csv")
        np.testing.assert_allclose(pts, labels, atol=0.01, equal_nan=True)
        assert np.isnan(pts[3]).all() == bool(i % 2)


def test_ingest_continues_numbering_and_never_overwrites(bags, tmp_path):
    out = tmp_path / "data"
    (out / "train_dataset").mkdir(parents=True)
    (out / "train_dataset" / "image41.csv").write_text("sentinel")
    assert ingest.main([str(bags["ros1_sw"]), "--out", str(out), "--every", "2"]) == 0
    assert sorted(samples(out)) == [41, 42, 43, 44]
    assert (out / "train_dataset" / "image41.csv").read_text() == "sentinel"
    # --start inside the existing range skips the taken numbers.
    assert ingest.main([str(bags["ros1_sw"]), "--out", str(out), "--every", "3", "--start", "42"]) == 0
    assert sorted(samples(out)) == [41, 42, 43, 44, 45, 46]


def test_split_is_seeded_and_exact():
    a = [ingest.split_of(k, 0.8, 0) for k in range(40)]
    assert a == [ingest.split_of(k, 0.8, 0) for k in range(40)]
    assert a.count("train_dataset") == 32
    assert a != [ingest.split_of(k, 0.8, 1) for k in range(40)]
    assert all(ingest.split_of(k, 1.0, 0) == "train_dataset" for k in range(25))


def test_ingest_capture_folder(tmp_path):
    src = tmp_path / "captures"
    src.mkdir()
    for i in range(3):
        rgb, depth, labels = frame(i)
        write_rgb_png(src / f"image{i}_rgb.png", rgb)
        # Capture script: uint16 mm PNG for software registration, float32 TIFF (even if named .png) for hardware.
        if i == 2:
            write_depth_tif(src / f"image{i}_depth.png", depth, fmt="float")
        else:
            from PIL import Image

            Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(src / f"image{i}_depth.png")
    (src / "image0.csv").write_text("red,1,1\ngreen,0,0\nyellow,0,0\nblue,0,0\n")  # full-frame, outside crop
    out = tmp_path / "data"
    assert ingest.main([str(src), "--out", str(out)]) == 0
    found = samples(out)
    assert sorted(found) == [0, 1, 2]
    for n, folder in found.items():
        _, depth, labels = frame(n)
        np.testing.assert_allclose(read_corners_csv(folder / f"image{n}.csv")[1], labels, atol=0.01)
        raw = read_raw_array(folder / f"image{n}.tif")
        assert raw.dtype == (np.float32 if n == 2 else np.uint16)
    # --use_csv keeps the capture labels, moved into the crop (the red one falls outside it).
    out2 = tmp_path / "data2"
    assert ingest.main([str(src), "--out", str(out2), "--use_csv"]) == 0
    folder = samples(out2)[0]
    assert np.isnan(read_corners_csv(folder / "image0.csv")[1]).all()


def test_ingest_errors(tmp_path, capsys):
    assert ingest.main([str(tmp_path), "--out", str(tmp_path / "d")]) == 2
    assert "imageN_rgb.png" in capsys.readouterr().err
    path = tmp_path / "depth_only.bag"
    write_bag(path, 1, [(SW_DEPTH_TOPIC, 1.0, np.zeros((480, 640), np.uint16), "16UC1")])
    assert ingest.main([str(path), "--out", str(tmp_path / "d")]) == 2
    assert "RGB topic" in capsys.readouterr().err
    assert ingest.main([str(path), "--out", str(tmp_path / "d"), "--split", "2"]) == 2
    capsys.readouterr()
    # a damaged or foreign bag: one line naming it, no traceback
    whole = tmp_path / "whole.bag"
    write_bag(whole, 1, [(SW_DEPTH_TOPIC, 1.0, np.zeros((480, 640), np.uint16), "16UC1")])
    cut, fake = tmp_path / "cut.bag", tmp_path / "fake.bag"
    cut.write_bytes(whole.read_bytes()[:-200])
    fake.write_text("not a bag\n")
    for bad in (cut, fake):
        assert ingest.main([str(bad), "--out", str(tmp_path / "d")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {bad}: cannot read the bag (") and err.count("\n") == 1, err
    assert not (tmp_path / "d").exists()


def test_a_bag_damaged_anywhere_is_one_line(tmp_path, capsys):
    """Record headers broken one at a time, through the bag: each ingest ends with 0 or with one error line
    naming the bag, never a traceback, whether rosbags fails while opening or while reading messages."""
    from data.capture.rosbag import open_reader

    whole = tmp_path / "whole.bag"
    msgs = []
    for i in range(3):
        rgb, depth, _ = frame(i)
        msgs += [(SW_DEPTH_TOPIC, 1.0 + i, np.round(depth * 1000).astype(np.uint16), "16UC1"),
                 ("/camera/rgb/image_rect_color", 1.0 + i, rgb, "rgb8")]
    write_bag(whole, 1, msgs)
    raw = whole.read_bytes()
    ops = [i for i in range(len(raw) - 3) if raw[i:i + 3] == b"op="]
    stages = set()
    for k, at in enumerate(ops):
        bad = tmp_path / f"bad{k}.bag"
        b = bytearray(raw)
        b[at - 8:at + 6] = b"\xff" * 14
        bad.write_bytes(bytes(b))
        stage = "open"
        try:
            with open_reader(bad) as reader:
                stage = "read"
                for _ in reader.messages():
                    pass
            stage = "none"
        except DatasetError as e:
            assert str(e).startswith(f"{bad}: cannot read the bag ("), e
        stages.add(stage)
        rc = ingest.main([str(bad), "--out", str(tmp_path / f"out{k}")])
        err = capsys.readouterr().err
        assert "Traceback" not in err
        assert rc == 0 or (rc == 2 and err.startswith(f"error: {bad}: cannot read the bag (")
                           and err.count("\n") == 1), err
        assert rc == 0 or not (tmp_path / f"out{k}").exists()
    assert {"open", "read"} <= stages, stages  # both ways of failing were met


def _captures(n: int) -> list:
    caps = []
    for i in range(n):
        rgb, depth, labels = frame(i)
        caps.append(ingest.Capture(f"c{i}", depth, rgb, "float", labels))
    return caps


def test_an_interrupt_while_placing_takes_back_what_was_placed(tmp_path, monkeypatch):
    out = tmp_path / "data"
    real, calls = ingest._claim, []

    def claim(src, dst):
        calls.append(dst)
        if len(calls) == 5:  # depth and RGB of two samples placed, the third's depth next
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(ingest, "_claim", claim)
    with pytest.raises(KeyboardInterrupt):
        ingest.ingest(iter(_captures(4)), out, split=1.0, crop=None)
    assert not out.exists()  # every file taken back, the staging and the folders made for the run removed
    monkeypatch.setattr(ingest, "_claim", real)
    ingest.ingest(iter(_captures(4)), out, split=1.0, crop=None)
    assert sorted(samples(out)) == [0, 1, 2, 3]
    assert [p.name for p in (out / "train_dataset").iterdir() if p.is_dir()] == []


@pytest.mark.parametrize("race", [False, True])
def test_a_number_taken_meanwhile_is_skipped_never_replaced(tmp_path, monkeypatch, race):
    """Another ingest writes sample 0 while ours reads its captures: ours skips 0 and leaves those files alone.
    ``race``: it writes them between our check of the number and our placing (the hard link refuses them)."""
    out = tmp_path / "data"
    if race:
        monkeypatch.setattr(ingest, "is_taken", lambda _out, _n: False)

    def caps():
        yield from _captures(2)
        folder = out / "train_dataset"  # after our last capture was read, before anything is placed
        for suffix, data in ((".tif", b"theirs"), (".png", b"theirs"), (".csv", b"red,1,1\n")):
            (folder / f"image0{suffix}").write_bytes(data)

    ingest.ingest(caps(), out, split=1.0, crop=None)
    assert sorted(samples(out)) == [0, 1, 2]
    assert (out / "train_dataset" / "image0.tif").read_bytes() == b"theirs"
    for n in (1, 2):
        assert read_raw_array(out / "train_dataset" / f"image{n}.tif").dtype == np.float32


def test_a_split_folder_on_another_filesystem(tmp_path):
    import tempfile

    elsewhere = Path(tempfile.mkdtemp(dir="/dev/shm")) if Path("/dev/shm").is_dir() else None
    if elsewhere is None:
        pytest.skip("no /dev/shm")
    try:
        out = tmp_path / "data"
        out.mkdir()
        (out / "train_dataset").symlink_to(elsewhere)
        ingest.ingest(iter(_captures(2)), out, split=1.0, crop=None)
        assert sorted(p.name for p in elsewhere.iterdir()) == ["image0.csv", "image0.png", "image0.tif",
                                                              "image1.csv", "image1.png", "image1.tif"]
    finally:
        shutil.rmtree(elsewhere)


def test_a_killed_ingests_staging_folder_is_removed(tmp_path):
    out = tmp_path / "data"
    stale = out / "train_dataset" / f"{ingest.STAGING_PREFIX}999999999-x"
    stale.mkdir(parents=True)
    (stale / "image0.tif").write_bytes(b"half")
    ingest.ingest(iter(_captures(1)), out, split=1.0, crop=None)
    assert not stale.exists() and sorted(samples(out)) == [0]


def test_ingest_is_all_or_nothing(tmp_path, capsys):
    """A capture that fails half-way leaves the dataset as it was; the fixed rerun writes each sample once."""
    src = tmp_path / "captures"
    src.mkdir()
    for i in range(4):
        rgb, depth, _ = frame(i)
        write_rgb_png(src / f"image{i}_rgb.png", rgb)
        write_depth_tif(src / f"image{i}_depth.png", depth, fmt="float")
    good = (src / "image2_depth.png").read_bytes()
    (src / "image2_depth.png").write_bytes(good[:300])
    out = tmp_path / "data"
    assert ingest.main([str(src), "--out", str(out), "--preview"]) == 2
    err = capsys.readouterr().err
    assert "image2_depth.png" in err and err.rstrip().endswith(f"(nothing written to {out})"), err
    assert not [p for p in out.rglob("*") if p.is_file()]  # not even the first two samples
    (src / "image2_depth.png").write_bytes(good)
    assert ingest.main([str(src), "--out", str(out), "--preview"]) == 0
    assert sorted(samples(out)) == [0, 1, 2, 3] and len(list(out.glob("preview/*.png"))) == 4
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no staging folder left


# --- capture ---------------------------------------------------------------------
def test_capture_without_ros(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(capture, "ros_flavour", lambda: None)
    assert capture.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "rospy" in err and "rclpy" in err and "data.capture.ingest" in err


def test_capture_session_saves_pairs_without_overwriting(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    rgb, depth, labels = frame(0)
    (tmp_path / "image5_rgb.png").write_bytes(b"existing")
    s = capture.CaptureSession(tmp_path)
    assert "no frames" in s.save()
    s.on_depth(make_msg(ts, 2, 10.0, depth, "32FC1"))
    s.on_rgb(make_msg(ts, 2, 10.1, rgb, "rgb8"))
    assert "not saved" in s.save()
    s.on_rgb(make_msg(ts, 2, 10.005, rgb, "rgb8"))
    assert s.save() == "saved image6 (4 corners: red, green, yellow, blue)"
    assert s.save() == "saved image7 (4 corners: red, green, yellow, blue)"
    assert (tmp_path / "image5_rgb.png").read_bytes() == b"existing"
    for n in (6, 7):
        assert read_raw_array(tmp_path / f"image{n}_depth.tif").dtype == np.float32
        np.testing.assert_array_equal(read_rgb(tmp_path / f"image{n}_rgb.png", crop=None), rgb)
        # the depth as sent (its 0 = no reading stored as NaN in a float TIFF)
        np.testing.assert_array_equal(read_raw_array(tmp_path / f"image{n}_depth.tif"),
                                      np.where(depth > 0, depth, np.nan))
        # the preview is the annotation of the crop: the four tapes circled at their labelled centroids
        c = DEFAULT_CROP
        view = rgb[c.top:c.top + c.height, c.left:c.left + c.width]
        corners = annotate_rgb(view)
        np.testing.assert_allclose(corners, labels, atol=1e-9)
        np.testing.assert_array_equal(read_rgb(tmp_path / f"image{n}_annotated.png", crop=None),
                                      draw_preview(view, corners))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["image5_rgb.png"] + [f"image{n}_{k}" for n in (6, 7) for k in ("depth.tif", "rgb.png", "annotated.png")])
