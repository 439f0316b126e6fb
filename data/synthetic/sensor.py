"""Depth-sensor models applied to an ideal depth frame: structured light, active stereo, time of flight.

Structured light (Xtion / Kinect class, ``apply_sensor``; the default dataset's model). Steps, in the
order the hardware produces them: lateral smoothing of the surface, axial noise whose sigma grows
with the square of the distance (Nguyen, Izadi and Lovell 2012: 1.2 mm + 1.9 mm * (z - 0.4 m)^2),
quantisation of the disparity (1/8 px steps), and missing readings (0) at depth discontinuities, in
the projector's shadow and in a few random holes.

Active stereo (RealSense D4xx, ``apply_stereo``) and time of flight (Azure Kinect / Kinect v2,
``apply_tof``) follow the team's depth-sensor note (shared/reference/depth-sensors.md);
``apply_family`` dispatches over ``SENSOR_FAMILIES`` and ``family_params`` draws per-sample
parameters within the ranges in ``JITTER``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np

from data.files.opencv import cv2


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


def gaussian_blur_fixed(img: np.ndarray, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur(img, (0, 0), sigma)`` of a float32 image (its kernel size and reflect-101 border),
    summed in float64 in a fixed order by elementwise numpy operations (float32 result).

    OpenCV's float filter takes a SIMD path chosen at run time (AVX2 with FMA, SSE4.1, ...), and the paths
    round differently: with its AVX2 path disabled, 2-3 pixels of 7 in 8 default frames changed by one 1/8-px
    disparity step. A separate multiply and add per tap are exact IEEE operations, the same on every CPU.
    The result differs from OpenCV's by a few float32 ulps.
    """
    r = (int(round(sigma * 8 + 1)) | 1) // 2  # OpenCV's size for float images: 4 sigma each side, odd
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.array([math.exp(-0.5 * v * v / (sigma * sigma)) for v in x])  # libm, not numpy's SIMD exp
    k /= k.sum()
    h, w = img.shape
    pad = np.pad(img.astype(np.float64), r, mode="reflect")  # numpy's reflect is OpenCV's BORDER_REFLECT_101
    rows = np.zeros((h + 2 * r, w))
    for j in range(2 * r + 1):
        rows += k[j] * pad[:, j:j + w]
    out = np.zeros((h, w))
    for j in range(2 * r + 1):
        out += k[j] * rows[j:j + h]
    return out.astype(np.float32)


def apply_sensor(depth: np.ndarray, fx: float, rng: np.random.Generator,
                 p: SensorParams = SensorParams(), frame_rng: FrameDraws | None = None) -> np.ndarray:
    """Noisy measured depth (metres, float32, 0 = no reading) from an ideal depth frame.

    ``frame_rng``: another frame of the same still scene (see :func:`still_scene`): only the dropouts at depth
    steps are drawn anew; the axial error and the holes follow the fixed projected pattern and repeat."""
    valid = np.isfinite(depth) & (depth > 0)
    d = np.where(valid, depth, 0.0).astype(np.float32)
    if p.lateral_sigma > 0:
        d = gaussian_blur_fixed(d, p.lateral_sigma)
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
    u = rng.uniform(size=raw.shape)
    if frame_rng is not None:
        u = frame_rng.own.uniform(size=raw.shape)
    drop = jump & (u < p.edge_drop)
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


# ---------------------------------------------------------------------------------------------
# Active stereo, time of flight, and a dispatcher over the three families. Sources, as keyed in
# shared/reference/depth-sensors.md: [BKM] Intel, "Tuning depth cameras for best performance";
# [AG] Grunnet-Jepsen in librealsense #3904/#999; [KES] Keselman et al., CVPRW 2017; [DS] Intel
# D400 datasheet; [RS4346] librealsense issue #4346 (flying pixels); [AKDC], [AKHW] Azure Kinect
# depth-camera and hardware pages; [FAN] Fankhauser et al., ICAR 2015; [SAR] Sarbolandi, Lefloch,
# Kolb, CVIU 2015; [BHA] Bhandari et al., IEEE Sensors 2014 (multipath).
# ---------------------------------------------------------------------------------------------

SENSOR_FAMILIES = ("structured_light", "active_stereo", "time_of_flight")


@dataclass
class StereoParams:
    """Active stereo (Intel RealSense D4xx class); metres and pixels. Defaults: D435 [DS], [BKM]."""

    baseline: float = 0.050  # left to right imager; D435 50 mm, D415 55 mm [DS]
    subpixel: float = 0.08  # disparity RMS, px ("best to use about 0.08") [BKM], [AG]
    noise_corr: float = 1.5  # correlation radius of the disparity noise (Gaussian sigma), px
    depth_unit: float = 0.001  # output step: 1 mm depth unit [AG]
    edge_jump: float = 0.01  # a nearer surface this much in front makes a depth step, metres
    edge_radius: int = 2  # fattening reach, px (about half the correlation window)
    flying: float = 0.35  # share of the fattened pixels that read between the two surfaces [RS4346]
    hole_sigma: float = 2.0  # blob size of the speckle holes (Gaussian sigma), px
    hole_thresh: float = 2.6  # z-score of the blob field above which a pixel is a hole, at signal_ref
    hole_gain: float = 0.5  # threshold change per e-fold of signal: weaker return, more holes
    signal_ref: float = 0.5  # albedo*cos/z^2 of the reference return (albedo 0.5, head on, 1 m)
    albedo: float = 0.6  # IR albedo assumed when none is given per pixel
    min_z: float = 0.2  # D435 Min-Z about 0.2 m [DS]
    max_z: float = 10.0
    shadow: bool = True  # occlusion: what the right imager cannot see
    left_band: bool = True  # the left columns the right imager does not overlap [DS]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TofParams:
    """Time of flight (Azure Kinect NFOV / Kinect v2 class); metres and pixels. Noise: [FAN]."""

    # Fankhauser's Kinect v2 axial sigma: a0 + a1 z + a2 z^2 (+ a3 z^1.5 th^2/(pi/2-th)^2), metres
    sigma_a0: float = 0.0015
    sigma_a1: float = -0.0005
    sigma_a2: float = 0.0003
    sigma_angle: float = 0.0001
    albedo_ref: float = 1.0  # with a per-pixel albedo, sigma scales as sqrt(albedo_ref/albedo): shot noise [AKDC]
    albedo: float = 0.6  # IR albedo the dropout model assumes when none is given per pixel
    depth_unit: float = 0.001  # 1 mm output step (uint16 millimetres) [AKDC]
    lateral_sigma: float = 0.0  # optional Gaussian blur of the surface (lens and pixel footprint), px
    edge_jump: float = 0.01  # a 3x3 neighbourhood spanning this much holds two surfaces, metres
    mixed_invalid: float = 0.3  # share of the mixed pixels the depth engine invalidates [AKDC]
    multipath: float = 0.5  # k: bias = k * max(z - blur(z), 0), concave folds read too far [AKDC], [BHA]
    multipath_sigma: float = 8.0  # reach of the interreflection (blur sigma), px
    multipath_max: float = 0.015  # above this concavity the engine flags multipath and invalidates, metres
    signal_min: float = 0.01  # albedo*cos/z^2 where half the pixels drop: albedo 0.15 at 3.86 m [AKHW]
    signal_sharpness: float = 4.0  # drop chance 1/(1 + (s/signal_min)^sharpness)
    signal_max: float = 100.0  # saturation (only a mirror-like return close up)
    min_z: float = 0.5  # NFOV unbinned operating range [AKHW]
    max_z: float = 3.86

    def to_dict(self) -> dict:
        return asdict(self)


# Per-sample jitter of the parameters (uniform in [lo, hi]; ints drawn inclusive), for
# family_params(family, rng). Kept narrow around what the sources report; fixed hardware
# constants (e.g. the Xtion's noise curve and 1/8 px step) are not jittered.
JITTER = {
    "structured_light": {
        "lateral_sigma": (0.5, 0.9),
        "edge_drop": (0.4, 0.8),
        "holes": (2, 8),
    },
    "active_stereo": {
        "baseline": (0.050, 0.055),  # D435 .. D415 [DS]
        "subpixel": (0.05, 0.12),  # 0.08 typical, worse on poor texture [BKM], [AG]
        "noise_corr": (1.0, 2.5),
        "edge_radius": (1, 3),
        "flying": (0.2, 0.5),
        "hole_thresh": (2.3, 3.0),
        "hole_gain": (0.3, 0.8),
    },
    "time_of_flight": {
        "multipath": (0.2, 1.0),  # bias magnitude; the size in cloth folds is unverified
        "multipath_sigma": (5.0, 12.0),
        "multipath_max": (0.01, 0.03),
        "mixed_invalid": (0.1, 0.6),
        "signal_min": (0.005, 0.03),  # dropout threshold
        "lateral_sigma": (0.0, 0.8),
    },
}

_PARAMS = {"structured_light": SensorParams, "active_stereo": StereoParams, "time_of_flight": TofParams}


# A still scene seen for several frames: which part of each family's error is drawn anew per frame and which
# repeats (the split, from depth-sensors.md): structured light's error is bound to the fixed speckle
# pattern and its disparity steps, so only the dropouts at depth steps flicker; active stereo's matching noise
# mostly changes (this share of its variance), its texture-bound holes do not; time of flight's shot noise and
# weak-return dropouts change, its multipath and mixed pixels follow the geometry.
STEREO_TEMPORAL_SHARE = 0.8


@dataclass
class FrameDraws:
    """The extra draws of frame k >= 1 of a still scene: ``own`` its own, ``scene`` the same for every such frame
    (what frame 0's draws imply about the part that repeats)."""

    scene: np.random.Generator
    own: np.random.Generator


def still_scene(apply, rng: np.random.Generator, frames: int, key: tuple[int, ...]
                ) -> tuple[np.ndarray, list[np.ndarray]]:
    """``frames`` frames of one still scene: ``apply(rng, frame_rng)`` once as the sample (``frame_rng`` None, so
    frame 0 and the draws after it are exactly those of a single frame), then for frames 1.. again from a copy of
    ``rng``'s state (the scene's draws repeat) with :class:`FrameDraws` seeded by ``(*key, 0)`` and ``(*key, k)``
    for the draws that change from frame to frame."""
    start = copy.deepcopy(rng.bit_generator.state)
    first = apply(rng, None)
    rest = []
    for k in range(1, frames):
        again = np.random.Generator(type(rng.bit_generator)())
        again.bit_generator.state = copy.deepcopy(start)
        rest.append(apply(again, FrameDraws(np.random.default_rng([*key, 0]), np.random.default_rng([*key, k]))))
    return first, rest


def family_params(family: str, rng: np.random.Generator | None = None):
    """The default parameters of ``family``; with ``rng``, each parameter in JITTER drawn uniformly in its range."""
    if family not in _PARAMS:
        raise ValueError(f"unknown sensor family {family!r}; one of {SENSOR_FAMILIES}")
    p = _PARAMS[family]()
    if rng is not None:
        for name, (lo, hi) in JITTER[family].items():
            if isinstance(lo, int) and isinstance(hi, int):
                setattr(p, name, int(rng.integers(lo, hi + 1)))
            else:
                setattr(p, name, float(rng.uniform(lo, hi)))
    return p


def apply_family(family: str, depth: np.ndarray, fx: float, rng: np.random.Generator,
                 albedo: np.ndarray | None = None, normals: np.ndarray | None = None,
                 params=None, frame_rng: FrameDraws | None = None) -> np.ndarray:
    """Measured depth (float32 metres, 0 = no reading) from an ideal depth frame by the model of ``family``.

    structured_light is ``apply_sensor`` unchanged (albedo and normals unused); active_stereo is
    ``apply_stereo`` (normals unused: it estimates the incidence from the depth); time_of_flight is
    ``apply_tof``. ``params`` defaults to ``family_params(family)``. ``frame_rng``: the draws of another frame
    of the same still scene (:func:`still_scene`).
    """
    p = family_params(family) if params is None else params
    if family in _PARAMS and not isinstance(p, _PARAMS[family]):
        raise TypeError(f"{family} takes {_PARAMS[family].__name__}, not {type(p).__name__}")
    if family == "structured_light":
        return apply_sensor(depth, fx, rng, p, frame_rng)
    if family == "active_stereo":
        return apply_stereo(depth, fx, rng, p, albedo=albedo, frame_rng=frame_rng)
    if family == "time_of_flight":
        return apply_tof(depth, fx, rng, p, albedo=albedo, normals=normals, frame_rng=frame_rng)
    raise ValueError(f"unknown sensor family {family!r}; one of {SENSOR_FAMILIES}")


def incidence_cos(depth: np.ndarray, fx: float, normals: np.ndarray | None = None) -> np.ndarray:
    """cos of the angle between the viewing ray and the surface normal, per pixel (float32, 0..1).

    Pinhole geometry with the principal point at the frame centre (as ``render.Camera``).
    ``normals``: None (estimated from the depth: the one-sided slope of smaller magnitude, so a
    pixel beside a depth step keeps its own surface's slope), an (H, W)
    array of cosines (used as is), or (H, W, 3) camera-frame normals (from ``Render.normal``, world
    frame: ``n_world @ cam.rot.T``; the table's world normal is +z).
    """
    h, w = depth.shape
    if normals is not None and normals.ndim == 2:
        return np.clip(normals, 0.0, 1.0).astype(np.float32)
    rx = ((np.arange(w, dtype=np.float32) - (w - 1) / 2) / fx)[None, :]
    ry = ((np.arange(h, dtype=np.float32) - (h - 1) / 2) / fx)[:, None]
    ray_n = np.sqrt(rx * rx + ry * ry + 1.0)
    if normals is not None:
        n = normals.astype(np.float32)
        dot = np.abs(n[..., 0] * rx + n[..., 1] * ry + n[..., 2])
        return np.clip(dot / (np.linalg.norm(n, axis=-1) * ray_n + 1e-12), 0.0, 1.0)
    z = depth.astype(np.float32)
    zu, zv = _min_slope(z, 1), _min_slope(z, 0)
    # P(u, v) = z r(u, v) with r = ((u-cx)/fx, (v-cy)/fx, 1); dP/du x dP/dv is parallel to
    # (-z_u, -z_v, z_u rx + z_v ry + z/fx), whose dot with r is z/fx
    zf = z * np.float32(1.0 / fx)
    t = zu * rx
    t += zv * ry
    t += zf
    nn = cv2.magnitude(cv2.magnitude(zu, zv), t)
    nn *= ray_n
    nn += np.float32(1e-20)  # z = 0 gives 0, not 0/0
    c = zf / nn
    return np.minimum(c, 1.0, out=c)


def _min_slope(z: np.ndarray, axis: int) -> np.ndarray:
    """Per-pixel depth slope along ``axis`` (per px): the one-sided difference of smaller magnitude."""
    zt = z if axis == 1 else z.T
    d = zt[:, 1:] - zt[:, :-1]
    ad = np.abs(d)
    out = np.zeros_like(zt)  # the frame's edge has one side only: slope 0
    out[:, 1:-1] = np.where(ad[:, 1:] < ad[:, :-1], d[:, 1:], d[:, :-1])
    return out if axis == 1 else out.T


def _gauss_noise(shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Spatially correlated, zero-mean, unit-variance noise: white noise blurred with ``sigma`` px.

    The white noise is uniform (a quarter of the cost of normal draws); the blur sums about
    4 pi sigma^2 of them, so the field is near Gaussian: the variance is exact, the tails lighter
    (measured: 5 % fewer values beyond 2.6 at sigma 2, 9 % at 1.5, 26 % at 1; the hole
    threshold is a tuning figure either way).
    """
    if sigma <= 0:
        return rng.standard_normal(shape, dtype=np.float32)
    r = int(np.ceil(3 * sigma))
    k = cv2.getGaussianKernel(2 * r + 1, sigma, cv2.CV_64F).ravel()
    # drawn with a margin and cropped: a reflected border would double the variance at the edges
    n = rng.random((shape[0] + 2 * r, shape[1] + 2 * r), dtype=np.float32)
    n = cv2.GaussianBlur(n, (2 * r + 1, 2 * r + 1), sigma)[r:r + shape[0], r:r + shape[1]]
    # uniform [0, 1): mean 1/2, std 1/sqrt(12); a separable filter scales the std by sum k^2
    n -= np.float32(0.5)
    n *= np.float32(np.sqrt(12.0) / np.sum(k * k))
    return n


def _near_far(z: np.ndarray, valid: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest and farthest valid depth in the (2r+1)^2 window of each pixel (invalid pixels ignored)."""
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    near = cv2.erode(np.where(valid, z, np.float32(np.inf)), k, borderType=cv2.BORDER_REPLICATE)
    far = cv2.dilate(np.where(valid, z, np.float32(0)), k, borderType=cv2.BORDER_REPLICATE)
    return near, far


def _ideal(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ideal depth as float32 with 0 where it has no surface (0, negative, inf, NaN), and that mask."""
    d = depth.astype(np.float32, copy=False)
    valid = (d > 0) & (d < np.inf)
    return np.where(valid, d, np.float32(0)), valid


def _quantise(z: np.ndarray, unit: float) -> np.ndarray:
    if unit <= 0:
        return z
    return (np.rint(z * np.float32(1.0 / unit)) * np.float32(unit)).astype(np.float32)


def apply_stereo(depth: np.ndarray, fx: float, rng: np.random.Generator, p: StereoParams = StereoParams(),
                 albedo: np.ndarray | None = None, frame_rng: FrameDraws | None = None) -> np.ndarray:
    """Active stereo (RealSense D4xx) measured depth: float32 metres, 0 = no reading.

    Model: block matching fattens foreground objects by about half its window, part of the fattened
    pixels reading between the two surfaces ("flying pixels", [RS4346]); the disparity error is
    constant, RMS ``subpixel`` px, so sigma_z = z^2 s/(fx B) [BKM], [KES], and patchy (white noise
    blurred over ``noise_corr`` px); speckle holes where a correlated random field exceeds a
    threshold that falls with the return albedo*cos/z^2 (dark or grazing surfaces, [BKM]); the
    right imager's occlusion shadow (baseline B, left of nearer objects) and the left band
    u < B fx/z it does not overlap [DS]; range cut and 1 mm output unit [AG]. ``frame_rng``: another frame of
    the same still scene (:func:`still_scene`): ``STEREO_TEMPORAL_SHARE`` of the disparity noise's variance is
    drawn anew, the rest, the fattening and the holes (tied to the cloth's texture under the fixed projector
    pattern) repeat.
    """
    z0, valid = _ideal(depth)
    h, w = z0.shape
    cos = incidence_cos(z0, fx)
    z = z0.copy()
    # fattening: the matching window around a background pixel holds the (textured, nearer)
    # foreground too and often locks onto it; some pixels settle between the two surfaces
    if p.edge_radius > 0:
        near, _ = _near_far(z0, valid, p.edge_radius)
        fat = valid & (z0 > near + p.edge_jump)
        idx = np.flatnonzero(fat)
        u = rng.random(idx.size, dtype=np.float32)
        fly = u < p.flying
        a = np.where(fly, u / max(p.flying, 1e-9), 0.0).astype(np.float32)  # 0: the foreground value
        zn, zb = near.ravel()[idx], z0.ravel()[idx]
        z.ravel()[idx] = zn + a * (zb - zn)
    # axial noise constant in disparity (d = fx B / z), patchy like the real error
    fb = np.float32(fx * p.baseline)
    n = _gauss_noise((h, w), p.noise_corr, rng)
    if frame_rng is not None:
        # frame 0's field n is one frame's sum sqrt(1-s) S + sqrt(s) T of the scene's part S and its own T; S
        # given n is sqrt(1-s) n + sqrt(s) z (z drawn once per scene), so every pair of frames correlates by 1-s
        a, b = np.float32(math.sqrt(1 - STEREO_TEMPORAL_SHARE)), np.float32(math.sqrt(STEREO_TEMPORAL_SHARE))
        shared = a * n + b * _gauss_noise((h, w), p.noise_corr, frame_rng.scene)
        n = a * shared + b * _gauss_noise((h, w), p.noise_corr, frame_rng.own)
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = fb / z + np.float32(p.subpixel) * n
        meas = np.where(valid & (disp > 0), fb / disp, 0.0).astype(np.float32)
    # holes: blobs of a correlated field over a threshold that drops by hole_gain per e-fold of
    # weaker return, so dark and grazing cloth loses more
    rho = np.float32(p.albedo) if albedo is None else np.clip(np.asarray(albedo, np.float32), 1e-3, None)
    with np.errstate(divide="ignore"):
        sig = rho * np.maximum(cos, 1e-3) / np.maximum(z0, 1e-3) ** 2
    thr = p.hole_thresh + p.hole_gain * np.log(sig / p.signal_ref)
    drop = ~valid | (_gauss_noise((h, w), p.hole_sigma, rng) > thr)
    if p.shadow:
        drop |= _right_occlusion(z0, valid, fb)
    if p.left_band:
        # a pixel u at depth z is seen by the right imager at u - B fx / z: off its frame if < 0
        cols = np.arange(w, dtype=np.float32)[None, :]
        with np.errstate(divide="ignore"):
            drop |= cols < fb / np.where(valid, z0, np.inf)
    meas = _quantise(meas, p.depth_unit)
    drop |= (meas < p.min_z) | (meas > p.max_z)
    meas[drop] = 0.0
    return meas


def _right_occlusion(z: np.ndarray, valid: np.ndarray, fb: float) -> np.ndarray:
    """Pixels the right imager (at +x, baseline B; fb = fx B) cannot see: a nearer point to their right hides them.

    A point at column u and depth z appears at u - fb/z in the right image; it is hidden when a point
    further right lands at least half a pixel left of it (mirror image of ``projector_shadow``).
    """
    w = z.shape[1]
    cols = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(divide="ignore"):
        ur = cols - fb / np.where(valid, z, np.float32(np.inf))
    # minimum over the columns strictly to the right
    right_min = np.minimum.accumulate(ur[:, ::-1], axis=1)[:, ::-1]
    hidden = np.zeros(z.shape, bool)
    hidden[:, :-1] = ur[:, :-1] > right_min[:, 1:] + 0.5
    return hidden


def _multipath_concavity(z: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """max(z - blur(z), 0): how far a pixel lies behind its surroundings (a concave fold, the foot of a step).

    Computed at 1/4 resolution (the blur is wide, so little is lost) and on an odd-reflected
    border, so that planes give 0 up to the frame's edge. With invalid pixels, the blur averages
    the valid ones only (normalised convolution), so a hole does not read as a deep pit.
    """
    h, w = z.shape
    f = 4
    sw, sh = max(1, -(-w // f)), max(1, -(-h // f))
    zs = cv2.resize(z, (sw, sh), interpolation=cv2.INTER_AREA)
    s = sigma / f
    r = int(np.ceil(3 * s))
    ks = (2 * r + 1, 2 * r + 1)
    if valid.all():
        pad = np.pad(zs, r, mode="reflect", reflect_type="odd") if min(sh, sw) > r else np.pad(zs, r, mode="edge")
        blur = cv2.GaussianBlur(pad, ks, s)[r:r + sh, r:r + sw]
    else:
        vs = cv2.resize(valid.astype(np.float32), (sw, sh), interpolation=cv2.INTER_AREA)
        den = cv2.GaussianBlur(vs, ks, s)
        blur = cv2.GaussianBlur(zs, ks, s) / np.maximum(den, 1e-6)  # zs is already z * valid
        zs = zs / np.maximum(vs, 1e-6)
        zs[vs == 0] = 0.0
        blur[vs == 0] = 0.0
    c = np.maximum(zs - blur, 0.0)
    return cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR)


def tof_sigma(z: np.ndarray | float, p: TofParams = TofParams(), cos: np.ndarray | float = 1.0,
              albedo: np.ndarray | float | None = None) -> np.ndarray:
    """Axial noise sigma of the ToF model (metres): Fankhauser's curve [FAN] times sqrt(albedo_ref/albedo)."""
    z = np.asarray(z, np.float32)
    s = p.sigma_a0 + z * (p.sigma_a1 + p.sigma_a2 * z)
    cos = np.broadcast_to(np.asarray(cos, np.float32), z.shape)
    # the angle term is under 2 um below 10 deg, so it is evaluated on the tilted pixels only;
    # it explodes towards 90 deg: capped at 80 deg, about where the fit's data end
    tilted = cos < np.float32(np.cos(np.radians(10.0)))
    if tilted.any():
        th = np.arccos(np.maximum(cos[tilted], np.float32(np.cos(np.radians(80.0)))))
        zt = z[tilted] if z.ndim else z
        s = np.array(s, np.float32)
        s[tilted] += p.sigma_angle * zt * np.sqrt(zt) * (th / (np.float32(np.pi / 2) - th)) ** 2
    if albedo is not None:
        s = s * np.sqrt(p.albedo_ref / np.clip(np.asarray(albedo, np.float32), 1e-2, None))
    return np.asarray(s, np.float32)


def apply_tof(depth: np.ndarray, fx: float, rng: np.random.Generator, p: TofParams = TofParams(),
              albedo: np.ndarray | None = None, normals: np.ndarray | None = None,
              frame_rng: FrameDraws | None = None) -> np.ndarray:
    """Time-of-flight (Azure Kinect / Kinect v2) measured depth: float32 metres, 0 = no reading.

    Model: optional lateral blur; mixed pixels where a 3x3 neighbourhood spans a depth step read a
    blend of the two returns (between the surfaces), part of them invalidated [AKDC], [SAR];
    multipath: light bouncing inside a concave fold arrives late, so z += k max(z - blur(z), 0),
    and strong concavity is invalidated [AKDC], [BHA]; axial noise sigma = 1.5 - 0.5z + 0.3z^2 mm
    (+ the incidence term) [FAN], times sqrt(albedo_ref/albedo) (shot noise, [AKDC]); dropouts where
    the return albedo*cos/z^2 is weak (dark, grazing, far) or saturates [AKDC]; range cut [AKHW] and
    1 mm output unit. No occlusion shadow: the illumination is nearly co-axial with the camera.
    ``normals``: see ``incidence_cos``. ``frame_rng``: another frame of the same still scene
    (:func:`still_scene`): the shot noise and the weak-return dropouts (photon counts) are drawn anew; mixed
    pixels and multipath follow the geometry and repeat.
    """
    z0, valid = _ideal(depth)
    h, w = z0.shape
    cos = incidence_cos(z0, fx, normals)
    z = z0.copy()
    if p.lateral_sigma > 0:
        z = cv2.GaussianBlur(z0, (0, 0), p.lateral_sigma)
        if not valid.all():  # average the valid neighbours only
            z /= np.maximum(cv2.GaussianBlur(valid.astype(np.float32), (0, 0), p.lateral_sigma), 1e-6)
    drop = ~valid
    # mixed pixels: the pixel's footprint straddles the step; the phase is a blend of the two
    # returns, so its own surface weighs 0.5..1 and the other side 0..0.5
    near, far = _near_far(z0, valid, 1)
    idx = np.flatnonzero(valid & (far - near > p.edge_jump))
    if idx.size:
        u = rng.random(idx.size, dtype=np.float32)
        inv = u < p.mixed_invalid
        wgt = 0.5 * (u - p.mixed_invalid) / max(1.0 - p.mixed_invalid, 1e-9)
        zi, zn, zf = z0.ravel()[idx], near.ravel()[idx], far.ravel()[idx]
        other = np.where(zi - zn < zf - zi, zf, zn)
        z.ravel()[idx] = np.where(inv, zi, zi + wgt * (other - zi))
        drop.ravel()[idx[inv]] = True
    # multipath: interreflection inside concave folds (and at the foot of steps) adds path length
    if p.multipath > 0:
        c = _multipath_concavity(z0, valid, p.multipath_sigma)
        z += np.float32(p.multipath) * c
        drop |= c > p.multipath_max
    # axial noise from the photon count: Fankhauser's curve, more on dark pixels
    sd = tof_sigma(z0, p, cos, albedo)
    shot = rng.standard_normal((h, w), dtype=np.float32)
    if frame_rng is not None:
        shot = frame_rng.own.standard_normal((h, w), dtype=np.float32)
    z += shot * sd
    # weak (or saturated) return: dark cloth, grazing folds and long range drop first
    rho = np.float32(p.albedo) if albedo is None else np.clip(np.asarray(albedo, np.float32), 1e-3, None)
    sig = rho * cos / np.maximum(z0, np.float32(1e-3)) ** 2
    # drop chance 1/(1 + (s/s_min)^k), drawn only where it exceeds 1e-4
    cand = np.flatnonzero(valid & (sig < p.signal_min * 1e4 ** (1.0 / p.signal_sharpness)))
    if cand.size:
        ratio = np.maximum(sig.ravel()[cand], 1e-9) / p.signal_min
        pdrop = 1.0 / (1.0 + ratio ** p.signal_sharpness)
        u = rng.random(cand.size)
        if frame_rng is not None:
            u = frame_rng.own.random(cand.size)
        drop.ravel()[cand[u < pdrop]] = True
    drop |= sig > p.signal_max
    meas = _quantise(np.where(valid, z, 0.0).astype(np.float32), p.depth_unit)
    drop |= (meas < p.min_z) | (meas > p.max_z)
    meas[drop] = 0.0
    return meas
