"""ROS bag decoding/pairing, ingest into train/val samples, and the capture tool's fallbacks."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from data import capture, ingest
from data.annotate import annotate_rgb, draw_preview
from data.format import (
    DEFAULT_CROP,
    DatasetError,
    read_corners_csv,
    read_raw_array,
    read_rgb,
    write_depth_tif,
    write_rgb_png,
)
from data.rosbag_io import (
    HW_DEPTH_TOPIC,
    RGB_TOPIC,
    SW_DEPTH_TOPIC,
    decode_image,
    iter_bag_frames,
    read_camera_info,
)
from tests.test_annotate import draw_scene

CROP_OFF = np.array([DEFAULT_CROP.top, DEFAULT_CROP.left], float)


# --- synthetic frames and bags ----------------------------------------------------------
def frame(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full-frame RGB with tapes that move with ``i``, depth (m) encoding ``i``, and crop labels."""
    tapes = {"red": (110 + 3 * i, 150, 10), "green": (120, 440 + 2 * i, 11), "yellow": (320, 170 + i, 9)}
    if i % 2 == 0:
        tapes["blue"] = (330, 500, 12)  # hidden in odd frames
    rgb, labels = draw_scene((480, 640), tapes=tapes, towel=(100, 140, 360, 520))
    depth = np.full((480, 640), 0.8 + 0.01 * i, np.float32)
    depth[:5] = 0.0  # no reading
    return rgb, depth, labels - CROP_OFF


def make_msg(ts, ros: int, t: float, arr: np.ndarray, enc: str, big: bool = False, pad: int = 0):
    """A ``sensor_msgs/Image`` for ``ts`` holding ``arr`` (optionally big-endian, rows padded)."""
    T = ts.types
    sec, nsec = int(t), round((t - int(t)) * 1e9)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="camera") if ros == 1
              else T["std_msgs/msg/Header"](stamp=stamp, frame_id="camera"))
    a = arr.astype(arr.dtype.newbyteorder(">")) if big else arr
    rows = a.reshape(arr.shape[0], -1).view(np.uint8)
    rows = np.concatenate([rows, np.zeros((rows.shape[0], pad), np.uint8)], axis=1)
    return T["sensor_msgs/msg/Image"](header=header, height=arr.shape[0], width=arr.shape[1], encoding=enc,
                                      is_bigendian=int(big), step=rows.shape[1], data=rows.ravel().copy())


def write_bag(path: Path, ros: int, msgs: list[tuple[str, float, np.ndarray, str]], storage: str = "sqlite3",
              camera_info: bool = False) -> None:
    """Write (topic, t, array, encoding) image messages to a ROS 1 or ROS 2 bag with rosbags' writers."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    if ros == 1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=8, storage_plugin=plugin)
        ser = ts.serialize_cdr
    with writer:
        conns = {}
        for topic, t, arr, enc in sorted(msgs, key=lambda m: m[1]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, "sensor_msgs/msg/Image", typestore=ts)
            raw = bytes(ser(make_msg(ts, ros, t, arr, enc), "sensor_msgs/msg/Image"))
            writer.write(conns[topic], int(t * 1e9), raw)
        if camera_info:
            info_t = "sensor_msgs/msg/CameraInfo"
            conn = writer.add_connection("/camera/rgb/camera_info", info_t, typestore=ts)
            T = ts.types
            stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
            header = (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="c") if ros == 1
                      else T["std_msgs/msg/Header"](stamp=stamp, frame_id="c"))
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            k = np.array([570.3, 0, 319.5, 0, 570.1, 239.5, 0, 0, 1], float)
            eye = np.eye(3).ravel()
            p = np.zeros(12)
            fields = ({"D": np.zeros(5), "K": k, "R": eye, "P": p} if ros == 1
                      else {"d": np.zeros(5), "k": k, "r": eye, "p": p})
            msg = T[info_t](header=header, height=480, width=640, distortion_model="plumb_bob", binning_x=0,
                            binning_y=0, roi=roi, **fields)
            writer.write(conn, int(1.0 * 1e9), bytes(ser(msg, info_t)))


def scenario(hw: bool, n: int = 6) -> tuple[list, dict[float, int]]:
    """Messages of ``n`` depth frames at 10 Hz; RGB 4 ms after, except frame 3 (40 ms: dropped).

    Frame 1's RGB also gets a decoy 30 ms before the depth, to test nearest-in-time.
    Returns the messages and the depth time -> frame index map.
    """
    msgs = []
    times = {}
    topic = HW_DEPTH_TOPIC if hw else SW_DEPTH_TOPIC
    for i in range(n):
        rgb, depth, _ = frame(i)
        t = 100.0 + 0.1 * i
        times[round(t, 6)] = i
        if hw:
            d = depth.copy()
            d[d == 0] = np.nan
            msgs.append((topic, t, d, "32FC1"))
        else:
            msgs.append((topic, t, np.round(depth * 1000).astype(np.uint16), "16UC1"))
        dt = 0.04 if i == 3 else 0.004
        msgs.append((RGB_TOPIC, t + dt, rgb[:, :, ::-1].copy() if i % 2 else rgb, "bgr8" if i % 2 else "rgb8"))
        if i == 1:
            msgs.append((RGB_TOPIC, t - 0.03, np.zeros_like(rgb), "rgb8"))
    return msgs, times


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


# --- capture ---------------------------------------------------------------------
def test_capture_without_ros(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(capture, "ros_flavour", lambda: None)
    assert capture.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "rospy" in err and "rclpy" in err and "data.ingest" in err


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
