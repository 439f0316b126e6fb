"""One preprocessing path: the dataset, the live detector and the ONNX export's input agree exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.files.crop import DEFAULT_CROP, FRAME_SHAPE
from data.files.images import read_depth, read_rgb, write_depth_tif, write_rgb_png
from data.files.labels import write_corners_csv
from data.samples.dataset import CornerDataset, DataConfig
from data.samples.preprocess import PreprocessSpec, preprocess
from data.synthetic.tiny import make_sample
from utils.live.export import onnx_input
from utils.live.inference import CornerDetector, InputSpec, prepare


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Full 480x640 frames with a tiny-data towel in the crop (the dataset crops them as the live detector does)."""
    d = tmp_path_factory.mktemp("pre")
    rng = np.random.default_rng(3)
    c = DEFAULT_CROP
    for i in range(2):
        depth_c, rgb_c, labels = make_sample(rng)
        depth = np.full(FRAME_SHAPE, 1.0, np.float32) + rng.normal(0, 0.001, FRAME_SHAPE).astype(np.float32)
        depth += np.linspace(0, 0.05, FRAME_SHAPE[0], dtype=np.float32)[:, None]  # a slight tilt
        depth[c.top:c.top + c.height, c.left:c.left + c.width] = depth_c
        rgb = np.full((*FRAME_SHAPE, 3), 100, np.uint8)
        rgb[c.top:c.top + c.height, c.left:c.left + c.width] = rgb_c
        write_depth_tif(d / f"image{i}.tif", depth)
        write_rgb_png(d / f"image{i}.png", rgb)
        write_corners_csv(d / f"image{i}.csv", labels)
    return d


@pytest.mark.parametrize("depth_norm", ["height", "plane"])
@pytest.mark.parametrize("channels", ["dec", "depth", "conv"])
def test_dataset_live_and_onnx_inputs_are_identical(frames, depth_norm, channels):
    cfg = DataConfig(crop=DEFAULT_CROP, input_size=96, channels=channels, depth_norm=depth_norm)
    ds = CornerDataset(frames, cfg)
    spec = PreprocessSpec.from_data_config({"crop": str(DEFAULT_CROP), "input_size": 96, "channels": channels,
                                            "depth": True, "depth_norm": depth_norm})
    assert spec == cfg.spec and InputSpec is PreprocessSpec
    seen = []

    def net(x: torch.Tensor) -> torch.Tensor:
        seen.append(x.clone())
        return torch.zeros(x.shape[0], 1, *x.shape[-2:])

    det = CornerDetector(spec, net)
    for i, f in enumerate(ds.files):
        frame = read_depth(f.depth, None)  # the full frame, as a camera gives it
        rgb = read_rgb(f.rgb, None)
        want = ds[i]["image"]
        assert want.shape == (spec.in_channels, 96, 96) and want.dtype == torch.float32
        live = prepare(frame, rgb, spec).x
        det.detect(frame, rgb)
        onnx = onnx_input(frame, spec, rgb)
        assert torch.equal(live[0], want)
        assert torch.equal(seen[-1][0], want)
        assert onnx.dtype == np.float32 and onnx.flags["C_CONTIGUOUS"]
        assert np.array_equal(onnx[0], want.numpy())
        assert torch.equal(ds.preprocessed(i).x, want)


def test_augmentation_runs_between_normalisation_and_channels(frames):
    spec = PreprocessSpec(DEFAULT_CROP, 64, "dec", depth_norm="height")
    frame = read_depth(next(frames.glob("*.tif")), None)
    calls = []

    def flip(image, corners):
        calls.append(image.ndim)
        assert image.min() >= 0 and image.max() <= 1  # normalised depth, not metres nor channels
        return np.ascontiguousarray(image[:, ::-1]), corners

    a = preprocess(frame, spec, augment=flip)
    b = preprocess(np.ascontiguousarray(frame[:, ::-1]), PreprocessSpec(None, 64, "dec", depth_norm="height"))
    assert calls == [2] and a.x.shape == b.x.shape == (3, 64, 64)


def test_inverse_mapping_takes_input_peaks_back_to_crop_and_frame(frames):
    spec = PreprocessSpec(DEFAULT_CROP, 128, "dec")
    frame = read_depth(next(frames.glob("*.tif")), None)
    corners = np.array([[10.0, 20.0], [150.0, 300.0]])
    p = preprocess(frame, spec, corners=corners)
    assert p.shape == (DEFAULT_CROP.height, DEFAULT_CROP.width - 1)  # the one-column excess trimmed
    back = p.to_crop(p.geom.to_input(p.corners))
    np.testing.assert_allclose(back, corners, atol=1e-9)
    np.testing.assert_allclose(spec.to_frame(back), corners + [DEFAULT_CROP.top, DEFAULT_CROP.left], atol=1e-9)
