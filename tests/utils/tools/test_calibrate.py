"""The calibration tool: a checkpoint with its peak calibration, the error where it was not fitted, the log line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.checkpoints import tiny_checkpoint
from utils.checkpoint import read_checkpoint
from utils.metrics import calibration as cal
from utils.tools import calibrate
from utils.tools import generalization as gb

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def calibrated(tmp_path, tiny_dataset):
    root = tiny_dataset(4, 6)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth")
    out = tmp_path / "calibrated.pth"
    args = ["--ckpt", str(ckpt), "--out", str(out), "--fit", str(root / "train_dataset"), "--bench_rows",
            "clutter=on", "--bench_num", "2", "--bench_cache", str(tmp_path / "bench"), "--data_dir", str(root),
            "--results", str(tmp_path / "results")]
    assert calibrate.main(args) == 0
    return root, ckpt, out, tmp_path / "results", args


def test_the_calibrated_checkpoint_keeps_the_weights(calibrated):
    root, ckpt, out, _, _ = calibrated
    a, b = read_checkpoint(ckpt), read_checkpoint(out)
    assert set(a["model_state_dict"]) == set(b["model_state_dict"])
    assert all(torch.equal(a["model_state_dict"][k], b["model_state_dict"][k]) for k in a["model_state_dict"])
    rec = b["calibration"]
    assert rec["features"] == list(cal.FEATURES) and rec["peaks"] > 0 and "calibration" not in a


def test_the_fit_is_the_logistic_fit_of_the_fit_split(calibrated):
    root, ckpt, out, _, _ = calibrated
    col = gb.load_column("t", str(ckpt), "cpu", "fp32", 4)
    x, y, _ = calibrate.peaks_of(col.evaluator, root / "train_dataset")
    w, b = cal.fit_logistic(x, y)
    rec = read_checkpoint(out)["calibration"]
    np.testing.assert_allclose(rec["weights"], w, atol=1e-9)
    assert rec["intercept"] == pytest.approx(b, abs=1e-9) and rec["peaks"] == len(y)


def test_results_measure_rows_it_was_not_fitted_on(calibrated):
    _, _, _, results, _ = calibrated
    rep = json.loads((results / "calibration.json").read_text())
    assert [r["row"] for r in rep["benchmark"]] == ["clutter=on"]
    assert 0 <= rep["benchmark"][0]["ece"] <= 1 and rep["default_split"]["peaks"] > 0
    assert (results / "reliability.png").read_bytes()[:4] == b"\x89PNG"
    assert "| clutter=on |" in (results / "calibration.md").read_text()


def test_refuses_to_overwrite(calibrated, capsys):
    *_, args = calibrated
    assert calibrate.main(args) == 2
    assert "already exists" in capsys.readouterr().err


def test_evaluation_prints_the_calibration_line(calibrated):
    root, ckpt, out, _, _ = calibrated

    def evaluate(path: Path) -> list[str]:
        r = subprocess.run([sys.executable, str(ROOT / "main.py"), "--train", "False", "--ckpt", str(path),
                            "--data_dir", str(root), "--workers", "0"], cwd=root, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr
        return r.stdout.splitlines()

    plain = evaluate(ckpt)
    lines = evaluate(out)
    report = [i for i, ln in enumerate(lines) if ln.startswith(" * Recall(%)")]
    assert len(report) == 1
    assert lines[report[0]] == plain[report[0]]  # the report's line does not move
    line = next(ln for ln in lines if " * Calibration:" in ln)
    assert line.startswith(" * Approach(deg): ") and lines.index(line) == report[0] + 2  # after the F1 line
    assert any("\t * Calibration: none" in ln for ln in plain)
    # the printed error is the one computed from the split's peaks and the stored calibration
    col = gb.load_column("t", str(out), "cpu", "auto", 4)
    _, y, p = calibrate.peaks_of(col.evaluator, root / "val_dataset", record=read_checkpoint(out)["calibration"])
    assert f"ECE {cal.expected_calibration_error(p, y):.3f} over {len(y)} peaks" in line
