"""Bad flag values are refused up front by main.py: exit 2, one line on stderr naming the flag, no traceback.

Every case is given with an otherwise valid tiny training run, so a value that slipped through would
start training (and end in a traceback, NaN targets or a silently useless run) instead.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

import main as cli
from data.synthetic.tiny import write_dataset
from tests.helpers.cli import ROOT

BAD = [  # (flags, what the one line must contain)
    (["--features", "15"], "--features 15"),
    (["--features", "6"], "--features 6"),
    (["--sigma", "0"], "--sigma 0"),
    (["--sigma", "-1"], "--sigma -1"),
    (["--sigma", "nan"], "--sigma nan"),
    (["--sigma", "3"], "--sigma 3"),  # 0.39 pixels of the 64-pixel input
    (["--train", "False", "--sigma", "0"], "--sigma 0"),  # evaluating: no sub-pixel rule, still > 0
    (["--train", "False", "--sigma", "-1"], "--sigma -1"),
    (["--input_size", "32"], "--input_size 32"),
    (["--batch_size", "1"], "--batch_size 1"),  # 64 px with batch 1: BatchNorm's 1x1 level
    (["--batch_size", "0"], "--batch_size 0"),
    (["--stacks", "0"], "--stacks 0"),
    (["--blocks", "0"], "--blocks 0"),
    (["--joints", "0"], "--joints 0"),
    (["--num_epochs", "0"], "--num_epochs 0"),
    (["--lr", "0"], "--lr 0"),
    (["--lr", "inf"], "--lr inf"),
    (["--lr_step", "0"], "--lr_step 0"),
    (["--lr_gamma", "0"], "--lr_gamma 0"),
    (["--lr_gamma", "1.5"], "--lr_gamma 1.5"),
    (["--time_limit", "-1"], "--time_limit -1"),
    (["--epoch_samples", "-1"], "--epoch_samples -1"),
    (["--epoch_samples", "3", "--batch_size", "4"], "--epoch_samples 3"),
    (["--rotate", "-5"], "--rotate -5"),
    (["--scale_aug", "-0.1"], "--scale_aug -0.1"),
    (["--warp_aug", "0.5"], "--warp_aug 0.5"),
    (["--noise_aug", "2"], "--noise_aug 2"),
    (["--workers", "-1"], "--workers -1"),
    (["--max_samples", "-2"], "--max_samples -2"),
    (["--seed", "-1"], "--seed -1"),
    (["--match_px", "0"], "--match_px 0"),
    (["--f1_px", "-20"], "--f1_px -20"),
    (["--min_distance", "0"], "--min_distance 0"),
    (["--peak_threshold", "0"], "--peak_threshold 0"),
    (["--peak_threshold", "1.5"], "--peak_threshold 1.5"),
    (["--threshold", "1"], "--threshold 1"),
    (["--threshold", "-0.5"], "--threshold -0.5"),
    (["--crop", "88,72,304"], "--crop"),
    (["--crop", "a,b,c,d"], "--crop"),
    (["--crop", "200,72,304,496"], "--crop 200,72,304,496"),  # rows 200..503 of a 480-row frame
    (["--crop", "0,0,0,496"], "--crop"),
    (["--features", "many"], "--features"),
    (["--depth", "maybe"], "--depth"),
    (["--channels", "rgb"], "--channels"),
    (["--input", "256"], "--input 256"),  # an abbreviation is not a flag
]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> list[str]:
    root = tmp_path_factory.mktemp("bad")
    data = write_dataset(root / "data", 2, 1, seed=31)
    return ["--data_dir", str(data), "--log_dir", "", "--log_images", "False",
            "--features", "16", "--stacks", "1", "--input_size", "64", "--batch_size", "2", "--num_epochs", "1",
            "--precision", "fp32"]


@pytest.mark.parametrize("flags,named", BAD, ids=[" ".join(f) for f, _ in BAD])
def test_bad_value_is_one_line_and_exit_2(base, flags, named, capsys, tmp_path):
    ck = tmp_path / "ck"
    rc = cli.main([*base, "--ckpt_dir", str(ck), *flags])  # the later flag wins
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and named in lines[0], err
    assert "training on" not in out  # refused before any work
    assert not ck.exists()


def test_valid_edges_are_accepted(base, capsys):
    from utils.config import parse_config

    for flags in (["--sigma", "3.87"], ["--threshold", "0"], ["--threshold", "0.99"], ["--peak_threshold", "1"],
                  ["--lr_gamma", "1"], ["--rotate", "180"], ["--crop", "none"], ["--crop", "176,144,304,496"],
                  ["--features", "8"], ["--warp_aug", "0.49"]):
        parse_config([*base, *flags])


@pytest.mark.parametrize("flags,named", [(["--features", "15"], "--features 15"), (["--sigma", "0"], "--sigma 0"),
                                         (["--input", "256"], "--input 256")])
def test_through_the_real_command_line(base, flags, named, tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), *base, "--ckpt_dir", str(tmp_path / "ck"), *flags],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and named in lines[0], r.stderr
