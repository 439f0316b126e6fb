"""Read Xtion depth/RGB frames from ROS 1 and ROS 2 bags without a ROS install.

Uses the pure-Python ``rosbags`` library to read ``.bag`` files and ROS 2 bag
folders (sqlite3 ``.db3`` or ``.mcap``), and numpy to decode ``sensor_msgs/Image``
(no cv_bridge). Shared by ``data.capture.ingest`` and the real-time detector.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data.files.errors import DatasetError
from data.files.images import depth_to_metres

HW_DEPTH_TOPIC = "/camera/depth_registered/hw_registered/image_rect_raw"  # 32FC1 metres, NaN = none
SW_DEPTH_TOPIC = "/camera/depth_registered/sw_registered/image_rect_raw"  # 16UC1 millimetres, 0 = none
DEPTH_TOPICS = (HW_DEPTH_TOPIC, SW_DEPTH_TOPIC)  # tried in this order when no topic is named
RGB_TOPIC = "/camera/rgb/image_rect_color"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"

# encoding -> (numpy dtype of one channel, channels)
ENCODINGS: dict[str, tuple[str, int]] = {
    "16UC1": ("u2", 1), "mono16": ("u2", 1),
    "32FC1": ("f4", 1),
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "8UC3": ("u1", 3),
}


def decode_image(msg: Any) -> np.ndarray:
    """Decode a ``sensor_msgs/Image`` into a native-endian numpy array.

    Depth encodings give HxW (uint16 for 16UC1/mono16, float32 for 32FC1);
    colour encodings give HxWx3 uint8 **RGB** (bgr8/bgra8 are reordered, alpha
    dropped); mono8 gives HxW uint8. Row padding (``step``) and big-endian data
    are handled.
    """
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise DatasetError(f"unsupported image encoding {enc!r}; supported: {', '.join(ENCODINGS)}")
    kind, channels = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(kind).itemsize
    row_bytes = w * channels * item
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if h <= 0 or w <= 0:
        raise DatasetError(f"{enc} image has empty size {h}x{w}")
    if step < row_bytes:
        raise DatasetError(f"{enc} image {h}x{w}: step {step} is below the row size {row_bytes}")
    # The last row may legally omit its padding, so only h-1 full steps are required.
    if data.size < step * (h - 1) + row_bytes:
        raise DatasetError(f"{enc} image {h}x{w}: {data.size} data bytes, expected {step * h}")
    if data.size < step * h:
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row_bytes]
    order = ">" if (int(msg.is_bigendian) and item > 1) else "<"
    arr = np.ascontiguousarray(rows).view(np.dtype(order + kind)).reshape(h, w, channels)
    arr = arr.astype(np.dtype(kind).newbyteorder("="), copy=False)
    if channels == 1:
        return np.ascontiguousarray(arr[:, :, 0])
    if enc.startswith("bgr"):
        arr = arr[:, :, 2::-1]
    return np.ascontiguousarray(arr[:, :, :3])


@dataclass
class BagFrame:
    """One depth frame from a bag with the RGB frame nearest in time (if any)."""

    t: float  # depth stamp, seconds
    depth_m: np.ndarray  # float32 metres, 0 = no reading, full frame
    depth_raw: np.ndarray  # as decoded: uint16 mm or float32 m
    rgb: np.ndarray | None  # uint8 HxWx3 RGB, or None when the bag has no RGB topic
    encoding: str  # depth encoding, e.g. "32FC1"
    rgb_t: float | None = None  # RGB stamp, seconds
    index: int = 0  # position among the pairs kept (before --every)


def open_reader(path: str | Path) -> OpenedBag:
    """A ROS 1 ``.bag`` or ROS 2 bag folder / file, to open with ``with``: a ``rosbags`` AnyReader inside.

    A damaged or foreign file (rosbags' own errors, at opening or while reading) is a one-line DatasetError.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: bag not found")
    shown = path
    if path.is_file() and path.suffix in (".db3", ".mcap"):
        path = path.parent  # ROS 2 bags are folders holding metadata.yaml and the storage file
    # ROS 2 bags may lack message definitions; the default store supplies sensor_msgs.
    return OpenedBag(shown, AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)))


def _bag_error(path: Path, exc: BaseException) -> DatasetError | None:
    """A DatasetError for an exception that rosbags raised while parsing ``path``; None for any other.

    rosbags signals a damaged file with its own error types, and with asserts, struct errors and the like
    from its parsers: what counts is where it was raised (inside rosbags), not its type.
    """
    if not isinstance(exc, Exception):
        return None  # KeyboardInterrupt, SystemExit: never a property of the file
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    if tb is None or f"{os.sep}rosbags{os.sep}" not in tb.tb_frame.f_code.co_filename:
        return None
    why = " ".join(str(exc).split()) or type(exc).__name__
    return DatasetError(f"{path}: cannot read the bag ({why})")


class OpenedBag:
    """``with open_reader(p) as reader``: opens the reader, closes it, and names the bag in its errors."""

    def __init__(self, path: Path, reader: Any):
        self.path, self.reader = path, reader

    def __enter__(self) -> Any:
        try:
            self.reader.open()
        except Exception as e:
            err = _bag_error(self.path, e)
            if err is None:
                raise
            raise err from e
        return self.reader

    def __exit__(self, _type, exc, _tb) -> bool:
        self.reader.close()
        err = _bag_error(self.path, exc) if exc is not None else None
        if err is not None:
            raise err from exc
        return False


def _sensor_or_bag_time(msg: Any, bag_ns: int) -> float:
    """Header stamp in seconds (sensor time, what synchronises cameras); bag time if unset."""
    try:
        st = msg.header.stamp
        sec, nsec = int(st.sec), int(st.nanosec)
    except AttributeError:
        return bag_ns * 1e-9
    if sec == 0 and nsec == 0:
        return bag_ns * 1e-9
    return sec + nsec * 1e-9


def _topics(reader: Any) -> dict[str, str]:
    return {c.topic: c.msgtype for c in reader.connections}


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"


def choose_topics(topics: dict[str, str], depth_topic: str | None, rgb_topic: str | None,
                  where: str = "<bag>") -> tuple[str, str | None]:
    """Depth and RGB topics to read; the RGB one is None when defaulted and absent."""
    if depth_topic is None:
        found = [t for t in DEPTH_TOPICS if t in topics]
        if not found:
            raise DatasetError(f"{where}: none of the depth topics {', '.join(DEPTH_TOPICS)} is in the bag; "
                               f"its topics: {_describe(topics)} (name one with --depth_topic)")
        depth_topic = found[0]
    elif depth_topic not in topics:
        raise DatasetError(f"{where}: depth topic {depth_topic} is not in the bag; its topics: {_describe(topics)}")
    if rgb_topic is None:
        rgb_topic = RGB_TOPIC if RGB_TOPIC in topics else None
    elif rgb_topic not in topics:
        raise DatasetError(f"{where}: RGB topic {rgb_topic} is not in the bag; its topics: {_describe(topics)}")
    for t in (depth_topic, rgb_topic):
        if t is not None and topics[t] != IMAGE_TYPE:
            raise DatasetError(f"{where}: topic {t} has type {topics[t]}, expected {IMAGE_TYPE}")
    return depth_topic, rgb_topic


def iter_bag_frames(path: str | Path, depth_topic: str | None = None, rgb_topic: str | None = None,
                    max_dt: float = 1 / 60, every: int = 1,
                    stats: dict[str, int] | None = None) -> Iterator[BagFrame]:
    """Yield depth frames paired with the nearest-in-time RGB frame, in bag order.

    Pairs more than ``max_dt`` seconds apart are dropped; of the rest every
    ``every``-th is kept. With no RGB topic in the bag (and none named) every
    depth frame is yielded with ``rgb=None``. ``stats``, if given, receives the
    counts ``depth``, ``rgb``, ``paired``, ``dropped`` and ``yielded``.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    st = stats if stats is not None else {}
    st.update(depth=0, rgb=0, paired=0, dropped=0, yielded=0)
    with open_reader(path) as reader:
        dtopic, ctopic = choose_topics(_topics(reader), depth_topic, rgb_topic, str(path))
        conns = [c for c in reader.connections if c.topic in (dtopic, ctopic)]
        # Streaming nearest-neighbour pairing: messages come in bag order, so a depth
        # frame's nearest RGB frame is the last one before it or the first one after
        # it. Depth frames wait (undecoded) only until the next RGB frame arrives.
        prev_rgb: tuple[float, Any] | None = None
        pending: list[tuple[float, Any]] = []

        def emit(dt_msg: tuple[float, Any], rgb: tuple[float, Any] | None) -> Iterator[BagFrame]:
            td, dmsg = dt_msg
            if ctopic is not None and (rgb is None or abs(rgb[0] - td) > max_dt):
                st["dropped"] += 1
                return
            k = st["paired"]
            st["paired"] += 1
            if k % every:
                return
            raw = decode_image(dmsg)
            if raw.ndim != 2 or raw.dtype not in (np.uint16, np.float32):
                raise DatasetError(f"{path}: depth topic {dtopic} has encoding {dmsg.encoding}, "
                                   f"expected 16UC1 or 32FC1")
            colour = None
            if rgb is not None:
                colour = decode_image(rgb[1])
                if colour.ndim == 2:
                    colour = np.repeat(colour[:, :, None], 3, axis=2)
                if colour.dtype != np.uint8:
                    raise DatasetError(f"{path}: RGB topic {ctopic} has encoding {rgb[1].encoding}, "
                                       f"expected rgb8 or bgr8")
                if colour.shape[:2] != raw.shape:
                    raise DatasetError(f"{path}: RGB frame {colour.shape[:2]} and depth frame {raw.shape} "
                                       f"differ in size; is the depth registered to the RGB camera?")
            st["yielded"] += 1
            yield BagFrame(t=td, depth_m=depth_to_metres(raw, f"{path}:{dtopic}"), depth_raw=raw,
                           rgb=colour, encoding=str(dmsg.encoding),
                           rgb_t=None if rgb is None else rgb[0], index=k)

        for conn, bag_ns, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            t = _sensor_or_bag_time(msg, bag_ns)
            if conn.topic == dtopic:
                st["depth"] += 1
                if ctopic is None:
                    yield from emit((t, msg), None)
                else:
                    pending.append((t, msg))
                continue
            st["rgb"] += 1
            for item in pending:
                best = (t, msg)
                if prev_rgb is not None and abs(prev_rgb[0] - item[0]) <= abs(t - item[0]):
                    best = prev_rgb
                yield from emit(item, best)
            pending = []
            prev_rgb = (t, msg)
        for item in pending:
            yield from emit(item, prev_rgb)


def read_camera_info(path: str | Path, topic: str | None = None) -> tuple[float, float, float, float] | None:
    """Intrinsics (fx, fy, cx, cy) from the first ``sensor_msgs/CameraInfo`` message, or None.

    With no ``topic``, an RGB camera_info topic is preferred (the depth is
    registered to the RGB camera), then any other camera_info topic.
    """
    with open_reader(path) as reader:
        infos = [c for c in reader.connections if c.msgtype == CAMERA_INFO_TYPE
                 and (topic is None or c.topic == topic)]
        if not infos:
            return None
        infos.sort(key=lambda c: (0 if "rgb" in c.topic else 1, c.topic))
        for conn, _, data in reader.messages(connections=[infos[0]]):
            msg = reader.deserialize(data, conn.msgtype)
            k = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, dtype=float).ravel()
            if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
                return None
            return float(k[0]), float(k[4]), float(k[2]), float(k[5])
    return None
