"""The one preprocessing path: frame -> crop -> depth normalisation -> channels -> letterbox -> tensor.

:class:`PreprocessSpec` is what a checkpoint was trained with (its ``data_config``: crop, input size,
channel mode, depth or RGB, depth normalisation); :func:`preprocess` applies it to one frame. The
dataset (training and evaluation), the pictures, the live detector and the ONNX export's input all
come through here, so training and live cannot drift apart. The stages are exposed for the dataset:
:func:`crop_and_normalise` (what ``CornerDataset.load`` returns) and :func:`to_network_input`, with the
training augmentation (``augment``: a callable on the normalised image and its corners) in between.
The inverse maps peaks back: :meth:`Preprocessed.to_crop` (network input -> cropped frame) and
:meth:`PreprocessSpec.to_frame` (cropped frame -> full frame).

This module imports nothing from ``utils/``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from data.files.crop import CANVAS, CropBox, crop_frame
from data.files.errors import DatasetError
from data.samples.channels import input_channels, make_channels
from data.samples.letterbox import Letterbox, letterbox, letterbox_geometry, trim_excess

Augment = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]  # (image, corners) -> same
NO_CORNERS = np.zeros((0, 2))


# --- the specification --------------------------------------------------------------------------
@dataclass(frozen=True)
class PreprocessSpec:
    """The preprocessing a checkpoint was trained with (the keys of its ``data_config`` but ``sigma``)."""

    crop: CropBox | None
    input_size: int = CANVAS
    channels: str = "dec"
    depth: bool = True
    depth_norm: str = "max"

    @classmethod
    def from_data_config(cls, data_config: dict) -> PreprocessSpec:
        """From a checkpoint's ``data_config`` (or ``Config.data_config()``); crop as text or a CropBox."""
        crop = data_config.get("crop")
        return cls(crop=crop if isinstance(crop, CropBox) or crop is None else CropBox.parse(str(crop)),
                   input_size=int(data_config["input_size"]), channels=str(data_config.get("channels", "dec")),
                   depth=bool(data_config.get("depth", True)),
                   depth_norm=str(data_config.get("depth_norm", "max")))

    @property
    def in_channels(self) -> int:
        return input_channels(self.channels) if self.depth else 3

    @property
    def offset(self) -> tuple[int, int]:
        """Crop-frame (0, 0) in full-frame pixels."""
        return (self.crop.top, self.crop.left) if self.crop is not None else (0, 0)

    def to_frame(self, pts: np.ndarray) -> np.ndarray:
        """Cropped-frame (row, col) points -> full-frame pixels."""
        return np.asarray(pts, dtype=np.float64).reshape(-1, 2) + np.array(self.offset, dtype=np.float64)


@dataclass
class Normalised:
    """A cropped frame after normalisation: what the network's channels are built from."""

    image: np.ndarray  # depth in [0, 1] HxW, or RGB HxWx3 float32 in [0, 1] (depth False)
    depth_m: np.ndarray | None  # cropped metres, 0 = none (None: an RGB sample without depth)
    rgb: np.ndarray | None  # cropped uint8 RGB registered to the depth, or None


@dataclass
class Preprocessed:
    """One frame ready for the network, with what is needed to read its output."""

    x: torch.Tensor  # (C, S, S) float32
    geom: Letterbox
    corners: np.ndarray  # (N, 2) in the cropped, trimmed frame (empty when none were given)
    depth01: np.ndarray  # what the network saw before channels, HxW in [0, 1], trimmed
    depth_m: np.ndarray | None  # cropped and trimmed metres
    rgb: np.ndarray | None  # cropped and trimmed uint8 RGB

    @property
    def shape(self) -> tuple[int, int]:
        """Rows and columns of the (trimmed) cropped image the input holds."""
        return self.depth01.shape[:2]

    def to_crop(self, pts: np.ndarray) -> np.ndarray:
        """Network-input (row, col) points -> cropped-frame pixels (the letterbox's inverse)."""
        return self.geom.to_image(pts)


# --- the stages ------------------------------------------------------------------------------
def crop_and_normalise(depth_m: np.ndarray | None, spec: PreprocessSpec, rgb: np.ndarray | None = None
                       ) -> Normalised:
    """Crop the frame (a frame already of the crop's size passes through) and normalise it.

    Depth mode: depth in [0, 1] by ``spec.depth_norm`` (a frame with no valid reading gives zeros).
    RGB mode (``spec.depth`` False): the registered RGB / 255; it must be there.
    """
    depth = None
    if depth_m is not None:
        depth = np.ascontiguousarray(crop_frame(np.asarray(depth_m, dtype=np.float32), spec.crop, "depth frame"))
    rgb_c = None if rgb is None else np.ascontiguousarray(crop_frame(rgb, spec.crop, "RGB frame"))
    if rgb_c is not None and depth is not None and rgb_c.shape[:2] != depth.shape:
        rgb_c = None  # unregistered colour cannot be drawn on, nor fed to the network
    if spec.depth:
        if depth is None:
            raise DatasetError("the checkpoint was trained on depth but no depth frame was given")
        # a frame with no valid reading gives an all-zero input instead of a division by zero
        image = normalise_depth(depth, spec.depth_norm) if depth.max() > 0 else np.zeros_like(depth)
    else:
        if rgb_c is None:
            raise DatasetError("the checkpoint was trained on RGB (depth False) but the source gives no "
                               "registered RGB frame")
        image = rgb_c.astype(np.float32) / 255.0
    return Normalised(image=image, depth_m=depth, rgb=rgb_c)


def to_network_input(image: np.ndarray, corners: np.ndarray | None, spec: PreprocessSpec
                     ) -> tuple[torch.Tensor, Letterbox, np.ndarray, tuple[int, int]]:
    """Channels -> trim -> letterbox -> (C, S, S) tensor; the corners follow (trimmed frame).

    Returns the tensor, the letterbox geometry, the corners and the trimmed image's shape.
    """
    if spec.depth:
        chans = make_channels(image if image.ndim == 2 else image[:, :, 0], spec.channels)
    else:
        chans = image if image.ndim == 3 else image[:, :, None]
    chans, corners = trim_excess(chans, NO_CORNERS if corners is None else corners)
    shape = chans.shape[:2]
    geom = letterbox_geometry(shape, spec.input_size)
    x = letterbox(chans.astype(np.float32), geom)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))), geom, corners, shape


def preprocess(depth_m: np.ndarray | None, spec: PreprocessSpec, *, rgb: np.ndarray | None = None,
               corners: np.ndarray | None = None, augment: Augment | None = None) -> Preprocessed:
    """One frame (full or already cropped; metres, 0 = no reading) -> the network's input.

    ``corners`` (cropped-frame (row, col), NaN = invisible) follow every geometric step; ``augment``
    (training only) runs on the normalised image and its corners, before the channels are built.
    """
    n = crop_and_normalise(depth_m, spec, rgb)
    image = n.image
    if augment is not None:
        image, corners = augment(image, NO_CORNERS if corners is None else corners)
    x, geom, corners, (h, w) = to_network_input(image, corners, spec)
    depth01 = image if image.ndim == 2 else image.mean(axis=2)
    return Preprocessed(x=x, geom=geom, corners=corners, depth01=depth01[:h, :w],
                        depth_m=None if n.depth_m is None else n.depth_m[:h, :w],
                        rgb=None if n.rgb is None else n.rgb[:h, :w])


# --- depth normalisation ---------------------------------------------------------------------
DEPTH_NORMS = ("max", "height", "plane")
HEIGHT_NORMS = ("height", "plane")  # those whose output is the height above the table (approach estimates read it)
HEIGHT_RANGE_M = 0.08  # `height` mode: 0..8 cm above the table fills [0, 1]


def table_plane(depth_m: np.ndarray, step: int = 8, iters: int = 3) -> np.ndarray:
    """Depth of the table plane at every pixel, fitted to the valid readings.

    Least squares on a subsampled grid, refitted on the points that lie on or behind the
    plane (the towel is in front of it), so the cloth does not pull the fit.
    """
    h, w = depth_m.shape
    rr, cc = np.mgrid[0:h:step, 0:w:step]
    z = depth_m[::step, ::step]
    keep = z > 0
    a = np.stack([rr.ravel(), cc.ravel(), np.ones(rr.size)], axis=1).astype(np.float64)
    zf = z.ravel().astype(np.float64)
    sel = keep.ravel()
    coef = np.zeros(3)
    for _ in range(iters):
        if sel.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(a[sel], zf[sel], rcond=None)
        resid = (a @ coef) - zf  # > 0: in front of the plane
        sel = keep.ravel() & (resid < 0.004)
    rows = (coef[0] * np.arange(h, dtype=np.float32))[:, None]
    cols = (coef[1] * np.arange(w, dtype=np.float32) + coef[2])[None, :]
    return (rows + cols).astype(np.float32)


def table_plane_inverse(depth_m: np.ndarray, step: int = 8, hypotheses: int = 96, iters: int = 3) -> np.ndarray:
    """Depth of the dominant plane (the table) at every pixel, for any camera tilt; 0 where none fits.

    A plane seen by a pinhole camera has an inverse depth that is linear in (row, col), whatever the
    intrinsics, so the fit needs none: RANSAC on a subsampled grid picks the plane that holds the most
    readings (the table, not the floor past its edge nor a box top), then least squares on the points
    on or behind it refines it (the towel lies in front). The hypotheses come from a fixed seed: the
    same frame always gives the same plane, in training, evaluation and live.
    """
    h, w = depth_m.shape
    rr, cc = np.mgrid[0:h:step, 0:w:step]
    z = depth_m[::step, ::step].astype(np.float64)
    keep = (z > 0) & np.isfinite(z)
    if keep.sum() < 3:
        return np.zeros((h, w), np.float32)
    a = np.stack([rr[keep], cc[keep], np.ones(int(keep.sum()))], axis=1).astype(np.float64)
    zk = z[keep]
    inv = 1.0 / zk
    tol = 0.006 + 0.004 * zk ** 2  # metres: a plane's readings scatter by the sensor noise, which grows with z
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(zk), (hypotheses, 3))  # a repeated point gives det 0 and is dropped
    mats = a[picks]  # (K, 3, 3)
    ok = np.abs(np.linalg.det(mats)) > 1e-12
    if not ok.any():
        return np.zeros((h, w), np.float32)
    coefs = np.linalg.solve(mats[ok], inv[picks[ok]][..., None])[..., 0]  # (K, 3)
    pred = a @ coefs.T  # (N, K) inverse depth of every reading under every hypothesis
    with np.errstate(divide="ignore"):
        zp = np.where(pred > 0, 1.0 / pred, np.inf)
    counts = np.count_nonzero(np.abs(zp - zk[:, None]) < tol[:, None], axis=0)
    best = coefs[int(np.argmax(counts))]  # the first of equals, as a loop would pick
    coef = best
    for _ in range(iters):
        pred = a @ coef
        with np.errstate(divide="ignore"):
            zp = np.where(pred > 0, 1.0 / pred, np.inf)
        resid = zp - zk  # > 0: the reading is in front of the plane
        sel = (resid < np.minimum(tol, 0.004)) & (resid > -tol)
        if sel.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(a[sel], inv[sel], rcond=None)
    rows = (coef[0] * np.arange(h, dtype=np.float64))[:, None]
    cols = (coef[1] * np.arange(w, dtype=np.float64) + coef[2])[None, :]
    pred = rows + cols
    with np.errstate(divide="ignore"):
        return np.where(pred > 0, 1.0 / pred, 0.0).astype(np.float32)


def normalise_depth(depth_m: np.ndarray, mode: str = "max") -> np.ndarray:
    """Depth in [0, 1] for the network; invalid pixels stay 0.

    ``max`` divides by the maximum valid depth, as the report does. ``height`` gives the height
    above the fitted table plane over ``HEIGHT_RANGE_M``: a towel a few millimetres thick is a
    fraction of a percent of the depth at 1.6 m, lost in the 8-bit edge and contour channels,
    but fills many grey levels as height. ``plane`` is the same height above a plane fitted in
    inverse depth (:func:`table_plane_inverse`): exact for a tilted camera, robust to the floor past
    the table's edge and to objects on it.
    """
    if mode == "max":
        return (depth_m / float(depth_m.max())).astype(np.float32)
    if mode == "height":
        valid = depth_m > 0
        hgt = (table_plane(depth_m) - depth_m) / HEIGHT_RANGE_M
        return np.where(valid, np.clip(hgt, 0.0, 1.0), 0.0).astype(np.float32)
    if mode == "plane":
        valid = depth_m > 0
        plane = table_plane_inverse(depth_m)
        hgt = (plane - depth_m) / HEIGHT_RANGE_M
        return np.where(valid & (plane > 0), np.clip(hgt, 0.0, 1.0), 0.0).astype(np.float32)
    raise ValueError(f"unknown depth normalisation {mode!r}; choose one of {', '.join(DEPTH_NORMS)}")
