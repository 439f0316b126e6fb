"""``python -m utils.tools.benchmark`` prints each of issue 16's targets as MET, MISSED or NOT RUN, with the peer's
figure beside ours where the peer runs the same thing (no timing here: rows are given)."""

from __future__ import annotations

import math

import numpy as np
import torch

from utils.tools import benchmark as bm
from utils.tools.benchmark import RECIPE, Row, check_targets, format_target


def _row(section, case, size, value=None, ms=float("nan"), batch=1, prec="bf16", unit=""):
    return Row(section, case, size, batch, prec, ms, ms, 10, value, unit)


def _rows(eager_ms: float, ratio: float, peaks_ms: float) -> list[Row]:
    return [
        _row("inference", "ours bf16", 495, ms=150.0), _row("inference", "peer bf16", 512, ms=140.0),
        _row("inference", "ours bf16 fused", 495, ms=eager_ms), _row("inference", "ours bf16 compiled", 495, ms=58.0),
        _row("inference", "peer bf16 compiled", 512, ms=70.0),
        _row("inference", "ours bf16", 512, ms=160.0), _row("inference", "peer bf16", 512, ms=150.0),
        _row("inference", "ours bf16 fused", 512, ms=ratio * 150.0),
        _row("inference", "ours/peer bf16", 512, 160 / 150), _row("inference", "ours/peer fused", 512, ratio),
        _row("training", "ours step", 256, 6.0, 666.0, batch=4),
        _row("training", f"recipe step ({RECIPE['features']} features)", 256, 20.0, 200.0, batch=4),
        _row("training", f"recipe eval batch ({RECIPE['features']} features)", 256, 80.0, 50.0, batch=4),
        _row("data", "loader workers=0", 256, 100.0, 40.0, batch=4, prec="-"),
        _row("peaks", "peaks, max-pool NMS (batched)", 495, ms=peaks_ms, batch=8, prec="fp32"),
        _row("peaks", "peaks, numpy reference", 495, ms=17.7, batch=8, prec="fp32"),
    ]


def test_each_issue16_target_is_judged_with_the_peer_beside() -> None:
    ts = {t["target"].split(" <=")[0].split(" >=")[0]: t for t in check_targets(_rows(85.0, 0.79, 0.4), auto="bf16")}
    assert len(ts) == 7
    train = ts["training step 256, batch 4, bf16, 256 features"]
    assert train["met"] is False and train["measured"] == 6.0
    epoch = next(v for k, v in ts.items() if k.startswith("epoch"))
    assert math.isclose(epoch["measured"], 312 / 20 + 88 / 80 + 400 / 100) and epoch["met"] is False
    eager = ts["inference 495, eager, --precision auto, folded"]
    assert eager["met"] is True and eager["measured"] == 85.0 and "peer bf16 at 512: 140.0 ms" in eager["peer"]
    comp = ts["inference 495, --compile"]
    assert comp["met"] is True and "peer bf16 compiled at 512: 70.0 ms" in comp["peer"]
    auto = ts["ours/peer eager bf16 (autocast both) at 512"]
    assert auto["met"] is False and "ours 160.0 ms, peer 150.0 ms" in auto["peer"]
    assert ts["ours/peer eager bf16 (ours fused, the peer autocast) at 512"]["met"] is True
    pk = ts["peak finding at 495, batched, per image"]
    assert pk["met"] is True and "17.7" in pk["note"]
    lines = [format_target(t) for t in ts.values()]
    assert lines[0].startswith("- MISSED ") and lines[2].startswith("- MET ")


def test_limits_are_the_issues_and_unmeasured_targets_say_so() -> None:
    ts = check_targets(_rows(90.5, 0.81, 2.01), auto="bf16")
    judged = {t["target"].split(" <=")[0]: t["met"] for t in ts}
    assert judged["inference 495, eager, --precision auto, folded"] is False
    assert judged["ours/peer eager bf16 (ours fused, the peer autocast) at 512"] is False
    assert judged["peak finding at 495, batched, per image"] is False
    assert check_targets(_rows(90.0, 0.8, 2.0), auto="bf16")[2]["met"] is True  # the limits themselves are met
    empty = check_targets([])
    assert len(empty) == 7 and all(t["met"] is None for t in empty)
    assert all(format_target(t).startswith("- NOT RUN") for t in empty)


def test_a_cpu_without_native_bf16_is_judged_on_its_fp32_rows() -> None:
    """--precision auto is fp32 there: the eager and compiled targets read the fp32 fused / compiled rows, the
    fused ratio is against the peer's fp32, and the bf16 targets say why they were not run."""
    rows = [_row("inference", "ours fp32", 495, ms=1400.0, prec="fp32"),
            _row("inference", "peer fp32", 512, ms=1450.0, prec="fp32"),
            _row("inference", "ours fp32 fused", 495, ms=1000.0, prec="fp32 fused"),
            _row("inference", "ours fp32 compiled", 495, ms=700.0, prec="fp32 compiled"),
            _row("inference", "peer fp32 compiled", 512, ms=720.0, prec="fp32 compiled"),
            _row("inference", "ours fp32 fused", 512, ms=1100.0, prec="fp32 fused"),
            _row("inference", "ours/peer fused", 512, 1100 / 1450, prec="fused")]
    ts = {t["target"].split(" <=")[0].split(" >=")[0]: t for t in check_targets(rows, auto="fp32")}
    eager = ts["inference 495, eager, --precision auto, folded"]
    assert eager["measured"] == 1000.0 and eager["met"] is False and "peer fp32 at 512: 1450.0 ms" in eager["peer"]
    assert ts["inference 495, --compile"]["measured"] == 700.0
    assert "peer fp32 compiled at 512: 720.0 ms" in ts["inference 495, --compile"]["peer"]
    fused = ts["ours/peer eager fp32 (ours fused, the peer plain) at 512"]
    assert fused["met"] is True and "ours 1100.0 ms" in fused["peer"]
    assert "no native bf16" in ts["ours/peer eager bf16 (autocast both) at 512"]["note"]
    assert "no native bf16" in ts["training step 256, batch 4, bf16, 256 features"]["note"]


def test_partial_run_of_peaks_prints_the_table(capsys) -> None:
    bm.main(["--quick", "--only", "peaks", "--no_onnx"])
    out = capsys.readouterr().out
    assert "| peaks | peaks, max-pool NMS (batched) | 495 |" in out
    assert "peak finding at 495, batched, per image <= 2 ms: measured" in out
    assert "NOT RUN inference 495, --compile" in out


def test_fused_forward_fn_is_ours_only() -> None:
    torch.manual_seed(0)
    ours = bm.build_model({**bm.FULL_MODEL, "features": 16}, 3)
    f = bm.forward_fn(ours, 64, "fused", torch.device("cpu"))
    assert f is not None and f()[0].shape == (1, 1, 64, 64)
    assert bm.forward_fn(torch.nn.Conv2d(3, 1, 1), 64, "fused", torch.device("cpu")) is None
    assert np.isfinite(f()[0].numpy()).all()


def test_throughput_rows_compare_both_settings_on_the_same_samples() -> None:
    import argparse
    import tempfile
    from pathlib import Path

    from utils.tools import benchmark as bm

    rows: list = []
    with tempfile.TemporaryDirectory() as td:
        bm.bench_throughput(argparse.Namespace(throughput_samples=4, throughput_rounds=1), rows, Path(td))
    by = {r.case: r for r in rows}
    cases = ["threads"] + (["procs", "procs batch 8"] if bm.os.cpu_count() and len(bm.os.sched_getaffinity(0)) == 2
                           else [])
    assert set(by) >= {"throughput old", *(f"throughput {c}" for c in cases), *(f"throughput {c}/old" for c in cases)}
    old = by["throughput old"]
    assert old.unit == "samples/s" and old.value > 0
    for c in cases:
        new = by[f"throughput {c}"]
        assert new.unit == "samples/s" and new.value > 0
        assert by[f"throughput {c}/old"].value == new.value / old.value
    if "procs batch 8" in cases:
        assert by["throughput procs batch 8"].batch == 8 and by["throughput procs"].batch == 4
    # a step's milliseconds and the samples per second describe the same timing (4 samples, batch 4: one step)
    assert abs(old.median_ms / 1e3 - 4 / old.value) < 1e-6
