"""Corner detection on single frames for live use: preprocessing, torch/ONNX network, peaks, 3-D points.

:class:`CornerDetector` turns one depth frame (full 480x640 or already cropped) into
ranked corners in the crop and full frame, with a median depth and a pinhole 3-D
point each. The preprocessing is the dataset's own (crop, normalise, channels, trim,
letterbox), read from the checkpoint's stored configuration.

``python -m utils.tools.latency --bench`` (formerly ``python -m utils.live.inference --bench``, which still
forwards there) measures latency per frame for each precision and backend (the README's table).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from data.files.camera import XTION_INTRINSICS
from data.files.errors import DatasetError, UserError
from data.samples.letterbox import Letterbox
from data.samples.preprocess import HEIGHT_NORMS, HEIGHT_RANGE_M, PreprocessSpec, preprocess
from utils.heatmaps.approach import APPROACH_RADIUS, MIN_HEIGHT_M, approach_angles
from utils.heatmaps.peaks import MIN_DISTANCE, find_peaks_torch
from utils.heatmaps.subpixel import refine_peaks
from utils.heatmaps.tip import LABEL_TAPE_MM, centroid_inset_mm, checkpoint_tape_mm
from utils.live.grasp import approach_vector, table_normal
from utils.metrics.calibration import probability

DEFAULT_THRESHOLD = 0.3  # of the target gaussians' 1.0 peak
MAX_CORNERS = 4  # a towel's
DEPTH_WINDOW = 2  # a corner's depth: the median over a (2W+1)-square window
STAGES = ("preprocess", "network", "peaks")

Network = Callable[[torch.Tensor], torch.Tensor]  # (B, C, S, S) input -> (B, 1, S, S) heatmap


InputSpec = PreprocessSpec  # the preprocessing a checkpoint was trained with: one class, data/samples/preprocess.py


@dataclass
class Prepared:
    """One frame ready for the network, with what is needed to read its output."""

    x: torch.Tensor  # (1, C, S, S) float32
    geom: Letterbox
    depth_m: np.ndarray  # cropped and trimmed, metres, 0 = none
    depth01: np.ndarray  # what the network saw (before channels), HxW in [0, 1]
    rgb: np.ndarray | None  # cropped and trimmed uint8 RGB


@dataclass
class Corner:
    score: float
    crop_rc: tuple[float, float]
    frame_rc: tuple[float, float]
    depth_m: float | None
    xyz_m: tuple[float, float, float] | None
    p: float | None = None  # calibrated probability of a corner within 8 px (None: the checkpoint has no calibration)
    approach_deg: float | None = None  # outward direction in the image (data/samples/angles.py); None: unknown
    approach_xyz: tuple[float, float, float] | None = None  # the same on the table, unit vector, camera frame
    # the cloth's tip (the peak moved out by the inset of the labels the checkpoint learned) and the grasp point
    # (the tip moved in by --grasp_inset), both along approach_xyz, camera frame, metres; without an approach
    # direction: no tip, and the grasp point is the detected point
    tip_xyz: tuple[float, float, float] | None = None
    grasp_xyz: tuple[float, float, float] | None = None

    @property
    def grasp_point(self) -> tuple[float, float, float] | None:
        """Where to grasp: ``grasp_xyz``, or the detected point where none was set."""
        return self.grasp_xyz if self.grasp_xyz is not None else self.xyz_m

    def as_dict(self) -> dict:
        r = _round_to
        return {"score": r(self.score, 4), "crop_rc": [r(v, 2) for v in self.crop_rc],
                "frame_rc": [r(v, 2) for v in self.frame_rc],
                "depth_m": None if self.depth_m is None else r(self.depth_m, 4),
                "xyz_m": None if self.xyz_m is None else [r(v, 4) for v in self.xyz_m],
                "p": None if self.p is None else r(self.p, 3),
                "approach_deg": None if self.approach_deg is None else r(self.approach_deg, 1),
                "approach_xyz": None if self.approach_xyz is None else [r(v, 4) for v in self.approach_xyz],
                "tip_xyz": None if self.tip_xyz is None else [r(v, 4) for v in self.tip_xyz],
                "grasp_xyz": None if self.grasp_xyz is None else [r(v, 4) for v in self.grasp_xyz]}


@dataclass
class Detection:
    corners: list[Corner]
    heat: torch.Tensor  # (S, S) last-stack heatmap in the input frame, float32
    prepared: Prepared
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    table_normal: tuple[float, float, float] | None = None  # unit, camera frame, into the table (utils/live/grasp.py)

    def heat_in_crop(self) -> np.ndarray:
        """The heatmap resized to the cropped frame (for pictures)."""
        from utils.visualize import heatmap_to_image_frame

        return heatmap_to_image_frame(self.heat.cpu().numpy(), self.prepared.geom, self.prepared.depth_m.shape)


def _round_to(v: float, nd: int) -> float:
    return float(round(float(v), nd))


# --- pure functions -------------------------------------------------------------------
def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """``fx,fy,cx,cy`` (pixels) -> tuple; fx and fy must be positive."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise UserError(f"--intrinsics expects fx,fy,cx,cy (4 numbers, fx and fy > 0), got {text!r}")
    return vals  # type: ignore[return-value]


def window_median_depth(depth_m: np.ndarray, rc: Sequence[float], radius: int = DEPTH_WINDOW) -> float | None:
    """Median of the valid (finite, > 0) depth in the (2r+1)-square window at ``rc``; None if none.

    The window is clamped to the image on every side: a window partly outside keeps its part
    inside, one wholly outside (or a non-finite ``rc``) has no depth. Both ends are clamped, so a
    negative end never wraps round as a Python slice would.
    """
    h, w = depth_m.shape[:2]
    if not (math.isfinite(rc[0]) and math.isfinite(rc[1])):
        return None
    r, c = int(round(rc[0])), int(round(rc[1]))
    r0, r1 = min(max(r - radius, 0), h), min(max(r + radius + 1, 0), h)
    c0, c1 = min(max(c - radius, 0), w), min(max(c + radius + 1, 0), w)
    if r0 >= r1 or c0 >= c1:
        return None
    win = depth_m[r0:r1, c0:c1]
    vals = win[np.isfinite(win) & (win > 0)]
    return float(np.median(vals)) if vals.size else None


def image_box(geom: Letterbox, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """First and last input-frame (row, col) of the image part of the letterboxed input, as letterbox() places it."""
    first = np.array([geom.off_row, geom.off_col], dtype=np.float64)
    return first, first + np.array([round(shape[0] * geom.scale), round(shape[1] * geom.scale)]) - 1


def on_image(pk: np.ndarray, geom: Letterbox, shape: tuple[int, int]) -> np.ndarray:
    """Flags of the input-frame peaks that lie on the image part of the letterboxed input, not its padding."""
    pk = np.asarray(pk).reshape(-1, 2)
    first, last = image_box(geom, shape)
    return ((pk >= first) & (pk < last + 1)).all(axis=1)


def backproject(frame_rc: Sequence[float], z: float, intrinsics: Sequence[float]) -> tuple[float, float, float]:
    """Pinhole camera-frame point (x right, y down, z forward, metres) of pixel (row, col) at depth z."""
    fx, fy, cx, cy = intrinsics
    return ((frame_rc[1] - cx) * z / fx, (frame_rc[0] - cy) * z / fy, z)


def detection_record(frame: int, t: float, corners: Sequence[Corner], frames_averaged: int = 1,
                     table_normal: Sequence[float] | None = None) -> dict:
    """One JSON line of the real-time output (schema in docs/realtime.md). ``frames_averaged`` is there without
    ``--average`` too (1), so that every consumer reads one schema."""
    return {"frame": int(frame), "t": _round_to(t, 6), "frames_averaged": int(frames_averaged),
            "table_normal": None if table_normal is None else [_round_to(v, 4) for v in table_normal],
            "corners": [c.as_dict() for c in corners]}


def percentile_ms(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q) * 1000.0) if len(values) else math.nan


# --- preprocessing -----------------------------------------------------------------
def prepare(depth_m: np.ndarray, rgb: np.ndarray | None, spec: InputSpec) -> Prepared:
    """Crop, normalise, build channels, trim and letterbox one frame: :func:`data.samples.preprocess.preprocess`,
    the dataset's own path, with a batch axis."""
    p = preprocess(depth_m, spec, rgb=rgb)
    return Prepared(x=p.x[None], geom=p.geom, depth_m=p.depth_m, depth01=p.depth01, rgb=p.rgb)


# --- networks ------------------------------------------------------------------------
def torch_network(model: torch.nn.Module, precision: str, device: torch.device, compile: bool = False) -> Network:
    """Callable running the last stack of ``model`` under inference mode and autocast.

    bf16 and fp32 on the CPU run the eager fast path instead (``models.fused.FusedHourglass``: BatchNorm
    folded, oneDNN-fused convolutions, fp32 heads; bf16 only where the CPU's oneDNN has a bf16 path).
    ``compile``: the folded model through ``torch.compile``
    (``utils.runtime.compiled_inference``); the first frame then takes tens of seconds.
    """
    from models.folding import inference_kwargs
    from utils.runtime import autocast, compiled_inference, memory_format

    if compile:
        fast = compiled_inference(model, precision, device)
        return lambda x: fast(x)[-1].float()
    from models import fused
    from models.hourglass import StackedHourglass

    dtype = {"bf16": torch.bfloat16, "fp32": torch.float32}.get(precision)
    if dtype is not None and device.type == "cpu" and isinstance(model, StackedHourglass) and fused.available(dtype):
        # the eager fast path: BatchNorm folded, oneDNN-fused convolutions, channels_last, fp32 heads; in fp32
        # (CPUs without native bf16) it is the same function as the model to fp32 rounding, and at 495 on an AVX2
        # EPYC as fast as --compile (results/benchmark-epyc-avx2.md: 637 ms; the plain model 922 ms)
        net = fused.FusedHourglass(model.eval(), dtype)
        return lambda x: net(x)[-1]
    mem = memory_format(precision, device)
    model = model.eval().to(device).to(memory_format=mem)
    kw = inference_kwargs(model)

    def run(x: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), autocast(precision, device):
            out = model(x.to(device, non_blocking=True).contiguous(memory_format=mem), **kw)[-1]
        return out.float()

    return run


def weights_fingerprint(model: torch.nn.Module) -> str:
    """SHA-256 of what a model computes with: its parameters and BatchNorm statistics (names, shapes, values
    rounded to float16), i.e. which weights an ONNX export was made from. The rounding makes a checkpoint
    shipped in float16 (``utils.tools.ship --fp16``) match the export of its float32 source; the step counter
    BatchNorm keeps (``num_batches_tracked``) is left out, as inference never reads it."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        if name.endswith("num_batches_tracked"):
            continue
        t = t.detach().cpu()
        h.update(f"{name}:{tuple(t.shape)}:".encode())
        h.update((t.half() if t.is_floating_point() else t).contiguous().numpy().tobytes())
    return h.hexdigest()


def onnx_network(path: str | Path, spec: InputSpec, threads: int = 0, weights: str | None = None,
                 ckpt: str | Path | None = None) -> Network:
    """Callable running an exported model with onnxruntime; its input must fit ``spec``.

    ``weights`` (a :func:`weights_fingerprint`): the checkpoint's weights, refused when the export records others.
    """
    from utils.optional import require

    ort = require("onnxruntime", "--backend onnx")

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: ONNX model not found (export one with python -m utils.live.export)")
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        sess = ort.InferenceSession(str(path), opts, providers=_ort_providers(ort))
    except Exception as e:  # onnxruntime raises its own exception types for bad files
        raise DatasetError(f"{path}: not a loadable ONNX model ({type(e).__name__}: {e})") from e
    inp = sess.get_inputs()[0]
    want = [spec.in_channels, spec.input_size, spec.input_size]
    if list(inp.shape[1:]) != want:
        raise DatasetError(f"{path}: ONNX input is {inp.shape}, but the checkpoint's preprocessing gives "
                           f"[batch, {', '.join(map(str, want))}]; export it from this checkpoint "
                           f"(python -m utils.live.export, with the same --input_size)")
    meta = sess.get_modelmeta().custom_metadata_map
    if weights is not None and meta.get("weights_sha256", weights) != weights:  # exports before it have none
        raise DatasetError(f"{path}: exported from other weights ({meta.get('source_checkpoint', '?')}) than "
                           f"{ckpt or 'the checkpoint'}; export it from this checkpoint (python -m utils.live.export)")
    name, out_name = inp.name, sess.get_outputs()[0].name

    def run(x: torch.Tensor) -> torch.Tensor:
        y = sess.run([out_name], {name: np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)})[0]
        return torch.from_numpy(y)

    return run


def _ort_providers(ort) -> list[str]:
    have = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in have]


def load_checkpoint_model(ckpt: str | Path, input_size: int = 0, crop: str = "") -> tuple[torch.nn.Module, InputSpec]:
    """Model with the checkpoint's weights and the preprocessing stored with it.

    ``input_size`` > 0 runs the network at that input instead of the one it was trained at (the hourglass is
    fully convolutional; docs/results.md measures what a larger input gives). ``crop`` (``--crop``'s text:
    ``top,left,height,width`` or ``none``; empty: the checkpoint's) crops the frames with another box. Both are
    checked as ``main.py --train False`` checks them: as given, then with what the checkpoint stores."""
    from utils.builders import load_for_inference
    from utils.config import DATA_KEYS, MODEL_KEYS, Config, validate_config

    cfg = Config.of(train=False)  # an inference: the training-only checks must not judge the size
    given = set()
    if input_size:
        cfg.set("input_size", int(input_size))
        given.add("input_size")
    if crop:
        cfg.set("crop", str(crop))
        given.add("crop")
    if given:
        validate_config(cfg)  # the flags as given (main.py's parse_config): a ConfigError, one line naming the flag
    model, _ = load_for_inference(str(ckpt), cfg, given)
    # what the checkpoint brought (a stored crop that no frame fits): one line naming the checkpoint, as in
    # main.py's evaluation (utils.training.evaluate.load_evaluator)
    validate_config(cfg, {k: f"from {ckpt}" for k in (*MODEL_KEYS, *DATA_KEYS) if k not in given})
    return model, InputSpec.from_data_config(cfg.data_config())


def choose_precision(precision: str, device: torch.device, warn: bool = True) -> str:
    """Resolve ``auto``; bf16 on a CPU without native bf16 falls back to fp32 (it would be slower)."""
    from utils.runtime import bf16_is_emulated, resolve_precision

    p = resolve_precision(precision, device)
    if bf16_is_emulated(p, device):
        if warn:
            print("warning: this CPU has no native bf16 (AVX512-BF16/AMX); using fp32", file=sys.stderr)
        return "fp32"
    return p


def grasp_points(xyz, approach_xyz, label_inset_m: float, grasp_inset_m: float):
    """(tip, grasp point) of a detected point: out along the approach direction by the learned labels' inset,
    then back in by the grasp inset (metres on the table); (None, the point) without a direction."""
    if xyz is None:
        return None, None
    if approach_xyz is None:  # nowhere to move along; a model of the tips found the tip itself
        return (tuple(float(v) for v in xyz) if label_inset_m == 0 else None), tuple(float(v) for v in xyz)
    tip = tuple(float(x + label_inset_m * d) for x, d in zip(xyz, approach_xyz))
    if grasp_inset_m == label_inset_m:  # the detected point itself, bit for bit
        return tip, tuple(float(v) for v in xyz)
    return tip, tuple(float(t - grasp_inset_m * d) for t, d in zip(tip, approach_xyz))


# --- the detector ----------------------------------------------------------------------
class CornerDetector:
    """Frame -> ranked corners. ``net`` is the test seam: any (B,C,S,S) -> (B,1,S,S) callable."""

    def __init__(self, spec: InputSpec, net: Network, *, threshold: float = DEFAULT_THRESHOLD,
                 max_corners: int = MAX_CORNERS, min_distance: float = MIN_DISTANCE, subpixel: bool = True,
                 intrinsics: Sequence[float] = XTION_INTRINSICS, window: int = DEPTH_WINDOW,
                 device: torch.device | None = None, name: str = "model", calibration: dict | None = None,
                 min_p: float = 0.0, label_tape_mm: float = LABEL_TAPE_MM, grasp_inset_mm: float | None = None):
        if min_p > 0 and calibration is None:
            raise UserError(f"--min_p {min_p}: {name} has no peak calibration (python -m utils.tools.calibrate "
                            f"adds one)")
        self.calibration, self.min_p = calibration, float(min_p)
        # the peaks sit this far inside the tips (the labels it learned); grasp points this far, by default where
        # the report's tapes put the labels (for a model of such labels, the detected points themselves)
        self.label_inset_m = centroid_inset_mm(label_tape_mm) / 1000.0
        self.grasp_inset_m = (centroid_inset_mm(LABEL_TAPE_MM) if grasp_inset_mm is None
                              else float(grasp_inset_mm)) / 1000.0
        self.spec, self.net = spec, net
        self.threshold, self.max_corners, self.min_distance = float(threshold), int(max_corners), float(min_distance)
        self.subpixel = bool(subpixel)
        self.intrinsics = tuple(float(v) for v in intrinsics)
        self.window = int(window)
        self.device = device or torch.device("cpu")
        self.name = name

    @classmethod
    def from_checkpoint(cls, ckpt: str | Path, *, backend: str = "torch", onnx_path: str | Path | None = None,
                        precision: str = "fp32", device: str = "cpu", compile: bool = False,
                        input_size: int = 0, crop: str = "", **kw) -> CornerDetector:
        """Detector from a checkpoint (torch) or a checkpoint plus its ONNX export (onnx).

        ``compile`` (torch backend): ``torch.compile`` the folded model; a slow first frame, faster after.
        ``input_size`` > 0: the network input instead of the checkpoint's (an ONNX export must have it too).
        ``crop``: ``--crop``'s text, the frames' crop box instead of the checkpoint's (empty: the checkpoint's).
        """
        from utils.runtime import pick_device

        dev = pick_device(device)
        model, spec = load_checkpoint_model(ckpt, input_size, crop)
        if backend == "torch":
            net = torch_network(model, choose_precision(precision, dev), dev, compile=compile)
        elif backend == "onnx":
            if compile:
                raise UserError("--compile applies to --backend torch")
            if onnx_path is None:
                raise UserError("--backend onnx needs --onnx MODEL.onnx (python -m utils.live.export makes one)")
            if precision not in ("auto", "fp32"):
                raise UserError(f"--precision {precision} applies to --backend torch; the ONNX model runs in fp32")
            net = onnx_network(onnx_path, spec, weights=weights_fingerprint(model), ckpt=ckpt)
            dev = torch.device("cpu")
        else:
            raise ValueError(f"unknown backend {backend!r}; choose torch or onnx")
        from utils.checkpoint import read_checkpoint

        stored = read_checkpoint(ckpt)
        return cls(spec, net, device=dev, name=str(ckpt), calibration=stored.get("calibration"),
                   label_tape_mm=checkpoint_tape_mm(stored.get("data_config") or {}), **kw)  # the path as given

    def peaks(self, heat: torch.Tensor, geom: Letterbox, shape: tuple[int, int] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Ranked peaks reaching ``threshold`` (max-pool NMS on the tensor), in the input frame.

        With ``shape`` (the cropped image's rows and columns), peaks on the letterbox padding are
        dropped before the best ``max_corners`` are taken: the padding is no part of the crop. With
        ``subpixel`` the positions are refined between the heatmap's grid nodes (float, else int).
        """
        none = np.zeros((0, 2), dtype=np.float64 if self.subpixel else np.int64), np.zeros(0, dtype=np.float32)
        top = float(heat.max())
        if not math.isfinite(top) or top < self.threshold or top <= 0:
            return none
        # find_peaks_torch thresholds relative to the maximum; this makes it the absolute --threshold
        (pk, vals), = find_peaks_torch(heat[None, None], self.min_distance * geom.scale, self.threshold / top)
        if shape is not None:
            keep = on_image(pk, geom, shape)
            pk, vals = pk[keep], vals[keep]
        pk, vals = pk[:self.max_corners], vals[:self.max_corners]
        if self.subpixel:
            pk = refine_peaks(heat.reshape(heat.shape[-2:]).cpu().numpy(), pk)
            if shape is not None:  # a refined peak stays on the image part, as its integer pixel was
                pk = np.clip(pk, *image_box(geom, shape))
        return pk, vals

    def corners_from_peaks(self, pk: np.ndarray, vals: np.ndarray, prep: Prepared
                           ) -> tuple[list[Corner], tuple[float, float, float] | None]:
        """Crop/frame coordinates, window-median depth, 3-D point, probability and approach of each input-frame
        peak, and the frame's table normal (None when no corner has an approach direction).

        A peak on the letterbox padding is dropped (it would be a point outside the crop); the others
        are clamped to the crop's pixel range (a peak on the image's outermost input pixel can map up
        to half a pixel past the last crop pixel), so every corner lies in the crop.
        """
        out = []
        off = self.spec.offset
        h, w = prep.depth_m.shape[:2]
        keep = on_image(pk, prep.geom, (h, w))
        # the features are those of the ranked peaks as evaluation saw them, so p is taken before any is dropped
        probs = (probability(self.calibration, np.asarray(vals, dtype=np.float64)) if self.calibration is not None
                 else np.full(len(vals), np.nan))
        at = np.asarray(pk, dtype=np.float64).reshape(-1, 2)[keep]
        normal = None
        if self.spec.depth and self.spec.depth_norm in HEIGHT_NORMS:  # channel 0 is the height above the table
            angles = approach_angles(prep.x[0, 0].float().cpu().numpy(), at, APPROACH_RADIUS * prep.geom.scale,
                                     MIN_HEIGHT_M / HEIGHT_RANGE_M)
            if np.isfinite(angles).any():
                normal = table_normal(prep.depth_m, prep.depth01 > MIN_HEIGHT_M / HEIGHT_RANGE_M, self.intrinsics,
                                      off)
        else:
            angles = np.full(len(at), np.nan)

        for rc, v, p, a in zip(prep.geom.to_image(np.asarray(pk).reshape(-1, 2)[keep]), np.asarray(vals)[keep],
                               probs[keep], angles):
            if self.calibration is not None and p < self.min_p:
                continue
            crop_rc = (min(max(float(rc[0]), 0.0), h - 1.0), min(max(float(rc[1]), 0.0), w - 1.0))
            frame_rc = (crop_rc[0] + off[0], crop_rc[1] + off[1])
            z = window_median_depth(prep.depth_m, crop_rc, self.window)
            if z is not None:
                z = _round_to(z, 4)  # rounded first so that xyz_m[2] == depth_m exactly in the output
            xyz = None if z is None else backproject(frame_rc, z, self.intrinsics)
            a3 = None
            if np.isfinite(a) and xyz is not None and normal is not None:
                vec = approach_vector(float(a), frame_rc, xyz, normal, self.intrinsics)
                a3 = None if vec is None else tuple(float(x) for x in vec)
            tip, grasp = grasp_points(xyz, a3, self.label_inset_m, self.grasp_inset_m)
            out.append(Corner(float(v), crop_rc, frame_rc, z, xyz, None if self.calibration is None else float(p),
                              float(a) if np.isfinite(a) else None, a3, tip, grasp))
        return out, None if normal is None else tuple(float(v) for v in normal)

    def detect(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> Detection:
        """Run one frame; ``timings`` holds seconds spent in preprocessing, network and peaks."""
        t0 = time.perf_counter()
        prep = prepare(depth_m, rgb, self.spec)
        t1 = time.perf_counter()
        heat = self.net(prep.x)
        if heat.device.type == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        heat = heat.detach().float().reshape(heat.shape[-2:])
        pk, vals = self.peaks(heat, prep.geom, prep.depth_m.shape[:2])
        corners, normal = self.corners_from_peaks(pk, vals, prep)
        t3 = time.perf_counter()
        return Detection(corners, heat, prep, {"preprocess": t1 - t0, "network": t2 - t1, "peaks": t3 - t2},
                         normal)


class LatencyLog:
    """Per-stage latencies of processed frames; the final summary line."""

    def __init__(self) -> None:
        self.stages: dict[str, list[float]] = {s: [] for s in (*STAGES, "total")}

    def add(self, timings: dict[str, float]) -> None:
        for s in STAGES:
            self.stages[s].append(timings.get(s, 0.0))
        self.stages["total"].append(sum(timings.get(s, 0.0) for s in STAGES))

    @property
    def frames(self) -> int:
        return len(self.stages["total"])

    def summary(self, wall_s: float) -> str:
        parts = [f"{self.frames} frames"]
        for s, v in self.stages.items():
            parts.append(f"{s} p50 {percentile_ms(v, 50):.1f} ms p95 {percentile_ms(v, 95):.1f} ms")
        fps = self.frames / wall_s if wall_s > 0 else 0.0
        return "; ".join(parts) + f"; {fps:.1f} fps"


if __name__ == "__main__":
    # the latency benchmark moved to utils/tools/latency.py; ``python -m utils.live.inference --bench`` still runs it
    # (by module name, not by import: utils.tools.latency imports this module)
    import runpy

    runpy.run_module("utils.tools.latency", run_name="__main__", alter_sys=True)
