"""Which label files the statistics tool reads: the loader's own samples, of both splits or of one folder."""

from __future__ import annotations

from data.synthetic.stats import find_csvs
from data.synthetic.tiny import write_dataset


def test_both_splits_in_natural_order(tmp_path):
    root = write_dataset(tmp_path, n_train=11, n_val=2)
    got = [(p.parent.name, p.name) for p in find_csvs(root)]
    assert got == [("train_dataset", f"image{i}.csv") for i in range(11)] + [
        ("val_dataset", "image0.csv"), ("val_dataset", "image1.csv")]  # image10 after image9, not after image1


def test_a_mixed_sets_prefixed_names_count(tmp_path):
    split = write_dataset(tmp_path, n_train=0, n_val=2) / "val_dataset"
    for f in sorted(split.iterdir()):
        f.rename(split / f"s0_{f.name}")  # the names data.synthetic.mix gives
    assert [p.name for p in find_csvs(split)] == ["s0_image0.csv", "s0_image1.csv"]
