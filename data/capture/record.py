"""Live capture from an Xtion under ROS 1 (rospy) or ROS 2 (rclpy).

``python -m data.capture --out DIR`` subscribes to the registered depth and the
RGB topics and, each time Enter is pressed, saves the latest synchronized pair
as ``imageN_rgb.png`` + ``imageN_depth.tif`` with an ``imageN_annotated.png``
preview, numbering after the highest N already in DIR (never overwriting).
Turn the folder into samples with ``python -m data.capture.ingest DIR --out data/``.
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from data.capture.annotate import annotate_rgb, draw_preview
from data.capture.rosbag import HW_DEPTH_TOPIC, RGB_TOPIC, decode_image
from data.files.crop import DEFAULT_CROP, CropBox, crop_frame
from data.files.images import depth_to_metres, write_depth_tif, write_rgb_png
from data.files.labels import COLORS
from data.files.layout import highest_sample_number

NO_ROS = ("data.capture.record needs ROS: neither rospy (ROS 1) nor rclpy (ROS 2) is importable. Source your ROS "
          "setup (e.g. `source /opt/ros/humble/setup.bash`) and retry, or record a bag with `rosbag record` / "
          "`ros2 bag record` and run `python -m data.capture.ingest BAG --out DIR`.")


def ros_flavour() -> str | None:
    """``"rospy"``, ``"rclpy"`` or None, by what is importable (see :func:`data.capture.ros_client.ros_flavour`)."""
    from data.capture.ros_client import ros_flavour as find

    return find()


def next_index(out: Path) -> int:
    """One past the highest N of any ``imageN*`` file in ``out`` (0 for an empty folder)."""
    return highest_sample_number(out) + 1


def _header_time(msg: Any) -> float:
    from data.capture.ros_client import stamp_seconds

    return stamp_seconds(msg.header.stamp)


class CaptureSession:
    """Keeps the latest depth and RGB messages and saves a pair on request (ROS-independent)."""

    def __init__(self, out: Path, max_dt: float = 1 / 60, crop: CropBox | None = DEFAULT_CROP) -> None:
        self.out, self.max_dt, self.crop = out, max_dt, crop
        self.out.mkdir(parents=True, exist_ok=True)
        self.lock = threading.Lock()
        self.depth: Any = None
        self.rgb: Any = None
        self.announced = False

    def on_depth(self, msg: Any) -> None:
        self._keep("depth", msg)

    def on_rgb(self, msg: Any) -> None:
        self._keep("rgb", msg)

    def _keep(self, kind: str, msg: Any) -> None:
        """The newest message of a kind; the first of each is announced."""
        with self.lock:
            first = getattr(self, kind) is None
            setattr(self, kind, msg)
        if first:
            self._announce()

    def _announce(self) -> None:
        with self.lock:
            now = self.depth is not None and self.rgb is not None and not self.announced
            self.announced = self.announced or now
        if now:  # once, when the second stream starts: from now on Enter can save
            print("receiving depth and RGB; Enter saves a pair", flush=True)

    def save(self) -> str:
        """Save the current pair; return a one-line report of what happened."""
        with self.lock:
            dmsg, cmsg = self.depth, self.rgb
        if dmsg is None or cmsg is None:
            return "no frames yet on " + ("depth" if dmsg is None else "RGB") + " topic; not saved"
        dt = abs(_header_time(dmsg) - _header_time(cmsg))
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


def run_ros(flavour: str, session: CaptureSession, depth_topic: str, rgb_topic: str,
            argv: list[str] | None = None) -> None:
    """Subscribe with rospy or rclpy (:mod:`data.capture.ros_client`) and save a pair at each Enter; q + Enter,
    end of input, Ctrl-C or SIGTERM quits."""
    import signal

    from data.capture.ros_client import connect

    def terminate(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, terminate)
    client = None
    try:
        client = connect(flavour, "corner_capture", argv,
                         **({"log": lambda s: print(s, file=sys.stderr, flush=True)} if flavour == "rospy" else {}))
        Image = client.sensor_msgs.Image
        client.subscribe(depth_topic, Image, session.on_depth, queue=1)
        client.subscribe(rgb_topic, Image, session.on_rgb, queue=1)
        print(f"capturing {depth_topic} + {rgb_topic} into {session.out}; Enter saves, q + Enter quits", flush=True)
        for line in sys.stdin:
            if line.strip().lower() == "q":
                break
            print(session.save(), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        if client is not None:
            client.shutdown()


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit code 2 when no ROS client library is importable."""
    ap = argparse.ArgumentParser(prog="python -m data.capture", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for imageN_rgb.png / imageN_depth.tif")
    ap.add_argument("--depth_topic", default=HW_DEPTH_TOPIC, help="depth topic (default hw_registered)")
    ap.add_argument("--rgb_topic", default=RGB_TOPIC, help="RGB topic")
    ap.add_argument("--max_dt", type=float, default=1 / 60, help="max depth-RGB time gap in s")
    from data.capture.ros_client import strip_ros_args

    args = ap.parse_args(strip_ros_args(sys.argv[1:] if argv is None else argv))
    flavour = ros_flavour()
    if flavour is None:
        print(f"error: {NO_ROS}", file=sys.stderr)
        return 2
    run_ros(flavour, CaptureSession(args.out, args.max_dt), args.depth_topic, args.rgb_topic,
            argv=None if argv is None else ["data.capture.record", *argv])
    return 0


if __name__ == "__main__":
    sys.exit(main())
