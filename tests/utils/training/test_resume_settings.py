"""Resuming with --ckpt alone continues the checkpoint's run with every training setting it used.

Settings given again win (one line says which differ); sizes are checked after the checkpoint's settings
are in; abbreviated flags are refused.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

import main as cli
from data.synthetic.tiny import write_dataset
from utils.builders import NOT_RESTORED, restore_training_settings
from utils.checkpoint import read_checkpoint
from utils.config import ConfigError, parse_config, stored_flags
from utils.training.train import fit


def _train_args(data: Path, ck: Path) -> list[str]:
    """A tiny run whose every training setting differs from its default."""
    return ["--data_dir", str(data), "--ckpt_dir", str(ck), "--log_dir", "", "--log_images", "False",
            "--features", "16", "--stacks", "1", "--input_size", "64", "--precision", "fp32",
            "--batch_size", "2", "--stack_loss", "last", "--max_samples", "3", "--num_epochs", "2",
            "--lr", "0.002", "--lr_step", "1", "--lr_gamma", "0.5", "--sigma", "9", "--rotate", "15",
            "--seed", "5", "--min_distance", "15", "--match_px", "6", "--peak_threshold", "0.2",
            "--depth_norm", "height"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``full``: 2 epochs uninterrupted; ``part``: the same run stopped after epoch 0."""
    root = tmp_path_factory.mktemp("resume")
    data = write_dataset(root / "data", 4, 4, seed=21)
    for name, stop in (("full", None), ("part", 1)):
        cfg, given = parse_config(_train_args(data, root / name))
        fit(cfg, given, show_progress=False, stop_after=stop)
    assert not (root / "part" / "hg_ckpt_1.pth").exists()
    return root, data


def _copy(root: Path, name: str) -> Path:
    dst = root / name
    shutil.copytree(root / "part", dst)
    return dst


def _config_and_weights(path: Path) -> tuple[dict, dict]:
    ck = read_checkpoint(path)
    return stored_flags(ck["config"], path), ck["model_state_dict"]


def test_resume_with_ckpt_alone_restores_every_training_setting(runs, capsys, monkeypatch, tmp_path):
    root, data = runs
    ck = _copy(root, "alone")
    monkeypatch.chdir(tmp_path)  # nothing may come from the working folder's defaults (data/, checkpoints/)
    capsys.readouterr()
    assert cli.main(["--ckpt", str(ck / "hg_ckpt_0.pth")]) == 0
    out = capsys.readouterr().out
    assert "training on 3 samples, validating on 3" in out  # --max_samples 3
    assert "input 64px" in out and "note: resuming" not in out
    want, w_full = _config_and_weights(root / "full" / "hg_ckpt_1.pth")
    got, w_res = _config_and_weights(ck / "hg_ckpt_1.pth")
    for k, v in want.items():
        if k not in NOT_RESTORED and k != "ckpt_dir":
            assert got[k] == v, k
    assert got["ckpt_dir"] == str(ck)  # restored: the resumed run writes beside its checkpoint
    # the resumed epoch is the uninterrupted run's epoch 1, bit for bit: no setting was forgotten
    assert all(torch.equal(w_full[k], w_res[k]) for k in w_full)
    h_full = read_checkpoint(root / "full" / "hg_ckpt_1.pth")["history"]
    h_res = read_checkpoint(ck / "hg_ckpt_1.pth")["history"]
    assert [r["train_loss"] for r in h_res] == [r["train_loss"] for r in h_full]
    assert [r["lr"] for r in h_res] == [r["lr"] for r in h_full] == [0.001, 0.0005]


def test_data_given_resume_of_a_64px_batch2_checkpoint_trains(runs, capsys):
    # the crash: sizes were checked before the checkpoint's 64 px were applied, batch 1 stayed
    root, data = runs
    ck = _copy(root, "with_data")
    assert cli.main(["--ckpt", str(ck / "hg_ckpt_0.pth"), "--data_dir", str(data)]) == 0
    assert read_checkpoint(ck / "hg_ckpt_1.pth")["config"]["train"]["batch_size"] == 2


def test_flags_given_again_win_and_one_line_says_so(runs, capsys):
    root, data = runs
    ck = _copy(root, "override")
    capsys.readouterr()
    assert cli.main(["--ckpt", str(ck / "hg_ckpt_0.pth"), "--lr", "0.004", "--batch_size", "3",
                     "--max_samples", "3", "--ckpt_dir", str(ck) + "/"]) == 0
    out = capsys.readouterr().out
    notes = [ln for ln in out.splitlines() if ln.startswith("note: resuming")]
    assert len(notes) == 1, out
    assert "--lr 0.004 (checkpoint: 0.002)" in notes[0] and "--batch_size 3 (checkpoint: 2)" in notes[0]
    # given again with the checkpoint's value (the folder spelled otherwise): nothing to say
    assert "max_samples" not in notes[0] and "ckpt_dir" not in notes[0]
    ckpt = read_checkpoint(ck / "hg_ckpt_1.pth")
    stored = stored_flags(ckpt["config"], ck / "hg_ckpt_1.pth")
    assert stored["lr"] == 0.004 and stored["batch_size"] == 3
    assert stored["stack_loss"] == "last"  # not given: still the checkpoint's
    # the schedule continues with the given lr: 0.004 * 0.5 ** 1 in epoch 1, then the step to epoch 2
    assert ckpt["history"][-1]["lr"] == pytest.approx(0.004 * 0.5 ** 2)
    assert ckpt["optimizer_state_dict"]["param_groups"][0]["lr"] == pytest.approx(0.004 * 0.5 ** 2)


def test_sizes_are_checked_with_the_checkpoints_settings(runs, capsys):
    root, data = runs
    ck = _copy(root, "batch1")
    rc = cli.main(["--ckpt", str(ck / "hg_ckpt_0.pth"), "--batch_size", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --input_size 64 with --batch_size 1"), err
    assert not (ck / "hg_ckpt_1.pth").exists()


def test_checkpoint_without_stored_settings_says_so(capsys):
    from utils.config import Config

    cfg = Config()
    assert restore_training_settings(cfg, "old.pth", {"model_config": {}}, set()) == {}
    assert "old.pth stores no training settings" in capsys.readouterr().out
    assert cfg == Config()


def test_abbreviated_flags_are_refused_and_given_is_exact(capsys):
    for argv in (["--input", "256"], ["--feat", "32"], ["--batch", "2"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.strip() == f"error: unrecognized arguments: {' '.join(argv)}", err
        with pytest.raises(ConfigError):
            parse_config(argv)
    _, given = parse_config(["--input_size=256", "--debug", "--data_dir=--x", "--features", "32"])
    assert given == {"input_size", "debug", "data_dir", "features"}


def test_finetune_needs_a_checkpoint():
    cfg, given = parse_config(["--finetune", "True", "--data_dir", "nowhere"])
    with pytest.raises(ConfigError, match=r"^--finetune True needs --ckpt "):
        fit(cfg, given, show_progress=False)


def test_finetune_refuses_to_write_over_the_checkpoint_it_starts_from(runs):
    root, data = runs
    best = root / "full" / "best_ckpt" / "model.pth"
    before = best.read_bytes()
    link = root / "full-link"  # the same folder by another name: compared as files, not as strings
    link.unlink(missing_ok=True)
    link.symlink_to(root / "full")
    for ckpt_dir in (link, root / "full" / ".." / "full"):
        cfg, given = parse_config(["--ckpt", str(best), "--finetune", "True", "--data_dir", str(data),
                                   "--ckpt_dir", str(ckpt_dir), "--log_dir", "", "--num_epochs", "1"])
        with pytest.raises(ConfigError, match=r"would put this run's best checkpoint in its place .*kept aside as "
                                              r"model\.prev1\.pth\); pass a --ckpt_dir of its own, e\.g\. "
                                              r"--ckpt_dir checkpoints/mine$"):
            fit(cfg, given, show_progress=False)
    assert best.read_bytes() == before and not list(best.parent.glob("model.prev*"))


def test_finetune_with_other_preprocessing_given_says_so(runs, capsys, tmp_path):
    root, data = runs
    best = root / "full" / "best_ckpt" / "model.pth"
    cfg, given = parse_config(["--ckpt", str(best), "--finetune", "True", "--data_dir", str(data),
                               "--ckpt_dir", str(tmp_path / "mine"), "--log_dir", "", "--log_images", "False",
                               "--depth_norm", "max", "--num_epochs", "1", "--max_samples", "2", "--batch_size", "2"])
    capsys.readouterr()
    fit(cfg, given, show_progress=False)
    out = capsys.readouterr().out
    assert f"note: fine-tuning {best} with --depth_norm max (checkpoint: height), as given" in out, out
    assert f"fine-tuning from the weights of {best} with a fresh optimizer" in out
    assert read_checkpoint(tmp_path / "mine" / "best_ckpt" / "model.pth")["data_config"]["depth_norm"] == "max"


def test_a_broken_validation_file_fails_before_the_first_epoch(runs, tmp_path, capsys):
    from data.files.errors import DatasetError

    root, data = runs
    bad = tmp_path / "data"
    shutil.copytree(data, bad)
    tif = sorted((bad / "val_dataset").glob("image*.tif"))[0]  # within --max_samples 3
    tif.write_bytes(tif.read_bytes()[:400])
    cfg, given = parse_config(_train_args(bad, tmp_path / "ck"))
    with pytest.raises(DatasetError, match=str(tif)):
        fit(cfg, given, show_progress=False)
    assert "training on" not in capsys.readouterr().out and not list(tmp_path.glob("ck/*.pth"))


def test_a_new_run_beside_another_runs_checkpoints_says_so(runs, tmp_path, capsys):
    root, data = runs
    other = tmp_path / "other"
    shutil.copytree(root / "full", other)
    cfg, given = parse_config(["--ckpt", str(root / "full" / "best_ckpt" / "model.pth"), "--finetune", "True",
                               "--data_dir", str(data), "--ckpt_dir", str(other), "--log_dir", "",
                               "--log_images", "False", "--num_epochs", "1", "--max_samples", "2", "--batch_size", "2"])
    capsys.readouterr()
    fit(cfg, given, show_progress=False)
    out = capsys.readouterr().out
    assert (f"note: {other} holds 2 checkpoint(s) of another run (hg_ckpt_0.pth .. hg_ckpt_1.pth); this run writes "
            f"beside them") in out, out
    assert (other / "hg_ckpt_0.prev1.pth").is_file() or list(other.glob("hg_ckpt_0.prev*.pth"))


def test_a_resume_with_nothing_left_to_train_reads_no_validation_file(runs, tmp_path, capsys):
    root, data = runs
    bad = tmp_path / "data"
    shutil.copytree(data, bad)
    tif = sorted((bad / "val_dataset").glob("image*.tif"))[0]
    tif.write_bytes(tif.read_bytes()[:400])  # would fail the check, were it made
    ck = _copy(root, "done")
    shutil.copy(root / "full" / "hg_ckpt_1.pth", ck / "hg_ckpt_1.pth")
    cfg, given = parse_config(["--ckpt", str(ck / "hg_ckpt_1.pth"), "--data_dir", str(bad)])
    fit(cfg, given, show_progress=False)
    assert "nothing to train" in capsys.readouterr().out
