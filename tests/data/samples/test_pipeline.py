"""Samples: channels, targets, augmentation, padding and scaling, the dataset."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageFilter

from data.files.crop import CROP_SHAPE, DEFAULT_CROP
from data.files.errors import DatasetError
from data.files.images import write_depth_tif
from data.files.labels import write_corners_csv
from data.files.layout import list_samples
from data.samples import letterbox as LB
from data.samples import transforms as T
from data.samples.channels import dec_channels, make_channels
from data.samples.dataset import CornerDataset, DataConfig, augment
from data.samples.targets import gaussian_heatmap
from data.synthetic.tiny import write_dataset


def _peak(h: np.ndarray) -> np.ndarray:
    return np.array(np.unravel_index(np.argmax(h), h.shape), dtype=float)


def test_dec_channels_equal_pillow_filters():
    rng = np.random.default_rng(0)
    d = rng.random((40, 60)).astype(np.float32)
    out = dec_channels(d)
    d8 = (d * 255).astype(np.uint8)
    im = Image.fromarray(d8, mode="L")
    np.testing.assert_array_equal(out[:, :, 0], d)
    np.testing.assert_array_equal(out[:, :, 1] * 255, np.asarray(im.filter(ImageFilter.FIND_EDGES), np.float32))
    np.testing.assert_array_equal(out[:, :, 2] * 255, np.asarray(im.filter(ImageFilter.CONTOUR), np.float32))


def test_channel_modes_shapes():
    d = np.random.default_rng(1).random((30, 20)).astype(np.float32)
    assert make_channels(d, "depth").shape == (30, 20, 3)
    assert (make_channels(d, "depth")[:, :, 2] == d).all()
    assert make_channels(d, "conv").shape == (30, 20, 1)
    with pytest.raises(ValueError):
        make_channels(d, "rgb")


def test_gaussian_peaks_on_corners_none_for_invisible():
    corners = np.array([[20.0, 30.0], [np.nan, np.nan], [70.0, 90.0]])
    h = gaussian_heatmap(corners, (100, 120), sigma=7)
    assert h[20, 30] == pytest.approx(1.0) and h[70, 90] == pytest.approx(1.0)
    assert h.max() == pytest.approx(1.0)
    # value one sigma away
    assert h[27, 30] == pytest.approx(np.exp(-0.5), rel=1e-5)
    assert gaussian_heatmap(np.full((4, 2), np.nan), (50, 50), 7).max() == 0.0


def test_overlapping_corners_keep_unit_peak():
    h = gaussian_heatmap(np.array([[50.0, 50.0], [50.0, 54.0]]), (100, 100), sigma=7)
    assert h.max() == pytest.approx(1.0)


def _check_aug(image, corners, out, new):
    target = gaussian_heatmap(new, out.shape[:2], sigma=3)
    for c in new:
        if np.isfinite(c).all():
            # the target's local peak near the transformed corner is within 1 px of it
            r0, c0 = int(round(c[0])), int(round(c[1]))
            win = target[max(0, r0 - 4):r0 + 5, max(0, c0 - 4):c0 + 5]
            pk = _peak(win) + [max(0, r0 - 4), max(0, c0 - 4)]
            assert np.hypot(*(pk - c)) <= 1.0


def _bright_spot_image(shape, corners):
    # small blobs, so interpolation keeps a clear maximum
    return gaussian_heatmap(corners, shape, sigma=2)


@pytest.mark.parametrize("aug", ["flip", "crop", "rotate"])
def test_augmentation_moves_corners_with_the_image(aug):
    shape = (120, 160)
    corners = np.array([[30.0, 40.0], [60.0, 100.0], [90.0, 70.0], [np.nan, np.nan]])
    img = _bright_spot_image(shape, corners)
    if aug == "flip":
        out, new = T.hflip(img, corners)
    elif aug == "crop":
        out, new = T.crop_rescale(img, corners, 12, 16, 96, 128)
    else:
        out, new = T.rotate(img, corners, 17.0)
    assert np.isnan(new[3]).all()
    for c in new[:3]:
        # the image's bright spot moved to where the corner went (within 1 px)
        r0, c0 = int(round(c[0])), int(round(c[1]))
        win = out[r0 - 3:r0 + 4, c0 - 3:c0 + 4]
        pk = _peak(win) + [r0 - 3, c0 - 3]
        assert np.hypot(*(pk - c)) <= 1.0, (aug, c, pk)
    _check_aug(img, corners, out, new)


def _spot_at(image: np.ndarray, c: np.ndarray, r: int = 3, fn=np.argmax) -> np.ndarray:
    """Position of the extreme (``fn``) of ``image`` in a (2r+1)-square window about ``c``."""
    r0, c0 = int(round(c[0])), int(round(c[1]))
    top, left = max(0, r0 - r), max(0, c0 - r)
    win = image[top:r0 + r + 1, left:c0 + r + 1]
    return np.array(np.unravel_index(fn(win), win.shape), dtype=float) + [top, left]


def test_augment_moves_the_corners_with_the_image():
    """data.samples.dataset.augment, whatever it draws (flip, crop, rotation, none), moves the corners with the
    image."""
    shape = (120, 160)
    corners = np.array([[30.0, 40.0], [60.0, 100.0], [90.0, 70.0], [45.0, 130.0], [np.nan, np.nan]])
    img = _bright_spot_image(shape, corners)[:, :, None]
    kinds = set()
    checked = 0
    for seed in range(24):
        rng = np.random.default_rng(seed)
        flip, crop = np.random.default_rng(seed).random(2) < 0.5  # augment's first two draws
        kinds.add((bool(flip), bool(crop)))
        out, new = augment(img, corners, rng, 10.0 if seed % 2 else 0.0)
        assert out.shape == img.shape and np.isnan(new[4]).all()
        for c in new:
            if np.isfinite(c).all():
                assert np.hypot(*(_spot_at(out[:, :, 0], c) - c)) <= 1.0, (seed, flip, crop, c)
                checked += 1
    assert kinds == {(False, False), (False, True), (True, False), (True, True)} and checked >= 80


def test_dataset_image_corners_and_target_agree_after_augmentation(tmp_path):
    """Through CornerDataset: the depth dip at each corner, the corner and the target peak stay together."""
    rng = np.random.default_rng(8)
    split = tmp_path / "train_dataset"
    split.mkdir()
    for i in range(3):
        corners = np.stack([rng.uniform(60, 240, 4), rng.uniform(90, 400, 4)], axis=1)
        depth = 1.0 - 0.05 * gaussian_heatmap(corners, CROP_SHAPE, sigma=2)
        write_depth_tif(split / f"image{i}.tif", depth, "float")
        write_corners_csv(split / f"image{i}.csv", corners)
    cfg = DataConfig(crop=DEFAULT_CROP, input_size=495, augment=True, channels="depth", seed=2)
    ds = CornerDataset(split, cfg)
    checked = 0
    for epoch in range(4):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            g = LB.Letterbox.from_array(s["geom"].tolist())
            image, target = s["image"][0].numpy(), s["target"][0].numpy()
            for c in g.to_input(s["corners"].numpy()):
                if np.isfinite(c).all():
                    assert np.hypot(*(_spot_at(image, c, fn=np.argmin) - c)) <= 1.0, (epoch, i, c)
                    assert np.hypot(*(_spot_at(target, c) - c)) <= 1.0, (epoch, i, c)
                    checked += 1
    assert checked >= 40


def test_corner_pushed_out_becomes_invisible():
    corners = np.array([[5.0, 5.0], [60.0, 80.0]])
    _, new = T.crop_rescale(np.zeros((120, 160), np.float32), corners, 20, 20, 96, 128)
    assert np.isnan(new[0]).all() and np.isfinite(new[1]).all()


def test_trim_excess_drops_the_496th_column():
    img = np.zeros((304, 496, 3), np.float32)
    out, c = LB.trim_excess(img, np.array([[10.0, 495.0], [10.0, 494.0]]))
    assert out.shape == (304, 495, 3)
    assert np.isnan(c[0]).all() and c[1, 1] == 494.0


def test_letterbox_pads_centred_at_495():
    g = LB.letterbox_geometry((304, 495), 495)
    assert (g.scale, g.off_row, g.off_col) == (1.0, 95, 0)
    img = np.ones((304, 495, 1), np.float32)
    out = LB.letterbox(img, g)
    assert out.shape == (495, 495, 1)
    assert out[:95].sum() == 0 and out[95:399].min() == 1 and out[399:].sum() == 0
    np.testing.assert_allclose(g.to_input([[0, 0]]), [[95, 0]])


def test_letterbox_scaling_round_trip_and_large_images():
    g = LB.letterbox_geometry((304, 495), 256)
    p = np.array([[100.0, 200.0], [0.0, 494.0]])
    np.testing.assert_allclose(g.to_image(g.to_input(p)), p, atol=1e-9)
    big = LB.letterbox_geometry((600, 990), 495)  # larger than the canvas: scaled down to fit
    assert big.scale == pytest.approx(0.5)
    out = LB.letterbox(np.ones((600, 990, 3), np.float32), big)
    assert out.shape == (495, 495, 3) and out[big.off_row + 10, 10].min() == 1


def test_dataset_sample_targets_sit_on_corners(tmp_path):
    write_dataset(tmp_path, 3, 1, seed=4)
    for size in (495, 256):
        ds = CornerDataset(tmp_path / "train_dataset", DataConfig(crop=DEFAULT_CROP, input_size=size))
        for i in range(len(ds)):
            s = ds[i]
            assert s["image"].shape == (3, size, size) and s["target"].shape == (1, size, size)
            g = LB.Letterbox.from_array(s["geom"].tolist())
            for c in s["corners"].numpy():
                if np.isfinite(c).all():
                    r, cc = np.round(g.to_input(c)[0]).astype(int)
                    assert s["target"][0, r, cc] > 0.9


def test_dataset_augmented_target_peaks_within_1px(tmp_path):
    write_dataset(tmp_path, 4, 1, seed=5)
    cfg = DataConfig(crop=DEFAULT_CROP, input_size=256, augment=True, rotate=10, seed=3)
    ds = CornerDataset(tmp_path / "train_dataset", cfg)
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            g = LB.Letterbox.from_array(s["geom"].tolist())
            t = s["target"][0].numpy()
            for c in g.to_input(s["corners"].numpy()):
                if np.isfinite(c).all():
                    r0, c0 = int(round(c[0])), int(round(c[1]))
                    win = t[max(0, r0 - 3):r0 + 4, max(0, c0 - 3):c0 + 4]
                    pk = _peak(win) + [max(0, r0 - 3), max(0, c0 - 3)]
                    assert np.hypot(*(pk - c)) <= 1.0


def test_augmentation_is_seeded_by_epoch_and_index(tmp_path):
    """Two copies of one sample: each (epoch, index) draws its own augmentation, the same whatever the
    order of access or the dataset object; another --seed draws other ones."""
    import shutil

    write_dataset(tmp_path, 1, 0, seed=6)
    split = tmp_path / "train_dataset"
    for ext in (".tif", ".png", ".csv"):
        shutil.copy(split / f"image0{ext}", split / f"image1{ext}")
    cfg = DataConfig(crop=DEFAULT_CROP, input_size=128, augment=True, seed=1)
    a = CornerDataset(split, cfg)
    epochs = range(6)
    seen = {}
    for e in epochs:
        a.set_epoch(e)
        for i in (0, 1):
            seen[e, i] = a[i]["image"].numpy()
    # the two copies are augmented differently in some epoch, and a sample differently across epochs
    assert any(not np.array_equal(seen[e, 0], seen[e, 1]) for e in epochs)
    assert len({seen[e, 1].tobytes() for e in epochs}) >= 3
    # a fresh dataset, epochs and samples visited backwards: the same image for each (epoch, index)
    b = CornerDataset(split, cfg)
    for e in reversed(epochs):
        b.set_epoch(e)
        for i in (1, 0):
            assert np.array_equal(b[i]["image"].numpy(), seen[e, i]), (e, i)
    c = CornerDataset(split, DataConfig(crop=DEFAULT_CROP, input_size=128, augment=True, seed=2))
    differs = 0
    for e in epochs:
        c.set_epoch(e)
        differs += not np.array_equal(c[0]["image"].numpy(), seen[e, 0])
    assert differs >= 2


def test_float_depth_dataset_and_rgb_mode(tmp_path):
    write_dataset(tmp_path, 2, 1, seed=7, fmt="float")
    ds = CornerDataset(tmp_path / "train_dataset", DataConfig(crop=DEFAULT_CROP, input_size=128))
    assert float(ds.load(0)[0].max()) == pytest.approx(1.0)
    assert ds[0]["image"].shape == (3, 128, 128)
    rgb = CornerDataset(tmp_path / "train_dataset", DataConfig(crop=DEFAULT_CROP, input_size=128, depth=False))
    assert rgb[0]["image"].shape == (3, 128, 128)


def test_natural_order_and_errors(tmp_path):
    d = tmp_path / "split"
    with pytest.raises(DatasetError, match="not found"):
        list_samples(d)
    d.mkdir()
    with pytest.raises(DatasetError, match="no samples"):
        list_samples(d)
    for n in (10, 2, 1):
        (d / f"image{n}.csv").write_text("red,0,0\ngreen,0,0\nyellow,0,0\nblue,0,0\n")
    assert [s.name for s in list_samples(d)] == ["image1", "image2", "image10"]
    with pytest.raises(DatasetError, match="no depth file"):
        CornerDataset(d, DataConfig(crop=DEFAULT_CROP))


def test_height_normalisation_removes_a_tilted_table():
    from data.samples.preprocess import HEIGHT_RANGE_M, normalise_depth

    r, c = np.mgrid[0:120, 0:160]
    depth = (1.5 + 0.001 * r + 0.0005 * c).astype(np.float32)  # a tilted table
    depth[40:60, 50:90] -= 0.02  # a 2 cm thick patch of cloth
    depth[0, 0] = 0.0  # no reading
    h = normalise_depth(depth, "height")
    assert h[0, 0] == 0.0
    np.testing.assert_allclose(h[45, 60], 0.02 / HEIGHT_RANGE_M, atol=1e-3)
    assert np.abs(h[100:, 100:]).max() < 1e-3  # the table itself is at height 0
    assert normalise_depth(depth, "max").max() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        normalise_depth(depth, "bogus")
