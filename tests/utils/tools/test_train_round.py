"""The one-command training round: fresh seeds, sets kept on a rerun, two phases, the best of both evaluated."""

from __future__ import annotations

import importlib.util
import json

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
            "--add", str(own),
            "--", "--num_epochs", "1", "--batch_size", "2"]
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
    assert len(rec["train"]) == 2
    for c, lr in zip(rec["train"], (5e-4, 5e-5)):  # the last --lr given is the one argparse keeps
        cmd = c["command"]
        assert float(cmd[len(cmd) - 1 - cmd[::-1].index("--lr") + 1]) == lr
    # phase 2 starts from phase 1's last checkpoint, not from --init
    second = rec["train"][1]["command"]
    assert second[second.index("--ckpt") + 1] == rec["train"][0]["last"]
    scores = [c["best_score"] for c in rec["train"]]
    assert rec["best"] == rec["train"][scores.index(max(scores))]["best"]
    assert read_checkpoint(rec["best"])["best_score"] == max(scores)
    assert rec["default_val"].startswith(" * Recall(%): ")


def test_a_rerun_keeps_complete_sets_and_refuses_other_parameters(round_dir, capsys):
    out = round_dir["out"]
    first = json.loads((out / "round.json").read_text())
    assert train_round.main(round_dir["argv"]) == 0
    printed = capsys.readouterr().out
    assert "wide_proc: complete, kept (6 samples, seed 41000)" in printed and "rep_proc: complete, kept" in printed
    # the first run's checkpoints are kept aside, and phase 2 goes on from this run's phase 1
    assert (out / "ckpts_phase1" / "hg_ckpt_0.prev1.pth").is_file()
    again = json.loads((out / "round.json").read_text())
    assert again["train"][1]["command"][again["train"][1]["command"].index("--ckpt") + 1] == \
        str(out / "ckpts_phase1" / "hg_ckpt_0.pth") == first["train"][0]["last"]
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
    (["--add", "nowhere"], "--add nowhere: no samples"),
])
def test_bad_arguments_are_one_line(argv, words, tmp_path, capsys):
    base = {"--out": str(tmp_path / "o"), "--init": str(tiny_checkpoint(tmp_path / "i.pth")), "--minutes": "5",
            "--seed": "41000"}
    base.update(dict(zip(argv[::2], argv[1::2])))
    assert train_round.main([x for kv in base.items() for x in kv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and words in err and "\n" not in err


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
