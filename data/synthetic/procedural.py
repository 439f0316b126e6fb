"""Procedural towel states: geometric folds, wrinkles, curls and tucks, no physics.

Fast and dependency-free; used by the tests and by ``--engine procedural``. The
states mimic those of the physics engine: flat with small wrinkles, folded once
or twice along a random line (with a rounded crease and the flap lying on the
rest), and crumpled (strong ridges, corners tucked under or curled up).
"""

from __future__ import annotations

import math

import numpy as np

from data.synthetic.cloth import Cloth, flat_grid

THICKNESS = 0.004  # one cloth layer, metres; also the rest height of the mid-surface x2
CELL = 0.01  # height-map cell used to stack a flap on what lies below it


def _height_map(points: np.ndarray, cell: float = CELL, pad: int = 1):
    """Max-height map of ``points`` (M, 3) on a coarse grid; returns a lookup function."""
    xy = points[:, :2]
    lo = xy.min(0) - (pad + 2) * cell
    ij = np.floor((xy - lo) / cell).astype(int)
    shape = (ij[:, 1].max() + pad + 3, ij[:, 0].max() + pad + 3)
    hmap = np.full(shape, -np.inf)
    np.maximum.at(hmap, (ij[:, 1], ij[:, 0]), points[:, 2])
    # dilate by ``pad`` cells so gaps between vertices are covered
    out = hmap.copy()
    for dy in range(-pad, pad + 1):
        for dx in range(-pad, pad + 1):
            out = np.maximum(out, np.roll(np.roll(hmap, dy, 0), dx, 1))

    def lookup(q: np.ndarray) -> np.ndarray:
        qi = np.floor((q[:, :2] - lo) / cell).astype(int)
        inside = (qi[:, 0] >= 0) & (qi[:, 1] >= 0) & (qi[:, 0] < shape[1]) & (qi[:, 1] < shape[0])
        h = np.full(len(q), -np.inf)
        h[inside] = out[qi[inside, 1], qi[inside, 0]]
        return h

    return lookup


def _smooth(z: np.ndarray, mask: np.ndarray, passes: int) -> np.ndarray:
    """Average masked grid values with their 4 neighbours (edge-replicated) a few times."""
    z = z.copy()
    for _ in range(passes):
        p = np.pad(z, 1, mode="edge")
        avg = (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] + 2 * z) / 6.0
        z = np.where(mask, avg, z)
    return z


def wrinkles(uv: np.ndarray, rng: np.random.Generator, amp: float, n_sin: int, n_ridge: int) -> np.ndarray:
    """A non-negative height field (ny, nx) of sinusoidal and random-ridge wrinkles."""
    z = np.zeros(uv.shape[:2])
    for _ in range(n_sin):
        ang = rng.uniform(0, math.pi)
        k = 2 * math.pi / rng.uniform(0.06, 0.2)
        d = uv[..., 0] * math.cos(ang) + uv[..., 1] * math.sin(ang)
        z += rng.uniform(0.3, 1.0) * amp * np.sin(k * d + rng.uniform(0, 2 * math.pi))
    span = uv.reshape(-1, 2).max(0)
    for _ in range(n_ridge):
        # a ridge: Gaussian cross-section along a random line, fading along it
        c = rng.uniform(0, 1, 2) * span
        ang = rng.uniform(0, math.pi)
        t = np.array([math.cos(ang), math.sin(ang)])
        rel = uv - c
        # products and sums as separate elementwise ops, not ``rel @ t``: BLAS picks its kernel (FMA or not,
        # summation order) by CPU, which changed these heights in the last bit
        along = rel[..., 0] * t[0] + rel[..., 1] * t[1]
        across = rel[..., 1] * t[0] - rel[..., 0] * t[1]
        sig = rng.uniform(0.008, 0.025)
        length = rng.uniform(0.08, 0.3)
        z += rng.uniform(0.8, 2.0) * amp * np.exp(-(across / sig) ** 2 - (along / length) ** 2)
    return np.maximum(z, 0.0)


def curl_corners(verts: np.ndarray, uv: np.ndarray, rng: np.random.Generator, prob: float) -> dict:
    """Lift some corners into a curl (in place); returns what was done."""
    ny, nx = verts.shape[:2]
    size = uv[-1, -1]
    done = []
    for k, (u0, v0) in enumerate([(0, 0), (size[0], 0), (size[0], size[1]), (0, size[1])]):
        if rng.uniform() >= prob:
            continue
        rc = rng.uniform(0.03, 0.07)
        h = rng.uniform(0.005, 0.02)
        r = np.hypot(uv[..., 0] - u0, uv[..., 1] - v0)
        verts[..., 2] += h * np.clip(1 - r / rc, 0, 1) ** 2
        done.append(k)
    return {"curled": done}


def fold(verts: np.ndarray, p0: np.ndarray, n: np.ndarray, under: bool = False,
         thickness: float = THICKNESS) -> np.ndarray:
    """Fold the part with ``(xy - p0) . n > 0`` over the line (or under it), with a rounded crease.

    The flap is mirrored across the line; on top, it rests on the height map of
    the rest plus one thickness; under, it lies on the table and the rest is
    lifted over it. Near the line the cloth follows a half circle.
    """
    ny, nx = verts.shape[:2]
    flat = verts.reshape(-1, 3).copy()
    d = flat[:, :2] - p0
    s = d[:, 0] * n[0] + d[:, 1] * n[1]  # elementwise, not ``@``: see wrinkles
    flap = s > 0
    if flap.sum() < 3 or (~flap).sum() < 3:
        return verts
    rest = flat[~flap]
    near = np.abs(s) < 0.03
    base_h = float(flat[near & ~flap, 2].max()) if np.any(near & ~flap) else thickness / 2
    R = max(thickness, 0.5 * (base_h + thickness))
    sf = s[flap]
    theta = np.minimum(sf / R, math.pi)
    beyond = np.maximum(sf - math.pi * R, 0.0)
    perp = np.where(sf < math.pi * R, R * np.sin(theta), -beyond)
    new = flat[flap].copy()
    new[:, :2] = flat[flap, :2] - np.outer(sf, n) + np.outer(perp, n)
    detail = flat[flap, 2] - thickness / 2  # the flap's own wrinkles, flipped and damped
    if not under:
        arc_z = thickness / 2 + R - R * np.cos(theta)
        support = _height_map(rest)(new)
        support = np.where(np.isfinite(support), support, 0.0)
        z = np.maximum(support + thickness, thickness / 2) + 0.3 * detail
        z = np.where(sf < math.pi * R, np.maximum(arc_z, z), z)
        new[:, 2] = z
        flat[flap] = new
    else:
        arc_z = thickness / 2 + R + R * np.cos(theta)
        new[:, 2] = np.where(sf < math.pi * R, arc_z, thickness / 2 + 0.3 * np.maximum(detail, 0))
        flat[flap] = new
        # lift the rest over the tucked flap, fading out over a few centimetres
        lookup = _height_map(new, pad=2)
        below = lookup(rest)
        covered = np.isfinite(below)
        lift = np.where(covered, below + thickness - rest[:, 2] + thickness / 2, 0.0)
        rest = rest.copy()
        rest[:, 2] += np.maximum(lift, 0.0)
        flat[~flap] = rest
    out = flat.reshape(ny, nx, 3)
    # soften the stacking steps on the moved part only
    mask = np.zeros(ny * nx, bool)
    mask[flap if not under else ~flap] = True
    out[..., 2] = _smooth(out[..., 2], mask.reshape(ny, nx), 2)
    return out


def _random_fold_line(verts: np.ndarray, rng: np.random.Generator, half: bool) -> tuple[np.ndarray, np.ndarray]:
    """A fold line (point, unit normal pointing to the flap) through the cloth."""
    pts = verts.reshape(-1, 3)[:, :2]
    centre = 0.5 * (pts.min(0) + pts.max(0))
    if half:
        # close to a symmetry axis, so that two corners end up stacked a few px apart
        ang = rng.choice([0.0, math.pi / 2, math.pi, 1.5 * math.pi]) + rng.normal(0, 0.04)
        off = rng.normal(0, 0.006)
    else:
        ang = rng.uniform(0, 2 * math.pi)
        rel = pts - centre
        extent = np.abs(rel[:, 0] * math.cos(ang) + rel[:, 1] * math.sin(ang)).max()  # not ``@``: see wrinkles
        off = rng.uniform(0.05, 0.6) * extent
    n = np.array([math.cos(ang), math.sin(ang)])
    return centre + off * n, n


def tuck_corner(verts: np.ndarray, k: int, depth: float, thickness: float = THICKNESS) -> np.ndarray:
    """Fold corner ``k`` (tape order) under the cloth along a line ``depth`` m from it."""
    ny, nx = verts.shape[:2]
    idx = [(0, 0), (0, nx - 1), (ny - 1, nx - 1), (ny - 1, 0)]
    corner = verts[idx[k]][:2]
    opposite = verts[idx[(k + 2) % 4]][:2]
    n = corner - opposite
    n = n / max(np.linalg.norm(n), 1e-9)
    return fold(verts, corner - depth * n, n, under=True, thickness=thickness)


STATES = ("flat", "fold1", "fold2", "crumple")


def make_state(kind: str, length: float, width: float, tape: float, rng: np.random.Generator,
               spacing: float = 0.01, thickness: float = THICKNESS, wrinkle_scale: float = 1.0) -> Cloth:
    """Build one towel state of ``kind`` centred on the origin.

    ``thickness`` is one layer's (the stacking height of folds); ``wrinkle_scale`` multiplies the
    wrinkle amplitudes: a limp cloth (> 1) wrinkles more than a stiff one (< 1).
    """
    t, ws = thickness, wrinkle_scale
    verts = flat_grid(length, width, spacing)
    cloth = Cloth(verts, length, width, tape, {"kind": kind})
    uv = cloth.uv()
    info: dict = {"kind": kind}
    if kind == "flat":
        verts[..., 2] = wrinkles(uv, rng, ws * rng.uniform(0.002, 0.006), 2, int(rng.integers(1, 4)))
        info.update(curl_corners(verts, uv, rng, 0.3))
    elif kind in ("fold1", "fold2"):
        verts[..., 2] = wrinkles(uv, rng, ws * rng.uniform(0.002, 0.005), 2, int(rng.integers(0, 3)))
        lines = []
        for _ in range(1 if kind == "fold1" else 2):
            half = bool(rng.uniform() < 0.35)
            p0, n = _random_fold_line(verts, rng, half)
            verts = fold(verts, p0, n, thickness=t)
            lines.append({"point": p0.tolist(), "normal": n.tolist(), "half": half})
        info["folds"] = lines
        info.update(curl_corners(verts, uv, rng, 0.2))
    elif kind == "crumple":
        verts[..., 2] = wrinkles(uv, rng, ws * rng.uniform(0.006, 0.014), 3, int(rng.integers(3, 8)))
        tucks = []
        for k in range(4):
            if rng.uniform() < 0.22:
                d = rng.uniform(0.03, 0.08)
                verts = tuck_corner(verts, k, d, t)
                tucks.append(k)
        info["tucked"] = tucks
        if rng.uniform() < 0.4:
            p0, n = _random_fold_line(verts, rng, False)
            verts = fold(verts, p0, n, thickness=t)
            info["folds"] = [{"point": p0.tolist(), "normal": n.tolist(), "half": False}]
        info.update(curl_corners(verts, uv, rng, 0.3))
    else:
        raise ValueError(f"unknown state {kind!r}; expected one of {STATES}")
    verts[..., 2] = np.maximum(verts[..., 2], t / 2)
    cloth.verts = verts
    cloth.info = info
    return cloth
