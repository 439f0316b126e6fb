"""Tests of the three depth-sensor families (data/synthetic/sensor.py) on known scenes; each fails if its artefact
is removed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data.synthetic.sensor import (
    JITTER,
    SENSOR_FAMILIES,
    SensorParams,
    StereoParams,
    TofParams,
    apply_family,
    apply_sensor,
    apply_stereo,
    apply_tof,
    axial_sigma,
    family_params,
    incidence_cos,
    tof_sigma,
)

FX = 570.0
H, W = 240, 320
UNIT_SD = 0.001 / np.sqrt(12)  # 1 mm output step of stereo and ToF, as a standard deviation


def _box(top: float = 0.97, table: float = 1.0) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """A raised flat box (``table - top`` high) on a fronto-parallel table; returns depth and (r0, r1, c0, c1)."""
    d = np.full((H, W), table)
    r0, r1, c0, c1 = 60, 180, 80, 240
    d[r0:r1, c0:c1] = top
    return d, (r0, r1, c0, c1)


def _tilted(z_left: float, z_right: float) -> np.ndarray:
    """A plane whose depth goes from ``z_left`` to ``z_right`` across the columns (1/z linear: a true plane)."""
    t = np.arange(W)[None, :] / (W - 1)
    return np.repeat(1.0 / ((1 - t) / z_left + t / z_right), H, axis=0)


def _std(out: np.ndarray, ideal: float) -> float:
    v = out > 0
    assert v.mean() > 0.8
    return float(np.std(out[v] - ideal))


# (a) step edges
def test_step_edge_flying_pixels_stereo_and_tof_not_structured_light():
    d, (r0, r1, c0, c1) = _box()
    perimeter = 2 * ((r1 - r0) + (c1 - c0))
    # 40 % of the step from either surface: 12 mm, more than 6 sigma of every family's noise at 1 m
    lo, hi = 0.97 + 0.4 * 0.03, 1.0 - 0.4 * 0.03
    far_from_edge = np.ones((H, W), bool)
    far_from_edge[r0 - 5:r1 + 5, c0 - 5:c1 + 5] = False
    far_from_edge[r0 + 5:r1 - 5, c0 + 5:c1 - 5] = True
    counts = {}
    for fam in SENSOR_FAMILIES:
        out = apply_family(fam, d, FX, np.random.default_rng(0))
        mid = (out > lo) & (out < hi)
        assert not mid[far_from_edge].any(), fam
        counts[fam] = int(mid.sum())
    assert counts["active_stereo"] >= 0.07 * perimeter, counts
    assert counts["time_of_flight"] >= 0.07 * perimeter, counts
    assert counts["structured_light"] <= 0.02 * perimeter, counts
    # structured light instead loses the pixels on either side of the step
    out = apply_family("structured_light", d, FX, np.random.default_rng(0))
    ring = np.zeros((H, W), bool)
    ring[r0 - 1:r1 + 1, c0 - 1:c1 + 1] = True
    ring[r0 + 1:r1 - 1, c0 + 1:c1 - 1] = False
    assert (out[ring] == 0).mean() > 0.45


def test_stereo_fattens_the_foreground_and_tof_casts_no_shadow():
    d, (r0, r1, c0, c1) = _box(top=1.0, table=1.2)  # 20 cm above the floor
    rows = slice(r0 + 5, r1 - 5)
    st = apply_stereo(d, FX, np.random.default_rng(1), StereoParams(flying=0.0, hole_thresh=99.0))
    # right of the box (no occlusion there) the two background columns next to it read the box
    assert np.all(np.abs(st[rows, c1:c1 + 2] - 1.0) < 0.01)
    # left of it, the right imager's occlusion shadow: fx B (1/z_near - 1/z_far) px
    shadow = FX * 0.05 * (1 / 1.0 - 1 / 1.2)
    assert np.all(st[rows, c0 - int(shadow) + 1:c0 - 2] == 0)
    assert np.all(st[rows, c0 - int(shadow) - 6:c0 - int(shadow) - 2] > 0)
    tof = apply_tof(d, FX, np.random.default_rng(1), TofParams(mixed_invalid=0.0, multipath=0.0))
    assert np.all(tof[rows, c0 - 8:c0 - 1] > 0)


# (b) noise against each family's formula
@pytest.mark.parametrize("z", [0.7, 1.8])
def test_flat_plane_noise_matches_each_family(z):
    plane = np.full((H, W), z)
    sp = StereoParams()
    st = _std(apply_stereo(plane, FX, np.random.default_rng(2), sp), z)
    st_pred = np.hypot(z * z * sp.subpixel / (FX * sp.baseline), UNIT_SD)  # constant in disparity [BKM]
    assert abs(st - st_pred) <= 0.1 * st_pred, (st, st_pred)
    tp = TofParams()
    tof = _std(apply_tof(plane, FX, np.random.default_rng(2), tp), z)
    tof_pred = np.hypot(float(tof_sigma(z, tp)), UNIT_SD)  # 1.5 - 0.5z + 0.3z^2 mm [FAN]
    assert abs(tof - tof_pred) <= 0.1 * tof_pred, (tof, tof_pred)
    slp = SensorParams(holes=0, border=(0, 0, 0, 0))
    sl = _std(apply_sensor(plane, FX, np.random.default_rng(2), slp), z)
    step = z * z * slp.subpixel / (FX * slp.baseline)  # one disparity level in depth
    sl_pred = np.hypot(float(axial_sigma(z, slp)), step / np.sqrt(12))
    assert abs(sl - sl_pred) <= 0.15 * sl_pred, (sl, sl_pred)
    if z == 1.8:
        assert st > 4 * tof


def test_tof_noise_scales_with_inverse_sqrt_albedo():
    plane = np.full((H, W), 1.0)
    p = TofParams(depth_unit=0.0)
    sds = [_std(apply_tof(plane, FX, np.random.default_rng(12), p, albedo=np.full((H, W), a)), 1.0)
           for a in (1.0, 0.25)]
    assert abs(sds[1] / sds[0] - 2.0) < 0.1, sds  # shot noise: sigma ~ 1/sqrt(signal)


@pytest.mark.parametrize("family", ["active_stereo", "time_of_flight"])
def test_stereo_and_tof_report_whole_millimetres(family):
    out = apply_family(family, _tilted(0.9, 1.3), FX, np.random.default_rng(3))
    mm = out[out > 0].astype(np.float64) * 1000
    assert mm.size > 0.8 * out.size and np.abs(mm - np.rint(mm)).max() < 1e-3


def test_stereo_noise_grows_with_the_square_of_distance():
    sds = [_std(apply_stereo(np.full((H, W), z), FX, np.random.default_rng(3)), z) for z in (0.7, 1.8)]
    ratio = sds[1] / sds[0]
    assert abs(ratio - (1.8 / 0.7) ** 2) <= 0.15 * (1.8 / 0.7) ** 2, ratio


def test_structured_light_terraces_on_a_tilted_plane():
    p = SensorParams(holes=0, border=(0, 0, 0, 0))
    z_near, z_far = 1.0, 1.1
    out = apply_sensor(_tilted(z_near, z_far), FX, np.random.default_rng(4), p)
    levels = len(np.unique(out[out > 0]))
    k = FX * p.baseline
    # disparity levels (1/8 px) the plane spans, plus what the noise adds at either end
    pred = int(np.floor(k / z_near / p.subpixel) - np.ceil(k / z_far / p.subpixel)) + 1
    spread = float(axial_sigma(z_near, p)) * k / z_near ** 2 / p.subpixel  # noise sigma in levels
    assert pred <= levels <= pred + 2 * int(np.ceil(4 * spread)), (levels, pred)


# (c) multipath
def test_tof_multipath_concave_fold_reads_far_flat_table_unbiased():
    cols = np.arange(W)[None, :].repeat(H, 0)
    c, half = W // 2, 40
    inside = np.abs(cols - c) < half
    fold = np.where(inside, 0.95 + 0.04 * (1 - np.abs(cols - c) / half), 0.95)  # a V, 4 cm deep
    p = TofParams()
    out = apply_tof(fold, FX, np.random.default_rng(5), p)
    bias = out - fold
    crease = (np.abs(cols - c) < 8) & (out > 0)
    interior = inside & (out > 0)
    flat = (np.abs(cols - c) > half + 40) & (out > 0)
    assert crease.sum() > 1000 and flat.sum() > 5000
    assert bias[crease].mean() > 1.0e-3, bias[crease].mean()
    assert bias[interior].mean() > 0.2e-3, bias[interior].mean()
    assert abs(bias[flat].mean()) < 0.1e-3, bias[flat].mean()
    # a convex ridge (the same V, towards the camera) has nothing to bounce off: no bias
    ridge = np.where(inside, 0.95 - 0.04 * (1 - np.abs(cols - c) / half), 0.95)
    out = apply_tof(ridge, FX, np.random.default_rng(5), p)
    crest = (np.abs(cols - c) < 8) & (out > 0)
    assert abs((out - ridge)[crest].mean()) < 0.2e-3, (out - ridge)[crest].mean()
    # a tilted table is no fold either
    table = _tilted(0.95, 1.6)
    out = apply_tof(table, FX, np.random.default_rng(5), p)
    assert abs((out - table)[out > 0].mean()) < 0.1e-3


# (d) dropouts on dark cloth
@pytest.mark.parametrize("family", ["active_stereo", "time_of_flight"])
def test_dropouts_increase_on_low_albedo(family):
    plane = np.full((H, W), 1.2)
    albedo = np.where(np.arange(W)[None, :] < W // 2, 0.03, 0.8).repeat(H, 0)
    out = apply_family(family, plane, FX, np.random.default_rng(6), albedo=albedo)
    dark = (out[:, 40:W // 2 - 5] == 0).mean()  # clear of the stereo left band (24 px at 1.2 m)
    bright = (out[:, W // 2 + 5:] == 0).mean()
    assert dark > 5 * bright + 0.02, (dark, bright)


# (e) the stereo left band
@pytest.mark.parametrize("z", [0.7, 1.0, 1.8])
def test_stereo_left_band_width(z):
    p = StereoParams(hole_thresh=99.0)
    out = apply_stereo(np.full((H, W), z), FX, np.random.default_rng(7), p)
    band = p.baseline * FX / z  # the right imager's frame starts B fx / z px into the left one [DS]
    first = np.argmax(out > 0, axis=1)
    assert abs(np.median(first) - band) <= 1.0, (np.median(first), band)
    assert np.all(out[:, :int(band)] == 0) and (out[:, int(band) + 1:] > 0).mean() > 0.99


# (f) determinism
@pytest.mark.parametrize("family", SENSOR_FAMILIES)
def test_same_seed_same_output(family):
    d, _ = _box()
    albedo = np.full((H, W), 0.3)
    a = apply_family(family, d, FX, np.random.default_rng(8), albedo=albedo)
    b = apply_family(family, d, FX, np.random.default_rng(8), albedo=albedo)
    c = apply_family(family, d, FX, np.random.default_rng(9), albedo=albedo)
    assert a.dtype == np.float32 and a.shape == d.shape
    assert a.tobytes() == b.tobytes() and not np.array_equal(a, c)


# (g) structured light is apply_sensor
def test_structured_light_dispatch_is_apply_sensor():
    d, _ = _box()
    d[:20, :30] = np.nan
    ref = apply_sensor(d, FX, np.random.default_rng(10), SensorParams())
    out = apply_family("structured_light", d, FX, np.random.default_rng(10),
                       albedo=np.full((H, W), 0.2), normals=np.full((H, W), 0.5))
    assert out.dtype == ref.dtype and out.tobytes() == ref.tobytes()
    assert family_params("structured_light") == SensorParams()


def test_invalid_input_reads_nothing():
    d, _ = _box()
    d[:30, :] = np.nan
    d[30:40, :] = np.inf
    d[40:50, :] = 0.0
    for fam in SENSOR_FAMILIES:
        out = apply_family(fam, d, FX, np.random.default_rng(11))
        assert out.dtype == np.float32 and np.all(out[:50] == 0) and np.isfinite(out).all(), fam
        assert (out[60:] > 0).mean() > 0.8, fam


@pytest.mark.parametrize("lateral_sigma", [0.0, 0.8])
def test_tof_input_holes_do_not_bias_their_surroundings(lateral_sigma):
    d = np.full((H, W), 1.0)
    d[:30] = np.nan
    d[100:120, 100:140] = np.nan
    out = apply_tof(d, FX, np.random.default_rng(13), TofParams(lateral_sigma=lateral_sigma))
    ring = np.zeros((H, W), bool)
    ring[30:40] = True
    ring[92:128, 92:148] = True
    ring[100:120, 100:140] = False
    assert (out[ring] > 0).mean() > 0.99  # no multipath flag: a hole is not a pit
    assert abs((out[ring] - 1.0).mean()) < 0.2e-3


def test_incidence_from_depth_matches_the_normals():
    n = np.array([np.sin(np.radians(40)), 0.2, np.cos(np.radians(40))])
    n /= np.linalg.norm(n)
    v, u = np.mgrid[0:H, 0:W]
    r = np.stack([(u - (W - 1) / 2) / FX, (v - (H - 1) / 2) / FX, np.ones((H, W))], -1)
    depth = 1.0 / (r @ n)  # the plane n . P = 1 m
    from_normals = incidence_cos(depth, FX, np.broadcast_to(n, (H, W, 3)))
    truth = np.abs(r @ n) / np.linalg.norm(r, axis=-1)
    assert np.abs(from_normals - truth).max() < 1e-5
    assert np.abs(incidence_cos(depth, FX) - truth)[1:-1, 1:-1].max() < 2e-3


def test_family_params_jitter_within_ranges():
    for fam in SENSOR_FAMILIES:
        assert family_params(fam) == type(family_params(fam))()
        for seed in range(20):
            p = family_params(fam, np.random.default_rng(seed))
            json.dumps(p.to_dict())
            for name, (lo, hi) in JITTER[fam].items():
                assert lo <= getattr(p, name) <= hi, (fam, name)
        assert family_params(fam, np.random.default_rng(0)) == family_params(fam, np.random.default_rng(0))
        assert family_params(fam, np.random.default_rng(0)) != family_params(fam, np.random.default_rng(1))
    with pytest.raises(ValueError):
        family_params("lidar")
    with pytest.raises(ValueError):
        apply_family("lidar", np.ones((4, 4)), FX, np.random.default_rng(0))
    with pytest.raises(TypeError):
        apply_family("time_of_flight", np.ones((4, 4)), FX, np.random.default_rng(0), params=StereoParams())
