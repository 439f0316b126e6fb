"""The wide generator profile, the plane depth normalisation, the wide augmentations and dataset mixing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from data.files.crop import DEFAULT_CROP
from data.files.errors import DatasetError
from data.files.labels import read_corners_csv
from data.samples.dataset import augment
from data.samples.preprocess import normalise_depth, table_plane_inverse
from data.synthetic.generate import GenParams, generate, generate_sample
from data.synthetic.mix import mix
from data.synthetic.render import Camera
from data.synthetic.scene import Table, box, mesh_depth
from data.synthetic.sensor import SENSOR_FAMILIES
from data.synthetic.wide import WideParams, _second_cloth, draw_camera


def _wide(**over) -> GenParams:
    return GenParams(num=8, seed=11, engine="procedural", profile="wide", wide=over)


@pytest.fixture(scope="module")
def wide_samples():
    p = _wide()
    return [generate_sample(p, i) for i in range(10)]


def test_factors_are_drawn_in_their_documented_ranges_and_recorded(wide_samples):
    w = WideParams()
    for arrays, meta in wide_samples:
        f = meta["factors"]
        assert w.height_range[0] <= f["height"] <= w.height_range[1]
        assert w.tilt_range_deg[0] <= f["tilt_deg"] <= w.tilt_range_deg[1]
        assert w.fx_range[0] <= f["fx"] <= w.fx_range[1]
        assert w.size_range[0] <= f["size"] <= w.size_range[1]
        assert f["sensor"] in SENSOR_FAMILIES
        assert meta["wide"]["sensor"]["family"] == f["sensor"]
        aspect = meta["towel"]["length"] / meta["towel"]["width"]
        assert w.aspect_range[0] - 1e-6 <= aspect <= w.aspect_range[1] + 1e-6
        assert w.thickness_range[0] <= meta["towel"]["thickness"] <= w.thickness_range[1]
        # the record is the camera that rendered the frame: its centre height and its optical axis' tilt
        cam: Camera = arrays["camera"]
        assert cam.centre[2] == pytest.approx(f["height"], abs=1e-6)
        axis_world = cam.rot[2]  # the camera's z axis in world coordinates
        tilt = math.degrees(math.acos(-axis_world[2]))
        assert tilt == pytest.approx(f["tilt_deg"], abs=1e-3)
        assert cam.fx == pytest.approx(meta["wide"]["camera"]["fx"], abs=1e-3)
    # ten draws are not all the same camera or sensor
    assert len({round(m["factors"]["height"], 3) for _, m in wide_samples}) == len(wide_samples)
    assert len({m["factors"]["sensor"] for _, m in wide_samples}) >= 2


def test_an_override_narrows_exactly_one_factor():
    p = _wide(height_range=[0.6, 0.7], sensor_mix={"time_of_flight": 1.0})
    metas = [generate_sample(p, i)[1] for i in range(4)]
    assert all(0.6 <= m["factors"]["height"] <= 0.7 for m in metas)
    assert {m["factors"]["sensor"] for m in metas} == {"time_of_flight"}
    with pytest.raises(ValueError, match="unknown wide-profile parameter"):
        WideParams.from_overrides({"hieght_range": [1, 2]})


@pytest.mark.parametrize("over, why", [
    ({"height_range": [1.2, 1.0]}, "height_range: low 1.2 is above high 1.0"),
    ({"height_range": 1.0}, r"height_range: expected \[low, high\] \(two numbers\), got 1.0"),
    ({"height_range": [-1, 0]}, r"height_range: must be above 0, got \[-1, 0\]"),
    ({"sensor_mix": {"foo": 1}}, "sensor_mix: unknown 'foo'; known: structured_light, active_stereo"),
    ({"sensor_mix": {"time_of_flight": 0}}, "sensor_mix: weights must be numbers >= 0, not all 0"),
    ({"edge_prob": 1.5}, "edge_prob: a probability, at most 1"),
    ({"clutter_max": "3"}, "clutter_max: expected a number >= 0"),
])
def test_a_bad_override_value_is_one_line_before_any_file(over, why, tmp_path, capsys):
    with pytest.raises(ValueError, match=why):
        WideParams.from_overrides(over)
    from data.synthetic.generate import main

    (k, v), = over.items()
    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path / "w"), "--num", "2", "--profile", "wide", "--wide", f"{k}={json.dumps(v)}"])
    assert e.value.code == 2 and "--wide: " in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_same_seed_same_sample_and_the_report_profile_is_not_the_wide_one(wide_samples):
    again, meta = generate_sample(_wide(), 0)
    np.testing.assert_array_equal(again["depth"], wide_samples[0][0]["depth"])
    assert meta == wide_samples[0][1]
    _, rmeta = generate_sample(GenParams(num=8, seed=11, engine="procedural"), 0)
    assert "factors" not in rmeta and rmeta["camera"]["centre"][2] == pytest.approx(1.6, abs=0.031)


def test_the_second_cloth_shows_in_the_crop_but_none_of_its_corners():
    rng = np.random.default_rng(4)
    cam, _ = draw_camera(WideParams(tilt_range_deg=(0, 5)), rng)
    placed = 0
    for k in range(10):
        others, rec = _second_cloth(cam, np.array([0.0, 0.0]), 0.3, np.random.default_rng(k))
        if not others:
            continue
        placed += 1
        v = others[0].verts
        corners = cam.project(np.array([v[0, 0], v[0, -1], v[-1, -1], v[-1, 0]]))
        c = DEFAULT_CROP
        inside = ((corners[:, 0] >= c.top) & (corners[:, 0] < c.top + c.height)
                  & (corners[:, 1] >= c.left) & (corners[:, 1] < c.left + c.width))
        assert not inside.any()
        rc = cam.project(v.reshape(-1, 3))
        seen = ((rc[:, 0] >= c.top) & (rc[:, 0] < c.top + c.height)
                & (rc[:, 1] >= c.left) & (rc[:, 1] < c.left + c.width))
        assert seen.mean() > 0.05
        assert rec["length"] >= rec["width"] > 0
    assert placed >= 3


def test_table_edge_shows_the_floor_beyond_it():
    cam = Camera.looking_down(500.0, 500.0, np.array([0.0, 0.0, 1.0]), 0.0, 0.0)
    # edge along the world y axis through x = 0; the table is at x <= 0 (image columns left of centre)
    table = Table((0.0, 0.0), (1.0, 0.0), 0.5)
    d = table.depth(cam)
    assert d[240, 100] == pytest.approx(1.0, abs=1e-9)  # on the table: the camera's height
    assert d[240, 540] == pytest.approx(1.5, abs=1e-9)  # past the edge: height + drop
    assert Table().depth(cam)[240, 540] == pytest.approx(1.0, abs=1e-9)


def test_a_box_on_the_table_is_nearer_by_its_height():
    cam = Camera.looking_down(500.0, 500.0, np.array([0.0, 0.0, 1.0]), 0.0, 0.0)
    d = mesh_depth([box((0.0, 0.0), (0.2, 0.2, 0.1), 0.3)], cam)
    assert d[240, 320] == pytest.approx(0.9, abs=1e-6)
    assert np.isinf(d[10, 10])


def _tilted_plane_depth(tilt_deg: float, shape=(304, 496), fx=520.0, height=1.2) -> np.ndarray:
    cam = Camera.looking_down(fx, fx, np.array([0.0, 0.0, height]), math.radians(tilt_deg), 0.0,
                              shape=shape)
    return cam.table_depth().astype(np.float32), cam


def test_plane_normalisation_is_exact_on_a_tilted_table_where_the_linear_fit_is_not():
    depth, cam = _tilted_plane_depth(30.0)
    raised = depth.copy()
    raised[100:160, 200:300] -= 0.02  # a 2 cm layer (along the ray: near enough for the check)
    plane = normalise_depth(raised, "plane")
    assert np.abs(plane[:90]).max() < 1e-3  # the bare table is 0
    assert plane[120:140, 220:280].mean() == pytest.approx(0.02 / 0.08, abs=2e-3)
    old = normalise_depth(raised, "height")  # a plane linear in depth cannot follow a 30 deg tilt
    assert np.abs(old[:90]).max() > 0.05


def test_plane_fit_keeps_the_table_when_the_floor_and_a_box_are_in_view():
    depth, _ = _tilted_plane_depth(10.0)
    scene = depth.copy()
    scene[:, 380:] += 0.7  # the floor past the table's edge, 23% of the frame
    scene[20:80, 20:90] -= 0.15  # a box top
    scene[scene < 0] = 0
    fitted = table_plane_inverse(scene)
    np.testing.assert_allclose(fitted[:, :370], depth[:, :370], atol=2e-3)
    out = normalise_depth(scene, "plane")
    assert out[:, 390:].max() == 0.0  # below the table: clipped to 0, not a towel
    assert out[30:70, 30:80].min() == 1.0  # 15 cm above: saturates


def _dot_image(r: float, c: float, shape=(120, 200)) -> tuple[np.ndarray, np.ndarray]:
    img = np.zeros(shape, np.float32)
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    img += np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / (2 * 2.0 ** 2)).astype(np.float32)
    return img, np.array([[r, c]], float)


@pytest.mark.parametrize("seed", range(6))
def test_scale_and_warp_move_the_corners_with_the_image(seed):
    img, corners = _dot_image(55.0, 90.0)
    out, moved = augment(img, corners, np.random.default_rng(seed), 0.0, scale=0.4, warp=0.06)
    if np.isnan(moved[0, 0]):
        assert out.max() < 0.5  # the dot left the frame with its corner
        return
    peak = np.unravel_index(np.argmax(out), out.shape)
    assert abs(peak[0] - moved[0, 0]) <= 1.0 and abs(peak[1] - moved[0, 1]) <= 1.0


def test_noise_augmentation_leaves_the_corners_where_the_geometry_put_them():
    img = np.full((120, 200), 0.3, np.float32)
    img[:, :15] = 0.0  # no reading: stays none
    corners = np.array([[10.0, 20.0], [np.nan, np.nan], [100.0, 150.0]])
    for seed in range(5):
        plain, c0 = augment(img, corners, np.random.default_rng(seed), 0.0)
        noisy, c1 = augment(img, corners, np.random.default_rng(seed), 0.0, noise=0.05)
        np.testing.assert_array_equal(c0, c1)
        assert not np.allclose(noisy, plain)
        assert noisy.min() >= 0.0 and noisy.max() <= 1.0
        assert noisy[plain == 0].max() == 0.0


def test_wide_dataset_on_disk_records_every_sample(tmp_path):
    out = tmp_path / "w"
    meta = generate(out, _wide(), workers=1, progress=False)
    assert meta["params"]["profile"] == "wide"
    assert len(meta["samples"]) == 8
    for s in meta["samples"]:
        assert {"height", "tilt_deg", "sensor", "size", "engine", "clutter"} <= set(s["factors"])
        csv = out / f"{s['split']}_dataset" / f"image{s['index']}.csv"
        _, pts = read_corners_csv(csv)
        labelled = [c["label"] for c in s["corners"].values()]
        assert np.isfinite(pts[:, 0]).sum() == sum(v is not None for v in labelled)
    assert json.loads((out / "meta.json").read_text())["samples"][0]["profile"] == "wide"


def test_mix_links_every_source_under_its_own_prefix(tmp_path, tiny_dataset):
    a = tiny_dataset(n_train=3, n_val=2, seed=1)
    b = tiny_dataset(n_train=2, n_val=1, seed=2)
    rec = mix(tmp_path / "m", [a, b], val_sources=[b])
    assert (rec["train"], rec["val"]) == (5, 1)
    names = sorted(p.name for p in (tmp_path / "m" / "train_dataset").glob("*.csv"))
    assert names == ["s0_image0.csv", "s0_image1.csv", "s0_image2.csv", "s1_image0.csv", "s1_image1.csv"]
    assert (tmp_path / "m" / "train_dataset" / "s1_image1.tif").resolve() == \
        (b / "train_dataset" / "image1.tif").resolve()
    with pytest.raises(DatasetError, match="not empty"):
        mix(tmp_path / "m", [a])
    assert mix(tmp_path / "m", [a], force=True)["train"] == 3  # --force replaces a mix


def test_mix_force_never_touches_a_real_dataset(tmp_path, tiny_dataset):
    a = tiny_dataset(n_train=2, n_val=1, seed=3)
    real = tiny_dataset(n_train=2, n_val=1, seed=4)
    before = sorted(p.name for p in real.rglob("*") if p.is_file())
    with pytest.raises(DatasetError, match=r"not a mix \(.*image0\..* is a file, not a link\); --force replaces only"):
        mix(real, [a], force=True)
    mix(tmp_path / "m", [a])
    with pytest.raises(DatasetError, match="no train_dataset/ or val_dataset/ folder"):
        mix(tmp_path / "m", [tmp_path / "nothing"], force=True)  # a bad source: the old mix is left whole
    assert sorted(p.name for p in real.rglob("*") if p.is_file()) == before
    assert len(list((tmp_path / "m" / "train_dataset").glob("*.csv"))) == 2
