"""utils/runtime.py: bf16 on a CPU without native bf16 (an AVX2-only CPU) is said to be emulated where it is asked,
and the live detector runs fp32 instead."""

from __future__ import annotations

import torch

import main as cli
from utils import runtime

CPU, CUDA = torch.device("cpu"), torch.device("cuda")


def test_emulated_bf16_is_named_only_for_bf16_on_a_cpu_without_it(monkeypatch) -> None:
    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: False)
    assert "emulated" in runtime.emulated_bf16_warning("bf16", CPU)
    assert runtime.emulated_bf16_warning("fp32", CPU) is None
    assert runtime.emulated_bf16_warning("bf16", CUDA) is None
    assert runtime.resolve_precision("auto", CPU) == "fp32"  # auto never picks the emulated path
    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: True)
    assert runtime.emulated_bf16_warning("bf16", CPU) is None
    assert runtime.resolve_precision("auto", CPU) == "bf16"


def test_evaluation_in_emulated_bf16_warns_and_still_runs(monkeypatch, tiny_ckpt, tiny_dataset, capsys) -> None:
    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: False)
    data = tiny_dataset(1, 2, seed=21)
    rc = cli.main(["--train", "False", "--ckpt", str(tiny_ckpt), "--data_dir", str(data), "--precision", "bf16",
                   "--device", "cpu"])
    out = capsys.readouterr()
    assert rc == 0
    assert "warning: --precision bf16 on a CPU without native bf16" in out.err
    assert " * Recall(%): " in out.out


def test_the_live_detector_falls_back_to_fp32_where_bf16_is_emulated(monkeypatch, capsys) -> None:
    from utils.live.inference import choose_precision

    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: False)
    assert choose_precision("bf16", CPU) == "fp32"
    assert "no native bf16" in capsys.readouterr().err
    assert choose_precision("auto", CPU) == "fp32" and choose_precision("fp32", CPU) == "fp32"
    monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda: True)
    assert choose_precision("bf16", CPU) == "bf16" and choose_precision("auto", CPU) == "bf16"
    assert capsys.readouterr().err == ""
