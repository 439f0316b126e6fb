"""--target tip: the training heatmaps peak on the sidecars' cloth tips; evaluation keeps the labels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data.files.errors import DatasetError
from data.files.labels import read_corners_csv
from data.files.sidecar import read_tips
from data.samples.dataset import CornerDataset
from data.synthetic.generate import GenParams, generate
from utils.builders import data_config
from utils.config import Config


@pytest.fixture(scope="module")
def towels(tmp_path_factory):
    out = tmp_path_factory.mktemp("tips")
    generate(out, GenParams(num=4, seed=4323, engine="procedural", profile="wide", val_fraction=0.5), progress=False)
    return out


def _ds(root, split, target, train):
    cfg = Config.of(data_dir=str(root), input_size=128, depth_norm="plane", target=target, augment=False)
    return CornerDataset(root / f"{split}_dataset", data_config(cfg, train=train))


def test_training_on_tips_puts_the_visible_corners_on_the_sidecars_tips(towels):
    labels, tips = _ds(towels, "train", "label", True), _ds(towels, "train", "tip", True)
    moved = 0
    for i in range(len(labels)):
        a, b = labels[i]["corners"].numpy(), tips[i]["corners"].numpy()
        csv = labels.files[i].csv
        names, _ = read_corners_csv(csv, shape=None)
        want = read_tips(csv, names)
        vis = np.isfinite(a).all(axis=1)
        np.testing.assert_array_equal(np.isfinite(b).all(axis=1), vis)  # the same corners are visible
        np.testing.assert_allclose(b[vis], want[vis], atol=1e-4)
        moved += int((np.hypot(*(b[vis] - a[vis]).T) > 1.0).sum())
        assert not np.array_equal(labels[i]["target"].numpy(), tips[i]["target"].numpy()) or not vis.any()
    assert moved >= 2  # tips lie a tape's inset from the labels


def test_evaluation_scores_against_the_labels_even_for_a_tip_model(towels):
    a, b = _ds(towels, "val", "label", False), _ds(towels, "val", "tip", False)
    for i in range(len(a)):
        np.testing.assert_array_equal(a[i]["corners"].numpy(), b[i]["corners"].numpy())


def test_a_visible_corner_without_a_tip_is_an_error_naming_the_sidecar(towels, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(towels, root)
    side = sorted((root / "train_dataset").glob("*.json"))[0]
    data = json.loads(side.read_text())
    for c in data["corners"]:
        c.pop("tip", None)
    side.write_text(json.dumps(data))
    ds = _ds(root, "train", "tip", True)
    i = [f.csv.with_suffix(".json") for f in ds.files].index(side)
    with pytest.raises(DatasetError, match=rf"{side.name}: no cloth tip for visible corner"):
        ds[i]
