"""Sidecars: the approach directions a dataset carries beside the report's CSV, and datasets without them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data.files.crop import DEFAULT_CROP
from data.files.errors import DatasetError
from data.files.sidecar import read_approach
from data.samples.dataset import CornerDataset, DataConfig, collate
from data.synthetic.tiny import write_dataset


def test_read_approach_by_name_and_without_a_sidecar(tmp_path):
    csv = tmp_path / "image0.csv"
    csv.write_text("red,1,2\ngreen,0,0\nyellow,3,4\nblue,5,6\n")
    assert np.isnan(read_approach(csv, ["red", "green", "yellow", "blue"])).all()
    side = {"corners": [{"name": "yellow", "approach_deg": 30.5}, {"name": "red", "approach_deg": -90},
                        {"name": "blue", "approach_deg": None}, {"name": "corner9", "approach_deg": 1.0}]}
    (tmp_path / "image0.json").write_text(json.dumps(side))
    got = read_approach(csv, ["red", "green", "yellow", "blue"])
    np.testing.assert_array_equal(got[[0, 2]], [-90.0, 30.5])
    assert np.isnan(got[[1, 3]]).all()
    (tmp_path / "image0.json").write_text("{broken")
    with pytest.raises(DatasetError, match="image0.json"):
        read_approach(csv, ["red"])


def test_the_dataset_gives_approach_for_evaluation_only(tmp_path):
    root = tmp_path / "d"
    write_dataset(root, n_train=2, n_val=0)
    split = root / "train_dataset"
    (split / "image0.json").write_text(json.dumps({"corners": [{"name": "green", "approach_deg": 12.0}]}))
    ev = CornerDataset(split, DataConfig(crop=DEFAULT_CROP, input_size=64))
    batch = collate([ev[0], ev[1]])
    names = ["red", "green", "yellow", "blue"]
    assert batch["approach"].shape == batch["corners"].shape[:2]
    assert batch["approach"][0, names.index("green")].item() == 12.0
    assert np.isnan(batch["approach"][1].numpy()).all()  # no sidecar: unknown
    tr = CornerDataset(split, DataConfig(crop=DEFAULT_CROP, input_size=64, augment=True, rotate=90.0))
    assert np.isnan(tr[0]["approach"].numpy()).all()  # a rotated image would not keep the stored angle
