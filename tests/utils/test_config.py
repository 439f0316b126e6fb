"""The typed configuration: one table of flags (field metadata), flat flags, strict stored keys, old checkpoints."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import torch

import main as cli
import realtime
import utils.config as config
from tests.helpers.cli import ROOT
from utils.checkpoint import read_checkpoint, save_checkpoint
from utils.config import FLAGS, SECTIONS, Config, ConfigError, build_parser, parse_config, stored_flags

SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"


def test_every_flag_has_its_help_and_choices_in_one_table():
    assert not hasattr(config, "HELP") and not hasattr(config, "CHOICES")
    for name, (section, f) in FLAGS.items():
        assert f.metadata["help"], name
        assert f.name in {g.name for g in dataclasses.fields(SECTIONS[section])}
    actions = {a.dest: a for a in build_parser()._actions}
    assert actions["channels"].choices == ("dec", "depth", "conv")
    assert actions["lr"].help == FLAGS["lr"][1].metadata["help"]


def test_flags_stay_flat_and_land_in_their_section():
    cfg, given = parse_config(["--lr", "1e-3", "--input_size", "256", "--min_distance", "12", "--train", "False"])
    assert given == {"lr", "input_size", "min_distance", "train"}
    assert (cfg.train.lr, cfg.data.input_size, cfg.peaks.min_distance, cfg.run.train) == (1e-3, 256, 12.0, False)
    assert cfg == Config.of(lr=1e-3, input_size=256, min_distance=12.0, train=False)
    with pytest.raises(ConfigError, match="unknown setting 'nope'"):
        Config.of(nope=1)


def test_help_is_grouped_by_section():
    text = build_parser().format_help()
    heads = [text.index(config.SECTION_TITLES[s] + ":") for s in SECTIONS]
    assert heads == sorted(heads)
    options = text[text.index("options:"):]  # past the usage line, which lists every flag
    train, peaks = (options.index(config.SECTION_TITLES[s] + ":") for s in ("train", "peaks"))
    assert train < options.index("--lr LR") < peaks


def test_one_default_per_constant():
    from utils.heatmaps.peaks import find_peaks
    from utils.live.inference import CornerDetector
    from utils.training.epoch import EvalSettings

    md = FLAGS["min_distance"][1].default
    assert EvalSettings().min_distance == md
    assert inspect.signature(find_peaks).parameters["min_distance"].default == md
    assert inspect.signature(CornerDetector.__init__).parameters["min_distance"].default == md
    assert realtime.build_parser().get_default("min_distance") == md


def test_the_live_defaults_are_defined_once():
    from utils.live import frames, inference, ros_node, sources

    ap = realtime.build_parser()
    det = inspect.signature(inference.CornerDetector.__init__).parameters
    assert ap.get_default("threshold") == det["threshold"].default == inference.DEFAULT_THRESHOLD
    assert ap.get_default("max_corners") == det["max_corners"].default == inference.MAX_CORNERS
    assert ap.get_default("window") == det["window"].default == inference.DEPTH_WINDOW
    ros = inspect.signature(ros_node.RosSource.__init__).parameters
    assert ap.get_default("max_dt") == ros["max_dt"].default == frames.MAX_DT
    assert ap.get_default("camera_timeout") == ros["camera_timeout"].default == frames.CAMERA_TIMEOUT
    assert ap.get_default("depth_scale") == inspect.signature(sources.open_source).parameters["depth_scale"].default


def test_stored_configuration_by_sections_round_trips():
    cfg = Config.of(lr=0.002, features=32, depth_norm="plane", threshold=0.4)
    stored = cfg.to_dict()
    assert set(stored) == set(SECTIONS) and stored["train"]["lr"] == 0.002
    assert stored_flags(stored, "x.pth") == cfg.flat()


def test_a_flat_stored_configuration_of_an_older_checkpoint_is_mapped():
    stored = read_checkpoint(SHIPPED)["config"]
    assert "lr" in stored  # the shipped checkpoint predates the sections
    flat = stored_flags(stored, SHIPPED)
    assert flat == stored


@pytest.mark.parametrize("stored, key", [({"lr": 1, "colour": "red"}, "colour"),
                                         ({"train": {"lr": 1, "momentum": 0.9}}, "train.momentum"),
                                         ({"data": {"lr": 1}}, "data.lr")])
def test_an_unknown_stored_key_is_one_line_naming_file_and_key(stored, key):
    with pytest.raises(ConfigError) as e:
        stored_flags(stored, "runs/a.pth")
    msg = str(e.value)
    assert msg.startswith("runs/a.pth: ") and key in msg and "\n" not in msg


def test_an_unknown_model_config_key_stops_evaluation_with_one_line(tmp_path, capsys):
    ck = read_checkpoint(SHIPPED)
    ck["model_config"] = {**ck["model_config"], "heads": 3}
    path = tmp_path / "odd.pth"
    save_checkpoint(path, ck)
    assert cli.main(["--train", "False", "--ckpt", str(path), "--data_dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {path}: model_config has an unknown setting 'heads'"), err
    assert len(err.splitlines()) == 1


def test_resuming_a_checkpoint_with_an_unknown_setting_names_it(tmp_path, capsys):
    ck = {"model_state_dict": {}, "model_config": {"features": 16}, "config": {"lr": 0.1, "warmup": 5}}
    path = tmp_path / "r.pth"
    torch.save(ck, path)
    assert cli.main(["--ckpt", str(path), "--data_dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {path}: stored configuration has an unknown setting 'warmup'", err


@pytest.mark.parametrize("argv, msg", [(["--tape_size", "-1"], "--tape_size -1.0: must be 0"),
                                       (["--fx", "0"], "--fx 0.0: must be greater than 0")])
def test_the_tape_size_and_focal_length_are_checked(argv, msg):
    with pytest.raises(ConfigError, match=msg):
        parse_config(["--train", "False", *argv])
