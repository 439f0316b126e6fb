"""Replay a folder of depth (+ RGB) images as a live Xtion on ROS topics, with camera_info.

``python -m utils.live.ros_replay DIR [--rate 30] [--loop]`` publishes every frame of DIR
(any folder ``realtime.py --source DIR`` reads) on the topics that openni2_launch uses,
stamped with the node's clock, so that ``realtime.py --source ros`` can be tried (and
its latency measured) without a camera. uint16 depth files go out as ``16UC1``
millimetres (what the Xtion's driver publishes), float files as ``32FC1`` metres; RGB as
``rgb8``. The tests drive :class:`CameraPublisher` directly.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from data.capture.ros_client import RosClient, connect, ros_flavour, strip_ros_args

FRAME_ID = "camera_rgb_optical_frame"  # openni2_launch's frame of registered depth


def load_folder(path: str | Path) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(name, raw depth as stored: uint16 mm or float32 m, RGB or None) of every frame of a folder."""
    from data.files.images import read_raw_array, read_rgb
    from utils.live.sources import FolderSource

    out = []
    for stem, dpath, cpath in FolderSource(path).items:
        raw = read_raw_array(dpath)
        raw = raw if raw.dtype == np.uint16 else np.nan_to_num(raw.astype(np.float32), nan=0.0)
        out.append((stem, raw, read_rgb(cpath, crop=None) if cpath is not None else None))
    return out


class CameraPublisher:
    """Publishes depth, RGB and camera_info messages the way an Xtion's driver does."""

    def __init__(self, client: RosClient, depth_topic: str, rgb_topic: str | None, info_topic: str,
                 intrinsics: Sequence[float], frame_id: str = FRAME_ID, latch_info: bool = True):
        s = client.sensor_msgs
        self.client, self.frame_id, self.intrinsics = client, frame_id, tuple(float(v) for v in intrinsics)
        self.pub_depth = client.publisher(depth_topic, s.Image, queue=30)
        self.pub_rgb = client.publisher(rgb_topic, s.Image, queue=30) if rgb_topic else None
        self.pub_info = client.publisher(info_topic, s.CameraInfo, queue=30, latch=latch_info)
        self.seq = 0

    def header(self, stamp: float) -> Any:
        h = self.client.std_msgs.Header()
        h.stamp, h.frame_id = self.client.stamp(stamp), self.frame_id
        if hasattr(h, "seq"):
            h.seq = self.seq
        return h

    def image(self, arr: np.ndarray, stamp: float) -> Any:
        arr = np.ascontiguousarray(arr)
        enc = {np.dtype(np.uint16): "16UC1", np.dtype(np.float32): "32FC1", np.dtype(np.uint8): "rgb8"}[arr.dtype]
        if arr.dtype == np.uint8 and arr.ndim != 3:
            raise ValueError("RGB images must be HxWx3")
        msg = self.client.sensor_msgs.Image()
        msg.header = self.header(stamp)
        msg.height, msg.width, msg.encoding = int(arr.shape[0]), int(arr.shape[1]), enc
        msg.is_bigendian = 0
        msg.step = int(arr.strides[0])
        self.client.set_bytes(msg, arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes())
        return msg

    def camera_info(self, shape: tuple[int, int], stamp: float) -> Any:
        fx, fy, cx, cy = self.intrinsics
        msg = self.client.sensor_msgs.CameraInfo()
        msg.header = self.header(stamp)
        msg.height, msg.width = int(shape[0]), int(shape[1])
        msg.distortion_model = "plumb_bob"
        k, p = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        if hasattr(msg, "k"):  # ROS 2 field names
            msg.k, msg.p, msg.d = k, p, [0.0] * 5
        else:
            msg.K, msg.P, msg.D = k, p, [0.0] * 5
        return msg

    def publish(self, depth_raw: np.ndarray, rgb: np.ndarray | None = None, stamp: float | None = None) -> float:
        """camera_info, then RGB (when given), then depth, all with one stamp (default: now); returns it."""
        stamp = self.client.now() if stamp is None else float(stamp)
        self.pub_info.publish(self.camera_info(depth_raw.shape[:2], stamp))
        if rgb is not None and self.pub_rgb is not None:
            self.pub_rgb.publish(self.image(rgb, stamp))
        self.pub_depth.publish(self.image(depth_raw, stamp))
        self.seq += 1
        return stamp


def main(argv: list[str] | None = None) -> int:
    from utils.live.inference import XTION_INTRINSICS, parse_intrinsics
    from utils.live.ros_node import DEPTH_TOPIC, RGB_TOPIC, info_topic_for

    ap = argparse.ArgumentParser(prog="python -m utils.live.ros_replay", description=__doc__.split("\n")[0])
    ap.add_argument("folder", help="folder of depth (+ RGB) images, e.g. data/val_dataset")
    ap.add_argument("--rate", type=float, default=30.0, help="frames per second")
    ap.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    ap.add_argument("--count", type=int, default=0, help="stop after N frames (0 = the folder once, or forever)")
    ap.add_argument("--depth_topic", default=DEPTH_TOPIC)
    ap.add_argument("--rgb_topic", default=RGB_TOPIC, help="'none': publish no RGB")
    ap.add_argument("--info_topic", default=None, help="default: the depth topic's camera_info")
    ap.add_argument("--intrinsics", default=",".join(str(v) for v in XTION_INTRINSICS), help="fx,fy,cx,cy")
    ap.add_argument("--frame_id", default=FRAME_ID)
    ap.add_argument("--wait", action="store_true", help="start when the depth topic has a subscriber")
    full = sys.argv if argv is None else ["ros_replay", *argv]
    args = ap.parse_args(strip_ros_args(full[1:]))
    flavour = ros_flavour()
    if flavour is None:
        print("error: neither rospy (ROS 1) nor rclpy (ROS 2) is importable", file=sys.stderr)
        return 2
    frames = load_folder(args.folder)
    client = connect(flavour, "towel_corners_replay", full)
    rgb_topic = None if args.rgb_topic.lower() == "none" else args.rgb_topic
    cam = CameraPublisher(client, args.depth_topic, rgb_topic, args.info_topic or info_topic_for(args.depth_topic),
                          parse_intrinsics(args.intrinsics), args.frame_id)
    while args.wait and not client.has_subscribers(cam.pub_depth):
        time.sleep(0.05)  # polls a condition: a subscriber has connected
    print(f"replaying {len(frames)} frames of {args.folder} at {args.rate:g} Hz on {args.depth_topic}", flush=True)
    n, period, t_next = 0, 1.0 / args.rate, time.monotonic()
    try:
        while True:
            for _name, raw, rgb in frames:
                cam.publish(raw, rgb)
                n += 1
                if args.count and n >= args.count:
                    raise StopIteration
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))  # the camera's frame clock
            if not (args.loop or args.count):
                break
    except (StopIteration, KeyboardInterrupt):
        pass
    finally:
        client.shutdown()
    print(f"published {n} frames", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
