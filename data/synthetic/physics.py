"""Physics towel states: a MuJoCo 2-D ``flexcomp`` cloth grasped, moved and dropped on a table.

No OpenGL: only ``mj_step``. Settings follow the measurements in the project's
reference notes (discrete integrator, CG solver, bending elasticity, no
self-collision). A grasp is a mocap body tied to one vertex by a ``connect``
equality that is switched on and off.

Self-collision is off because it made a sample cost 5-14 s and often never
settled. Layers may then sink into each other where the cloth lands on itself;
:func:`stack_layers` puts them back in landing order (what lands later lies on
top) by lifting a vertex one cloth thickness above the earlier-landed cloth
under it, before rendering. Visibility is still decided by the renderer's z-buffer.
"""

from __future__ import annotations

import math

import numpy as np

from data.synthetic.cloth import Cloth, flat_grid
from data.synthetic.procedural import wrinkles

RADIUS = 0.004  # vertex collision radius: the cloth's mid-surface rests this high
THICKNESS = 0.004  # lift of a layer over the one under it
AIR = 0.02  # a vertex above this height is "in the air" for the landing order
SETTLE_SPEED = 0.01  # m/s: settled when every vertex moves slower
MAX_SETTLE = 2.5  # s
# Grid (metres) for every position written into MuJoCo (initial vertices, the grip). The simulation amplifies a
# 1-ulp change of its input (1e-18 m) to up to 7 mm of folded cloth, so numpy's CPU-dependent SIMD paths (sin, exp,
# BLAS dot products) would otherwise change the towel from one CPU to the next; snapped, a one-ulp difference
# changes the input only when the value lies within that ulp of a grid boundary (a chance of 2e-9 for a 1 cm
# height, 6e-8 for a 30 cm coordinate), and 1 nm is far below anything the physics resolves. MuJoCo itself
# is one code path on every x86 CPU with AVX (its library has AVX code, no FMA, no run-time dispatch).
INPUT_GRID = 1e-9


def snap(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to the nearest multiple of :data:`INPUT_GRID` (see there)."""
    return np.rint(np.asarray(x, np.float64) / INPUT_GRID) * INPUT_GRID


def _xml(nx: int, ny: int, spacing: float, timestep: float, z0: float) -> str:
    iters = 30 if timestep <= 0.01 else 20
    return f"""
<mujoco>
  <option timestep="{timestep}" integrator="discrete" solver="CG" iterations="{iters}" tolerance="1e-5"/>
  <worldbody>
    <geom name="table" type="plane" size="3 3 0.1" friction="0.9 0.01 0.001" condim="3"/>
    <body name="grip" mocap="true" pos="0 0 1"/>
    <flexcomp name="towel" type="grid" count="{nx} {ny} 1" spacing="{spacing} {spacing} {spacing}"
              pos="0 0 {z0}" radius="{RADIUS}" dim="2" mass="0.25">
      <edge equality="true"/>
      <elasticity young="5e4" poisson="0.2" thickness="0.003" elastic2d="bend" damping="1e-3"/>
      <contact selfcollide="none" condim="3" friction="0.9 0.01 0.001"/>
    </flexcomp>
  </worldbody>
  <equality>
    <connect name="grasp" body1="grip" body2="towel_0" anchor="0 0 0" active="false"/>
  </equality>
</mujoco>
"""


class TowelSim:
    """One MuJoCo towel with a single grasp, stepped through scripted motions."""

    def __init__(self, nx: int, ny: int, spacing: float, timestep: float, init: np.ndarray | None = None):
        import mujoco

        self.mj = mujoco
        self.nx, self.ny, self.dt = nx, ny, timestep
        z0 = 0.02
        self.m = mujoco.MjModel.from_xml_string(_xml(nx, ny, spacing, timestep, z0))
        self.d = mujoco.MjData(self.m)
        self.eq = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_EQUALITY, "grasp")
        self.vbody = np.array(self.m.flex_vertbodyid[:nx * ny])
        self.rest = np.array(self.m.body_pos[self.vbody])  # slide joints measure from here
        if init is not None:
            self.d.qpos[:] = (snap(init).reshape(-1, 3) - self.rest).ravel()
        mujoco.mj_forward(self.m, self.d)
        self.time = 0.0
        self.last_air = np.zeros(nx * ny)
        self.steps = 0

    # flex vertex i sits at grid column i // ny, row i % ny
    def vid(self, row: int, col: int) -> int:
        return col * self.ny + row

    def pos(self) -> np.ndarray:
        return np.array(self.d.flexvert_xpos[:self.nx * self.ny])

    def grid(self) -> np.ndarray:
        """Vertex positions as a (ny, nx, 3) grid."""
        return self.pos().reshape(self.nx, self.ny, 3).transpose(1, 0, 2)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.mj.mj_step(self.m, self.d)
            self.steps += 1
            self.time += self.dt
        air = self.pos()[:, 2] > AIR
        self.last_air[air] = self.time

    def grasp(self, vertex: int) -> None:
        self.m.eq_obj2id[self.eq] = self.vbody[vertex]
        self.m.eq_data[self.eq, :6] = 0.0
        self.set_grip(self.pos()[vertex])
        self.d.eq_active[self.eq] = 1

    def set_grip(self, xyz: np.ndarray) -> None:
        self.d.mocap_pos[0] = snap(xyz)  # see INPUT_GRID

    def release(self) -> None:
        self.d.eq_active[self.eq] = 0

    def move(self, target: np.ndarray, duration: float) -> None:
        """Move the grip to ``target`` along a smooth (smoothstep) straight path."""
        start = np.array(self.d.mocap_pos[0])
        n = max(1, int(round(duration / self.dt)))
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3 - 2 * s)
            self.set_grip(start + s * (np.asarray(target) - start))
            self.step(1)

    def settle(self, max_time: float = MAX_SETTLE, min_time: float = 0.2) -> float:
        t0 = self.time
        while self.time - t0 < max_time:
            self.step(5)
            if self.time - t0 >= min_time and np.abs(self.d.qvel).max() < SETTLE_SPEED:
                break
        return self.time - t0


def stack_layers(verts: np.ndarray, last_air: np.ndarray, spacing: float) -> np.ndarray:
    """Lift vertices that landed on earlier-landed cloth one thickness above it (see module doc)."""
    ny, nx = verts.shape[:2]
    p = verts.reshape(-1, 3).copy()
    t = last_air.reshape(nx, ny).T.ravel()  # grid order (row-major over (ny, nx))
    rows, cols = np.divmod(np.arange(ny * nx), nx)
    order = np.argsort(t, kind="stable")
    r2 = (0.8 * spacing) ** 2
    done = np.zeros(len(p), bool)
    lift = np.zeros(len(p))
    for i in order:
        # cloth under i that is not i's own neighbourhood on the grid
        far = (np.abs(rows - rows[i]) > 2) | (np.abs(cols - cols[i]) > 2)
        under = done & far & (np.sum((p[:, :2] - p[i, :2]) ** 2, axis=1) < r2) & (t < t[i] - 1e-9)
        if np.any(under):
            top = p[under, 2].max()
            if p[i, 2] < top + THICKNESS:
                lift[i] = top + THICKNESS - p[i, 2]
                p[i, 2] = top + THICKNESS
        done[i] = True
    # spread the lift a little so a lifted patch has no single-vertex spikes
    lg = lift.reshape(ny, nx)
    pad = np.pad(lg, 1, mode="edge")
    smooth = np.maximum(lg, 0.5 * (pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:]) / 2)
    out = verts.copy()
    out[..., 2] = verts[..., 2] + smooth
    return out


def make_state(kind: str, length: float, width: float, tape: float, rng: np.random.Generator,
               spacing: float = 0.02, timestep: float = 0.01) -> Cloth:
    """Simulate one towel state of ``kind`` (flat, fold1, fold2, crumple), centred on the origin."""
    nx = max(3, int(round(length / spacing)) + 1)
    ny = max(3, int(round(width / spacing)) + 1)
    length, width = (nx - 1) * spacing, (ny - 1) * spacing
    init = flat_grid(length, width, spacing)
    uv = np.stack(np.meshgrid(np.linspace(0, length, nx), np.linspace(0, width, ny)), -1)
    amp = 0.004 if kind == "flat" else 0.002
    init[..., 2] = RADIUS + 0.005 + wrinkles(uv, rng, amp, 2, int(rng.integers(1, 4)))
    # the flexcomp grid is column-major (x index slowest)
    sim = TowelSim(nx, ny, spacing, timestep, init.transpose(1, 0, 2))
    info: dict = {"kind": kind, "engine": "physics", "spacing": spacing, "timestep": timestep}
    actions = []
    if kind == "flat":
        sim.settle(0.6, 0.2)
    elif kind in ("fold1", "fold2"):
        sim.settle(0.3, 0.1)
        for i in range(1 if kind == "fold1" else 2):
            if i:
                sim.release()  # the first fold partly springs back: a soft, bulging fold
            actions.append(_fold(sim, rng))
        sim.settle(0.6, 0.2)
    elif kind == "crumple":
        sim.settle(0.1, 0.05)
        actions.append(_lift_drop(sim, rng))
        sim.settle(MAX_SETTLE, 0.3)
    else:
        raise ValueError(f"unknown state {kind!r}")
    verts = stack_layers(sim.grid(), sim.last_air, spacing)
    verts[..., 2] = np.maximum(verts[..., 2], RADIUS * 0.5)
    info["actions"] = actions
    info["steps"] = sim.steps
    info["max_speed_end"] = float(np.abs(sim.d.qvel).max())
    return Cloth(verts, length, width, tape, info)


def _boundary_vertex(sim: TowelSim, rng: np.random.Generator) -> tuple[int, int]:
    """A random vertex on the towel's border, corners more likely (people fold by corners and edges)."""
    ny, nx = sim.ny, sim.nx
    if rng.uniform() < 0.75:
        return [(0, 0), (0, nx - 1), (ny - 1, nx - 1), (ny - 1, 0)][int(rng.integers(0, 4))]
    side = int(rng.integers(0, 4))
    if side == 0:
        return 0, int(rng.integers(0, nx))
    if side == 1:
        return ny - 1, int(rng.integers(0, nx))
    if side == 2:
        return int(rng.integers(0, ny)), 0
    return int(rng.integers(0, ny)), nx - 1


def _fold(sim: TowelSim, rng: np.random.Generator) -> dict:
    """Pick a border vertex, carry it over the towel across a fold line, lay it down, let go."""
    r, c = _boundary_vertex(sim, rng)
    v = sim.vid(r, c)
    p = sim.pos()
    start = p[v].copy()
    corners = [(0, 0), (0, sim.nx - 1), (sim.ny - 1, sim.nx - 1), (sim.ny - 1, 0)]
    u = rng.uniform()
    if (r, c) in corners and u < 0.7:
        # lay the corner on the neighbouring corner (fold in half) or on the opposite one
        # (fold along the diagonal); mostly precisely, so the lower tape is covered,
        # sometimes a little off, so that two corners lie a few pixels apart
        k = corners.index((r, c))
        step = (1 if rng.uniform() < 0.5 else 3) if u < 0.3 else 2
        other = corners[(k + step) % 4]
        corner_xy = p[sim.vid(*other), :2]
        out_dir = corner_xy - p[:, :2].mean(0)
        out_dir /= max(float(np.linalg.norm(out_dir)), 1e-9)
        if rng.uniform() < 0.65:
            # a little past the corner: the flap covers the lower tape, as a hand-laid fold does
            target_xy = corner_xy + rng.uniform(0.008, 0.016) * out_dir + rng.normal(0, 0.003, 2)
        else:
            # a little short of it: both tapes stay in view, a few pixels apart
            target_xy = corner_xy - rng.uniform(0.005, 0.025) * out_dir + rng.normal(0, 0.004, 2)
        kind = "half" if step != 2 else "diagonal"
    else:
        # across a random line near the centre
        to_c = p[:, :2].mean(0) - start[:2]
        target_xy = start[:2] + rng.uniform(0.7, 1.9) * to_c + rng.normal(0, 0.02, 2)
        kind = "line"
    lift = rng.uniform(0.08, 0.16)
    sim.grasp(v)
    sim.move(np.array([*start[:2], lift]), 0.3)
    mid = 0.5 * (start[:2] + target_xy)
    sim.move(np.array([*mid, lift + 0.02]), 0.3)
    sim.move(np.array([*target_xy, 0.03]), 0.35)
    # lay the corner down and keep holding it: without self-collision nothing (no
    # cloth-on-cloth friction) would stop the elastic crease from springing back,
    # so the grip stands in for that friction; the soft grip lags, so aim off by its lag
    sim.move(np.array([*target_xy, RADIUS + 0.002]), 0.2)
    for _ in range(2):
        sim.settle(0.3, 0.1)
        err = target_xy - sim.pos()[v, :2]
        sim.set_grip(np.array([*(sim.d.mocap_pos[0, :2] + err), sim.d.mocap_pos[0, 2]]))
    return {"type": "fold", "fold": kind, "vertex": [int(r), int(c)], "target": np.round(target_xy, 5).tolist(),
            "lift": round(float(lift), 4)}


def _lift_drop(sim: TowelSim, rng: np.random.Generator) -> dict:
    """Lift a random vertex 0.35-0.5 m, swing it sideways while lowering, drop it."""
    r, c = int(rng.integers(0, sim.ny)), int(rng.integers(0, sim.nx))
    v = sim.vid(r, c)
    start = sim.pos()[v].copy()
    h = rng.uniform(0.35, 0.5)
    sim.grasp(v)
    sim.move(np.array([*start[:2], h]), 0.5)
    sim.step(int(round(0.3 / sim.dt)))
    side = rng.uniform(-0.15, 0.15, 2)
    low = rng.uniform(0.05, 0.2)
    sim.move(np.array([*(start[:2] + side), low]), 0.4)
    sim.release()
    return {"type": "lift_drop", "vertex": [r, c], "height": round(float(h), 4),
            "side": np.round(side, 5).tolist(), "release_height": round(float(low), 4),
            "angle": round(math.atan2(side[1], side[0]), 4)}
