"""Frame sources for the real-time detector: a folder, a ROS bag, live ROS topics, a camera.

Every source yields :class:`Frame` objects in one form: depth in metres (float32,
0 = no reading) as a full 480x640 frame or an already cropped image, and RGB
(uint8 HxWx3) when the source has it. ``open_source(spec)`` parses ``--source``:
``DIR``, ``rosbag:PATH``, ``ros``, ``camera:N`` (OpenNI2 device) or ``camera:FILE``
(a recorded depth video standing in for a camera; grey level x ``depth_scale`` m).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from data.files.errors import DatasetError
from data.files.images import DEPTH_SUFFIXES, depth_to_metres, read_raw_array, read_rgb
from data.files.layout import natural_key
from utils.live.frames import DEPTH_SCALE, MAX_DT, Frame, Source, SourceError

SPLIT_DIRS = ("train_dataset", "val_dataset")
NO_OPENNI = ("camera:N needs OpenCV built with the OpenNI2 backend (this build has none: "
             "cv2.videoio_registry.hasBackend(cv2.CAP_OPENNI2) is False). Build opencv with "
             "-DWITH_OPENNI2=ON, or run the camera driver under ROS and use --source ros, or record a bag "
             "and use --source rosbag:PATH.")


# --- folders ------------------------------------------------------------------------
def folder_items(d: Path) -> list[tuple[str, Path, Path | None]]:
    """(stem, depth file, RGB file or None) of one folder, in natural order.

    Dataset layout: ``imageN.tif`` (depth) + ``imageN.png`` (RGB); capture layout:
    ``imageN_depth.*`` + ``imageN_rgb.png``; a lone ``X.png`` / ``X.tif`` / ``X.npy`` is depth.
    """
    depth: dict[str, Path] = {}
    rgb: dict[str, Path] = {}
    pngs: dict[str, Path] = {}
    for p in d.iterdir():
        if not p.is_file():
            continue
        name, low = p.name, p.name.lower()
        if low.endswith("_rgb.png"):
            rgb[name[:-len("_rgb.png")]] = p
            continue
        suffix = next((s for s in DEPTH_SUFFIXES if low.endswith("_depth" + s)), None)
        if suffix is not None:
            depth[name[:-len("_depth" + suffix)]] = p  # the capture naming wins over a bare name
            continue
        if p.suffix.lower() == ".png":
            pngs[p.stem] = p
        elif p.suffix.lower() in DEPTH_SUFFIXES:
            depth.setdefault(p.stem, p)
    for stem, p in pngs.items():
        if stem in depth:
            rgb.setdefault(stem, p)
        elif not stem.lower().endswith(("_annotated", "_preview")):
            depth[stem] = p  # e.g. a 16-bit PNG depth image
    return [(s, depth[s], rgb.get(s)) for s in sorted(depth, key=natural_key)]


class FolderSource(Source):
    """A dataset (split) folder or a folder of depth images, replayed in natural order."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise SourceError(f"{self.path}: folder not found")
        splits = [self.path / s for s in SPLIT_DIRS if (self.path / s).is_dir()]
        self.items = [it for d in (splits or [self.path]) for it in folder_items(d)]
        if not self.items:
            hint = (" (it looks like a ROS 2 bag: use --source rosbag:PATH)"
                    if (self.path / "metadata.yaml").is_file() else "")
            raise SourceError(f"{self.path}: no depth images (imageN.tif, imageN_depth.png, .npy) found{hint}")
        self.description = f"folder {self.path} ({len(self.items)} frames)"

    def __iter__(self) -> Iterator[Frame]:
        for i, (stem, dpath, cpath) in enumerate(self.items):
            raw = read_raw_array(dpath)
            if raw.ndim == 3 and raw.shape[2] in (3, 4):
                raise SourceError(f"{dpath}: a colour image, not depth (name depth files imageN.tif or "
                                  f"imageN_depth.png)")
            depth = depth_to_metres(raw, dpath)
            rgb = None
            if cpath is not None:
                try:
                    rgb = read_rgb(cpath, crop=None)
                except (DatasetError, OSError) as e:  # the RGB is only for the picture: corners come from depth
                    print(f"warning: {e}; showing depth", file=sys.stderr)
            if rgb is not None and rgb.shape[:2] != depth.shape:
                print(f"warning: {cpath.name}: RGB {rgb.shape[:2]} differs from depth {depth.shape}; "
                      f"showing depth", file=sys.stderr)
                rgb = None
            yield Frame(i, dpath.stat().st_mtime, depth, rgb, stem)


# --- bags ------------------------------------------------------------------------------
class BagSource(Source):
    """A ROS 1 ``.bag`` or ROS 2 bag folder, read with the ingest tool's :mod:`data.capture.rosbag`."""

    def __init__(self, path: str | Path, depth_topic: str | None = None, rgb_topic: str | None = None,
                 max_dt: float = MAX_DT, every: int = 1):
        from data.capture.rosbag import read_camera_info

        self.path = Path(path)
        self.args = (depth_topic, rgb_topic, max_dt, every)
        try:
            self.intrinsics = read_camera_info(self.path)
        except DatasetError:
            raise
        except Exception as e:  # rosbags raises its own types for unreadable bags
            raise SourceError(f"{self.path}: cannot read the bag ({type(e).__name__}: {e})") from e
        self.description = f"bag {self.path}"

    def __iter__(self) -> Iterator[Frame]:
        from data.capture.rosbag import iter_bag_frames

        depth_topic, rgb_topic, max_dt, every = self.args
        for i, f in enumerate(iter_bag_frames(self.path, depth_topic, rgb_topic, max_dt, every)):
            yield Frame(i, f.t, f.depth_m, f.rgb, f"{self.path.name}#{f.index}")


# --- live ROS ------------------------------------------------------------------------
# RosSource lives in utils/live/ros_node.py (with the publisher of --publish); open_source imports it on demand.


# --- cameras -----------------------------------------------------------------------------
def has_openni2() -> bool:
    """Whether this OpenCV build can open OpenNI2 devices (Xtion, Kinect v1)."""
    from data.files.opencv import cv2

    try:
        return bool(cv2.videoio_registry.hasBackend(cv2.CAP_OPENNI2))
    except AttributeError:
        return False


class CameraSource(Source):
    """An OpenCV ``VideoCapture``: an OpenNI2 depth camera, or a depth video standing in for one.

    ``openni`` True reads the registered depth map (uint16 mm) and the BGR image of each
    grab; False reads 8-bit frames of a video whose grey level times ``depth_scale`` is
    depth in metres (0 = no reading). ``cap`` is any object with VideoCapture's methods.
    """

    def __init__(self, cap: Any, openni: bool, name: str, depth_scale: float = DEPTH_SCALE):
        self.cap, self.openni, self.depth_scale = cap, openni, float(depth_scale)
        self.description = f"camera {name}" + (" (OpenNI2)" if openni else " (depth video)")
        self.name = name
        if openni:
            from data.files.opencv import cv2

            focal = float(cap.get(cv2.CAP_PROP_OPENNI_FOCAL_LENGTH) or 0)
            if focal > 0:
                self.intrinsics = (focal, focal, 319.5, 239.5)

    @classmethod
    def open(cls, target: str, depth_scale: float = DEPTH_SCALE) -> CameraSource:
        """``target`` is a device number (OpenNI2) or a video file path."""
        from data.files.opencv import cv2

        if target.isdigit():
            if not has_openni2():
                raise SourceError(NO_OPENNI)
            cap = cv2.VideoCapture(int(target), cv2.CAP_OPENNI2)
            if not cap.isOpened():
                raise SourceError(f"camera:{target}: no OpenNI2 device {target} could be opened "
                                  f"(is the Xtion plugged in and not used by another program?)")
            cap.set(cv2.CAP_PROP_OPENNI_REGISTRATION, 1)  # depth in the RGB camera's pixels
            return cls(cap, True, target, depth_scale)
        if not Path(target).is_file():
            raise SourceError(f"camera:{target}: neither a device number nor a video file")
        cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            raise SourceError(f"camera:{target}: OpenCV cannot open this video file")
        return cls(cap, False, target, depth_scale)

    def __iter__(self) -> Iterator[Frame]:
        from data.files.opencv import cv2

        i = 0
        while True:
            if self.openni:
                if not self.cap.grab():
                    return
                ok, raw = self.cap.retrieve(None, cv2.CAP_OPENNI_DEPTH_MAP)
                if not ok:
                    return
                ok_c, bgr = self.cap.retrieve(None, cv2.CAP_OPENNI_BGR_IMAGE)
                depth = depth_to_metres(np.asarray(raw, dtype=np.uint16), f"camera:{self.name}")
                rgb = np.ascontiguousarray(bgr[:, :, ::-1]) if ok_c and bgr is not None else None
                if rgb is not None and rgb.shape[:2] != depth.shape:
                    rgb = None
            else:
                ok, img = self.cap.read()
                if not ok:
                    return
                grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                depth = grey.astype(np.float32) * self.depth_scale
                rgb = None
            yield Frame(i, time.time(), depth, rgb, f"camera:{self.name}#{i}")
            i += 1

    def close(self) -> None:
        self.cap.release()


# --- parsing --source -------------------------------------------------------------------
def open_source(spec: str, *, depth_topic: str | None = None, rgb_topic: str | None = None,
                max_dt: float = MAX_DT, every: int = 1, depth_scale: float = DEPTH_SCALE, **ros_kw: Any) -> Source:
    """Source from a ``--source`` value (see the module docstring).

    ``ros_kw`` (info_topic, camera_timeout, node_name, argv, should_stop) go to :class:`utils.live.ros_node.RosSource`.
    """
    if spec.startswith("rosbag:"):
        return BagSource(spec[len("rosbag:"):], depth_topic, rgb_topic, max_dt, every)
    if spec == "ros":
        from data.capture import record as capture

        flavour = capture.ros_flavour()
        if flavour is None:
            raise SourceError("--source ros needs ROS: neither rospy (ROS 1) nor rclpy (ROS 2) is importable. "
                              "Source your ROS setup (e.g. `source /opt/ros/humble/setup.bash`) and retry, or "
                              "record a bag and replay it with --source rosbag:PATH.")
        from utils.live.ros_node import RosSource

        return RosSource(flavour, depth_topic, rgb_topic, max_dt, **ros_kw)
    if spec.startswith("camera:"):
        return CameraSource.open(spec[len("camera:"):], depth_scale)
    return FolderSource(spec)
