"""realtime.py --crop (and the ROS launch files' crop argument): main.py's flag, checked as main.py checks it."""

from __future__ import annotations

import json
import re
import shlex
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import main
import realtime
from data.files.crop import DEFAULT_CROP, FRAME_SHAPE, CropBox
from data.files.images import write_depth_tif
from tests.helpers.checkpoints import tiny_checkpoint
from tests.helpers.cli import ROOT
from tests.helpers.towels import towel_depth
from utils.checkpoint import read_checkpoint, save_checkpoint
from utils.live.inference import CornerDetector

SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"
# a towel in the 88 frame rows above the default crop box (rows 88..391): wholly outside it
TOWEL = np.array([(14, 180), (16, 420), (80, 430), (78, 170)], float)
NEAR_PX = 15.0  # the shipped model's corner lies a few pixels inside a towel's soft edge (10 px seen here)


def _run(capsys, argv: list[str]) -> tuple[int, list[dict], list[str]]:
    rc = realtime.main(argv)
    cap = capsys.readouterr()
    return rc, [json.loads(x) for x in cap.out.splitlines()], cap.err.strip().splitlines()


def test_a_towel_outside_the_default_crop_is_found_with_crop_none_only(tmp_path, capsys):
    assert TOWEL[:, 0].max() < DEFAULT_CROP.top  # the premise: the default crop cannot see it
    src = tmp_path / "frames"
    src.mkdir()
    write_depth_tif(src / "image0.tif", towel_depth(FRAME_SHAPE, TOWEL, np.random.default_rng(0)), "float",
                    durable=False)
    base = ["--ckpt", str(SHIPPED), "--source", str(src), "--display", "off", "--precision", "fp32"]
    rc, lines, err = _run(capsys, [*base, "--crop", "none"])
    assert rc == 0 and len(lines) == 1 and "crop none" in err[0], err
    found = lines[0]["corners"]
    assert len(found) >= 2, found  # two corners reach the default 0.3 here (0.57, 0.51), the top two 0.1-0.2
    for c in found:
        assert c["frame_rc"] == c["crop_rc"]  # no crop: the frame's own pixels
        assert np.hypot(*(TOWEL - c["frame_rc"]).T).min() <= NEAR_PX, (c, TOWEL)
    rc, lines, err = _run(capsys, base)  # the checkpoint's crop, the default one (its heatmap peaks at 0.01)
    assert rc == 0 and lines[0]["corners"] == [] and f"crop {DEFAULT_CROP}" in err[0], err


def _error(capsys, fn, argv) -> list[str]:
    assert fn(argv) == 2
    return capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("bad, why", [("1,2,3", "4 integers"), ("a,b,c,d", "4 integers"),
                                      ("-1,0,10,10", "non-negative"), ("0,0,481,640", "does not fit in a 480x640"),
                                      ("200,200,304,496", "does not fit in a 480x640")])
def test_a_bad_crop_is_one_line_and_main_py_s_line(tiny_ckpt, tmp_path, capsys, bad, why):
    err = _error(capsys, realtime.main, ["--ckpt", str(tiny_ckpt), "--source", str(tmp_path), f"--crop={bad}"])
    assert len(err) == 1 and err[0].startswith("error: ") and "--crop" in err[0] and why in err[0], err
    # the same check as main.py's, word for word
    assert err == _error(capsys, main.main, ["--train", "False", "--ckpt", str(tiny_ckpt), f"--crop={bad}"])


def test_a_checkpoint_whose_stored_crop_fits_no_frame_is_one_line_naming_it(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "m.pth")
    payload = read_checkpoint(ckpt)
    payload["data_config"]["crop"] = "300,0,304,496"
    save_checkpoint(ckpt, payload)
    err = _error(capsys, realtime.main, ["--ckpt", str(ckpt), "--source", str(tmp_path)])
    assert len(err) == 1 and f"--crop 300,0,304,496 (from {ckpt}): does not fit" in err[0], err
    assert err == _error(capsys, main.main, ["--train", "False", "--ckpt", str(ckpt)])
    # a good crop given on the command line replaces it, as with main.py
    assert CornerDetector.from_checkpoint(ckpt, crop="none").spec.crop is None


def test_crop_given_or_empty_or_left_out(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "m.pth")
    payload = read_checkpoint(ckpt)
    payload["data_config"]["crop"] = "none"  # a checkpoint trained on whole frames
    save_checkpoint(ckpt, payload)
    assert CornerDetector.from_checkpoint(ckpt).spec.crop is None
    assert CornerDetector.from_checkpoint(ckpt, crop="").spec.crop is None  # empty: not given
    given = CornerDetector.from_checkpoint(ckpt, crop="10,20,300,400").spec
    assert given.crop == CropBox(10, 20, 300, 400) and given.offset == (10, 20)
    assert realtime.build_parser().parse_args(["--ckpt", "c", "--source", "s", "--crop="]).crop == ""


def _launch_args(extra: dict[str, str]) -> list[str]:
    """The flags towel_corners.launch gives realtime.py, its $(arg ...) filled as roslaunch fills them."""
    root = ET.parse(ROOT / "utils" / "ros_launch" / "towel_corners.launch").getroot()
    args = {a.get("name"): a.get("default") for a in root.iter("arg")} | extra
    text = root.find("node").get("args")
    text = re.sub(r"\$\(arg (\w+)\)", lambda m: args[m.group(1)], text.replace("$(dirname)", "."))
    return shlex.split(text)


def test_the_ros_launch_file_passes_the_crop_realtime_takes():
    parser = realtime.build_parser()
    assert parser.parse_args(_launch_args({})).crop == ""  # the checkpoint's
    assert parser.parse_args(_launch_args({"crop": "none"})).crop == "none"
    ros2 = (ROOT / "utils" / "ros_launch" / "towel_corners.launch.py").read_text()
    assert 'DeclareLaunchArgument("crop", default_value="")' in ros2 and '["--crop=", arg("crop")]' in ros2
