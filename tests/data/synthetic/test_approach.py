"""Ground truth of the approach direction: the outward bisector of each corner, on hand-made towels."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from data.samples.angles import angle_difference_deg, image_angle_deg
from data.synthetic import approach as ap
from data.synthetic.cloth import flat_grid
from data.synthetic.generate import GenParams, generate
from data.synthetic.render import Camera


def rotated(verts: np.ndarray, deg: float, shift=(0.0, 0.0)) -> np.ndarray:
    t = math.radians(deg)
    r = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    out = verts @ r.T
    out[..., 0] += shift[0]
    out[..., 1] += shift[1]
    return out


def nadir(height: float = 1.2) -> Camera:
    # looking straight down: image column = world x, image row = -world y, so image angles are world angles
    return Camera.looking_down(500.0, 500.0, np.array([0.0, 0.0, height]), 0.0, 0.0)


@pytest.mark.parametrize("deg", [0.0, 30.0, -75.0, 160.0])
def test_a_flat_square_towel_at_known_rotations(deg):
    verts = rotated(flat_grid(0.4, 0.4, 0.01), deg)
    recs = ap.corner_approaches(verts, nadir(), (0, 0))
    # corner k of a square grid points outwards along -135, -45, 45, 135 degrees (tape order), turned by deg
    for rec, base in zip(recs, (-135.0, -45.0, 45.0, 135.0)):
        assert angle_difference_deg(rec["approach_deg"], base + deg) < 1e-6
        want = (math.cos(math.radians(base + deg)), math.sin(math.radians(base + deg)))
        world = ap.outward_bisector(*[verts[i] for i in [(0, 0), (0, 3), (3, 0)]]) if base == -135.0 else None
        if world is not None:
            np.testing.assert_allclose(world[:2], want, atol=1e-9)
        # in the camera frame: x = world x, y = -world y, z = -world z (no tilt)
        np.testing.assert_allclose(rec["approach_xyz"], [want[0], -want[1], 0.0], atol=1e-6)


def test_a_rectangle_bisects_its_right_angles_too():
    recs = ap.corner_approaches(flat_grid(0.6, 0.3, 0.01), nadir(), (0, 0))
    assert [round(r["approach_deg"]) for r in recs] == [-135, -45, 45, 135]


def test_a_corner_folded_over_points_into_the_towel():
    verts = flat_grid(0.4, 0.4, 0.01)
    # fold the corner at (-0.2, -0.2) over the line x + y = -0.2 onto the towel, 4 mm up (a second layer)
    xy = verts[..., :2]
    s = xy.sum(axis=-1)
    under = s < -0.2
    refl = xy - (s + 0.2)[..., None] * np.array([1.0, 1.0])  # the mirror image across the fold line
    verts[under, :2] = refl[under]
    verts[under, 2] = 0.004
    rec = ap.corner_approaches(verts, nadir(), (0, 0))[0]
    assert angle_difference_deg(rec["approach_deg"], 45.0) < 1e-6  # the fold's corner: towards the centre
    assert angle_difference_deg(ap.corner_approaches(verts, nadir(), (0, 0))[1]["approach_deg"], -45.0) < 1e-6


def test_a_tilted_camera_projects_the_table_direction():
    verts = flat_grid(0.4, 0.4, 0.01)
    cam = Camera.looking_down(500.0, 500.0, np.array([0.0, -0.5, 1.0]), math.radians(25), 0.0)
    rec = ap.corner_approaches(verts, cam, (10, 20))[0]
    tip = cam.project(verts[0, 0][None])[0]
    assert rec["tip"] == pytest.approx([tip[0] - 10, tip[1] - 20], abs=1e-3)
    q = cam.project((verts[0, 0] + 0.02 * np.array([-1, -1, 0]) / math.sqrt(2))[None])[0]
    assert rec["approach_deg"] == pytest.approx(math.degrees(math.atan2(-(q[0] - tip[0]), q[1] - tip[1])), abs=1e-3)
    assert np.linalg.norm(rec["approach_xyz"]) == pytest.approx(1.0, abs=1e-5)


def test_angles_and_degenerate_edges():
    assert angle_difference_deg(170.0, -170.0) == pytest.approx(20.0)
    assert angle_difference_deg(0.0, 180.0) == pytest.approx(180.0)
    assert angle_difference_deg(10.0, 370.0) == pytest.approx(0.0)
    assert image_angle_deg(0.0, -1.0) == 180.0 and image_angle_deg(-1.0, 0.0) == pytest.approx(90.0)
    c = np.zeros(3)
    assert ap.outward_bisector(c, np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])) is None  # a straight edge
    assert ap.outward_bisector(c, c, np.array([1.0, 0, 0])) is None
    assert ap.edge_neighbours(10, 20, 2) == ((9, 16), (6, 19))


def test_generated_samples_carry_the_approach_in_a_sidecar(tmp_path):
    meta = generate(tmp_path / "d", GenParams(num=3, seed=3, engine="procedural", profile="wide", val_fraction=0.0),
                    progress=False)
    for s in meta["samples"]:
        side = json.loads((tmp_path / "d" / "train_dataset" / f"image{s['index']}.json").read_text())
        assert [c["name"] for c in side["corners"]] == ["red", "green", "yellow", "blue"]
        for c in side["corners"]:
            rec = s["corners"][c["name"]]
            assert c["approach_deg"] == rec["approach_deg"] and c["tip"] == rec["geometric"]
            assert c["point"] == rec["label"]
            if c["approach_xyz"] is not None:
                assert np.linalg.norm(c["approach_xyz"]) == pytest.approx(1.0, abs=1e-4)
