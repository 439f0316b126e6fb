"""What lies around the towel in the wide profile: the table (its edge and the floor below it),
clutter objects on the table, and a second cloth partly in view; and the z-buffer that composes them.

World frame as in :mod:`data.synthetic.cloth`: metres, the table top is ``z = 0``, ``z`` up. Objects are
triangle meshes rendered with :func:`data.synthetic.render.rasterize_sparse`, so occlusion between the towel,
the clutter and the table is exact per pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from data.synthetic.cloth import grid_faces
from data.synthetic.render import Camera, Render, rasterize_sparse, render_layers


@dataclass
class Table:
    """The table top ``z = 0``, optionally ending at a straight edge beyond which the floor lies.

    The edge is the line ``{p : n . (p - point) = 0}``; the table is where ``n . (p - point) <= 0``.
    """

    edge_point: tuple[float, float] | None = None
    edge_normal: tuple[float, float] | None = None
    floor_drop: float = 0.75  # floor below the table top, metres

    def depth(self, cam: Camera) -> np.ndarray:
        """Camera z of the table (or the floor past its edge) at every pixel; inf where the ray misses."""
        rows = (np.arange(cam.height_px) - cam.cy) / cam.fy
        cols = (np.arange(cam.width_px) - cam.cx) / cam.fx
        # world direction of each pixel's ray with unit camera z: d_world = rot.T @ (x, y, 1)
        dirs = (cols[None, :, None] * cam.rot[0] + rows[:, None, None] * cam.rot[1] + cam.rot[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = -cam.centre[2] / dirs[..., 2]
        t_top = np.where(t_top > 0, t_top, np.inf)
        if self.edge_point is None:
            return t_top
        hit = cam.centre[None, None, :2] + dirs[..., :2] * np.where(np.isfinite(t_top), t_top, 0)[..., None]
        n = np.asarray(self.edge_normal, float)
        on_table = (hit - np.asarray(self.edge_point)) @ n <= 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = -(cam.centre[2] + self.floor_drop) / dirs[..., 2]
        t_floor = np.where(t_floor > 0, t_floor, np.inf)
        # a ray that passes the edge above the table top meets the floor (the table's side is not modelled)
        return np.where(on_table & np.isfinite(t_top), t_top, t_floor)

    def to_dict(self) -> dict:
        if self.edge_point is None:
            return {"edge": None}
        return {"edge": {"point": [round(float(v), 6) for v in self.edge_point],
                         "normal": [round(float(v), 6) for v in self.edge_normal],
                         "floor_drop": round(float(self.floor_drop), 6)}}


@dataclass
class Mesh:
    """A rigid object on the table: vertices (N, 3) and triangles (F, 3), with what it is for meta.json."""

    verts: np.ndarray
    faces: np.ndarray
    info: dict = field(default_factory=dict)


def box(centre_xy: tuple[float, float], size: tuple[float, float, float], yaw: float) -> Mesh:
    """A box standing on the table (top and four sides; the bottom is never seen)."""
    sx, sy, sz = size
    x = np.array([-1, 1, 1, -1]) * sx / 2
    y = np.array([-1, -1, 1, 1]) * sy / 2
    c, s = math.cos(yaw), math.sin(yaw)
    xr, yr = c * x - s * y + centre_xy[0], s * x + c * y + centre_xy[1]
    bottom = np.stack([xr, yr, np.zeros(4)], 1)
    top = np.stack([xr, yr, np.full(4, sz)], 1)
    verts = np.concatenate([bottom, top])
    faces = [[4, 5, 6], [4, 6, 7]]
    for i in range(4):
        j = (i + 1) % 4
        faces += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
    return Mesh(verts, np.array(faces), {"kind": "box", "centre_xy": [round(float(v), 6) for v in centre_xy],
                                         "size": [round(float(v), 6) for v in size], "yaw": round(yaw, 6)})


def cylinder(centre_xy: tuple[float, float], radius: float, height: float, segments: int = 24) -> Mesh:
    """An upright cylinder on the table (a cup, a can, a bottle)."""
    a = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([centre_xy[0] + radius * np.cos(a), centre_xy[1] + radius * np.sin(a)], 1)
    bottom = np.concatenate([ring, np.zeros((segments, 1))], 1)
    top = np.concatenate([ring, np.full((segments, 1), height)], 1)
    cap = np.array([[centre_xy[0], centre_xy[1], height]])
    verts = np.concatenate([bottom, top, cap])
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, j, segments + j], [i, segments + j, segments + i], [2 * segments, segments + i, segments + j]]
    return Mesh(verts, np.array(faces), {"kind": "cylinder", "centre_xy": [round(float(v), 6) for v in centre_xy],
                                         "radius": round(radius, 6), "height": round(height, 6)})


def mesh_depth(meshes: list[Mesh], cam: Camera) -> np.ndarray:
    """Nearest camera z of the meshes at every pixel (inf where none)."""
    shape = (cam.height_px, cam.width_px)
    out = np.full(shape[0] * shape[1], np.inf)
    for m in meshes:
        pix, _, _, zz = rasterize_sparse(cam.project(m.verts), m.faces, shape)
        np.minimum.at(out, pix, zz)
    return out.reshape(shape)


def random_clutter(rng: np.random.Generator, keep_out: tuple[float, float, float], around: tuple[float, float],
                   spread: float, count: int) -> list[Mesh]:
    """``count`` boxes and cylinders within ``spread`` of ``around``, none inside the towel's circle ``keep_out``
    (centre x, y, radius): clutter stands beside the towel, it does not lie on it."""
    out: list[Mesh] = []
    kx, ky, kr = keep_out
    for _ in range(count):
        for _try in range(20):
            is_box = rng.uniform() < 0.6
            size = (rng.uniform(0.05, 0.25), rng.uniform(0.05, 0.25), rng.uniform(0.03, 0.25)) if is_box else \
                (rng.uniform(0.025, 0.08), rng.uniform(0.05, 0.25))
            reach = (math.hypot(size[0], size[1]) / 2) if is_box else size[0]
            ang = rng.uniform(0, 2 * math.pi)
            dist = rng.uniform(0, spread)
            cx, cy = around[0] + dist * math.cos(ang), around[1] + dist * math.sin(ang)
            if math.hypot(cx - kx, cy - ky) < kr + reach + 0.01:
                continue
            if any(math.hypot(cx - m.info["centre_xy"][0], cy - m.info["centre_xy"][1]) < reach + 0.15 for m in out):
                continue
            out.append(box((cx, cy), size, float(rng.uniform(0, math.pi))) if is_box
                       else cylinder((cx, cy), size[0], size[1]))
            break
    return out


def render_scene(cloth, cam: Camera, table: Table, extras: list[Mesh], others: list = ()) -> Render:
    """Render the towel among the table, clutter meshes and other (untaped) cloths.

    The background (table, floor, clutter, other cloths) is one depth map; the towel is drawn in front
    of it where it is nearer, so a tall box seen from a tilted camera hides the towel behind it.
    """
    background = table.depth(cam)
    meshes = list(extras)
    for o in others:
        ny, nx = o.grid
        meshes.append(Mesh(o.verts.reshape(-1, 3), grid_faces(ny, nx)))
    if meshes:
        background = np.minimum(background, mesh_depth(meshes, cam))
    return render_layers(cloth, cam, background)
