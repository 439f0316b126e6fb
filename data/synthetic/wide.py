"""The wide generator profile: every factor a lab's setup may differ in, drawn per sample.

The calibrated ``report`` profile (:mod:`data.synthetic.generate`) reproduces the report's one camera,
one sensor and one towel size. A model trained only on it learns that generator, not towels.
This profile draws per sample: the camera (height 0.6-2.0 m, tilt 0-40 deg in any direction,
roll, intrinsics), the sensor family and its parameters, the towel (size, aspect, thickness,
stiffness, state) and the scene (table edge, clutter, a second cloth), and records every draw
in the sample's meta record under ``"wide"`` (and the headline values under ``"factors"``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from data.files.crop import DEFAULT_CROP
from data.synthetic.cloth import Cloth, place
from data.synthetic.render import Camera, shade_rgb
from data.synthetic.scene import Table, random_clutter, render_scene

# ranges whose low end must be above 0 (a camera under the table, a towel of no size, logs of 0)
POSITIVE_RANGES = {"height_range", "fx_range", "size_range", "aspect_range", "thickness_range", "wrinkle_range",
                   "tape_range", "apparent_px"}


@dataclass
class WideParams:
    """Ranges of the wide profile; a field overridden in ``GenParams.wide`` narrows one factor."""

    height_range: tuple[float, float] = (0.6, 2.0)  # camera centre above the table top, metres
    tilt_range_deg: tuple[float, float] = (0.0, 40.0)  # angle between the optical axis and the vertical
    roll_range_deg: tuple[float, float] = (-180.0, 180.0)
    fx_range: tuple[float, float] = (360.0, 620.0)  # px at 640x480 (D435 ~384, Azure ~504, Xtion ~570)
    fy_ratio_sd: float = 0.005
    principal_sd_px: float = 8.0  # principal point jitter about the image centre
    size_range: tuple[float, float] = (0.25, 1.4)  # towel's long side, metres, log-uniform
    aspect_range: tuple[float, float] = (1.0, 2.0)  # long side / short side
    thickness_range: tuple[float, float] = (0.001, 0.008)  # one layer, metres
    wrinkle_range: tuple[float, float] = (0.5, 2.0)  # wrinkle amplitude factor (limp > 1 > stiff), log-uniform
    tape_range: tuple[float, float] = (0.02, 0.03)
    # apparent long side in frame px: a towel that fills many frames or is a speck is a setup nobody uses;
    # the towel size is redrawn (up to 20 times) until it falls in this band
    apparent_px: tuple[float, float] = (60.0, 900.0)
    centre_range: tuple[float, float] = (-0.05, 1.05)  # towel centre, as a fraction of the crop (cut by its border)
    state_mix: dict = field(default_factory=lambda: {"flat": 0.15, "fold1": 0.25, "fold2": 0.15, "crumple": 0.45})
    sensor_mix: dict = field(default_factory=lambda: {"structured_light": 0.4, "active_stereo": 0.3,
                                                      "time_of_flight": 0.3})
    towel_value_range: tuple[float, float] = (0.12, 0.95)  # HSV value of the towel: dark towels lose ToF/stereo pixels
    edge_prob: float = 0.3  # the table's edge (and the floor beyond) in view
    clutter_prob: float = 0.4
    clutter_max: int = 3
    second_cloth_prob: float = 0.25

    @classmethod
    def from_overrides(cls, over: dict | None) -> WideParams:
        known = {f.name for f in fields(cls)}
        over = dict(over or {})
        bad = sorted(set(over) - known)
        if bad:
            raise ValueError(f"unknown wide-profile parameter(s): {', '.join(bad)}; known: {', '.join(sorted(known))}")
        defaults = cls()
        for k, v in over.items():  # each value of the type and sense of its default: a bad one is one line
            d = getattr(defaults, k)
            if isinstance(d, tuple):
                if not (isinstance(v, (list, tuple)) and len(v) == 2
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                    raise ValueError(f"{k}: expected [low, high] (two numbers), got {v!r}")
                if not v[0] <= v[1]:
                    raise ValueError(f"{k}: low {v[0]} is above high {v[1]}")
                if k in POSITIVE_RANGES and v[0] <= 0:
                    raise ValueError(f"{k}: must be above 0, got {v!r}")
            elif isinstance(d, dict):
                if not isinstance(v, dict) or not v:
                    raise ValueError(f"{k}: expected an object of weights like {d}, got {v!r}")
                unknown = sorted(set(v) - set(d))
                if unknown:
                    raise ValueError(f"{k}: unknown {unknown[0]!r}; known: {', '.join(d)}")
                if any(not isinstance(x, (int, float)) or x < 0 for x in v.values()) or not sum(v.values()) > 0:
                    raise ValueError(f"{k}: weights must be numbers >= 0, not all 0, got {v!r}")
            elif not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{k}: expected a number >= 0, got {v!r}")
            elif k.endswith("_prob") and v > 1:
                raise ValueError(f"{k}: a probability, at most 1, got {v!r}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in over.items()})

    def to_dict(self) -> dict:
        return asdict(self)


def _choice(rng: np.random.Generator, mix: dict) -> str:
    keys = list(mix)
    p = np.array([mix[k] for k in keys], float)
    return str(keys[int(rng.choice(len(keys), p=p / p.sum()))])


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_camera(w: WideParams, rng: np.random.Generator) -> tuple[Camera, dict]:
    """A pinhole camera above the table looking down, tilted and rolled; and its record."""
    height = float(rng.uniform(*w.height_range))
    tilt = math.radians(float(rng.uniform(*w.tilt_range_deg)))
    direction = float(rng.uniform(0, 2 * math.pi))
    roll = math.radians(float(rng.uniform(*w.roll_range_deg)))
    fx = float(rng.uniform(*w.fx_range))
    fy = fx * (1.0 + float(rng.normal(0, w.fy_ratio_sd)))
    cam = Camera.looking_down(fx, fy, np.array([0.0, 0.0, height]), 0.0, 0.0, roll)
    # tilt by exactly ``tilt`` about a horizontal camera axis at ``direction`` (two successive axis
    # rotations would compose to another angle than the one recorded)
    axis = np.array([math.cos(direction), math.sin(direction), 0.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r_tilt = np.eye(3) + math.sin(tilt) * k + (1 - math.cos(tilt)) * (k @ k)
    cam.rot = r_tilt @ cam.rot
    cam.cx += float(rng.normal(0, w.principal_sd_px))
    cam.cy += float(rng.normal(0, w.principal_sd_px))
    rec = {"height": round(height, 6), "tilt_deg": round(math.degrees(tilt), 4),
           "tilt_direction_deg": round(math.degrees(direction), 4), "roll_deg": round(math.degrees(roll), 4),
           "fx": round(fx, 4), "fy": round(fy, 4), "cx": round(cam.cx, 4), "cy": round(cam.cy, 4)}
    return cam, rec


def table_point(cam: Camera, row: float, col: float) -> np.ndarray:
    """Where the ray through frame pixel (row, col) meets the table top (x, y)."""
    ray = np.array([(col - cam.cx) / cam.fx, (row - cam.cy) / cam.fy, 1.0]) @ cam.rot
    if ray[2] >= 0:  # looking up: cannot happen under the 40 deg tilt limit, but never divide by it
        raise ValueError("the ray does not meet the table")
    return cam.centre[:2] + ray[:2] * (-cam.centre[2] / ray[2])


def _make_cloth(engine: str, kind: str, length: float, width: float, tape: float, thickness: float,
                wrinkle: float, rng: np.random.Generator, params) -> Cloth:
    if engine == "procedural":
        from data.synthetic.procedural import make_state

        # keep the mesh near 60 cells along the long side: a 1.4 m towel at 1 cm would cost 20k vertices
        spacing = max(params.procedural_spacing, length / 60.0)
        return make_state(kind, length, width, tape, rng, spacing, thickness=thickness, wrinkle_scale=wrinkle)
    if engine == "physics":
        from data.synthetic.physics import make_state as make_physics

        spacing = max(params.physics_spacing, length / 25.0)
        return make_physics(kind, length, width, tape, rng, spacing, params.physics_timestep)
    raise ValueError(f"unknown engine {engine!r}; expected physics or procedural")


def _second_cloth(cam: Camera, towel_xy: np.ndarray, towel_r: float, rng: np.random.Generator
                  ) -> tuple[list[Cloth], dict | None]:
    """An untaped cloth partly in view whose corners all fall outside the crop (so no label is missing)."""
    from data.synthetic.procedural import make_state

    crop = DEFAULT_CROP
    length = float(rng.uniform(0.3, 1.0))
    width = length / float(rng.uniform(1.0, 2.0))
    kind = str(rng.choice(["flat", "crumple"]))
    other = make_state(kind, length, width, 0.0, rng, max(0.01, length / 40.0))
    r2 = 0.5 * math.hypot(length, width)
    for _ in range(40):
        # aim its centre just outside a random side of the crop, so that part of it reaches in
        side = int(rng.integers(0, 4))
        t = float(rng.uniform(0, 1))
        rows = (crop.top + t * crop.height, crop.top + t * crop.height, crop.top, crop.top + crop.height)
        cols = (crop.left, crop.left + crop.width, crop.left + t * crop.width, crop.left + t * crop.width)
        out = float(rng.uniform(0.1, 0.6)) * r2 * cam.fx / max(cam.centre[2], 0.1)
        step = ((0, -out), (0, out), (-out, 0), (out, 0))[side]
        try:
            xy = table_point(cam, rows[side] + step[0], cols[side] + step[1])
        except ValueError:
            continue
        if np.linalg.norm(xy - towel_xy) < towel_r + r2 + 0.02:
            continue
        verts = place(other.verts, float(rng.uniform(0, 2 * math.pi)), (float(xy[0]), float(xy[1])))
        rc = cam.project(verts.reshape(-1, 3))
        inside = ((rc[:, 0] >= crop.top) & (rc[:, 0] < crop.top + crop.height)
                  & (rc[:, 1] >= crop.left) & (rc[:, 1] < crop.left + crop.width) & (rc[:, 2] > 0))
        corners = cam.project(np.array([verts[r, c] for r, c in [(0, 0), (0, -1), (-1, -1), (-1, 0)]]))
        m = 12  # px: a corner just outside the crop still shows its tip after the border's blur
        corner_in = ((corners[:, 0] >= crop.top - m) & (corners[:, 0] < crop.top + crop.height + m)
                     & (corners[:, 1] >= crop.left - m) & (corners[:, 1] < crop.left + crop.width + m))
        if inside.mean() > 0.08 and not corner_in.any():
            other.verts = verts
            return [other], {"kind": kind, "length": round(length, 6), "width": round(width, 6),
                             "centre_xy": [round(float(v), 6) for v in xy]}
    return [], None


def attempt_wide(params, index: int, attempt: int, rng: np.random.Generator) -> tuple[dict, dict]:
    """One draw of the wide profile: arrays (depth, rgb, labels, render, cloth, camera) and the meta record."""
    from data.synthetic.common import _low_sat_colour, corner_records, labels_from_render, round_floats
    from data.synthetic.sensor import apply_family, family_params, still_scene

    w = WideParams.from_overrides(params.wide)
    crop = DEFAULT_CROP
    cam, cam_rec = draw_camera(w, rng)
    kind = _choice(rng, w.state_mix)
    target_r = crop.top + crop.height * rng.uniform(*w.centre_range)
    target_c = crop.left + crop.width * rng.uniform(*w.centre_range)
    centre_xy = table_point(cam, target_r, target_c)
    dist = float(np.linalg.norm(np.append(centre_xy, 0.0) - cam.centre))
    for _ in range(20):
        length = _log_uniform(rng, *w.size_range)
        if w.apparent_px[0] <= cam.fx * length / dist <= w.apparent_px[1]:
            break
    width = length / float(rng.uniform(*w.aspect_range))
    tape = float(rng.uniform(*w.tape_range))
    thickness = float(rng.uniform(*w.thickness_range))
    wrinkle = _log_uniform(rng, *w.wrinkle_range)
    yaw = float(rng.uniform(0, 2 * math.pi))
    cloth = _make_cloth(params.engine, kind, length, width, tape, thickness, wrinkle, rng, params)
    cloth.verts = place(cloth.verts, yaw, (float(centre_xy[0]), float(centre_xy[1])))
    cloth.tape_back = tuple(bool(b) for b in rng.uniform(size=4) < params.tape_back_prob)
    towel_r = 0.5 * math.hypot(length, width)

    table = Table()
    if rng.uniform() < w.edge_prob:
        ang = float(rng.uniform(0, 2 * math.pi))
        n = np.array([math.cos(ang), math.sin(ang)])
        point = centre_xy + n * (towel_r + float(rng.uniform(0.02, 0.4)))
        table = Table(tuple(point), tuple(n), float(rng.uniform(0.4, 0.9)))
    clutter = []
    if rng.uniform() < w.clutter_prob:
        spread = 1.5 * towel_r + 0.6 * dist * crop.width / cam.fx
        clutter = random_clutter(rng, (float(centre_xy[0]), float(centre_xy[1]), towel_r), tuple(centre_xy), spread,
                                 int(rng.integers(1, w.clutter_max + 1)))
        if table.edge_point is not None:  # nothing stands on air past the edge
            n = np.asarray(table.edge_normal)
            clutter = [m for m in clutter if (np.asarray(m.info["centre_xy"]) - table.edge_point) @ n < -0.05]
    others, other_rec = [], None
    if rng.uniform() < w.second_cloth_prob:
        others, other_rec = _second_cloth(cam, centre_xy, towel_r, rng)

    rend = render_scene(cloth, cam, table, clutter, others)
    family = _choice(rng, w.sensor_mix)
    sensor = family_params(family, rng)
    if family == "active_stereo":
        # labs run a D4xx at 848x480 or 1280x720 with its temporal filter on, not raw at 640x480: a
        # disparity RMS of 0.02-0.06 px at this frame's fx stands for that (0.032 px is the best raw
        # figure [AG]); raw 640x480 at 2 m leaves no towel relief to learn from (depth-sensors.md)
        sensor.subpixel = float(rng.uniform(0.02, 0.06))
    value = float(rng.uniform(*w.towel_value_range))
    towel_rgb = _low_sat_colour(rng, (0, 360), (0.0, 0.35), (value, value))
    table_rgb = _low_sat_colour(rng, (0, 360), (0.0, 0.35), (0.2, 0.9))
    albedo = np.full(rend.depth.shape, float(table_rgb.mean()) / 255.0, np.float32)
    albedo[rend.cloth] = float(towel_rgb.mean()) / 255.0
    albedo[rend.tape >= 0] = 0.6
    # only time of flight reads the normals (the others take the incidence from depth or ignore it)
    normals = _camera_normals(rend, cam) if family == "time_of_flight" else None
    depth, still = still_scene(lambda r, fr: apply_family(family, rend.depth, cam.fx, r, albedo=albedo,
                                                          normals=normals, params=sensor, frame_rng=fr),
                               rng, params.frames, (params.seed, index, attempt))
    light = np.array([rng.normal(0, 0.35), rng.normal(0, 0.35), 1.0])
    light /= np.linalg.norm(light)
    ambient = float(rng.uniform(0.3, 0.5))
    rgb = shade_rgb(rend, towel_rgb, table_rgb, light, ambient, rng, float(rng.uniform(1.5, 4.0)))
    labels, counts = labels_from_render(rend.tape, params.min_tape_px)
    apparent = cam.fx * length / dist
    meta = {
        "index": index,
        "attempt": attempt,
        "profile": "wide",
        "state": round_floats(cloth.info),
        "towel": {"length": round(length, 6), "width": round(width, 6), "tape": round(tape, 6),
                  "thickness": round(thickness, 6), "wrinkle_scale": round(wrinkle, 6),
                  "grid": list(cloth.grid), "yaw": round(yaw, 6), "tape_back": list(cloth.tape_back),
                  "centre_xy": [round(float(v), 6) for v in centre_xy], "apparent_px": round(apparent, 3)},
        "camera": cam.to_dict(),
        "wide": {"camera": cam_rec, "sensor": {"family": family, "params": round_floats(sensor.to_dict())},
                 "table": table.to_dict(), "clutter": [m.info for m in clutter], "second_cloth": other_rec},
        "factors": {"height": cam_rec["height"], "tilt_deg": cam_rec["tilt_deg"], "fx": cam_rec["fx"],
                    "sensor": family, "size": round(length, 6), "engine": params.engine,
                    "clutter": bool(clutter), "table_edge": table.edge_point is not None,
                    "second_cloth": other_rec is not None, "state": kind},
        "colours": {"towel": np.round(towel_rgb, 3).tolist(), "table": np.round(table_rgb, 3).tolist(),
                    "light": np.round(light, 6).tolist(), "ambient": round(ambient, 6)},
        "corners": corner_records(cloth, cam, rend, labels, counts),
    }
    return {"depth": depth, "frames": still, "rgb": rgb, "labels": labels, "render": rend, "cloth": cloth,
            "camera": cam}, meta


def _camera_normals(rend, cam: Camera) -> np.ndarray:
    """Unit surface normals (H, W, 3) in the camera frame: the table's +z, the cloth's from the render.

    Clutter and the floor take the table's normal (their sides are rare and small in view)."""
    n_world = np.zeros(rend.depth.shape + (3,), np.float32)
    n_world[..., 2] = 1.0
    n_world.reshape(-1, 3)[rend.pix] = rend.normal
    return n_world @ cam.rot.T.astype(np.float32)
