"""The live ROS node of ``realtime.py --source ros [--publish]``: camera topics in, grasp points out.

:class:`RosSource` subscribes to the depth, RGB and ``camera_info`` topics (rospy or
rclpy, through :mod:`data.capture.ros_client`) and yields the newest depth frame with the RGB
frame nearest to it in time. Frames that arrive while one is being processed replace
each other (the latest wins; the count of those dropped is in the final line); a depth
frame with no RGB within ``max_dt`` is processed without it; a camera that stops gives a
warning every ``camera_timeout`` seconds; waiting blocks on a condition variable.

:class:`DetectionPublisher` publishes each frame's detections: ``geometry_msgs/PoseArray``
(the grasp points, in the depth image's frame and with its stamp), ``std_msgs/String``
(the JSON line of ``realtime.py``), ``visualization_msgs/MarkerArray`` (spheres and labels
for rviz) and ``sensor_msgs/Image`` (the annotated picture, rendered only while someone
subscribes).
"""

from __future__ import annotations

import collections
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from data.capture.ros_client import RosClient, connect, stamp_seconds
from data.files.images import depth_to_metres
from utils.live.frames import CAMERA_TIMEOUT, MAX_DT, Frame, Source
from utils.live.grasp import grasp_orientation
from utils.live.inference import Detection, percentile_ms

# what openni2_launch publishes for an Xtion (`roslaunch openni2_launch openni2.launch depth_registration:=true`)
DEPTH_TOPIC = "/camera/depth_registered/image_raw"  # registered to the RGB camera: 16UC1 mm (or 32FC1 m)
RGB_TOPIC = "/camera/rgb/image_raw"  # rgb8
NODE_NAME = "towel_corners"
OUT_TOPICS = {"poses": "towel_corners/poses", "json": "towel_corners/json", "markers": "towel_corners/markers",
              "image": "towel_corners/image"}  # relative: inside the node's namespace
RANK_COLOURS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 0.0), (0.0, 0.4, 1.0))  # red, green, yellow, blue
SPHERE_M = 0.03
ARROW_M = 0.08  # length of the approach arrow
MARKER_LIFETIME_S = 1.0
WAKE_S = 0.1  # longest wait without looking at the stop flag and the camera timeout
DEPTH_QUEUE = 30  # messages the client library may hold before our callback (about 1 s of a 30 Hz camera)


def info_topic_for(image_topic: str) -> str:
    """The ``camera_info`` topic beside an image topic (image_transport's convention)."""
    return image_topic.rsplit("/", 1)[0] + "/camera_info" if "/" in image_topic else "camera_info"


class FrameSlot:
    """One slot, the latest item wins: ``put`` never blocks, ``take`` waits with a timeout."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.item: Any = None
        self.received = 0
        self.dropped = 0
        self.last_put = time.monotonic()

    def put(self, item: Any) -> None:
        with self.cond:
            if self.item is not None:
                self.dropped += 1  # replaced before it was processed
            self.item = item
            self.received += 1
            self.last_put = time.monotonic()
            self.cond.notify()

    def take(self, timeout: float) -> Any:
        """The newest item, or None after ``timeout`` seconds without one."""
        with self.cond:
            if self.item is None:
                self.cond.wait(timeout)
            item, self.item = self.item, None
            return item


class RosSource(Source):
    """Live depth (+ RGB, + camera_info) topics; see the module docstring."""

    def __init__(self, flavour: str, depth_topic: str | None = None, rgb_topic: str | None = None,
                 max_dt: float = MAX_DT, info_topic: str | None = None, camera_timeout: float = CAMERA_TIMEOUT,
                 node_name: str = NODE_NAME, argv: list[str] | None = None,
                 should_stop: Callable[[], bool] = lambda: False, log: Callable[[str], None] | None = None):
        self.flavour, self.max_dt = flavour, float(max_dt)
        self.depth_topic = depth_topic or DEPTH_TOPIC
        self.rgb_topic = RGB_TOPIC if rgb_topic is None else (rgb_topic if rgb_topic.lower() != "none" else "")
        self.info_topic = info_topic or info_topic_for(self.depth_topic)
        self.camera_timeout = float(camera_timeout)
        self.node_name, self.argv = node_name, argv
        self.should_stop = should_stop
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.slot = FrameSlot()
        self.calls = {"camera_info": 0, "rgb": 0, "depth": 0}  # callback invocations, for state()
        self.rgb: collections.deque = collections.deque(maxlen=8)  # recent RGB messages, for pairing by stamp
        self.lock = threading.Lock()
        self.client: RosClient | None = None
        self.info_size: tuple[int, int] | None = None
        self.description = (f"ROS ({flavour}) {self.depth_topic} + {self.rgb_topic or 'no RGB'}, "
                            f"intrinsics from {self.info_topic}")

    # callbacks (client library threads) ---------------------------------------------------
    def on_depth(self, msg: Any) -> None:
        self.calls["depth"] += 1
        self.slot.put(msg)

    def on_rgb(self, msg: Any) -> None:
        self.calls["rgb"] += 1
        with self.lock:
            self.rgb.append(msg)

    def on_info(self, msg: Any) -> None:
        self.calls["camera_info"] += 1
        k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=float).ravel()
        if k.size != 9 or not (k[0] > 0 and k[4] > 0):
            return
        intr = (float(k[0]), float(k[4]), float(k[2]), float(k[5]))
        if intr != self.intrinsics:
            self.log(f"camera_info from {self.info_topic}: fx {intr[0]:g} fy {intr[1]:g} cx {intr[2]:g} "
                     f"cy {intr[3]:g} ({msg.width}x{msg.height})")
        self.info_size = (int(msg.height), int(msg.width))
        self.intrinsics = intr

    # the node ---------------------------------------------------------------------------
    def start(self) -> RosClient:
        """Start the node (waiting for a ROS 1 master) and subscribe; idempotent."""
        if self.client is None:
            ros1 = {"should_stop": self.should_stop, "log": self.log, "master_warn_s": self.camera_timeout or 2.0}
            c = connect(self.flavour, self.node_name, self.argv, **(ros1 if self.flavour == "rospy" else {}))
            Image, CameraInfo = c.sensor_msgs.Image, c.sensor_msgs.CameraInfo
            c.subscribe(self.info_topic, CameraInfo, self.on_info, queue=1)
            if self.rgb_topic:
                c.subscribe(self.rgb_topic, Image, self.on_rgb, queue=2)
            c.subscribe(self.depth_topic, Image, self.on_depth, queue=DEPTH_QUEUE)
            self.client = c
            self.log(f"node {c.node_name}: waiting for {self.depth_topic}")
        return self.client

    def nearest_rgb(self, t: float) -> Any:
        with self.lock:
            msgs = list(self.rgb)
        best = min(msgs, key=lambda m: abs(stamp_seconds(m.header.stamp) - t), default=None)
        if best is None or abs(stamp_seconds(best.header.stamp) - t) > self.max_dt:
            return None
        return best

    def __iter__(self) -> Iterator[Frame]:
        from data.capture.rosbag import decode_image

        self.start()
        i = 0
        stalled_since: float | None = None
        last_warn = time.monotonic()
        warned_info = False
        while not self.should_stop():
            dmsg = self.slot.take(WAKE_S)
            now = time.monotonic()
            if dmsg is None:
                idle = now - self.slot.last_put
                if self.camera_timeout > 0 and idle >= self.camera_timeout and now - last_warn >= self.camera_timeout:
                    what = "no depth image yet" if self.slot.received == 0 else "no new depth image"
                    self.log(f"warning: {what} on {self.depth_topic} for {idle:.1f} s (is the camera driver "
                             f"running? check `rostopic hz {self.depth_topic}`)")
                    last_warn, stalled_since = now, stalled_since or now
                continue
            if stalled_since is not None:
                self.log(f"depth images on {self.depth_topic} again" if i else
                         f"first depth image on {self.depth_topic}")
                stalled_since = None
            t = stamp_seconds(dmsg.header.stamp)
            depth = depth_to_metres(decode_image(dmsg), self.depth_topic)
            if self.intrinsics is None and not warned_info:
                self.log(f"warning: no camera_info on {self.info_topic} yet; using --intrinsics or the Xtion "
                         f"defaults until one arrives")
                warned_info = True
            elif self.info_size is not None and self.info_size != depth.shape[:2] and not warned_info:
                self.log(f"warning: camera_info on {self.info_topic} is for {self.info_size[1]}x{self.info_size[0]} "
                         f"images, the depth images are {depth.shape[1]}x{depth.shape[0]}")
                warned_info = True
            rgb = None
            cmsg = self.nearest_rgb(t) if self.rgb_topic else None
            if cmsg is not None:
                rgb = decode_image(cmsg)
                rgb = np.repeat(rgb[:, :, None], 3, axis=2) if rgb.ndim == 2 else rgb
            yield Frame(i, t, depth, rgb, f"ros#{i}", header=dmsg.header)
            i += 1

    def state(self) -> list[str]:
        """What the node has received, callback by callback, and what its client library holds per topic."""
        head = "callbacks " + ", ".join(f"{k} {v}" for k, v in self.calls.items())
        return [head] + (self.client.state() if self.client is not None else ["no ROS client yet"])

    def summary(self) -> str:
        pending = 1 if self.slot.item is not None else 0  # arrived during the last frame, never processed
        return f"dropped {self.slot.dropped + pending} of {self.slot.received} received"

    def close(self) -> None:
        if self.client is not None:
            self.client.shutdown()


class DetectionPublisher:
    """Per-frame outputs of the node (see the module docstring); ``latencies`` are stamp-to-PoseArray, s."""

    def __init__(self, client: RosClient, topics: dict[str, str] | None = None,
                 render: Callable[[Detection, str], np.ndarray] | None = None):
        t = {**OUT_TOPICS, **(topics or {})}
        self.topics = t
        self.client, self.render = client, render
        g, s, v, m = client.geometry_msgs, client.sensor_msgs, client.visualization_msgs, client.std_msgs
        self.pub_poses = client.publisher(t["poses"], g.PoseArray, queue=2)
        self.pub_json = client.publisher(t["json"], m.String, queue=2)
        self.pub_markers = client.publisher(t["markers"], v.MarkerArray, queue=2)
        self.pub_image = client.publisher(t["image"], s.Image, queue=1)
        self.latencies: list[float] = []

    def poses(self, header: Any, det: Detection) -> Any:
        g = self.client.geometry_msgs
        msg = g.PoseArray()
        msg.header = header
        for c in det.corners:
            if c.grasp_point is None:
                continue  # no depth reading around the corner: no 3-D grasp point (the JSON has its pixels)
            p = g.Pose()
            p.position.x, p.position.y, p.position.z = (float(v) for v in c.grasp_point)  # --grasp_inset's point
            q = grasp_orientation(c.approach_xyz, det.table_normal)
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = q
            msg.poses.append(p)
        return msg

    def markers(self, header: Any, det: Detection) -> Any:
        v, g = self.client.visualization_msgs, self.client.geometry_msgs
        M = v.Marker
        out = v.MarkerArray()
        clear = M()
        clear.header, clear.ns, clear.action = header, "towel_corners", M.DELETEALL
        out.markers.append(clear)
        life = self.client.duration(MARKER_LIFETIME_S)
        for rank, c in enumerate(det.corners):
            if c.grasp_point is None:
                continue
            colour = RANK_COLOURS[rank] if rank < len(RANK_COLOURS) else (1.0, 1.0, 1.0)
            for kind in (M.SPHERE, M.TEXT_VIEW_FACING):
                mk = M()
                mk.header, mk.ns, mk.action, mk.lifetime = header, "towel_corners", M.ADD, life
                mk.type, mk.id = kind, 2 * rank + (kind == M.TEXT_VIEW_FACING)
                mk.pose.position.x, mk.pose.position.y, mk.pose.position.z = (float(x) for x in c.grasp_point)
                mk.pose.orientation.w = 1.0
                mk.color.r, mk.color.g, mk.color.b, mk.color.a = (*colour, 1.0)
                if kind == M.SPHERE:
                    mk.scale.x = mk.scale.y = mk.scale.z = SPHERE_M
                else:  # the rank and score, just above the sphere (optical frame: -y is up in the image)
                    mk.pose.position.y -= 1.5 * SPHERE_M
                    mk.scale.z = SPHERE_M
                    mk.text = f"{rank + 1}: {c.score:.2f}"
                out.markers.append(mk)
            if c.approach_xyz is not None:  # the gripper's way in: an arrow from outside onto the corner
                mk = M()
                mk.header, mk.ns, mk.action, mk.lifetime = header, "towel_corners", M.ADD, life
                mk.type, mk.id = M.ARROW, 1000 + rank
                tail, head = g.Point(), g.Point()
                start = [x + ARROW_M * d for x, d in zip(c.grasp_point, c.approach_xyz)]
                tail.x, tail.y, tail.z = (float(v) for v in start)
                head.x, head.y, head.z = (float(v) for v in c.grasp_point)
                mk.points = [tail, head]
                mk.pose.orientation.w = 1.0
                mk.scale.x, mk.scale.y, mk.scale.z = SPHERE_M / 3, SPHERE_M / 1.5, SPHERE_M
                mk.color.r, mk.color.g, mk.color.b, mk.color.a = (*colour, 1.0)
                out.markers.append(mk)
        return out

    def image(self, header: Any, pic: np.ndarray) -> Any:
        msg = self.client.sensor_msgs.Image()
        msg.header = header
        msg.height, msg.width = int(pic.shape[0]), int(pic.shape[1])
        msg.encoding, msg.is_bigendian, msg.step = "rgb8", 0, int(pic.shape[1]) * 3
        self.client.set_bytes(msg, np.ascontiguousarray(pic, dtype=np.uint8).tobytes())
        return msg

    def publish(self, frame: Frame, det: Detection, record: dict, caption: str = "") -> float:
        """Publish one frame's messages (the PoseArray first); return stamp-to-PoseArray latency, s."""
        header = frame.header
        self.pub_poses.publish(self.poses(header, det))
        latency = self.client.now() - frame.t
        self.latencies.append(latency)
        self.pub_json.publish(self.client.std_msgs.String(data=json.dumps(record)))
        self.pub_markers.publish(self.markers(header, det))
        if self.render is not None and self.client.has_subscribers(self.pub_image):
            self.pub_image.publish(self.image(header, self.render(det, caption)))
        return latency

    def summary(self) -> str:
        return (f"stamp to PoseArray p50 {percentile_ms(self.latencies, 50):.1f} ms "
                f"p95 {percentile_ms(self.latencies, 95):.1f} ms")
