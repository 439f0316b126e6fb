"""Real-time towel corner detection: grasp points in 3-D from a depth stream, live picture, JSON lines.

``python realtime.py --ckpt CKPT --source SOURCE`` where SOURCE is a folder, ``rosbag:PATH``,
``ros`` or ``camera:N``. Each frame gives one JSON line (stdout or ``--jsonl FILE``); the
picture goes to a window when a display exists, or to ``--video FILE.mp4`` / ``--frames DIR``.
With ``--source ros --publish`` the detections are also published as ROS messages (the
node of utils/live/ros_node.py). The crop, input size and channels come from the checkpoint (``--crop`` and
``--input_size`` read it with another crop box or input size, as main.py's flags do).
``--average N`` runs the detector on the per-pixel median of the last N frames of a still scene
(utils/live/average.py), restarted when the scene moves. SIGINT and SIGTERM end the run after the current frame,
with the summary line.
See docs/realtime.md.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from data.files.errors import DatasetError, UserError
from utils.checkpoint import CheckpointError
from utils.config import Parser, flag_kwargs, str2bool
from utils.heatmaps.peaks import MIN_DISTANCE
from utils.live.average import AVERAGE, RESET_FRAC, RESET_MM, DepthAverager
from utils.live.frames import CAMERA_TIMEOUT, DEPTH_SCALE, MAX_DT
from utils.live.inference import (
    DEFAULT_THRESHOLD,
    DEPTH_WINDOW,
    MAX_CORNERS,
    XTION_INTRINSICS,
    CornerDetector,
    Detection,
    LatencyLog,
    detection_record,
    parse_intrinsics,
)
from utils.optional import MissingPackageError

EXIT_BAD_INPUT = 2
RED, GREEN = (255, 0, 0), (0, 255, 0)


def or_default(kind: type, default):
    """argparse type: ``kind``, with an empty value read as ``default``. The launch files pass ``--flag=$(arg x)``
    with an empty default, so that the default stays here, in the flag, and is not copied into them."""
    def parse(text: str):
        return default if text == "" else kind(text)

    parse.__name__ = kind.__name__  # argparse names it in "invalid int value: 'x'"
    return parse


def build_parser() -> argparse.ArgumentParser:
    # no abbreviated flags; a bad flag is one line (ConfigError), printed by main with exit 2
    ap = Parser(prog="python realtime.py", description=__doc__.split("\n")[0],
                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="trained checkpoint (gives model and preprocessing)")
    ap.add_argument("--source", required=True,
                    help="DIR (dataset or depth images), rosbag:PATH (ROS 1 .bag or ROS 2 folder), ros, "
                         "camera:N (OpenNI2 device) or camera:FILE (depth video)")
    ap.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                    help="a corner's heatmap peak must reach this (targets peak at 1.0)")
    ap.add_argument("--max_corners", type=int, default=MAX_CORNERS, help="at most this many corners per frame")
    ap.add_argument("--min_p", type=float, default=0.0,
                    help="only corners whose calibrated probability (JSON 'p': within 8 px of a corner) reaches "
                         "this; needs a calibrated checkpoint (python -m utils.tools.calibrate)")
    ap.add_argument("--grasp_inset", type=or_default(float, None), default=None, metavar="MM",
                    help="grasp points this far (mm on the table) inside the cloth's tip, along each corner's "
                         "approach direction (JSON grasp_xyz, the PoseArray's positions; tip_xyz is the tip); "
                         "default: where the report's 25 mm tapes put the labels, 17.7 mm (for the shipped "
                         "model, which learned them, the detected point); 0: the tip")
    ap.add_argument("--min_distance", type=float, default=MIN_DISTANCE,
                    help="min distance between corners, crop pixels")
    ap.add_argument("--subpixel", type=str2bool, default=True, metavar="BOOL", nargs="?", const=True,
                    help="refine each corner between the heatmap's grid nodes (False: integer input pixels)")
    ap.add_argument("--input_size", type=int, default=0,
                    help="network input side (default 0: the one the checkpoint was trained at; docs/results.md "
                         "measures the shipped model at 320); applies to --compare too")
    # main.py's --crop (utils/config.py's field: its type and help); not given, the checkpoint's crop, as main.py
    # --train False takes it. Empty is "not given" too: a launch file passes --crop=$(arg crop) with an empty default.
    # (%(default)s, the empty default, keeps argparse from appending "(default: )".)
    crop = flag_kwargs("crop")
    ap.add_argument("--crop", **{**crop, "default": "", "help": crop["help"] + "; applies to --compare too (default: "
                                                                               "the checkpoint's crop%(default)s)"})
    ap.add_argument("--window", type=int, default=DEPTH_WINDOW, help="depth median over a (2W+1)-square window")
    ap.add_argument("--average", type=or_default(int, AVERAGE), default=AVERAGE, metavar="N",
                    help="run on the per-pixel median of the valid depth of the last N frames (a still scene: "
                         "frame-to-frame noise falls about as 1/sqrt(N)), restarted when the scene moves; "
                         "1 = each frame as it is")
    ap.add_argument("--average_reset_mm", type=or_default(float, RESET_MM), default=RESET_MM, metavar="MM",
                    help="--average: a pixel moved when the new frame differs from the window's median there by "
                         "more than this")
    ap.add_argument("--average_reset_frac", type=or_default(float, RESET_FRAC), default=RESET_FRAC, metavar="F",
                    help="--average: the window restarts when more than this fraction of the pixels with a reading "
                         "in both moved (1: only when no pixel has one in both)")
    ap.add_argument("--intrinsics", default=None,
                    help="fx,fy,cx,cy in full-frame pixels (default: the bag's camera_info, else Xtion "
                         + ",".join(str(v) for v in XTION_INTRINSICS) + ")")
    ap.add_argument("--jsonl", default=None, help="write the JSON lines here instead of stdout")
    ap.add_argument("--video", default=None, help="write the pictures as an MP4 video")
    ap.add_argument("--video_fps", type=float, default=10.0, help="frame rate of --video")
    ap.add_argument("--frames", default=None, help="write the pictures as DIR/frame_NNNNNN.png")
    ap.add_argument("--display", choices=("auto", "on", "off"), default="auto",
                    help="window with the picture (auto: when a display exists); q quits")
    ap.add_argument("--compare", default=None, help="second checkpoint, overlaid in green (first in red)")
    ap.add_argument("--backend", choices=("torch", "onnx"), default="torch", help="inference engine")
    ap.add_argument("--onnx", default=None, help="ONNX model for --backend onnx (python -m utils.live.export)")
    ap.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                    help="torch backend: on the CPU the fused fast path (models/fused.py) in bf16 where the CPU has "
                         "native bf16, else fp32; fp16/bf16 autocast on CUDA")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                    help="torch backend device (auto: CUDA when present)")
    ap.add_argument("--compile", action="store_true",
                    help="torch backend: torch.compile the folded model (first frame slow, then about 1.5x faster)")
    ap.add_argument("--max_frames", type=int, default=0, help="stop after N frames (0 = whole source)")
    ap.add_argument("--depth_topic", default=None,
                    help="depth topic (default: bags hw_registered then sw_registered/image_rect_raw; ros "
                         "/camera/depth_registered/image_raw, openni2_launch with depth_registration:=true)")
    ap.add_argument("--rgb_topic", default=None,
                    help="RGB topic (default: bags /camera/rgb/image_rect_color; ros /camera/rgb/image_raw; "
                         "ros 'none' subscribes to no RGB)")
    ros = ap.add_argument_group("ROS node (--source ros)")
    ros.add_argument("--publish", action="store_true",
                     help="publish PoseArray, JSON String, MarkerArray and annotated Image per frame")
    ros.add_argument("--info_topic", default=None,
                     help="camera_info topic giving the intrinsics (default: the depth topic's, e.g. "
                          "/camera/depth_registered/camera_info)")
    ros.add_argument("--camera_timeout", type=float, default=CAMERA_TIMEOUT,
                     help="warn after this many seconds without a depth image (0 = never)")
    ros.add_argument("--node_name", default="towel_corners", help="ROS node name")
    ros.add_argument("--poses_topic", default="towel_corners/poses", help="geometry_msgs/PoseArray of grasp points")
    ros.add_argument("--json_topic", default="towel_corners/json", help="std_msgs/String: the frame's JSON line")
    ros.add_argument("--markers_topic", default="towel_corners/markers",
                     help="visualization_msgs/MarkerArray: spheres and labels for rviz")
    ros.add_argument("--image_topic", default="towel_corners/image",
                     help="sensor_msgs/Image: heatmap | picture with the corners (rendered only when subscribed)")
    ap.add_argument("--max_dt", type=float, default=MAX_DT, help="max depth-RGB time gap, s")
    ap.add_argument("--every", type=int, default=1, help="bags: keep every K-th frame")
    ap.add_argument("--depth_scale", type=float, default=DEPTH_SCALE, help="camera:FILE: metres per grey level")
    return ap


# --- pictures -------------------------------------------------------------------------
def _base(det: Detection) -> np.ndarray:
    from utils.visualize import gray

    prep = det.prepared
    return prep.rgb.copy() if prep.rgb is not None else gray(prep.depth01)


def _circles(img: np.ndarray, det: Detection, color: tuple[int, int, int]) -> None:
    from data.files.opencv import cv2

    for c in det.corners:
        cv2.circle(img, (int(round(c.crop_rc[1])), int(round(c.crop_rc[0]))), 8, color, 2)


def draw_detection(det: Detection, other: Detection | None = None, caption: str = "") -> np.ndarray:
    """heatmap | RGB (or depth) with corners. With ``other``: heatmaps in red/green, circles likewise."""
    from data.files.opencv import cv2
    from utils.visualize import afmhot, draw_peaks

    # absolute scale (targets peak at 1): a frame without a towel should look dark, not be stretched
    heat = np.clip(det.heat_in_crop(), 0, 1)
    if other is None:
        hm = afmhot(heat)
        pts = np.array([c.crop_rc for c in det.corners]).reshape(-1, 2)
        view = draw_peaks(_base(det), pts)
        for c in det.corners:  # the approach as an arrow into the corner, the calibrated probability beside it
            if c.approach_deg is not None:
                t = math.radians(c.approach_deg)
                tip = (int(round(c.crop_rc[1])), int(round(c.crop_rc[0])))
                tail = (int(round(c.crop_rc[1] + 22 * math.cos(t))), int(round(c.crop_rc[0] - 22 * math.sin(t))))
                cv2.arrowedLine(view, tail, tip, (0, 255, 255), 1, cv2.LINE_AA, tipLength=0.3)
            if c.p is not None:
                org = (int(round(c.crop_rc[1])) + 7, int(round(c.crop_rc[0])) - 5)
                cv2.putText(view, f"{c.p:.2f}", org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    else:
        heat_b = np.clip(other.heat_in_crop(), 0, 1)
        hm = (np.stack([heat, heat_b, np.zeros_like(heat)], axis=-1) * 255).astype(np.uint8)
        view = _base(det)
        _circles(view, det, RED)
        _circles(view, other, GREEN)
    sep = np.full((hm.shape[0], 4, 3), 255, dtype=np.uint8)
    pic = np.ascontiguousarray(np.concatenate([hm, sep, view], axis=1))
    if caption:
        cv2.putText(pic, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return pic


def display_available() -> bool:
    """A window can open: OpenCV has a GUI backend and (on Linux) a display is set."""
    from data.files.opencv import cv2

    if re.search(r"GUI:\s+NONE", cv2.getBuildInformation()):
        return False
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    return True


class Outputs:
    """Where each picture goes: window, MP4 video, PNG frames."""

    def __init__(self, window: bool, video: str | None, video_fps: float, frames: str | None):
        self.window, self.video_path, self.fps = window, video, video_fps
        self.frames_dir = Path(frames) if frames else None
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.writer = None
        self.size: tuple[int, int] | None = None
        self.count = 0

    @property
    def wanted(self) -> bool:
        return self.window or self.video_path is not None or self.frames_dir is not None

    def put(self, pic_rgb: np.ndarray) -> bool:
        """Write/show one picture; False when the user pressed q."""
        from data.files.opencv import cv2

        bgr = cv2.cvtColor(pic_rgb, cv2.COLOR_RGB2BGR)
        if self.size is None:
            self.size = (bgr.shape[1], bgr.shape[0])
        elif (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = cv2.resize(bgr, self.size)  # a video needs one frame size
        if self.video_path is not None:
            if self.writer is None:
                Path(self.video_path).parent.mkdir(parents=True, exist_ok=True)
                self.writer = cv2.VideoWriter(self.video_path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self.size)
                if not self.writer.isOpened():
                    raise OSError(f"{self.video_path}: OpenCV cannot write an MP4 video here")
            self.writer.write(bgr)
        if self.frames_dir is not None:
            path = self.frames_dir / f"frame_{self.count:06d}.png"
            if not cv2.imwrite(str(path), bgr):
                raise OSError(f"{path}: could not write the picture")
        self.count += 1
        if self.window:
            cv2.imshow("corners (q quits)", bgr)
            if (cv2.waitKey(1) & 0xFF) == ord("q"):
                return False
        return True

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
        if self.window:
            from data.files.opencv import cv2

            cv2.destroyAllWindows()


# --- main -------------------------------------------------------------------------------
def check_args(args: argparse.Namespace) -> None:
    """One line naming the flag for a value out of range (NaN and infinity included)."""
    rules = [("threshold", args.threshold > 0, "must be greater than 0"),
             ("max_corners", args.max_corners >= 1, "must be at least 1"),
             ("min_p", 0 <= args.min_p <= 1, "must be in [0, 1]"),
             ("grasp_inset", args.grasp_inset is None or args.grasp_inset >= 0, "must be 0 (the tip) or more"),
             ("window", args.window >= 0, "must be 0 or more"),
             ("average", args.average >= 1, "must be at least 1 (1 = no averaging)"),
             ("average_reset_mm", args.average_reset_mm > 0, "must be greater than 0"),
             ("average_reset_frac", 0 <= args.average_reset_frac <= 1, "must be in [0, 1]"),
             ("min_distance", args.min_distance > 0, "must be greater than 0"),
             ("video_fps", args.video_fps > 0, "must be greater than 0"),
             ("max_dt", args.max_dt > 0, "must be greater than 0"),
             ("every", args.every >= 1, "must be at least 1"),
             ("max_frames", args.max_frames >= 0, "must be 0 (all) or more"),
             ("depth_scale", args.depth_scale > 0, "must be greater than 0")]
    for name, ok, what in rules:
        v = getattr(args, name)
        if isinstance(v, float) and not math.isfinite(v):
            raise UserError(f"--{name} {v}: must be a finite number")
        if not ok:
            raise UserError(f"--{name} {v}: {what}")


class StopSignal:
    """SIGINT / SIGTERM set ``signum``: the run ends after the current frame; a second one interrupts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.old: dict = {}

    def __call__(self, signum: int, _frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.signal(s, self) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)


ROS_STATE: list = []  # the running ROS source, for `kill -USR2` (at most one)


def print_ros_state(*_: object) -> None:
    """The SIGUSR2 handler: the ROS source's state() lines on stderr, ending with "ros state end"."""
    from data.capture.ros_client import write_state

    write_state(lambda: ROS_STATE[0].state() if ROS_STATE else ["no ROS source"])


def install_diagnostic_signals() -> None:
    """``kill -USR1 PID``: every thread's stack on stderr; ``kill -USR2 PID``: the ROS state, per topic (what
    rospy received, and what reached the node's callbacks). Both leave the node running. For a process of its own:
    called by this script's ``__main__`` and by roslaunch's entry (utils/ros_launch/towel_corners_node, which
    imports this module), not by main(), which tests and other programs call in their own process."""
    if threading.current_thread() is threading.main_thread():
        faulthandler.register(signal.SIGUSR1, all_threads=True)
        signal.signal(signal.SIGUSR2, print_ros_state)


def run(args: argparse.Namespace) -> int:
    try:
        with StopSignal() as stop:
            return _run(args, stop)
    finally:
        ROS_STATE.clear()  # its client is shut down


def _run(args: argparse.Namespace, stop: StopSignal) -> int:
    from utils.live.sources import open_source

    intr = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    check_args(args)
    if args.publish and args.source != "ros":
        raise UserError("--publish needs --source ros (it publishes into a running ROS system)")
    if args.display == "on" and not display_available():
        raise UserError("--display on, but no display is available (OpenCV without GUI or no $DISPLAY); "
                         "use --video FILE.mp4 or --frames DIR")
    kw = {"threshold": args.threshold, "max_corners": args.max_corners, "min_distance": args.min_distance,
          "subpixel": args.subpixel, "window": args.window, "min_p": args.min_p, "grasp_inset_mm": args.grasp_inset}
    det = CornerDetector.from_checkpoint(args.ckpt, backend=args.backend, onnx_path=args.onnx,
                                         precision=args.precision, device=args.device,
                                         compile=args.compile, input_size=args.input_size, crop=args.crop, **kw)
    det_b = None
    if args.compare:
        # the comparison model runs on torch (an ONNX file of its own would need a second --onnx)
        det_b = CornerDetector.from_checkpoint(args.compare, precision=args.precision if args.backend == "torch"
                                               else "fp32", device=args.device, input_size=args.input_size,
                                               crop=args.crop, **kw)
        if det_b.spec != det.spec:
            print(f"note: {args.compare} was trained with other preprocessing ({det_b.spec}); each model gets "
                  f"its own input", file=sys.stderr)
    ros_kw = {}
    if args.source == "ros":
        ros_kw = {"info_topic": args.info_topic, "camera_timeout": args.camera_timeout,
                  "node_name": args.node_name, "argv": args.ros_argv, "should_stop": lambda: stop.requested}
    src = open_source(args.source, depth_topic=args.depth_topic, rgb_topic=args.rgb_topic, max_dt=args.max_dt,
                      every=args.every, depth_scale=args.depth_scale, **ros_kw)
    publisher = None
    if args.source == "ros":
        ROS_STATE[:] = [src]
        try:
            client = src.start()
        except InterruptedError:  # a signal while waiting for the ROS master
            print(LatencyLog().summary(0.0) + "; " + src.summary(), file=sys.stdout if args.jsonl else sys.stderr)
            return 128 + (stop.signum or signal.SIGINT)
        if args.publish:
            from utils.live.ros_node import DetectionPublisher

            publisher = DetectionPublisher(client, {"poses": args.poses_topic, "json": args.json_topic,
                                                    "markers": args.markers_topic, "image": args.image_topic},
                                           render=lambda d, caption: draw_detection(d, None, caption))
    window = args.display == "on" or (args.display == "auto" and display_available())
    outs = Outputs(window, args.video, args.video_fps, args.frames)
    jsonl = open(args.jsonl, "w", encoding="utf-8") if args.jsonl else sys.stdout  # noqa: SIM115
    summary_to = sys.stdout if args.jsonl else sys.stderr  # keep stdout pure JSON lines
    print(f"{src.description}; model {det.name} ({args.backend}, input {det.spec.input_size} px, "
          f"{det.spec.channels}, crop {det.spec.crop or 'none'}); threshold {args.threshold}", file=sys.stderr)
    log, log_b = LatencyLog(), LatencyLog()
    averager = DepthAverager(args.average, args.average_reset_mm, args.average_reset_frac)
    n = 0
    t0 = time.perf_counter()
    interrupted = False
    try:
        for frame in src:
            if stop.requested or (args.max_frames and n >= args.max_frames):
                break
            for d in (det, det_b):
                if d is not None:
                    d.intrinsics = intr or src.intrinsics or XTION_INTRINSICS  # ROS camera_info may come late
            ta = time.perf_counter()
            depth, used = averager.add(frame.depth_m)  # --average 1: frame.depth_m itself
            ta = time.perf_counter() - ta
            res = det.detect(depth, frame.rgb)
            res.timings["preprocess"] += ta  # averaging prepares the input too: the stages still add up to the total
            log.add(res.timings)
            rec = detection_record(n, frame.t, res.corners, frames_averaged=used, table_normal=res.table_normal)
            res_b = None
            if det_b is not None:
                res_b = det_b.detect(depth, frame.rgb)
                res_b.timings["preprocess"] += ta
                log_b.add(res_b.timings)
                rec["compare_corners"] = [c.as_dict() for c in res_b.corners]
            caption = f"frame {n}  {sum(res.timings.values()) * 1000:.0f} ms  {len(res.corners)} corners"
            if args.average > 1:
                caption += f"  median of {used}"
            if publisher is not None:
                publisher.publish(frame, res, rec, caption)
            jsonl.write(json.dumps(rec) + "\n")
            jsonl.flush()
            n += 1
            if outs.wanted:
                if not outs.put(draw_detection(res, res_b, caption)):
                    break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        wall = time.perf_counter() - t0
        src.close()
        outs.close()
        if jsonl is not sys.stdout:
            jsonl.close()
    if det_b is not None:
        print(f"compare {det_b.name}: " + log_b.summary(wall), file=summary_to)
    extra = [x.summary() for x in (src, publisher, averager if args.average > 1 else None) if hasattr(x, "summary")]
    print("; ".join([log.summary(wall), *extra]), file=summary_to, flush=True)
    if stop.requested:
        return 128 + stop.signum
    return 130 if interrupted else 0


def main(argv: list[str] | None = None) -> int:
    from data.capture.ros_client import strip_ros_args

    full = sys.argv if argv is None else ["realtime.py", *argv]
    # roslaunch and ros2 launch append remappings and --ros-args: those are for the ROS client, not for argparse
    try:
        args = build_parser().parse_args(strip_ros_args(full[1:]))  # a bad value is a ConfigError: one line
        args.ros_argv = full
        return run(args)
    except (DatasetError, CheckpointError, ValueError, OSError, MissingPackageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    install_diagnostic_signals()
    code = main()
    # Everything is written and closed by now. Leave without the interpreter's teardown, which takes up to a
    # second with torch loaded: roslaunch and systemd wait for this exit after their SIGINT / SIGTERM.
    import logging

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
