"""The averaging benchmark: rows scored on the median of a still scene's first N frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data.files.errors import DatasetError
from data.files.images import depth_to_metres, read_raw_array
from data.synthetic.generate import FRAMES_DIR
from utils.live.average import valid_median
from utils.tools import averaging
from utils.tools import generalization as gb


@pytest.fixture(scope="module")
def row_folder(tmp_path_factory):
    folder, made = gb.ensure_row(gb.ROW_BY_KEY["sensor=active_stereo"], 2, tmp_path_factory.mktemp("rows"),
                                 frames=3)
    assert made
    return folder


def _depth(path):
    d = depth_to_metres(read_raw_array(path), path).astype(np.float32)
    return np.where(d > 0, d, np.nan)


def test_the_row_with_frames_is_the_benchmark_row(row_folder, tmp_path):
    plain, _ = gb.ensure_row(gb.ROW_BY_KEY["sensor=active_stereo"], 2, tmp_path)
    fp = [json.loads((f / "meta.json").read_text())["fingerprint"] for f in (plain, row_folder)]
    assert fp[0] == fp[1]  # N = 1 is scored on exactly the benchmark's frames
    assert len(list((row_folder / FRAMES_DIR).glob("*.tif"))) == 4


def test_averaged_folder_holds_the_live_median(row_folder, tmp_path):
    out = averaging.averaged_folder(row_folder, 3, tmp_path / "n3")
    for name in ("image0", "image1"):
        frames = [_depth(row_folder / "val_dataset" / f"{name}.tif")]
        frames += [_depth(row_folder / FRAMES_DIR / f"{name}_{k:02d}.tif") for k in (1, 2)]
        want = valid_median(frames)
        got = _depth(out / "val_dataset" / f"{name}.tif")
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=1e-6)
        assert not np.array_equal(np.nan_to_num(got), np.nan_to_num(frames[0]))  # the noise moved
        for suf in (".csv", ".png"):
            assert (out / "val_dataset" / f"{name}{suf}").read_bytes() == \
                (row_folder / "val_dataset" / f"{name}{suf}").read_bytes()
    with pytest.raises(DatasetError, match="--frames 5"):
        averaging.averaged_folder(row_folder, 5, tmp_path / "n5")


def test_bad_rows_are_one_line(capsys, tmp_path):
    assert averaging.main(["--rows", "nope=1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --rows nope=1") and "\n" not in err
