"""The latency benchmark's command line: rows say the precision that really ran; bad input is one line."""

from __future__ import annotations

import pytest

from tests.helpers.checkpoints import tiny_checkpoint
from utils.runtime import cpu_has_fast_bf16
from utils.tools.latency import main


def test_rows_name_the_precision_that_ran(tmp_path, capsys):
    ck = tiny_checkpoint(tmp_path / "tiny.pth")
    assert main(["--bench", "--ckpt", str(ck), "--frames", "1", "--backends", "torch",
                 "--precisions", "fp32,bf16", "--threads", "1"]) == 0
    out, err = capsys.readouterr()
    rows = [ln.split("|")[1:3] for ln in out.splitlines() if ln.startswith("| torch ")]
    want = ["fp32", "bf16"] if cpu_has_fast_bf16() else ["fp32"]  # emulated bf16 runs, and is timed, as fp32
    assert [p.strip() for _, p in rows] == want, out
    if not cpu_has_fast_bf16():
        assert "torch/bf16: runs as fp32 on this CPU (no native bf16); not timed twice" in err


def test_bad_input_is_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.pth"
    assert main(["--bench", "--ckpt", str(missing), "--frames", "1", "--backends", "torch"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {missing}: checkpoint not found\n"
    with pytest.raises(SystemExit) as e:
        main(["--bench", "--backends", "torch,foo"])
    assert e.value.code == 2
    assert "--backends: unknown 'foo'; choose from torch, onnx, compiled" in capsys.readouterr().err
