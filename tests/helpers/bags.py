"""Synthetic camera frames and the ROS 1 / ROS 2 bags holding them (written with rosbags' writers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data.capture.rosbag import HW_DEPTH_TOPIC, RGB_TOPIC, SW_DEPTH_TOPIC
from data.files.crop import DEFAULT_CROP
from tests.helpers.scenes import draw_scene

CROP_OFF = np.array([DEFAULT_CROP.top, DEFAULT_CROP.left], float)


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
