"""The one-command training round: fresh seeds, sets kept on a rerun, two phases, the best of both evaluated."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest

from data.synthetic.tiny import write_dataset
from tests.helpers.checkpoints import tiny_checkpoint
from utils.checkpoint import read_checkpoint
from utils.tools import train_round


@pytest.fixture(scope="module")
def round_dir(tmp_path_factory):
    """One tiny round: 6 wide procedural, 2 wide physics, 2 report samples; one epoch a phase."""
    root = tmp_path_factory.mktemp("round")
    init = tiny_checkpoint(root / "init.pth")
    default = write_dataset(root / "default", 4, 2, seed=1)
    own = write_dataset(root / "own", 3, 1, seed=2)  # a lab's own labelled frames
    out = root / "r"
    argv = ["--out", str(out), "--init", str(init), "--minutes", "30", "--seed", "41000", "--wide", "6",
            "--wide_physics", "2", "--report", "2", "--val", "2", "--default", str(default), "--workers", "2",
            "--add", str(own), "--max_epochs", "1", "--", "--batch_size", "2"]
    assert train_round.main(argv) == 0
    return {"out": out, "argv": argv, "default": default, "init": init}


def test_round_generates_fresh_seeds_mixes_and_trains_two_phases(round_dir):
    out = round_dir["out"]
    rec = json.loads((out / "round.json").read_text())
    assert {k: (v["seed"], v["engine"], v["profile"], v["num"]) for k, v in rec["sets"].items()} == {
        "wide_proc": (41000, "procedural", "wide", 6), "wide_phys": (41001, "physics", "wide", 2),
        "rep_proc": (41002, "procedural", "report", 2)}
    for name, v in rec["sets"].items():  # what each set's meta.json says, not only the record
        assert json.loads((out / name / "meta.json").read_text())["seed"] == v["seed"]
    # train: 4 + 2 + 2 + the added set's 3 + the default's 4; val: the wide set's 2 only (the default's val
    # split is reported)
    assert rec["mix"] == {"train": 15, "val": 2}
    assert [(t["phase"], t["epochs"]) for t in rec["train"]] == [(1, 1), (2, 1)]
    for t, lr in zip(rec["train"], (5e-4, 5e-5)):  # the last --lr given is the one argparse keeps
        cmd = t["command"]
        assert float(cmd[len(cmd) - 1 - cmd[::-1].index("--lr") + 1]) == lr
    # phase 1 fine-tunes --init; phase 2 resumes phase 1's last epoch (its optimizer state and epoch count)
    first, second = (t["command"] for t in rec["train"])
    assert first[first.index("--ckpt") + 1] == str(round_dir["init"]) and "--finetune" in first
    assert second[second.index("--ckpt") + 1] == rec["train"][0]["last"] == str(out / "ckpts" / "hg_ckpt_0.pth")
    assert "--finetune" not in second and rec["train"][1]["last"] == str(out / "ckpts" / "hg_ckpt_1.pth")
    best = read_checkpoint(rec["best"])
    assert rec["best"] == str(out / "ckpts" / "best_ckpt" / "model.pth") and best["best_score"] == rec["best_score"]
    assert [h["epoch"] for h in read_checkpoint(out / "ckpts" / "hg_ckpt_1.pth")["history"]] == [0, 1]
    assert rec["default_val"].startswith(" * Recall(%): ")
    # the starting checkpoint on the same validation split, before training, and whether the round beat it
    assert rec["init_val"].startswith(" * Recall(%): ")
    assert rec["improved"] == (rec["best_score"] > rec["init_score"])


def test_the_score_of_a_report_line_is_the_one_training_selects_on():
    assert train_round._score(" * Recall(%): 59.715\t * Precision(%):  (67.000, 52.744, 41.497, 30.114)") == \
        (59.715 + 67.0) / 2
    assert train_round._score(" * Recall(%): 40.000\t * Precision(%):  (nan, nan, nan, nan)") == 20.0
    assert math.isnan(train_round._score(None)) and math.isnan(train_round._score("no line"))


def test_a_rerun_keeps_complete_sets_and_the_earlier_checkpoints(round_dir, capsys):
    out = round_dir["out"]
    first = read_checkpoint(out / "ckpts" / "hg_ckpt_1.pth")["model_state_dict"]
    first_record = (out / "round.json").read_text()
    assert train_round.main(round_dir["argv"]) == 0
    printed = capsys.readouterr().out
    assert "wide_proc: complete, kept (6 samples, seed 41000)" in printed and "rep_proc: complete, kept" in printed
    # the first run's folder is kept whole; this run's phase 2 goes on from this run's phase 1
    assert f"{out / 'ckpts'} held an earlier run's checkpoints: kept as {out / 'ckpts.prev1'}" in printed
    kept = read_checkpoint(out / "ckpts.prev1" / "hg_ckpt_1.pth")["model_state_dict"]
    assert all((kept[k] == first[k]).all() for k in first)
    assert (out / "ckpts.prev1" / "round.json").read_text() == first_record  # its record kept with them
    again = json.loads((out / "round.json").read_text())
    second = again["train"][1]["command"]
    assert second[second.index("--ckpt") + 1] == str(out / "ckpts" / "hg_ckpt_0.pth")
    bad = list(round_dir["argv"])
    bad[bad.index("--wide") + 1] = "7"
    assert train_round.main(bad) == 2
    err = capsys.readouterr().err
    assert f"{round_dir['out'] / 'wide_proc'} holds a generated set with other parameters" in err


@pytest.mark.parametrize("argv, words", [
    (["--seed", "99999"], "--seed 99999: the round uses seeds S..S+2"),
    (["--seed", "900001"], "--seed 900001"),
    (["--minutes", "1"], "--minutes 1 leaves nothing to train after --reserve 1"),
    (["--init", "nowhere.pth"], "--init nowhere.pth: no such checkpoint"),
    (["--add", "nowhere"], "no labelled samples in"),
    (["--val", "0"], "--val must be at least 1"),
    (["--wide", "10", "--val", "6"], "--wide at least twice --val"),
    (["--init", "README.md"], "README.md"),  # not a checkpoint: refused before any generation
])
def test_bad_arguments_are_one_line(argv, words, tmp_path, capsys):
    base = {"--out": str(tmp_path / "o"), "--init": str(tiny_checkpoint(tmp_path / "i.pth")), "--minutes": "5",
            "--seed": "41000"}
    base.update(dict(zip(argv[::2], argv[1::2])))
    assert train_round.main([x for kv in base.items() for x in kv]) == 2
    assert not (tmp_path / "o").exists()  # nothing generated
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and words in err and "\n" not in err


def test_flags_the_round_sets_itself_are_refused_after_the_separator(tmp_path, capsys):
    argv = ["--out", str(tmp_path / "o"), "--init", str(tiny_checkpoint(tmp_path / "i.pth")), "--minutes", "5",
            "--seed", "41000", "--", "--batch_size", "2", "--ckpt_dir=elsewhere"]
    assert train_round.main(argv) == 2
    assert "--ckpt_dir after `--`: the round sets it" in capsys.readouterr().err


def test_without_mujoco_the_physics_set_is_left_out_and_said(monkeypatch, tmp_path, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a))
    argv = ["--out", str(tmp_path / "r"), "--init", str(tiny_checkpoint(tmp_path / "i.pth")), "--minutes", "1.02",
            "--reserve", "1", "--seed", "41100", "--wide", "2", "--wide_physics", "3", "--report", "0", "--val", "1",
            "--default", str(tmp_path / "empty"), "--workers", "1"]
    assert train_round.main(argv) == 2  # and no default dataset without mujoco: refused, not generated
    out, err = capsys.readouterr()
    assert "mujoco is not installed: the wide physics set (3 samples) is left out" in out
    assert not (tmp_path / "r" / "wide_phys").exists() and (tmp_path / "r" / "wide_proc" / "meta.json").is_file()
    assert "holds no samples, and generating the default dataset needs mujoco" in err
