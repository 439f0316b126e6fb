"""The experiment grid in --quick mode: every run trains, and the table, CSVs and plots are written."""

from __future__ import annotations

import csv
import json

import pytest

from data.files.errors import UserError
from utils.tools.experiments import GRID, main


def test_quick_grid_writes_table_histories_and_plots(tmp_path, capsys, tiny_dataset):
    data = tiny_dataset(4, 2, seed=21)
    out = tmp_path / "results"
    assert main(["--quick", "--data_dir", str(data), "--out", str(out)]) == 0
    table = (out / "results.md").read_text()
    for name, _, _ in GRID:
        assert f"| {name} |" in table
        with open(out / "runs" / name / "history.csv") as f:
            rows = list(csv.DictReader(f))
        assert [int(r["epoch"]) for r in rows] == [0, 1]
        assert all(float(r["train_loss"]) > 0 for r in rows)
        assert (out / "runs" / name / "checkpoints" / "best_ckpt" / "model.pth").is_file()
    assert "54.830 | 97.727 | 79.804 | 41.202 | 14.815" in table
    assert (out / "loss.png").stat().st_size > 1000 and (out / "metrics.png").stat().st_size > 1000


def test_only_rerun_keeps_the_other_runs_rows(tmp_path, tiny_dataset):
    data = tiny_dataset(4, 2, seed=22)
    out = tmp_path / "results"
    assert main(["--quick", "--data_dir", str(data), "--out", str(out), "--only", "dec,depth"]) == 0
    first = json.loads((out / "results.json").read_text())
    assert main(["--quick", "--data_dir", str(data), "--out", str(out), "--only", "conv"]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["run"] for r in rows] == ["dec", "depth", "conv"]
    assert rows[:2] == first  # untouched by the partial rerun
    table = (out / "results.md").read_text()
    assert "| dec |" in table and "| depth |" in table and "| conv |" in table
    assert 0 <= rows[2]["best_recall"] <= 100 and rows[2]["epochs"] == 2


def test_an_earlier_runs_results_are_kept_unless_force(tmp_path, capsys, tiny_dataset):
    out = tmp_path / "results"
    out.mkdir()
    (out / "results.json").write_text("[]")
    assert main(["--quick", "--data_dir", str(tiny_dataset(4, 2, seed=23)), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: {out / 'results.json'}: an earlier run's results are there; pass --force to replace "
                   f"them, --only RUN,... to add or redo runs, or another --out\n")
    assert (out / "results.json").read_text() == "[]" and not (out / "runs").exists()


def test_merge_refuses_rows_of_another_schedule():
    from utils.tools.experiments import merge_rows

    old = [{"run": "dec", "schedule": "cpu"}, {"run": "depth", "schedule": "cpu"}]
    assert [r["run"] for r in merge_rows(old, [{"run": "dec", "schedule": "cpu", "x": 1}])] == ["dec", "depth"]
    with pytest.raises(UserError, match=r"results.json holds runs of another schedule than 'quick' \(depth\)"):
        merge_rows(old, [{"run": "dec", "schedule": "quick"}], "results.json")
