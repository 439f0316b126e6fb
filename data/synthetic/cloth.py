"""The towel as a triangle mesh: a regular grid of vertices with material coordinates.

World frame used by every engine and the renderer: metres, the table is the
plane ``z = 0``, ``z`` points up. Material coordinates ``uv`` are the flat
towel's coordinates in metres (``0 <= u <= length``, ``0 <= v <= width``); the
renderer reads the tapes from them, so a tape is a square of the cloth itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Corner k of the flat towel carries tape COLORS[k] (red, green, yellow, blue),
# going round the rectangle: (0,0), (L,0), (L,W), (0,W) in (u, v).
CORNER_UV_SIGN = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)


@dataclass
class Cloth:
    """A towel mesh: ``verts`` (ny, nx, 3) world positions and its flat size."""

    verts: np.ndarray
    length: float  # side along u (the grid's columns), metres
    width: float  # side along v (the grid's rows), metres
    tape: float  # side of the square corner tapes, metres
    info: dict = field(default_factory=dict)  # how the state was made, for meta.json
    # per corner: does its tape also wrap round onto the back face? (else the top face only,
    # so a flipped-over corner shows bare cloth)
    tape_back: tuple[bool, bool, bool, bool] = (True, True, True, True)

    @property
    def grid(self) -> tuple[int, int]:
        return self.verts.shape[0], self.verts.shape[1]

    def uv(self) -> np.ndarray:
        """Material coordinates (ny, nx, 2) of the grid."""
        ny, nx = self.grid
        u = np.linspace(0.0, self.length, nx)
        v = np.linspace(0.0, self.width, ny)
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv], axis=-1)

    def corner_index(self) -> list[tuple[int, int]]:
        """Grid (row, col) of the four corners in tape order."""
        ny, nx = self.grid
        return [(0, 0), (0, nx - 1), (ny - 1, nx - 1), (ny - 1, 0)]

    def corners(self) -> np.ndarray:
        """World positions (4, 3) of the geometric corners in tape order."""
        return np.array([self.verts[r, c] for r, c in self.corner_index()])


def grid_faces(ny: int, nx: int) -> np.ndarray:
    """Triangles (F, 3) of flat indices into a (ny, nx) grid, two per cell."""
    idx = np.arange(ny * nx).reshape(ny, nx)
    a = idx[:-1, :-1].ravel()
    b = idx[:-1, 1:].ravel()
    c = idx[1:, :-1].ravel()
    d = idx[1:, 1:].ravel()
    # alternate the diagonal so the mesh has no preferred fold direction
    flip = ((np.arange(ny - 1)[:, None] + np.arange(nx - 1)[None, :]) % 2).ravel().astype(bool)
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([a, d, c], 1), np.stack([b, d, c], 1))
    return np.concatenate([t1, t2], axis=0)


def flat_grid(length: float, width: float, spacing: float) -> np.ndarray:
    """A flat (ny, nx, 3) grid centred on the origin at height 0."""
    nx = max(3, int(round(length / spacing)) + 1)
    ny = max(3, int(round(width / spacing)) + 1)
    x = np.linspace(-length / 2, length / 2, nx)
    y = np.linspace(-width / 2, width / 2, ny)
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, np.zeros_like(xx)], axis=-1)


def vertex_normals(verts: np.ndarray) -> np.ndarray:
    """Unit normals (ny, nx, 3) of a grid surface from central differences."""
    du = np.gradient(verts, axis=1)
    dv = np.gradient(verts, axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def place(verts: np.ndarray, yaw: float, xy: tuple[float, float]) -> np.ndarray:
    """Rotate a mesh about the vertical by ``yaw`` around its x/y centre, then move it to ``xy``."""
    c, s = np.cos(yaw), np.sin(yaw)
    centre = 0.5 * (verts[..., :2].reshape(-1, 2).min(0) + verts[..., :2].reshape(-1, 2).max(0))
    p = verts[..., :2] - centre
    out = verts.copy()
    out[..., 0] = c * p[..., 0] - s * p[..., 1] + xy[0]
    out[..., 1] = s * p[..., 0] + c * p[..., 1] + xy[1]
    return out
