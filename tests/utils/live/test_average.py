"""Averaging a still scene (utils/live/average.py, realtime.py --average): the median over valid readings, the
noise it removes, the reset on a moving scene, the JSON field, the flags and the launch files' arguments."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import realtime
from data.files.crop import CROP_SHAPE
from data.files.images import write_depth_tif
from tests.helpers.cli import ROOT
from tests.helpers.towels import towel_depth
from tests.utils.live.test_crop import _launch_args
from utils.live.average import (
    AVERAGE,
    RESET_FRAC,
    RESET_MM,
    SORT_NETWORK_MAX,
    DepthAverager,
    moved_fraction,
    valid_median,
)
from utils.live.inference import CornerDetector

NAN = np.nan
SIGMA_M = 0.003  # an Xtion's frame-to-frame noise at about 1 m


def noisy_plane(rng: np.random.Generator, shape=(120, 160), z: float = 1.0) -> np.ndarray:
    return (z + rng.normal(0, SIGMA_M, shape)).astype(np.float32)


# --- the median over valid readings ---------------------------------------------------------------------
# three 2x3 frames; 0, NaN, inf and negative values are no reading
FRAMES = [np.array([[1.0, 0.0, 1.0], [1.0, -1.0, 0.0]], np.float32),
          np.array([[1.2, NAN, 1.0], [1.1, 2.0, 0.9]], np.float32),
          np.array([[0.0, np.inf, 3.0], [1.3, 2.2, NAN]], np.float32)]
WANT = np.array([[1.1,  # valid in 2 of 3 frames: the median of those two (their mean)
                  0.0,  # never valid: stays no reading
                  1.0],  # an outlier frame (3.0) that a mean would move to 1.67; the median stays at 1.0
                 [1.1,  # all three valid: the middle one
                  2.1,  # a negative reading is none: the two others
                  0.9]], np.float32)  # valid in one frame only: that reading


def test_median_over_valid_readings_by_hand():
    got = valid_median([np.where(f > 0, f, NAN) for f in FRAMES])
    assert np.isnan(got[0, 1]) and np.allclose(np.nan_to_num(got), WANT, atol=1e-6)
    # the averager: the frames' own convention out (0 = no reading), with the count of frames used
    avg = DepthAverager(3, reset_frac=1.0)  # the outlier must not restart the window here
    outs = [avg.add(f) for f in FRAMES]
    assert [k for _, k in outs] == [1, 2, 3]
    out = outs[-1][0]
    assert out.dtype == np.float32 and out.shape == (2, 3) and not np.isnan(out).any()
    assert np.allclose(out, WANT, atol=1e-6)
    assert np.array_equal(outs[0][0], np.where(FRAMES[0] > 0, FRAMES[0], 0))  # one frame: itself
    # the window slides: a 4th frame drops the 1st
    out, k = avg.add(np.full((2, 3), 1.4, np.float32))
    assert k == 3
    assert out[0, 0] == pytest.approx(1.3) and out[1, 0] == pytest.approx(1.3) and out[0, 2] == pytest.approx(1.4)
    assert out[0, 1] == pytest.approx(1.4)  # its first reading


def test_median_equals_numpy_s_for_any_window_and_holes():
    # both sorting paths (the min/max network up to SORT_NETWORK_MAX frames, np.sort beyond), against nanmedian
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 5, 8, SORT_NETWORK_MAX, SORT_NETWORK_MAX + 1, 24):
        frames = [noisy_plane(rng, (30, 40)) for _ in range(n)]
        for f in frames:
            f[rng.random(f.shape) < 0.3] = NAN
            f[rng.random(f.shape) < 0.01] = 5.0  # flying pixels
        frames[0][:3] = NAN  # rows with few or no readings
        if n > 1:
            frames[1][:2] = NAN
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # nanmedian's "All-NaN slice": those pixels are NaN
            want = np.nanmedian(np.stack(frames), axis=0)
        got = valid_median(frames)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=1e-6, err_msg=f"{n} frames")


def test_window_of_one_is_each_frame_itself():
    avg = DepthAverager(1)
    for f in FRAMES:
        out, k = avg.add(f)
        assert out is f and k == 1  # today's behaviour: not even a copy


# --- noise ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [9, 16])
def test_averaging_a_still_plane_cuts_its_noise_as_the_median_of_n_does(n):
    rng = np.random.default_rng(11)
    avg = DepthAverager(n)
    for _ in range(n):
        out, k = avg.add(noisy_plane(rng))
    assert k == n and avg.resets == 0
    ratio = float(out.std()) / SIGMA_M
    # the median of n gaussians: std about 1.2533 / sqrt(n) sigma for large n (here 0.41 at 9, 0.31 at 16); a mean
    # would give 1 / sqrt(n) (0.33, 0.25), outside these bounds, and a single frame 1
    expect = 1.2533 / np.sqrt(n)
    assert 0.9 * expect < ratio < 1.1 * expect, (ratio, expect)


def test_holes_that_come_and_go_are_filled_by_the_other_frames():
    rng = np.random.default_rng(5)
    avg = DepthAverager(4)
    for _ in range(4):
        f = noisy_plane(rng)
        f[rng.random(f.shape) < 0.2] = 0.0  # a fifth of each frame without a reading, elsewhere each time
        out, k = avg.add(f)
    assert k == 4 and avg.resets == 0
    # a pixel lacks a reading only where all 4 frames lack it: 0.2^4 of them
    assert (out == 0).mean() < 0.005 and np.abs(out[out > 0] - 1.0).max() < 6 * SIGMA_M


# --- reset ---------------------------------------------------------------------------------------------------
def test_a_scene_that_moves_restarts_the_window_a_small_change_does_not():
    rng = np.random.default_rng(7)
    avg = DepthAverager(5)
    for _ in range(3):
        _, k = avg.add(noisy_plane(rng))
    assert k == 3
    # a step of 50 mm over 20% of the pixels (a towel lifted): the window restarts from that frame
    moved = noisy_plane(rng)
    moved[: moved.shape[0] // 5] -= 0.05
    out, k = avg.add(moved)
    assert k == 1 and avg.resets == 1 and np.array_equal(out, moved)
    # the new scene then averages again
    still = moved.copy()
    _, k = avg.add(still + rng.normal(0, SIGMA_M, still.shape).astype(np.float32))
    assert k == 2
    # below the threshold in depth (10 mm everywhere) or in extent (50 mm over 3% of the pixels): no restart
    _, k = avg.add(moved + 0.01)
    assert k == 3
    small = moved.copy()
    small[: int(small.shape[0] * 0.03)] -= 0.05
    _, k = avg.add(small)
    assert k == 4 and avg.resets == 1
    # a frame without a reading anywhere shares no pixel with the median: another scene
    empty = np.zeros_like(moved)
    out, k = avg.add(empty)
    assert k == 1 and avg.resets == 2 and not out.any()
    # and a frame of another size
    _, k = avg.add(noisy_plane(rng, (60, 80)))
    assert k == 1 and avg.resets == 3


def test_the_reset_rule_s_numbers():
    ref = np.full((10, 10), 1.0, np.float32)
    new = ref.copy()
    new[0, :6] += 0.021  # 6 of 100 beyond 20 mm
    new[1, :6] += 0.019  # 6 within
    new[2, :] = NAN  # no reading in the new frame: not counted
    assert moved_fraction(new, ref) == pytest.approx(6 / 90)
    assert moved_fraction(new, ref, reset_mm=18) == pytest.approx(12 / 90)
    assert moved_fraction(np.full_like(ref, NAN), ref) is None
    avg = DepthAverager(3)
    avg.add(ref)
    assert avg.moved(new)  # 6.7% > 5%
    assert not DepthAverager(3).moved(new)  # no median yet: nothing to have moved from
    lax = DepthAverager(3, reset_frac=0.07)
    lax.add(ref)
    assert not lax.moved(new)
    assert (RESET_MM, RESET_FRAC, AVERAGE) == (20.0, 0.05, 1)  # the defaults docs/realtime.md states
    for bad in ({"n": 0}, {"n": 2.5}, {"reset_mm": 0}, {"reset_mm": np.inf}, {"reset_frac": 1.5},
                {"reset_frac": -0.1}, {"reset_frac": NAN}):
        with pytest.raises(ValueError):
            DepthAverager(**{"n": 2, **bad})


# --- realtime.py -------------------------------------------------------------------------------------------
TOWEL = np.array([(80, 150), (70, 350), (230, 360), (240, 140)], float)


@pytest.fixture(scope="module")
def still_then_moved(tmp_path_factory):
    """Five frames of a still towel (1 mm of fresh noise each), then one with its top fifth 50 mm nearer."""
    folder = tmp_path_factory.mktemp("still")
    rng = np.random.default_rng(0)
    frames = [towel_depth(CROP_SHAPE, TOWEL, rng) for _ in range(6)]
    frames[5][: CROP_SHAPE[0] // 5] -= 0.05
    for i, f in enumerate(frames):
        write_depth_tif(folder / f"image{i}.tif", f, "float", durable=False)
    return folder, frames


def _run(capsys, argv: list[str]) -> tuple[int, str, list[str]]:
    rc = realtime.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip().splitlines()


def test_realtime_average_runs_the_detector_on_the_median(tiny_ckpt, still_then_moved, capsys, monkeypatch):
    folder, frames = still_then_moved
    seen = []
    detect = CornerDetector.detect

    def spy(self, depth_m, rgb=None):
        seen.append(np.array(depth_m))
        return detect(self, depth_m, rgb)

    monkeypatch.setattr(CornerDetector, "detect", spy)
    base = ["--ckpt", str(tiny_ckpt), "--source", str(folder), "--display", "off", "--threshold", "0.01"]
    rc, out, err = _run(capsys, [*base, "--average", "4"])
    assert rc == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    assert [x["frames_averaged"] for x in lines] == [1, 2, 3, 4, 4, 1]  # the 6th frame moved
    assert list(lines[0]) == ["frame", "t", "frames_averaged", "table_normal", "corners"]
    assert err[-1].endswith("; median of up to 4 frames, 1 restart"), err[-1]
    # the detector saw the median of the window, not the newest frame
    assert np.array_equal(seen[0], frames[0])
    np.testing.assert_allclose(seen[4], np.median(np.stack(frames[1:5]), axis=0), atol=1e-7)
    assert np.abs(seen[4] - frames[4]).max() > 1e-3  # (which differs from the newest frame by its noise)
    assert np.array_equal(seen[5], frames[5])


def test_average_1_is_the_output_without_the_flag(tiny_ckpt, still_then_moved, capsys):
    folder, _ = still_then_moved
    base = ["--ckpt", str(tiny_ckpt), "--source", str(folder), "--display", "off", "--threshold", "0.01"]
    rc, plain, err = _run(capsys, base)
    assert rc == 0, err
    assert "restart" not in err[-1]  # the final line as before
    rc, one, _ = _run(capsys, [*base, "--average", "1"])
    assert rc == 0 and one == plain
    lines = [json.loads(x) for x in plain.splitlines()]
    assert len(lines) == 6 and all(x["frames_averaged"] == 1 for x in lines) and any(x["corners"] for x in lines)


@pytest.mark.parametrize("flag, value, why", [
    ("--average", "0", "--average 0: must be at least 1"),
    ("--average", "-3", "--average -3: must be at least 1"),
    ("--average", "2.5", "--average: invalid int value: '2.5'"),
    ("--average_reset_mm", "0", "--average_reset_mm 0.0: must be greater than 0"),
    ("--average_reset_mm", "nan", "--average_reset_mm nan: must be a finite number"),
    ("--average_reset_frac", "1.5", "--average_reset_frac 1.5: must be in [0, 1]"),
    ("--average_reset_frac", "-0.1", "--average_reset_frac -0.1: must be in [0, 1]"),
])
def test_a_bad_average_value_is_one_line_and_exit_2(tiny_ckpt, tmp_path, capsys, flag, value, why):
    rc, out, err = _run(capsys, ["--ckpt", str(tiny_ckpt), "--source", str(tmp_path), flag, value])
    assert rc == 2 and out == "" and len(err) == 1 and err[0].startswith("error: ") and why in err[0], err


def test_empty_values_are_the_defaults_and_the_launch_files_pass_them():
    parser = realtime.build_parser()
    base = ["--ckpt", "c", "--source", "s"]
    empty = parser.parse_args([*base, "--average=", "--average_reset_mm=", "--average_reset_frac="])
    assert (empty.average, empty.average_reset_mm, empty.average_reset_frac) == (AVERAGE, RESET_MM, RESET_FRAC)
    # ROS 1: left out, realtime.py's defaults; given, the value
    ros1 = parser.parse_args(_launch_args({}))
    assert (ros1.average, ros1.average_reset_mm, ros1.average_reset_frac) == (AVERAGE, RESET_MM, RESET_FRAC)
    given = parser.parse_args(_launch_args({"average": "4", "average_reset_mm": "30", "average_reset_frac": "0.1"}))
    assert (given.average, given.average_reset_mm, given.average_reset_frac) == (4, 30.0, 0.1)
    ros2 = (ROOT / "utils" / "ros_launch" / "towel_corners.launch.py").read_text()
    for name in ("average", "average_reset_mm", "average_reset_frac"):
        assert f'DeclareLaunchArgument("{name}", default_value="")' in ros2
        assert f'["--{name}=", arg("{name}")]' in ros2
