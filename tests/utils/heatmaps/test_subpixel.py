"""Sub-pixel peaks: the parabola's vertex against hand-computed values, its limits, and the premise that
the network's heatmap is quantised to a grid of GRID_STRIDE input pixels which the refinement undoes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.hourglass import build_model
from tests.helpers.heatmaps import grid_peak
from utils.heatmaps.peaks import find_peaks
from utils.heatmaps.subpixel import GRID_STRIDE, refine_peaks


def _line(values: dict[int, float], shape=(1, 20)) -> np.ndarray:
    h = np.zeros(shape, np.float32)
    for c, v in values.items():
        h[0, c] = v
    return h


def test_vertex_of_the_parabola_by_hand():
    # columns 6, 10, 14 hold 0.5, 1.0, 0.7: vertex at 10 + 4 * (0.5 - 0.7) / (2 * (0.5 - 2 + 0.7)) = 10.5
    got = refine_peaks(_line({6: 0.5, 10: 1.0, 14: 0.7}), np.array([[0, 10]]))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, [[0.0, 10.5]])
    # mirrored: towards the lower column; the row has no neighbours (1 row) and stays
    np.testing.assert_allclose(refine_peaks(_line({6: 0.7, 10: 1.0, 14: 0.5}), np.array([[0, 10]])), [[0.0, 9.5]])
    # step 2 reads columns 8 and 12 instead: 0.2 and 0.6 -> 10 + 2 * (0.2 - 0.6) / (2 * (0.2 - 2 + 0.6)) = 10 + 1/3
    h = _line({8: 0.2, 10: 1.0, 12: 0.6})
    np.testing.assert_allclose(refine_peaks(h, np.array([[0, 10]]), step=2), [[0.0, 10 + 1 / 3]])


def test_both_axes_and_several_peaks_at_once():
    h = np.zeros((20, 20), np.float32)
    h[10, 10], h[6, 10], h[14, 10], h[10, 6], h[10, 14] = 1.0, 0.4, 0.8, 0.9, 0.5
    # rows: 10 + 4 * (0.4 - 0.8) / (2 * (0.4 - 2 + 0.8)) = 11; cols: 10 + 4 * 0.4 / (2 * -0.6) = 8.666..
    h[3, 15] = 1.0  # a second peak with flat zero neighbours: the parabola is -2, vertex at the peak itself
    got = refine_peaks(h, np.array([[10, 10], [3, 15]]))
    np.testing.assert_allclose(got, [[11.0, 10.0 - 4 / 3], [3.0, 15.0]])


def test_limits_border_flat_and_half_step():
    # a neighbour off the map: that axis stays
    np.testing.assert_allclose(refine_peaks(_line({2: 1.0, 6: 0.9}), np.array([[0, 2]])), [[0.0, 2.0]])
    np.testing.assert_allclose(refine_peaks(_line({19: 1.0, 15: 0.9}), np.array([[0, 19]])), [[0.0, 19.0]])
    # no downward curvature (a plateau, or a ramp through the point): stays
    np.testing.assert_allclose(refine_peaks(_line({6: 1.0, 10: 1.0, 14: 1.0}), np.array([[0, 10]])), [[0.0, 10.0]])
    np.testing.assert_allclose(refine_peaks(_line({6: 0.5, 10: 1.0, 14: 1.5}), np.array([[0, 10]])), [[0.0, 10.0]])
    # not a maximum of its neighbours (vertex 10 + 4 * (0.1 - 1.2) / (2 * (0.1 - 2 + 1.2)) = 13.14): at most half a step
    np.testing.assert_allclose(refine_peaks(_line({6: 0.1, 10: 1.0, 14: 1.2}), np.array([[0, 10]])), [[0.0, 12.0]])
    # no peaks, and a non-finite neighbour: no shift
    assert refine_peaks(np.zeros((5, 5)), np.zeros((0, 2), np.int64)).shape == (0, 2)
    np.testing.assert_allclose(refine_peaks(_line({6: np.nan, 10: 1.0, 14: 0.5}), np.array([[0, 10]])), [[0.0, 10.0]])


def test_refinement_undoes_the_grid_quantisation():
    rng = np.random.default_rng(3)
    err_int, err_sub = [], []
    for _ in range(40):
        c = rng.uniform(40, 210, 2)
        h = grid_peak((float(c[0]), float(c[1])))
        pk, _ = find_peaks(h, 10, 0.5)
        assert len(pk) == 1
        err_int.append(np.linalg.norm(pk[0] - c))
        err_sub.append(np.linalg.norm(refine_peaks(h, pk)[0] - c))
    err_int, err_sub = np.array(err_int), np.array(err_sub)
    # integer peaks sit on the grid: off by up to ~2 px per axis; the vertex is within half a pixel
    assert err_int.mean() > 1.0
    assert err_sub.max() < 0.6 and err_sub.mean() < 0.3 * err_int.mean()


@pytest.mark.parametrize("size,cells", [(64, 16), (495, 124)])
def test_grid_stride_is_the_networks(size, cells):
    """The hourglass's heatmap head runs at 1/GRID_STRIDE of the input (at 495: 124 cells of 3.99 px): the
    refinement's step is that grid."""
    model = build_model({"stacks": 1, "blocks": 1, "features": 16, "joints": 1, "channels": "dec", "depth": True},
                        3).eval()
    seen = []
    model.stacks[0].score.register_forward_hook(lambda m, i, o: seen.append(tuple(o.shape[-2:])))
    with torch.no_grad():
        out = model(torch.zeros(1, 3, size, size))
    assert seen == [(cells, cells)] and tuple(out[-1].shape[-2:]) == (size, size)
    assert abs(size / cells - GRID_STRIDE) < 0.05


@pytest.mark.parametrize("subpixel", [False, True])
def test_evaluation_peaks_follow_the_flag(subpixel):
    from data.samples.letterbox import letterbox_geometry
    from utils.training.epoch import EvalSettings, peaks_in_image_frame

    # two images at two letterbox scales (1 and 0.5), each with its own peak midway between grid nodes (4i + 1.5)
    centres = [(103.5, 147.5), (151.5, 63.5)]
    heat = torch.from_numpy(np.stack([grid_peak(c) for c in centres]))[:, None]
    geoms = [letterbox_geometry((256, 256), 256, canvas=256), letterbox_geometry((512, 512), 256, canvas=512)]
    assert [g.scale for g in geoms] == [1.0, 0.5]
    found = peaks_in_image_frame(heat, torch.from_numpy(np.stack([g.as_array() for g in geoms])),
                                 EvalSettings(10.0, 0.5, 8.0, subpixel))
    for (pk, _), c, g in zip(found, centres, geoms):
        err = float(np.linalg.norm(pk[0] - g.to_image(np.array([c]))[0])) * g.scale  # in input pixels
        if subpixel:
            assert err < 0.6
        else:  # the integer peak: 1.5 or 2.5 input pixels off per axis
            assert err > 1.0
