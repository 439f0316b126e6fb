"""The few-shot adaptation tool: K frames, replay, the before/after scores and the table it writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from data.synthetic.seeds import adapt_seed, is_benchmark_seed, is_training_seed
from tests.helpers.checkpoints import tiny_checkpoint
from utils.checkpoint import read_checkpoint
from utils.tools import adapt
from utils.tools import generalization as gb


class Listed:
    """A stand-in dataset: item i is {"i": i, "epoch": the epoch it was drawn in}."""

    def __init__(self, n: int, tag: str = "own"):
        self.n, self.tag, self.epoch = n, tag, 0

    def __len__(self) -> int:
        return self.n

    def set_epoch(self, e: int) -> None:
        self.epoch = e

    def __getitem__(self, i: int) -> dict:
        return {"i": i, "epoch": self.epoch, "tag": self.tag}


def test_cycle_walks_whole_passes_each_with_its_own_augmentation():
    c = adapt.Cycle(Listed(5), seed=3)
    items = c.take(15)
    for p in range(3):
        one = items[5 * p:5 * p + 5]
        assert sorted(x["i"] for x in one) == [0, 1, 2, 3, 4]  # every frame once per pass
        assert {x["epoch"] for x in one} == {p}  # the dataset's augmentation seed moves with the pass
    assert [x["i"] for x in items[:5]] != [x["i"] for x in items[5:10]]  # reshuffled


def test_replay_is_half_of_each_batch():
    own, wide = adapt.Cycle(Listed(3, "own"), 0), adapt.Cycle(Listed(50, "wide"), 1)
    tags = [x["tag"] for x in adapt.batch_items(own, wide)]
    assert tags == ["own", "own", "wide", "wide"]
    assert [x["tag"] for x in adapt.batch_items(own, None)] == ["own"] * 4


def test_domain_seeds_are_their_own():
    for row in adapt.DOMAINS.values():
        assert is_training_seed(adapt_seed(row.number)) and is_benchmark_seed(row.seed)
        assert row.number not in {r.number for r in gb.ROWS}
    seeds = {adapt_seed(r.number) for r in adapt.DOMAINS.values()} | {adapt_seed(adapt.REPLAY_ROW)}
    assert len(seeds) == len(adapt.DOMAINS) + 1
    with pytest.raises(ValueError):
        adapt_seed(17)  # a benchmark row number is not a domain


def test_domains_lie_outside_the_wide_profile():
    from data.synthetic.wide import WideParams

    w = WideParams()
    for row in adapt.DOMAINS.values():
        (field, (lo, hi)), = row.wide
        plo, phi = getattr(w, field)
        assert lo > phi or hi < plo, f"{row.value}: {field} {lo}-{hi} overlaps the profile's {plo}-{phi}"


def test_finetune_uses_only_the_first_k_frames_and_moves_the_weights(tmp_path, tiny_dataset):
    root = tiny_dataset(6, 3)
    ckpt = read_checkpoint(tiny_checkpoint(tmp_path / "tiny.pth"))
    dom = adapt.Domain("mine", "my frames", root / "train_dataset", root / "val_dataset")
    seen = []
    real_take = adapt.Cycle.take

    def spy(self, n):
        out = real_take(self, n)
        seen.append(len(self.ds))
        return out

    adapt.Cycle.take = spy
    try:
        state, cost = adapt.finetune(ckpt, dom, 2, None, steps=3, lr=0.05, precision="fp32")
    finally:
        adapt.Cycle.take = real_take
    assert set(seen) == {2}  # the dataset the batches come from holds K = 2 frames
    assert cost["steps"] == 3 and cost["samples"] == 12 and cost["minutes"] > 0
    name = "stacks.0.score.weight"
    assert not torch.allclose(state[name], ckpt["model_state_dict"][name], atol=1e-4)
    with pytest.raises(Exception, match="fewer than K = 10"):
        adapt.finetune(ckpt, dom, 10, None, steps=1, lr=0.05, precision="fp32")


def test_command_writes_before_and_after_for_a_folder_of_own_frames(tmp_path, tiny_dataset, capsys):
    root = tiny_dataset(6, 4)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth")
    out = tmp_path / "out"
    args = ["--ckpt", str(ckpt), "--domains", str(root), "--k", "2,4", "--steps", "2", "--replay", "off",
            "--bench_rows", "clutter=on", "--bench_num", "2", "--threads", "1", "--work", str(tmp_path / "work"),
            "--out", str(out)]
    assert adapt.main(args) == 0
    res = json.loads((out / "adaptation.json").read_text())
    assert [(r["k"], r["replay"]) for r in res["runs"]] == [(2, False), (4, False)]
    # "before" is the checkpoint's own score on the domain's val split, as the benchmark computes it
    col = gb.load_column("check", str(ckpt), "cpu", "auto", 4)
    direct = gb.evaluate_folder(col, root / "val_dataset")
    base = res["base"][root.name]
    assert base["recall"] == pytest.approx(direct["recall"], nan_ok=True)
    assert base["images"] == 4 and len(base["bench_rows"]) == 1
    # the fine-tuned checkpoints are scored, not the starting one: their weights differ from it
    after = read_checkpoint(tmp_path / "work" / "ckpt" / f"{root.name}_k2_plain.pth")
    start = read_checkpoint(ckpt)
    assert after["adapt"]["k"] == 2
    assert not torch.equal(after["model_state_dict"]["stacks.0.score.weight"],
                           start["model_state_dict"]["stacks.0.score.weight"])
    md = (out / "adaptation.md").read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith(f"| {root.name} |")]
    assert len(lines) == 2 and lines[0].split("|")[2].strip() == "2"
    r0 = res["runs"][0]["score"]["recall"]
    assert (f"-> {r0:.1f} |" in lines[0]) if np.isfinite(r0) else ("-> - |" in lines[0])


def test_bad_input_is_one_line(tmp_path, capsys):
    assert adapt.main(["--domains", str(tmp_path / "nowhere"), "--work", str(tmp_path / "w"),
                       "--out", str(tmp_path / "o"), "--bench_rows", "clutter=on"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --domains") and "\n" not in err
    assert adapt.main(["--k", "0", "--out", str(tmp_path / "o")]) == 2
    assert adapt.main(["--bench_rows", "nope=1", "--domains", "far", "--k", "1", "--test_num", "1",
                       "--work", str(tmp_path / "w"), "--out", str(tmp_path / "o"), "--replay", "off"]) == 2
    assert "no such benchmark row" in capsys.readouterr().err


def test_a_larger_input_is_fine_tuned_stored_and_scored_before_fine_tuning_too(tmp_path, tiny_dataset, capsys):
    root = tiny_dataset(4, 3)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth")
    trained = read_checkpoint(ckpt)["data_config"]["input_size"]
    size = trained + 64
    out = tmp_path / "out"
    args = ["--ckpt", str(ckpt), "--domains", str(root), "--k", "2", "--steps", "1", "--replay", "off",
            "--bench_rows", "clutter=on", "--bench_num", "2", "--threads", "1", "--work", str(tmp_path / "work"),
            "--out", str(out), "--input_size", str(size)]
    assert adapt.main(args) == 0
    res = json.loads((out / "adaptation.json").read_text())
    after = read_checkpoint(tmp_path / "work" / "ckpt" / f"{root.name}_k2_plain_in{size}.pth")
    assert after["data_config"]["input_size"] == size and after["adapt"]["input_size"] == size
    assert res["runs"][0]["input_size"] == size and res["settings"]["trained_input"] == trained
    # the starting model read at the larger input, without fine-tuning, as the benchmark reads it
    direct = gb.evaluate_folder(gb.load_column("check", str(ckpt), "cpu", "auto", 4, input_size=size),
                                root / "val_dataset")
    assert res["base_at_input"][root.name]["recall"] == pytest.approx(direct["recall"], nan_ok=True)
    md = (out / "adaptation.md").read_text()
    assert f"read at input {size}" in md
    assert [ln.split("|")[4].strip() for ln in md.splitlines() if ln.startswith(f"| {root.name} |")] == [str(size)]
    assert adapt.main([*args[:-1], "100"]) == 2
    assert "multiple of 64" in capsys.readouterr().err
