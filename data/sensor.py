"""A structured-light depth sensor (Xtion / Kinect class) applied to an ideal depth frame.

Steps, in the order the hardware produces them: lateral smoothing of the
surface, axial noise whose sigma grows with the square of the distance
(Nguyen, Izadi and Lovell 2012: 1.2 mm + 1.9 mm * (z - 0.4 m)^2), quantisation
of the disparity (1/8 px steps), and missing readings (0) at depth
discontinuities, in the projector's shadow and in a few random holes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


@dataclass
class SensorParams:
    """Parameters of the depth sensor model (metres and pixels)."""

    baseline: float = 0.075  # projector to IR camera, along the image columns
    sigma0: float = 0.0012  # axial noise at 0.4 m
    sigma2: float = 0.0019  # growth per (z - 0.4 m)^2
    subpixel: float = 1.0 / 8.0  # disparity quantisation step, px
    lateral_sigma: float = 0.7  # Gaussian smoothing of the surface, px
    edge_jump: float = 0.012  # a neighbour this much nearer/further makes an edge, metres
    edge_drop: float = 0.6  # chance an edge pixel reads nothing
    holes: int = 4  # random holes per frame (mean)
    hole_radius: tuple[float, float] = (1.0, 4.0)  # px
    # frame rows/cols with no reading after depth-to-RGB registration (top, bottom, left, right);
    # the report's crop exists to cut them (and the paperboard) away
    border: tuple[int, int, int, int] = (6, 4, 40, 12)

    def to_dict(self) -> dict:
        return asdict(self)


def axial_sigma(z: np.ndarray | float, p: SensorParams = SensorParams()) -> np.ndarray:
    """Standard deviation of the axial noise at distance ``z`` (metres)."""
    return p.sigma0 + p.sigma2 * (np.asarray(z) - 0.4) ** 2


def projector_shadow(depth: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """Pixels the projector cannot light: another surface lies between them and the projector.

    The projector sits ``baseline`` to the camera's left, so a point at column u
    is lit at projector column u + fx*b/z; a point is shadowed when a point to
    its left on the same row reaches a larger projector column.
    """
    w = depth.shape[1]
    cols = np.arange(w, dtype=np.float64)[None, :]
    with np.errstate(divide="ignore"):
        up = cols + fx * baseline / depth
    up = np.where(np.isfinite(up), up, -np.inf)
    prev_max = np.maximum.accumulate(up, axis=1)
    prev_max = np.concatenate([np.full((depth.shape[0], 1), -np.inf), prev_max[:, :-1]], axis=1)
    return up < prev_max - 0.5


def apply_sensor(depth: np.ndarray, fx: float, rng: np.random.Generator,
                 p: SensorParams = SensorParams()) -> np.ndarray:
    """Noisy measured depth (metres, float32, 0 = no reading) from an ideal depth frame."""
    valid = np.isfinite(depth) & (depth > 0)
    d = np.where(valid, depth, 0.0).astype(np.float32)
    if p.lateral_sigma > 0:
        d = cv2.GaussianBlur(d, (0, 0), p.lateral_sigma)
    noisy = d + rng.standard_normal(d.shape, dtype=np.float32) * axial_sigma(d, p)
    # the device measures disparity in 1/8 px steps; depth inherits the step
    scale = fx * p.baseline
    with np.errstate(divide="ignore"):
        disp = np.where(noisy > 0, scale / noisy, 0.0)
    disp = np.round(disp / p.subpixel) * p.subpixel
    with np.errstate(divide="ignore"):
        out = np.where(disp > 0, scale / disp, 0.0)
    # discontinuities: the correlation window straddles two surfaces and fails
    raw = np.where(valid, depth, 0.0)
    jump = np.zeros(raw.shape, bool)
    for ax in (0, 1):
        diff = np.abs(np.diff(raw, axis=ax)) > p.edge_jump
        if ax == 0:
            jump[1:] |= diff
            jump[:-1] |= diff
        else:
            jump[:, 1:] |= diff
            jump[:, :-1] |= diff
    drop = jump & (rng.uniform(size=raw.shape) < p.edge_drop)
    drop |= projector_shadow(np.where(valid, depth, np.inf), fx, p.baseline)
    n_holes = rng.poisson(p.holes)
    hole = np.zeros(raw.shape, np.uint8)
    for _ in range(n_holes):
        r = int(rng.integers(0, raw.shape[0]))
        c = int(rng.integers(0, raw.shape[1]))
        cv2.circle(hole, (c, r), int(round(rng.uniform(*p.hole_radius))), 1, -1)
    drop |= hole.astype(bool) | ~valid
    t, b, lft, rgt = p.border
    drop[:t] = True
    drop[drop.shape[0] - b:] = True
    drop[:, :lft] = True
    drop[:, drop.shape[1] - rgt:] = True
    out[drop] = 0.0
    return out.astype(np.float32)
