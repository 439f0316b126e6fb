"""The training campaign command: start, resume from the committed state, refuse what contradicts it, score."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.helpers.checkpoints import tiny_checkpoint
from utils.tools import campaign as cp

ROOT = Path(__file__).resolve().parents[3]


def _args(tmp: Path, *extra: str) -> list[str]:
    return ["--state", str(tmp / "state"), "--work", str(tmp / "work"), "--tuning", str(tmp / "tuning"),
            "--curve", str(tmp / "curve.csv"), "--data_dir", str(tmp / "data"), "--workers", "0",
            "--threads", "1", "--log_every", "1", *extra]


NEW = ("--chunk", "6,0,2", "--passes", "2", "--no-evaluate", "--lr", "0.05")  # a rate that moves in 8 steps


@pytest.fixture
def init(tmp_path) -> Path:
    return tiny_checkpoint(tmp_path / "tiny.pth")


def _state(tmp: Path) -> dict:
    return torch.load(tmp / "state" / "state.pth", weights_only=True)


def test_two_runs_go_on_where_one_stopped(tmp_path, init) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert cp.main(_args(a, "--init", str(init), "--minutes", "30", "--max_steps", "5", *NEW)) == 0
    s1 = _state(a)
    assert (s1["samples_seen"], s1["step"], s1["position"]) == (20, 5, {"chunk": 1, "pass_": 0, "offset": 4})
    # two batches per pass of 8: chunk 0 passes 0 and 1 (4 steps), then chunk 1's first batch
    assert cp.main(_args(a, "--minutes", "30", "--max_steps", "3", "--no-evaluate")) == 0
    s2 = _state(a)
    assert cp.main(_args(b, "--init", str(init), "--minutes", "30", "--max_steps", "8", *NEW)) == 0
    whole = _state(b)
    assert (s2["samples_seen"], s2["step"], s2["position"]) == (whole["samples_seen"], whole["step"],
                                                                 whole["position"])
    assert [r["samples"] for r in s2["runs"]] == [20, 12] and s2["cpu_seconds"] > s1["cpu_seconds"] > 0
    # training moved the weights and their average, which lags them
    start = torch.load(init, weights_only=True)["model_state_dict"]
    name = "stacks.0.score.weight"
    w, e = s2["weights"][name].float(), s2["ema"][name].float()
    assert s2["weights"][name].dtype == torch.float16
    assert not torch.allclose(w, start[name], atol=1e-3)
    assert (e - start[name]).abs().sum() < (w - start[name]).abs().sum()
    # chunk 0 is never read again: its files are gone, chunk 1's are there
    assert not (a / "work" / "chunk00000").exists() and (a / "work" / "chunk00001" / "wide_proc").is_dir()


def test_the_chunks_use_the_campaign_seeds(tmp_path, init) -> None:
    assert cp.main(_args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "1", *NEW)) == 0
    metas = {d.name: json.loads((d / "meta.json").read_text()) for d in (tmp_path / "work" / "chunk00000").iterdir()}
    assert {k: m["seed"] for k, m in metas.items()} == {"wide_proc": 50_000, "rep_proc": 50_002}
    assert metas["wide_proc"]["params"]["profile"] == "wide" and metas["rep_proc"]["params"]["profile"] == "report"


def test_refusals_are_one_line(tmp_path, init, capsys) -> None:
    assert cp.main(_args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "1", *NEW)) == 0
    capsys.readouterr()
    for argv, msg in ((_args(tmp_path, "--init", str(init), "--minutes", "1"), "a campaign is already there"),
                      (_args(tmp_path, "--lr", "1e-3", "--minutes", "1"), "--lr is fixed when a campaign starts"),
                      (_args(tmp_path), "--minutes M"),
                      (_args(tmp_path / "new", "--init", str(init), "--minutes", "1", "--chunk", "8,1"),
                       "--chunk 8,1: expected three counts"),
                      (_args(tmp_path / "new", "--init", str(init), "--minutes", "1", "--tuning_rows", "nope"),
                       "unknown row 'nope'"),
                      (_args(tmp_path / "new", "--init", str(tmp_path / "missing.pth"), "--minutes", "1"),
                       "checkpoint not found")):
        assert cp.main(list(argv)) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err
    (tmp_path / "bad" / "state").mkdir(parents=True)
    (tmp_path / "bad" / "state" / "state.pth").write_bytes(b"PK\x03\x04 truncated")
    assert cp.main(_args(tmp_path / "bad", "--minutes", "1")) == 2
    err = capsys.readouterr().err
    assert "not a readable campaign state" in err and err.count("\n") == 1


def test_sigterm_saves_the_state(tmp_path, init) -> None:
    cmd = [sys.executable, "-m", "utils.tools.campaign", *_args(tmp_path, "--init", str(init), "--minutes", "30",
                                                                *NEW)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    out = []
    for line in p.stdout:  # the first step's line says training runs; then stop it
        out.append(line)
        if "campaign: step 2 " in line:
            p.send_signal(signal.SIGTERM)
            break
    rest, _ = p.communicate(timeout=120)
    assert p.returncode == 130, "".join(out) + rest
    assert "SIGTERM: saving the state" in rest
    s = _state(tmp_path)
    assert s["step"] >= 2 and s["samples_seen"] == 4 * s["step"] and len(s["runs"]) == 1


def test_export_and_evaluation_score_the_average_on_tuning_seeds(tmp_path, init, tiny_dataset) -> None:
    data = tiny_dataset(2, 3)
    argv = _args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "2", "--chunk", "6,0,2",
                 "--tuning_num", "2", "--tuning_rows", "clutter=off", "--eval_raw")
    argv[argv.index("--data_dir") + 1] = str(data)
    assert cp.main(argv) == 0
    with open(tmp_path / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["weights"] for r in rows] == ["ema", "ema", "raw"]  # the start, then the run's average and raw
    assert [int(r["samples_seen"]) for r in rows] == [0, 8, 8]
    assert rows[0]["tuning_worst_row"] == "clutter=off" and rows[1]["default_recall"] != "nan"
    assert float(rows[1]["core_hours"]) > 0 and rows[1]["cpu_flags"]
    meta = json.loads(next((tmp_path / "tuning").glob("*clutter_off/meta.json")).read_text())
    assert meta["seed"] == 80_052  # tuning seed of row 52, not its benchmark seed 900052
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    out = tmp_path / "export.pth"
    assert cp.main(_args(tmp_path, "--export", str(out))) == 0
    ck = torch.load(out, weights_only=True)
    s = _state(tmp_path)
    assert torch.equal(ck["model_state_dict"]["stacks.0.score.weight"], s["ema"]["stacks.0.score.weight"].float())
    # the export is an ordinary checkpoint: main.py evaluates it
    import main as cli

    assert cli.main(["--train", "False", "--ckpt", str(out), "--data_dir", str(data)]) == 0
    # --score scores the state as it is (a run stopped before its closing evaluation): the same figures again
    score = _args(tmp_path, "--score")
    score[score.index("--data_dir") + 1] = str(data)
    assert cp.main(score) == 0
    again = cp.read_curve(tmp_path / "curve.csv")[-1]
    assert len(cp.read_curve(tmp_path / "curve.csv")) == 4 and again["samples_seen"] == "8"
    assert [again[k] for k in ("tuning_median_recall", "default_recall", "tuning_sets")] == [
        rows[1][k] for k in ("tuning_median_recall", "default_recall", "tuning_sets")]
    # an earlier checkpoint (here the start, in fp32; the state began from its float16 copy) scored again at the
    # compute it had had
    assert cp.main([*score, "--score_checkpoint", str(init), "--at", "0.25,7"]) == 0
    first = cp.read_curve(tmp_path / "curve.csv")[-1]
    assert (first["core_hours"], first["samples_seen"], first["tuning_sets"]) == ("0.250", "7", rows[0]["tuning_sets"])
    assert first["tuning_median_recall"] not in ("", "nan")
    assert cp.main([*score, "--score_checkpoint", str(init), "--at", "3.5"]) == 2


def test_a_run_scored_on_other_tuning_sets_rescores_its_start(tmp_path, init, tiny_dataset) -> None:
    data = tiny_dataset(2, 2)
    argv = _args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "1", "--chunk", "6,0,2",
                 "--tuning_num", "2", "--tuning_rows", "clutter=off")
    argv[argv.index("--data_dir") + 1] = str(data)
    assert cp.main(argv) == 0
    lines = cp.read_curve(tmp_path / "curve.csv")
    assert len(lines) == 2 and lines[0]["tuning_sets"] == lines[1]["tuning_sets"] != ""
    # an older curve, written before the sets' fingerprint was recorded (or scored on sets since regenerated)
    path = tmp_path / "curve.csv"
    old = [{k: v for k, v in r.items() if k != "tuning_sets"} for r in lines]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in cp.CURVE_FIELDS if k != "tuning_sets"], lineterminator="\n")
        w.writeheader()
        w.writerows(old)
    resume = [a for a in argv if a not in ("--init", str(init))]
    for flag in ("--chunk", "--tuning_num", "--tuning_rows"):
        i = resume.index(flag)
        del resume[i:i + 2]
    assert cp.main(resume) == 0
    now = cp.read_curve(path)
    assert path.read_text().splitlines()[0] == ",".join(cp.CURVE_FIELDS)  # the header gained the column
    assert len(now) == 4 and [r["samples_seen"] for r in now] == ["0", "4", "4", "8"]
    # the third line scores the weights the run started from (those of the second) on today's sets
    assert now[2]["core_hours"] == now[1]["core_hours"] and now[2]["tuning_sets"] == now[3]["tuning_sets"]
    assert now[2]["tuning_median_recall"] == now[1]["tuning_median_recall"]  # same weights, same sets here
    assert [len(g) for g in cp.curve_groups(now)] == [2, 2]


def test_the_curve_draws_a_campaign_whose_core_hours_are_all_zero(tmp_path) -> None:
    # a new campaign from random weights starts at 0 core-hours; a few fast steps add less than 0.001
    fields = {k: "" for k in cp.CURVE_FIELDS}
    lines = [{**fields, "core_hours": h, "samples_seen": n, "tuning_median_recall": "10.0",
              "tuning_worst_recall": "5.0", "default_recall": "12.0", "weights": "ema"}
             for h, n in (("0.000", "0"), ("0.000", "8"))]
    path = tmp_path / "curve.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cp.CURVE_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(lines)
    assert cp.plot_curve(path, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"


def test_a_few_seconds_of_training_are_not_rounded_to_zero_core_hours(tmp_path) -> None:
    state = {"runs": [{"threads": 1, "precision": "fp32", "core_seconds": 2.0, "samples": 8}]}
    scores = {k: 1.0 for k in ("tuning_median_recall", "tuning_worst_recall", "default_recall", "default_precision1")}
    line = cp.append_curve(tmp_path / "curve.csv", state, scores, 0.1, "ema", at=(2.0 / 3600, 8))
    assert 0 < float(line["core_hours"]) < 0.001
    assert cp.append_curve(tmp_path / "curve.csv", state, scores, 0.1, "ema", at=(0.25, 7))["core_hours"] == "0.250"


def test_a_campaign_on_tips_trains_on_them_and_says_so_in_its_checkpoints(tmp_path, init, monkeypatch) -> None:
    from utils.heatmaps.tip import checkpoint_tape_mm

    seen = []
    real = cp.chunk_dataset

    def spy(folders, state, settings):
        ds, parts = real(folders, state, settings)
        seen.extend(p.cfg.target for p in parts)
        return ds, parts

    monkeypatch.setattr(cp, "chunk_dataset", spy)
    assert cp.main(_args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "1", *NEW,
                         "--target", "tip")) == 0
    assert seen and set(seen) == {"tip"}
    s = _state(tmp_path)
    assert s["settings"]["target"] == "tip" and s["data_config"]["target"] == "tip"
    out = tmp_path / "export.pth"
    assert cp.main(_args(tmp_path, "--export", str(out))) == 0
    dc = torch.load(out, weights_only=True)["data_config"]
    assert dc["target"] == "tip" and checkpoint_tape_mm(dc) == 0.0  # evaluated: peaks move inward to the labels
    assert cp.main(_args(tmp_path, "--minutes", "30", "--max_steps", "1", "--target", "label")) == 2


def test_two_processes_walk_the_same_stream(tmp_path, init) -> None:
    from data.samples.dataset import collate
    from utils.training.campaign import CampaignSettings, Position, next_batch
    from utils.training.epoch import heatmap_loss

    one, two = tmp_path / "one", tmp_path / "two"
    fp32 = ("--precision", "fp32")
    assert cp.main(_args(one, "--init", str(init), "--minutes", "30", "--max_steps", "5", *NEW, *fp32)) == 0
    assert cp.main(_args(two, "--init", str(init), "--minutes", "30", "--max_steps", "5", "--procs", "2", *NEW,
                         *fp32)) == 0
    s1, s2 = _state(one), _state(two)
    assert (s2["samples_seen"], s2["step"], s2["position"]) == (s1["samples_seen"], s1["step"], s1["position"])
    assert s2["runs"][-1]["procs"] == 2 and s2["cpu_seconds"] > 0
    # the first step's loss is the mean of the two halves' losses, each half normalised by its own BatchNorm
    # statistics: so each process read its own half of the same batch, augmented as the single process's was
    three = tmp_path / "three"
    assert cp.main(_args(three, "--init", str(init), "--minutes", "30", "--max_steps", "1", "--procs", "2", *NEW,
                         *fp32)) == 0
    s3 = _state(three)
    settings = CampaignSettings.from_dict(s3["settings"])
    folders = [three / "work" / "chunk00000" / name / "train_dataset" for name, _ in cp.chunk_sets(settings, 0)]
    ds, parts = cp.chunk_dataset(folders, s3, settings)
    for p in parts:
        p.set_epoch(0)
    idx = next_batch(Position(), settings.chunk_size, settings.batch_size, settings.seed)
    model = cp._model_of(cp.new_state(str(init), settings)).to(memory_format=torch.channels_last).train()
    with torch.no_grad():
        halves = [collate([ds[i] for i in part]) for part in (idx[:2], idx[2:])]
        losses = [heatmap_loss(model(b["image"].contiguous(memory_format=torch.channels_last)), b["target"]).item()
                  for b in halves]
    assert s3["loss_log"][0][1] == pytest.approx(sum(losses) / 2, rel=1e-4)


def test_procs_that_cannot_split_the_batch_are_refused(tmp_path, init, capsys) -> None:
    argv = _args(tmp_path, "--init", str(init), "--minutes", "30", "--max_steps", "1", "--procs", "3", *NEW)
    assert cp.main(argv) == 2
    assert "cannot be split 3 ways" in capsys.readouterr().err
