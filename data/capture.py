"""Live capture from an Xtion under ROS 1 (rospy) or ROS 2 (rclpy).

``python -m data.capture --out DIR`` subscribes to the registered depth and the
RGB topics and, each time Enter is pressed, saves the latest synchronized pair
as ``imageN_rgb.png`` + ``imageN_depth.tif`` with an ``imageN_annotated.png``
preview, numbering after the highest N already in DIR (never overwriting).
Turn the folder into samples with ``python -m data.ingest DIR --out data/``.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from data.annotate import annotate_rgb, draw_preview
from data.format import (
    COLORS,
    DEFAULT_CROP,
    CropBox,
    crop_frame,
    depth_to_metres,
    write_depth_tif,
    write_rgb_png,
)
from data.rosbag_io import HW_DEPTH_TOPIC, RGB_TOPIC, decode_image

NO_ROS = ("data.capture needs ROS: neither rospy (ROS 1) nor rclpy (ROS 2) is importable. Source your ROS "
          "setup (e.g. `source /opt/ros/humble/setup.bash`) and retry, or record a bag with `rosbag record` / "
          "`ros2 bag record` and run `python -m data.ingest BAG --out DIR`.")
CAPTURE_FILE = re.compile(r"^image(\d+)(?:_[a-z]+)?\.[a-z0-9]+$", re.IGNORECASE)


def ros_flavour() -> str | None:
    """``"rospy"``, ``"rclpy"`` or None, by what is importable (rospy first, as the original used it)."""
    for name in ("rospy", "rclpy"):
        try:
            if importlib.util.find_spec(name) is not None:
                return name
        except (ImportError, ValueError):
            continue
    return None


def next_index(out: Path) -> int:
    """One past the highest N of any ``imageN*`` file in ``out`` (0 for an empty folder)."""
    ns = [int(m.group(1)) for p in out.iterdir() if (m := CAPTURE_FILE.match(p.name))] if out.is_dir() else []
    return max(ns, default=-1) + 1


def _stamp(msg: Any) -> float:
    st = msg.header.stamp
    nsec = getattr(st, "nanosec", None)
    if nsec is None:  # rospy Time has secs/nsecs
        return float(st.secs) + float(st.nsecs) * 1e-9
    return float(st.sec) + float(nsec) * 1e-9


class CaptureSession:
    """Keeps the latest depth and RGB messages and saves a pair on request (ROS-independent)."""

    def __init__(self, out: Path, max_dt: float = 1 / 60, crop: CropBox | None = DEFAULT_CROP) -> None:
        self.out, self.max_dt, self.crop = out, max_dt, crop
        self.out.mkdir(parents=True, exist_ok=True)
        self.lock = threading.Lock()
        self.depth: Any = None
        self.rgb: Any = None

    def on_depth(self, msg: Any) -> None:
        with self.lock:
            self.depth = msg

    def on_rgb(self, msg: Any) -> None:
        with self.lock:
            self.rgb = msg

    def save(self) -> str:
        """Save the current pair; return a one-line report of what happened."""
        with self.lock:
            dmsg, cmsg = self.depth, self.rgb
        if dmsg is None or cmsg is None:
            return "no frames yet on " + ("depth" if dmsg is None else "RGB") + " topic; not saved"
        dt = abs(_stamp(dmsg) - _stamp(cmsg))
        if dt > self.max_dt:
            return f"depth and RGB are {dt * 1000:.1f} ms apart (> {self.max_dt * 1000:.1f} ms); not saved, retry"
        raw = decode_image(dmsg)
        rgb = decode_image(cmsg)
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[:, :, None], 3, axis=2)
        n = next_index(self.out)  # recomputed each time: another process may have written meanwhile
        write_depth_tif(self.out / f"image{n}_depth.tif", depth_to_metres(raw),
                        fmt="float" if raw.dtype == np.float32 else "uint16")
        write_rgb_png(self.out / f"image{n}_rgb.png", rgb)
        view = crop_frame(rgb, self.crop, "capture")
        corners = annotate_rgb(view)
        write_rgb_png(self.out / f"image{n}_annotated.png", draw_preview(view, corners))
        found = [c for c, p in zip(COLORS, corners) if np.isfinite(p[0])]
        return f"saved image{n} ({len(found)} corners: {', '.join(found) or 'none'})"


def run_ros(flavour: str, session: CaptureSession, depth_topic: str, rgb_topic: str) -> None:
    """Subscribe with rospy or rclpy and save a pair at each Enter; 'q' + Enter quits."""
    if flavour == "rospy":
        import rospy  # type: ignore[import-not-found]
        from sensor_msgs.msg import Image  # type: ignore[import-not-found]

        rospy.init_node("corner_capture", anonymous=True)
        rospy.Subscriber(depth_topic, Image, session.on_depth, queue_size=1)
        rospy.Subscriber(rgb_topic, Image, session.on_rgb, queue_size=1)
        stop = rospy.signal_shutdown
    else:
        import rclpy  # type: ignore[import-not-found]
        from sensor_msgs.msg import Image  # type: ignore[import-not-found]

        rclpy.init()
        node = rclpy.create_node("corner_capture")
        node.create_subscription(Image, depth_topic, session.on_depth, 1)
        node.create_subscription(Image, rgb_topic, session.on_rgb, 1)
        # rclpy needs a spinning thread; rospy spins its own.
        threading.Thread(target=rclpy.spin, args=(node,), daemon=True).start()

        def stop(_reason: str) -> None:
            rclpy.shutdown()
    print(f"capturing {depth_topic} + {rgb_topic} into {session.out}; Enter saves, q + Enter quits")
    try:
        for line in sys.stdin:
            if line.strip().lower() == "q":
                break
            print(session.save())
    except KeyboardInterrupt:
        pass
    stop("done")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit code 2 when no ROS client library is importable."""
    ap = argparse.ArgumentParser(prog="python -m data.capture", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for imageN_rgb.png / imageN_depth.tif")
    ap.add_argument("--depth_topic", default=HW_DEPTH_TOPIC, help="depth topic (default hw_registered)")
    ap.add_argument("--rgb_topic", default=RGB_TOPIC, help="RGB topic")
    ap.add_argument("--max_dt", type=float, default=1 / 60, help="max depth-RGB time gap in s")
    args = ap.parse_args(argv)
    flavour = ros_flavour()
    if flavour is None:
        print(f"error: {NO_ROS}", file=sys.stderr)
        return 2
    run_ros(flavour, CaptureSession(args.out, args.max_dt), args.depth_topic, args.rgb_topic)
    return 0


if __name__ == "__main__":
    sys.exit(main())
