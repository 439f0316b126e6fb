"""Software rendering of the towel on the table: a vectorised numpy triangle z-buffer.

No OpenGL. Pixel centres are integer (row, col) coordinates, the convention of
the labels. The renderer returns the ideal depth (camera z, metres), the tape id
seen at each pixel (-1 none, 0..3 in tape order), and the interpolated material
coordinates and normals from which the RGB image is shaded.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from data.files.crop import FRAME_SHAPE
from data.synthetic.cloth import CORNER_UV_SIGN, Cloth, grid_faces, vertex_normals


@dataclass
class Camera:
    """A pinhole camera: intrinsics in pixels and a world-to-camera pose."""

    fx: float
    fy: float
    cx: float
    cy: float
    rot: np.ndarray  # (3, 3) world-to-camera rotation
    centre: np.ndarray  # (3,) camera centre in the world
    height_px: int = FRAME_SHAPE[0]
    width_px: int = FRAME_SHAPE[1]

    @classmethod
    def looking_down(cls, fx: float, fy: float, centre: np.ndarray, tilt_x: float, tilt_y: float,
                     roll: float = 0.0, shape: tuple[int, int] = FRAME_SHAPE) -> Camera:
        """A camera above the table looking down, tilted by small angles (radians)."""
        r0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # image x = world x, image y = -world y

        def rx(a: float) -> np.ndarray:
            return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

        def ry(a: float) -> np.ndarray:
            return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

        def rz(a: float) -> np.ndarray:
            return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

        rot = rz(roll) @ ry(tilt_y) @ rx(tilt_x) @ r0
        h, w = shape
        return cls(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0, rot, np.asarray(centre, float), h, w)

    def to_camera(self, pts: np.ndarray) -> np.ndarray:
        """World points (..., 3) in camera coordinates."""
        # three products and two sums per coordinate as elementwise ops, not ``@``: BLAS chooses its kernel
        # (FMA or not, summation order) by CPU, which moved rendered depths by up to 1e-14 m
        d = pts - self.centre
        r = self.rot
        return np.stack([d[..., 0] * r[i, 0] + d[..., 1] * r[i, 1] + d[..., 2] * r[i, 2] for i in range(3)], -1)

    def project(self, pts: np.ndarray) -> np.ndarray:
        """World points (..., 3) to (row, col, z) in the full frame."""
        pc = self.to_camera(pts)
        z = pc[..., 2]
        col = self.fx * pc[..., 0] / z + self.cx
        row = self.fy * pc[..., 1] / z + self.cy
        return np.stack([row, col, z], axis=-1)

    def table_depth(self) -> np.ndarray:
        """Camera z of the table plane ``z = 0`` at every pixel (inf where the ray misses it)."""
        rows = (np.arange(self.height_px) - self.cy) / self.fy
        cols = (np.arange(self.width_px) - self.cx) / self.fx
        r = self.rot[:, 2]  # world z of a ray direction d is (rot.T @ d)[2] = d . rot[:, 2]
        dz_world = cols[None, :] * r[0] + rows[:, None] * r[1] + r[2]
        with np.errstate(divide="ignore"):
            t = -self.centre[2] / dz_world
        return np.where(t > 0, t, np.inf)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rot"] = np.round(self.rot, 9).tolist()
        d["centre"] = np.round(self.centre, 9).tolist()
        return d


def rasterize(rcz: np.ndarray, faces: np.ndarray, shape: tuple[int, int]):
    """Z-buffer triangles given per-vertex (row, col, z).

    Returns ``face`` (H, W) int (-1 where empty), perspective-correct
    barycentrics ``bary`` (H, W, 3) and ``depth`` (H, W) (inf where empty).
    """
    face = np.full(shape, -1, np.int64)
    bary = np.zeros(shape + (3,))
    depth = np.full(shape, np.inf)
    p, f, b, zz = rasterize_sparse(rcz, faces, shape)
    face.ravel()[p] = f
    depth.ravel()[p] = zz
    bary.reshape(-1, 3)[p] = b
    return face, bary, depth


def rasterize_sparse(rcz: np.ndarray, faces: np.ndarray, shape: tuple[int, int]):
    """Like :func:`rasterize` but only for the covered pixels: flat index, face, barycentrics, depth."""
    h, w = shape
    tri = rcz[faces]  # (F, 3, 3)
    r, c, z = tri[..., 0], tri[..., 1], tri[..., 2]
    rmin = np.clip(np.ceil(r.min(1)), 0, h).astype(np.int64)
    rmax = np.clip(np.floor(r.max(1)), -1, h - 1).astype(np.int64)
    cmin = np.clip(np.ceil(c.min(1)), 0, w).astype(np.int64)
    cmax = np.clip(np.floor(c.max(1)), -1, w - 1).astype(np.int64)
    nh = np.maximum(rmax - rmin + 1, 0)
    nw = np.maximum(cmax - cmin + 1, 0)
    ok = (nh > 0) & (nw > 0) & np.all(z > 1e-3, axis=1)
    fid = np.nonzero(ok)[0]
    if len(fid) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    # per-face edge functions b_i(row, col) = A_i row + B_i col + C_i, so each candidate pixel
    # costs a few gathers instead of re-deriving the triangle
    r0, r1, r2 = r[fid, 0], r[fid, 1], r[fid, 2]
    c0, c1, c2 = c[fid, 0], c[fid, 1], c[fid, 2]
    area = (r1 - r0) * (c2 - c0) - (c1 - c0) * (r2 - r0)
    good = np.abs(area) > 1e-12
    inv = np.where(good, 1.0 / np.where(good, area, 1.0), 0.0)
    coef = np.stack([
        (c1 - c2) * inv, (r2 - r1) * inv, (r1 * c2 - c1 * r2) * inv,
        (c2 - c0) * inv, (r0 - r2) * inv, (r2 * c0 - c2 * r0) * inv,
    ], 1)
    cnt = np.where(good, nh[fid] * nw[fid], 0)
    local = np.repeat(np.arange(len(fid)), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    k = np.arange(cnt.sum()) - start
    nwl = nw[fid][local]
    pr = rmin[fid][local] + k // nwl
    pc = cmin[fid][local] + k % nwl
    cf = coef[local]
    b0 = cf[:, 0] * pr + cf[:, 1] * pc + cf[:, 2]
    b1 = cf[:, 3] * pr + cf[:, 4] * pc + cf[:, 5]
    b2 = 1.0 - b0 - b1
    eps = -1e-9
    inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    f, pr, pc, b0, b1, b2 = fid[local[inside]], pr[inside], pc[inside], b0[inside], b1[inside], b2[inside]
    if len(f) == 0:  # bounding boxes touched pixels, but no pixel centre lies inside a triangle
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    iz = b0 / z[f, 0] + b1 / z[f, 1] + b2 / z[f, 2]  # 1/z is linear in screen space
    zz = 1.0 / iz
    pix = pr * w + pc
    # one sort by pixel then depth: depth scaled into [0, 0.5) rides below the integer pixel index
    order = np.argsort(pix + 0.5 * zz / (zz.max() + 1.0), kind="stable")
    pix_s = pix[order]
    first = np.ones(len(pix_s), bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    sel = order[first]
    fs = f[sel]
    pb = np.stack([b0[sel] / z[fs, 0], b1[sel] / z[fs, 1], b2[sel] / z[fs, 2]], -1) * zz[sel, None]
    return pix[sel], fs, pb, zz[sel]


def tape_of_uv(uv: np.ndarray, length: float, width: float, tape: float) -> np.ndarray:
    """Tape id (-1 none, 0..3) of material points (..., 2): a square of side ``tape`` at each corner."""
    out = np.full(uv.shape[:-1], -1, np.int64)
    size = np.array([length, width])
    for k, sign in enumerate(CORNER_UV_SIGN):
        corner = sign * size
        d = np.abs(uv - corner)
        out[(d[..., 0] <= tape) & (d[..., 1] <= tape)] = k
    return out


@dataclass
class Render:
    """What one frame shows, before the sensor model."""

    depth: np.ndarray  # (H, W) camera z in metres, table where no cloth
    cloth: np.ndarray  # (H, W) bool, the cloth is seen
    tape: np.ndarray  # (H, W) int, tape id seen (-1 none)
    pix: np.ndarray  # (P,) flat indices of the cloth pixels
    normal: np.ndarray  # (P, 3) world normal of the cloth at those pixels (the table's is +z)
    table_depth: np.ndarray  # (H, W) depth of the bare table


def render(cloth: Cloth, cam: Camera) -> Render:
    """Render the towel on the table with ``cam``."""
    return render_layers(cloth, cam, cam.table_depth())


def render_layers(cloth: Cloth, cam: Camera, table: np.ndarray) -> Render:
    """Render the towel in front of a background depth map ``table`` (the table, or a whole scene)."""
    ny, nx = cloth.grid
    faces = grid_faces(ny, nx)
    rcz = cam.project(cloth.verts.reshape(-1, 3))
    shape = (cam.height_px, cam.width_px)
    pix, f, b, zz = rasterize_sparse(rcz, faces, shape)
    # the cloth never goes below the table; where a vertex touches it, the table wins
    keep = zz < table.ravel()[pix]
    pix, f, b, zz = pix[keep], f[keep], b[keep], zz[keep]
    uv = cloth.uv().reshape(-1, 2)
    nrm = vertex_normals(cloth.verts).reshape(-1, 3)
    tri = faces[f]
    uv_px = np.einsum("nk,nkd->nd", b, uv[tri])
    n_px = np.einsum("nk,nkd->nd", b, nrm[tri])
    n_px /= np.maximum(np.linalg.norm(n_px, axis=-1, keepdims=True), 1e-12)
    tape = np.full(shape, -1, np.int64)
    ids = tape_of_uv(uv_px, cloth.length, cloth.width, cloth.tape)
    back = np.array(cloth.tape_back, bool)
    if not back.all():
        # a tape stuck on the top face only (normal +z when flat): seen from its back,
        # the corner shows bare cloth
        front = n_px @ -cam.rot[2] > 0
        ids = np.where(front | (ids < 0) | back[np.maximum(ids, 0)], ids, -1)
    tape.ravel()[pix] = ids
    seen = np.zeros(shape, bool)
    seen.ravel()[pix] = True
    full_depth = table.copy()
    full_depth.ravel()[pix] = zz
    return Render(full_depth, seen, tape, pix, n_px, table)


def tape_footprint(cloth: Cloth, cam: Camera, k: int) -> int:
    """Pixels tape ``k`` would cover if nothing hid it (its own triangles rendered alone)."""
    ny, nx = cloth.grid
    faces = grid_faces(ny, nx)
    uv = cloth.uv().reshape(-1, 2)
    size = np.array([cloth.length, cloth.width])
    corner = CORNER_UV_SIGN[k] * size
    near = np.all(np.abs(uv - corner) <= cloth.tape + 1.5 * max(cloth.length / (nx - 1), cloth.width / (ny - 1)), -1)
    sub = faces[np.any(near[faces], axis=1)]
    rcz = cam.project(cloth.verts.reshape(-1, 3))
    _, f, b, _ = rasterize_sparse(rcz, sub, (cam.height_px, cam.width_px))
    uv_px = np.einsum("nk,nkd->nd", b, uv[sub[f]])
    ids = tape_of_uv(uv_px, cloth.length, cloth.width, cloth.tape)
    if not cloth.tape_back[k]:
        nrm = vertex_normals(cloth.verts).reshape(-1, 3)
        n_px = np.einsum("nk,nkd->nd", b, nrm[sub[f]])
        ids = np.where(n_px @ -cam.rot[2] > 0, ids, -1)
    return int(np.count_nonzero(ids == k))


def shade_rgb(rend: Render, towel_rgb: np.ndarray, table_rgb: np.ndarray, light: np.ndarray,
              ambient: float, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Lambertian RGB image (uint8) with the corner tapes; two-sided lighting for the cloth.

    The pixel noise is triangular (the sum of two uniform bytes) with standard deviation
    ``noise``: a third of the cost of Gaussian draws; the depth models never see the RGB image
    (only ``--depth False`` trains on it), the HSV annotation finds every tape in it.
    """
    tape_rgb = np.array([[205, 25, 25], [30, 160, 50], [225, 200, 25], [30, 55, 200]], np.float32)
    palette = np.concatenate([tape_rgb, towel_rgb[None].astype(np.float32), table_rgb[None].astype(np.float32)])
    # palette index: tapes 0..3, towel 4, table 5
    idx = np.where(rend.cloth, 4, 5).astype(np.uint8)
    on_tape = rend.tape >= 0
    idx[on_tape] = rend.tape[on_tape]
    shade = np.full(idx.shape, ambient + (1 - ambient) * abs(float(light[2])), np.float32)
    shade.ravel()[rend.pix] = ambient + (1 - ambient) * np.abs(rend.normal @ light)
    # tapes are glossy and bright; keep their value high so a fixed HSV threshold finds them
    shade[on_tape] = 0.75 + 0.25 * shade[on_tape]
    img = np.take(palette, idx, axis=0)
    img *= shade[..., None]
    u = np.frombuffer(rng.bytes(2 * img.size), np.uint8).reshape(2, *img.shape)
    step = np.float32(noise * math.sqrt(6.0) / 256.0)  # the sum of two bytes has sd 256 / sqrt(6)
    img += (u[0].astype(np.int16) + u[1]) * step
    img -= 255 * step
    np.rint(img, out=img)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
