"""Still scenes seen for several frames: what each sensor family draws anew per frame and what repeats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data.files.images import read_raw_array
from data.synthetic.generate import FRAMES_DIR, GenParams, generate
from data.synthetic.sensor import (
    STEREO_TEMPORAL_SHARE,
    StereoParams,
    apply_family,
    family_params,
    still_scene,
)

H, W = 120, 160


def scene() -> np.ndarray:
    """A table at 1.2 m with a 3 cm step (a folded layer): flat areas for the noise, an edge for the dropouts."""
    d = np.full((H, W), 1.2, np.float32)
    d[40:80, 50:110] = 1.17
    return d


def frames_of(family: str, n: int, seed: int = 5) -> list[np.ndarray]:
    p = family_params(family)
    if family == "time_of_flight":
        p.signal_min = 0.25  # weak enough a return that some pixels drop: the dropouts must flicker too
    first, rest = still_scene(lambda r, fr: apply_family(family, scene(), 500.0, r, params=p, frame_rng=fr),
                              np.random.default_rng([seed, 0, 0]), n, (seed, 0, 0))
    return [first, *rest]


def test_still_scene_replays_the_scene_and_redraws_the_frame():
    def apply(rng, frame_rng):
        static = rng.random(3)
        temporal = rng.random(3) if frame_rng is None else (rng.random(3), frame_rng.own.random(3))[1]
        return np.concatenate([static, temporal, rng.random(1)])

    single = apply(np.random.default_rng(1), None)
    rng = np.random.default_rng(1)
    first, rest = still_scene(apply, rng, 3, (1,))
    np.testing.assert_array_equal(first, single)  # frame 0 is exactly the single-frame draw
    after = rng.random()  # and what the caller draws next is what it drew before
    assert after == pytest.approx(np.random.default_rng(1).random(8)[7])
    for f in rest:
        np.testing.assert_array_equal(f[:3], first[:3])  # the scene's draws repeat
        np.testing.assert_array_equal(f[6:], first[6:])  # so do those after the frame's own
        assert not np.allclose(f[3:6], first[3:6])
    assert not np.allclose(rest[0][3:6], rest[1][3:6])  # each frame its own draws


def test_structured_light_repeats_its_pattern_and_flickers_at_steps():
    fr = frames_of("structured_light", 4)
    for f in fr[1:]:
        both = (f > 0) & (fr[0] > 0)
        assert both.mean() > 0.5
        np.testing.assert_array_equal(f[both], fr[0][both])  # axial error and disparity steps stay
    # the correlation window fails at the step differently each frame
    assert any(((f > 0) != (fr[0] > 0)).any() for f in fr[1:])


def test_active_stereo_noise_is_mostly_new_each_frame():
    fr = frames_of("active_stereo", 3)
    p = StereoParams()
    fb = 500.0 * p.baseline
    both = (fr[0] > 0) & (fr[1] > 0) & (fr[2] > 0)
    both[35:85, 45:115] = False  # away from the step's fattening
    disp = [fb / f[both].astype(np.float64) - fb / 1.2 for f in fr]
    # every frame has the whole noise (variance s^2), and any two frames share the repeated part only:
    # var(d_j - d_k) = 2 share s^2, frame 0 against a later one as between two later ones
    expected = 2 * STEREO_TEMPORAL_SHARE * p.subpixel ** 2
    for j, k in ((0, 1), (0, 2), (1, 2)):
        assert (disp[j] - disp[k]).var() == pytest.approx(expected, rel=0.2), (j, k)
    for d in disp:
        assert d.var() == pytest.approx(p.subpixel ** 2, rel=0.2)
    np.testing.assert_array_equal(fr[0] > 0, fr[1] > 0)  # texture-bound holes stay


def test_time_of_flight_shot_noise_and_weak_returns_are_new_each_frame():
    fr = frames_of("time_of_flight", 16)
    valid = np.all([f > 0 for f in fr], axis=0)
    stack = np.stack([f[valid] for f in fr]).astype(np.float64)
    per_pixel_sd = stack.std(axis=0, ddof=1)
    single_err = np.abs(fr[0][valid] - scene()[valid])
    assert np.median(per_pixel_sd) > 0.3 * np.median(single_err)  # the error is redrawn, not repeated
    mean_err = np.abs(stack.mean(axis=0) - scene()[valid])
    assert np.median(mean_err) < 0.5 * np.median(single_err)  # averaging 16 frames removes most of it
    assert len({int((f > 0).sum()) for f in fr}) > 1  # weak-return dropouts flicker


def test_frames_leave_the_dataset_as_it_was(tmp_path):
    one, four = tmp_path / "one", tmp_path / "four"
    base = dict(num=4, seed=11, engine="procedural", profile="wide", val_fraction=0.5)
    m1 = generate(one, GenParams(**base), progress=False)
    m4 = generate(four, GenParams(**base, frames=4), progress=False)
    assert m1["fingerprint"] == m4["fingerprint"]
    assert "frames" not in GenParams(**base).to_dict() and GenParams(frames=4).to_dict()["frames"] == 4
    names = sorted(p.name for p in (four / FRAMES_DIR).iterdir())
    assert names == [f"image{i}_{k:02d}.tif" for i in range(4) for k in (1, 2, 3)]
    meta = json.loads((four / "meta.json").read_text())
    for s in meta["samples"]:
        d0 = read_raw_array(four / f"{s['split']}_dataset" / f"image{s['index']}.tif")
        d1 = read_raw_array(four / FRAMES_DIR / f"image{s['index']}_01.tif")
        assert d0.shape == d1.shape and d0.dtype == d1.dtype
        if s["factors"]["sensor"] != "structured_light":
            assert (d0 != d1).any()
    assert not (one / FRAMES_DIR).exists()
