"""The live detector never reports a corner outside the crop, and its depth windows are clamped to the image.

Hand-built heatmaps go through the detector's network seam: peaks on the letterbox padding (above, below),
on the outermost image pixels, at the report's input size (scale 1) and at a scaled one.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.files.crop import DEFAULT_CROP, FRAME_SHAPE
from data.samples.letterbox import letterbox_geometry
from data.samples.targets import gaussian_heatmap
from tests.helpers.heatmaps import grid_peak
from utils.live.inference import CornerDetector, InputSpec, window_median_depth

OFF = (DEFAULT_CROP.top, DEFAULT_CROP.left)
H, W = 304, 495  # the crop the network sees: 304x496 less the excess column


def _row_ramp() -> np.ndarray:
    """Full-frame depth that grows with the row: a window's median tells which rows it covered."""
    rows = np.arange(FRAME_SHAPE[0], dtype=np.float32)[:, None]
    return np.broadcast_to(1.0 + 0.001 * rows, FRAME_SHAPE).astype(np.float32).copy()


def _detector(heat: np.ndarray, input_size: int, **kw) -> CornerDetector:
    spec = InputSpec(DEFAULT_CROP, input_size, "dec")
    return CornerDetector(spec, lambda x: torch.from_numpy(heat)[None, None], threshold=0.3, **kw)


def _inside(c) -> bool:
    r, col = c.crop_rc
    return 0 <= r <= H - 1 and 0 <= col <= W - 1


def test_window_median_depth_is_clamped_never_wrapped():
    d = (1.0 + 0.001 * np.arange(H, dtype=np.float64)[:, None]) * np.ones((1, W))
    # the case: a centre 75 rows above the image; before the fix rows 0..231 gave a depth
    assert window_median_depth(d, (-75.0, 10.0), 2) is None
    assert window_median_depth(d, (-4.0, 10.0), 2) is None  # the window ends one row above the image
    assert window_median_depth(d, (10.0, -4.0), 2) is None  # likewise left of it
    assert window_median_depth(d, (H + 4.0, 10.0), 2) is None
    assert window_median_depth(d, (float("nan"), 10.0), 2) is None
    # partly outside: the part inside, rows 0..1
    assert window_median_depth(d, (-1.0, 10.0), 2) == pytest.approx(np.median(d[0:2, 8:13]))
    # the far corner: rows 301..303, columns 492..494
    assert window_median_depth(d, (302.6, 494.4), 2) == pytest.approx(np.median(d[301:304, 492:495]))
    assert window_median_depth(d, (0.0, 0.0), 2) == pytest.approx(np.median(d[0:3, 0:3]))


def test_peaks_on_the_letterbox_padding_are_never_corners():
    # 495 input: the 304-row crop sits at input rows 95..398 (scale 1); rows 0..94 and 399..494 are padding
    heat = np.zeros((495, 495), np.float32)
    for (r, c), v in [((20, 200), 1.0),     # crop row -75, the example
                      ((470, 100), 0.9),    # crop row 375, below the crop
                      ((94, 300), 0.85),    # one row above the crop
                      ((95 + 150, 250), 0.8)]:
        np.maximum(heat, v * gaussian_heatmap(np.array([[r, c]], float), heat.shape, 5.0), out=heat)
    depth = _row_ramp()
    for max_corners in (4, 1):  # the padding's stronger peaks must not take the places either
        corners = _detector(heat, 495, max_corners=max_corners).detect(depth).corners
        assert all(_inside(c) for c in corners), [c.crop_rc for c in corners]
        assert len(corners) == 1
        c = corners[0]
        assert c.crop_rc == pytest.approx((150.0, 250.0)) and c.score == pytest.approx(0.8, abs=1e-4)
        # the window's median row is the corner's own: frame row 88 + 150
        assert c.depth_m == pytest.approx(1.0 + 0.001 * (OFF[0] + 150), abs=1e-4)
        assert c.xyz_m is not None and c.xyz_m[2] == c.depth_m


def test_peaks_at_the_borders_get_the_clamped_window_depth():
    rng = np.random.default_rng(3)
    crop = rng.uniform(0.8, 1.6, (DEFAULT_CROP.height, DEFAULT_CROP.width)).astype(np.float32)
    crop[0, 1] = crop[H - 1, W - 2] = 0.0  # missing readings inside the clamped windows stay out
    depth = np.zeros(FRAME_SHAPE, np.float32)
    depth[OFF[0]:OFF[0] + DEFAULT_CROP.height, OFF[1]:OFF[1] + DEFAULT_CROP.width] = crop
    heat = np.zeros((495, 495), np.float32)
    heat[95, 0], heat[95 + H - 1, W - 1], heat[95, W - 1], heat[95 + H - 1, 0] = 1.0, 0.9, 0.8, 0.7
    res = _detector(heat, 495).detect(depth)
    got = {tuple(round(v) for v in c.crop_rc): c.depth_m for c in res.corners}
    assert set(got) == {(0, 0), (H - 1, W - 1), (0, W - 1), (H - 1, 0)}

    def med(win):
        return round(float(np.median(win[win > 0])), 4)

    assert got[(0, 0)] == pytest.approx(med(crop[0:3, 0:3]), abs=1e-6)
    assert got[(H - 1, W - 1)] == pytest.approx(med(crop[H - 3:H, W - 3:W]), abs=1e-6)
    assert got[(0, W - 1)] == pytest.approx(med(crop[0:3, W - 3:W]), abs=1e-6)
    assert got[(H - 1, 0)] == pytest.approx(med(crop[H - 3:H, 0:3]), abs=1e-6)


@pytest.mark.parametrize("size", [256, 990])
def test_scaled_input_borders_and_padding(size):
    # 256: scale 256/495, the crop fills input rows 49..205 and every column; 990: scale 2, rows 191..798.
    # An outermost image pixel maps up to half a crop pixel outside (scale 2: crop row -0.25): clamped.
    geom = letterbox_geometry((H, W), size)
    nh, nw = round(H * geom.scale), round(W * geom.scale)
    top, bottom = geom.off_row, geom.off_row + nh - 1
    heat = np.zeros((size, size), np.float32)
    heat[top, 0] = 1.0                  # first image row and column
    heat[bottom, nw - 1] = 0.9          # last image row and column
    heat[top - 1, nw // 2] = 0.95       # one row of padding above
    heat[bottom + 1, nw // 4] = 0.92    # one row of padding below
    heat[2, nw - 5] = 0.97              # deep in the padding
    res = _detector(heat, size, max_corners=4).detect(_row_ramp())
    assert len(res.corners) == 2
    assert all(_inside(c) for c in res.corners), [c.crop_rc for c in res.corners]
    first, last = res.corners
    assert first.score == pytest.approx(1.0) and last.score == pytest.approx(0.9)
    assert first.crop_rc[0] < 1 and first.crop_rc[1] < 1
    assert last.crop_rc[0] > H - 2 and last.crop_rc[1] > W - 2
    for c in res.corners:
        assert c.depth_m is not None and c.frame_rc == pytest.approx((c.crop_rc[0] + OFF[0], c.crop_rc[1] + OFF[1]))
        r = round(c.crop_rc[0])  # the window, rows r-2..r+2, clamped to the crop's rows
        rows = np.arange(max(r - 2, 0), min(r + 3, H))
        assert c.depth_m == pytest.approx(float(np.median(1.0 + 0.001 * (OFF[0] + rows))), abs=1e-4)


@pytest.mark.parametrize("subpixel", [True, False])
def test_live_corners_are_refined_between_grid_nodes(subpixel):
    geom = letterbox_geometry((H, W), 256)
    centre = (111.5, 119.5)  # on the image (input rows 49..205), midway between the grid's nodes (4i + 1.5)
    det = _detector(grid_peak(centre, 256), 256, subpixel=subpixel)
    corners = det.detect(_row_ramp()).corners
    assert len(corners) == 1
    want = geom.to_image(np.array([centre]))[0]
    err = float(np.linalg.norm(np.subtract(corners[0].crop_rc, want)))
    # one input pixel is 1.93 crop pixels: the integer peak is off by about two input pixels per axis
    assert err < 1.2 if subpixel else err > 3.0


def test_refined_peaks_on_the_first_and_last_image_rows_stay_corners():
    # the padding row beyond holds most of each peak's mass: the vertex lies off the image, clamped to its edge row
    geom = letterbox_geometry((H, W), 256)
    top, bottom = geom.off_row, geom.off_row + round(H * geom.scale) - 1
    heat = np.zeros((256, 256), np.float32)
    heat[top, 100], heat[top - 4, 100], heat[top + 4, 100] = 1.0, 0.9, 0.1
    heat[bottom, 180], heat[bottom + 4, 180], heat[bottom - 4, 180] = 0.95, 0.85, 0.1
    corners = _detector(heat, 256).detect(_row_ramp()).corners
    assert len(corners) == 2
    want = geom.to_image(np.array([[top, 100], [bottom, 180]]))
    for c, w in zip(corners, want):
        assert c.crop_rc == pytest.approx(tuple(w))
