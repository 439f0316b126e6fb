"""Training: resume equals an uninterrupted run, a tiny model learns, the CLI end to end and its errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import main as cli
from models.folding import fast_inference_model
from tests.helpers.cli import ROOT
from utils.builders import make_dataset, make_loader, model_from_config
from utils.checkpoint import read_checkpoint
from utils.config import Config
from utils.training.epoch import EvalSettings, evaluate, train_one_epoch
from utils.training.train import fit

TINY = ["--features", "16", "--input_size", "64", "--precision", "fp32", "--log_dir", "", "--batch_size", "2"]


def _cfg(data: Path, ckpt_dir: Path, **kw) -> Config:
    base = dict(data_dir=str(data), features=16, input_size=64, precision="fp32", batch_size=2,
                ckpt_dir=str(ckpt_dir), log_dir="", log_images=False, seed=3, lr_step=2)
    base.update(kw)
    return Config.of(**base)


def test_resume_equals_uninterrupted(tiny_dataset, tmp_path):
    data = tiny_dataset(4, 2, seed=11)
    full = fit(_cfg(data, tmp_path / "a", num_epochs=3), set(), show_progress=False)
    fit(_cfg(data, tmp_path / "b", num_epochs=3), set(), show_progress=False, stop_after=2)
    resumed = fit(_cfg(data, tmp_path / "b", num_epochs=3, ckpt=str(tmp_path / "b" / "hg_ckpt_1.pth")),
                  {"ckpt"}, show_progress=False)
    losses_full = [h["train_loss"] for h in full["history"]]
    losses_res = [h["train_loss"] for h in resumed["history"]]
    assert losses_res == losses_full  # the resumed epoch's loss equals the uninterrupted one exactly
    a = read_checkpoint(tmp_path / "a" / "hg_ckpt_2.pth")["model_state_dict"]
    b = read_checkpoint(tmp_path / "b" / "hg_ckpt_2.pth")["model_state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_contents(tiny_dataset, tmp_path):
    data = tiny_dataset(2, 1, seed=12)
    fit(_cfg(data, tmp_path / "ck", num_epochs=1), set(), show_progress=False)
    ck = read_checkpoint(tmp_path / "ck" / "hg_ckpt_0.pth")
    for key in ("epoch", "model_state_dict", "optimizer_state_dict", "scheduler_state_dict", "loss",
                "model_config", "data_config"):
        assert key in ck
    assert ck["model_config"]["features"] == 16 and ck["data_config"]["input_size"] == 64
    assert (tmp_path / "ck" / "best_ckpt" / "model.pth").is_file()


@pytest.fixture
def one_thread():
    """One intra-op thread: the float summation order, and so a training run, is the same on any core count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_tiny_model_learns_its_training_samples(tiny_dataset, tmp_path, one_thread):
    """A 32-feature hourglass at 128 px reaches 100% 1-precision on its 4 samples (eval mode), and its
    metrics in bf16 equal fp32's within 1 percentage point."""
    data = tiny_dataset(4, 1, seed=1)
    cfg = Config.of(data_dir=str(data), features=32, input_size=128, batch_size=2, augment=False, sigma=14,
                 lr=2e-3)
    torch.manual_seed(0)
    ds = make_dataset(cfg, "train", train=False)
    dev = torch.device("cpu")
    model = model_from_config(cfg).to(memory_format=torch.channels_last)
    opt = torch.optim.RMSprop(model.parameters(), lr=cfg.train.lr)
    # 60 epochs at 2e-3 then 30 at 2e-4: 100% with torch seeds 0-3 on these package versions; the former
    # 40 + 20 epochs at 1e-3 left its zero-output plateau too late to converge on some versions
    sched = torch.optim.lr_scheduler.StepLR(opt, 60, 0.1)
    ev = EvalSettings()
    for epoch in range(90):  # a fixed schedule: the check below must not choose when to stop
        train_one_epoch(model, make_loader(ds, cfg, True, dev), opt, dev, "bf16", "all", ev, epoch,
                        mem_format=torch.channels_last, show_progress=False)
        sched.step()
    res = evaluate(model, make_loader(ds, cfg, False, dev), dev, "bf16", "all", ev, show_progress=False,
                   mem_format=torch.channels_last)
    best = res.summary["precision1"]
    assert best == 100.0
    # fp32, bf16 autocast and the folded-BatchNorm bf16 path: same 1-precision, recall within one corner
    # of one image. At 128 px one input pixel is 3.9 cropped-frame pixels, so a weak peak moved by bf16
    # can cross the 8 px radius; the 1-point agreement of every metric is measured on the shipped model
    # over the whole validation split (README, Speed).
    loader = make_loader(ds, cfg, False, dev)
    ref = evaluate(model.to(memory_format=torch.contiguous_format), loader, dev, "fp32", "all", ev,
                   show_progress=False)
    fast = fast_inference_model(model)
    # the folded bf16 copy, not the trained model again
    assert fast is not model and fast.stem_conv.weight.dtype == torch.bfloat16
    assert not isinstance(fast.stem_bn, torch.nn.BatchNorm2d) and isinstance(model.stem_bn, torch.nn.BatchNorm2d)
    for m in (model.to(memory_format=torch.channels_last), fast):
        got = evaluate(m, loader, dev, "bf16", "all", ev, show_progress=False, mem_format=torch.channels_last)
        assert got.summary["precision1"] == ref.summary["precision1"] == 100.0
        assert abs(got.summary["recall"] - ref.summary["recall"]) <= 100.0 / len(ds) + 1e-9


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "main.py"), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_cli_train_evaluate_save_pictures(tiny_dataset, tmp_path):
    data = tiny_dataset(4, 2, seed=13)
    ck, logs, out = tmp_path / "ck", tmp_path / "logs", tmp_path / "out"
    r = _run(["--data_dir", str(data), "--num_epochs", "1", "--features", "16", "--input_size", "64",
              "--ckpt_dir", str(ck), "--log_dir", str(logs), "--batch_size", "2"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Epoch: [0] [4/4] Loss.avg:" in r.stdout and " * Recall(%): " in r.stdout
    assert list(logs.glob("events.out.tfevents.*"))
    r = _run(["--train", "False", "--ckpt", str(ck / "best_ckpt" / "model.pth"), "--data_dir", str(data),
              "--save_imgs", "yes", "--output_dir", str(out), "--val_data", "0"], tmp_path)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith(" * Recall(%): ")]
    assert len(lines) == 2  # train and validation splits
    assert sorted(p.name for p in out.glob("*.png")) == ["image0.png", "image1.png", "train_image0.png",
                                                         "train_image1.png", "train_image2.png",
                                                         "train_image3.png"]
    # the picture is depth | heatmap | RGB, each 304 x 495
    from PIL import Image

    assert Image.open(out / "image0.png").size == (3 * 495 + 8, 304)


def test_pictures_without_rgb_warn_not_crash(tiny_dataset, tmp_path, capsys):
    data = tiny_dataset(2, 2, seed=14, rgb=False)
    assert cli.main(["--data_dir", str(data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path / "ck"), *TINY]) == 0
    rc = cli.main(["--train", "False", "--ckpt", str(tmp_path / "ck" / "best_ckpt" / "model.pth"),
                   "--data_dir", str(data), "--save_imgs", "True", "--output_dir", str(tmp_path / "o")])
    assert rc == 0
    assert "no RGB image" in capsys.readouterr().err
    assert len(list((tmp_path / "o").glob("*.png"))) == 2


def test_a_broken_rgb_warns_once_and_the_pictures_show_depth(tiny_dataset, tmp_path, capsys):
    data = tiny_dataset(2, 2, seed=15)
    assert cli.main(["--data_dir", str(data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path / "ck"), *TINY]) == 0
    png = data / "val_dataset" / "image1.png"
    png.write_bytes(png.read_bytes()[:200])
    capsys.readouterr()
    rc = cli.main(["--train", "False", "--ckpt", str(tmp_path / "ck" / "best_ckpt" / "model.pth"),
                   "--data_dir", str(data), "--save_imgs", "True", "--output_dir", str(tmp_path / "o")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning")]
    assert rc == 0 and len(list((tmp_path / "o").glob("*.png"))) == 2
    assert len(err) == 1 and err[0].startswith(f"warning: {png}: ") and err[0].count(str(png)) == 1, err
    assert err[0].endswith("; the third panel shows depth"), err


def _error(args: list[str], capsys) -> str:
    rc = cli.main(args)
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_the_default_data_folder_missing_says_how_to_make_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # no data/ here
    assert _error(TINY, capsys) == ("error: data: data folder not found (generate it with `bash data/get_dataset.sh` "
                                    "or pass --data_dir)")


def test_cli_errors_are_one_clear_line(tiny_dataset, tmp_path, capsys):
    missing = tmp_path / "nope"
    msg = _error(["--data_dir", str(missing), *TINY], capsys)
    assert msg == f"error: {missing}: data folder not found (check --data_dir)"
    data = tiny_dataset(2, 1, seed=15)
    (tmp_path / "empty" / "train_dataset").mkdir(parents=True)
    (tmp_path / "empty" / "val_dataset").mkdir()
    assert "no samples" in _error(["--data_dir", str(tmp_path / "empty"), *TINY], capsys)
    # a bad CSV names file and line
    bad = data / "train_dataset" / "image1.csv"
    good = bad.read_text()
    bad.write_text("red,1,2\ngreen,oops,4\nyellow,0,0\nblue,0,0\n")
    msg = _error(["--data_dir", str(data), "--ckpt_dir", str(tmp_path / "c1"), *TINY], capsys)
    assert f"{bad}:2" in msg
    bad.write_text(good)
    # an unreadable image names the file
    img = data / "train_dataset" / "image0.tif"
    img.write_bytes(b"II*\x00garbage")
    assert str(img) in _error(["--data_dir", str(data), "--ckpt_dir", str(tmp_path / "c2"), *TINY], capsys)


def test_cli_checkpoint_errors(tiny_dataset, tmp_path, capsys):
    data = tiny_dataset(2, 1, seed=16)
    ck = tmp_path / "ck"
    assert cli.main(["--data_dir", str(data), "--num_epochs", "1", "--ckpt_dir", str(ck), *TINY]) == 0
    best = ck / "best_ckpt" / "model.pth"
    msg = _error(["--train", "False", "--ckpt", str(best), "--data_dir", str(data), "--features", "32"], capsys)
    assert "--features 16" in msg and "--features 32" in msg
    assert "not found" in _error(["--train", "False", "--ckpt", str(tmp_path / "x.pth"), "--data_dir", str(data)],
                                 capsys)
    trunc = tmp_path / "trunc.pth"
    trunc.write_bytes(best.read_bytes()[:5000])
    assert str(trunc) in _error(["--train", "False", "--ckpt", str(trunc), "--data_dir", str(data)], capsys)


def test_gpu_checkpoint_loads_on_cpu(tiny_dataset, tmp_path, monkeypatch, capsys):
    """A checkpoint saved from CUDA tensors (every storage tagged 'cuda:0' in the file, as torch.save writes
    them on a GPU machine) loads, evaluates and resumes on a machine without CUDA."""
    import io
    import zipfile

    import torch.serialization

    from utils.builders import model_from_dict
    from utils.checkpoint import load_model_state, save_checkpoint

    data = tiny_dataset(2, 1, seed=17)
    fit(_cfg(data, tmp_path / "ck", num_epochs=1), set(), show_progress=False)
    ck = read_checkpoint(tmp_path / "ck" / "hg_ckpt_0.pth")
    assert all(v.device.type == "cpu" for v in ck["model_state_dict"].values())
    gpu = tmp_path / "gpu" / "hg_ckpt_0.pth"
    with monkeypatch.context() as m:
        m.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        save_checkpoint(gpu, {k: v for k, v in ck.items() if k != "format_version"})
    with zipfile.ZipFile(gpu) as z:  # the file really claims CUDA storages
        pkl = next(n for n in z.namelist() if n.endswith("data.pkl"))
        assert b"cuda:0" in z.read(pkl)
    if not torch.cuda.is_available():  # a plain torch.load cannot place them here
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(io.BytesIO(gpu.read_bytes()), weights_only=True)
    back = read_checkpoint(gpu)
    state = back["model_state_dict"]
    assert all(v.device.type == "cpu" for v in state.values())
    assert all(torch.equal(state[k], ck["model_state_dict"][k]) for k in ck["model_state_dict"])
    model = model_from_dict(back["model_config"])
    load_model_state(model, gpu, state)
    # the CLI evaluates it, and resumes training from it, on the CPU
    assert cli.main(["--train", "False", "--ckpt", str(gpu), "--data_dir", str(data), *TINY]) == 0
    assert " * Recall(%): " in capsys.readouterr().out
    out = fit(_cfg(data, tmp_path / "gpu", num_epochs=2, ckpt=str(gpu)), {"ckpt", "num_epochs"}, show_progress=False)
    assert [h["epoch"] for h in out["history"]] == [0, 1]
    if torch.cuda.is_available():  # pragma: no cover - only on a GPU machine: a file torch.save wrote from CUDA
        m = model_from_config(_cfg(data, tmp_path)).cuda()
        torch.save({"model_state_dict": m.state_dict(), "model_config": ck["model_config"]}, tmp_path / "g.pth")
        assert read_checkpoint(tmp_path / "g.pth")["model_state_dict"]["stem_conv.weight"].device.type == "cpu"


def test_earlier_run_checkpoints_are_kept_aside(tiny_dataset, tmp_path):
    data = tiny_dataset(2, 1, seed=18)
    ck = tmp_path / "ck"
    fit(_cfg(data, ck, num_epochs=1), set(), show_progress=False)
    first = (ck / "best_ckpt" / "model.pth").read_bytes()
    fit(_cfg(data, ck, num_epochs=1, seed=4), set(), show_progress=False)
    assert (ck / "best_ckpt" / "model.prev1.pth").read_bytes() == first
    assert (ck / "hg_ckpt_0.prev1.pth").is_file()


@pytest.mark.parametrize("channels", ["depth", "conv"])
def test_other_channel_modes_train(tiny_dataset, tmp_path, channels, device):
    data = tiny_dataset(2, 1, seed=19)
    out = fit(_cfg(data, tmp_path / "ck", num_epochs=1, channels=channels, device=device.type), set(),
              show_progress=False)
    assert np.isfinite(out["history"][0]["train_loss"])


def test_time_limit_arithmetic():
    from utils.training.train import should_stop_for_time
    assert not should_stop_for_time(100.0, 50.0, 0.0)  # 0: no limit
    assert not should_stop_for_time(100.0, 50.0, 2.5)  # 150 s of 150: the next epoch just fits
    assert should_stop_for_time(100.5, 50.0, 2.5)  # 150.5 s: it would not
    assert should_stop_for_time(10.0, 200.0, 3.0)  # a long epoch decides, not the time used so far


def test_time_limit_ends_the_run_after_the_last_epoch_that_fits(tiny_dataset, tmp_path, capsys):
    data = tiny_dataset(4, 2, seed=11)
    # 1e-6 min: no epoch fits after the first, whatever this machine's speed
    fit(_cfg(data, tmp_path / "a", num_epochs=3, time_limit=1e-6), set(), show_progress=False)
    out = capsys.readouterr().out
    assert "time limit: stopping after epoch 0 " in out
    assert f"resume with --ckpt {tmp_path / 'a' / 'hg_ckpt_0.pth'}" in out
    assert (tmp_path / "a" / "hg_ckpt_0.pth").exists() and not (tmp_path / "a" / "hg_ckpt_1.pth").exists()
    # a limit that is never reached changes nothing, and the last epoch never prints the line
    res = fit(_cfg(data, tmp_path / "b", num_epochs=2, time_limit=1e6), set(), show_progress=False)
    assert len(res["history"]) == 2 and "time limit" not in capsys.readouterr().out
    res = fit(_cfg(data, tmp_path / "c", num_epochs=1, time_limit=1e-6), set(), show_progress=False)
    assert len(res["history"]) == 1 and "time limit" not in capsys.readouterr().out


def test_epoch_indices_walk_a_shuffled_order():
    from utils.training.sampling import epoch_indices

    order0 = [int(i) for i in np.random.default_rng([3, 0]).permutation(7)]
    order1 = [int(i) for i in np.random.default_rng([3, 1]).permutation(7)]
    assert epoch_indices(7, 5, 0, 3) == order0[:5]
    assert epoch_indices(7, 5, 1, 3) == order0[5:] + order1[:3]  # the next order begins where one ends
    assert epoch_indices(7, 5, 2, 3) == order1[3:] + [int(i) for i in np.random.default_rng([3, 2]).permutation(7)][:1]
    assert sorted(epoch_indices(7, 5, 0, 3) + epoch_indices(7, 5, 1, 3)[:2]) == list(range(7))
    assert epoch_indices(7, 7, 4, 3) == [int(i) for i in np.random.default_rng([3, 4]).permutation(7)]  # whole split
    assert epoch_indices(0, 5, 0, 3) == []


def test_epoch_samples_trains_on_the_epochs_subsets_and_resumes_identically(tiny_dataset, tmp_path, monkeypatch):
    from utils.training import train as train_mod
    from utils.training.sampling import epoch_indices

    data = tiny_dataset(6, 2, seed=12)
    seen: list[list[int]] = []
    real = train_mod.EpochSubsetSampler

    class Recording(real):
        def __iter__(self):
            seen.append(list(self.idx))
            return super().__iter__()

    monkeypatch.setattr(train_mod, "EpochSubsetSampler", Recording)
    # 5 of 6 with batch 2: the epoch's lone last sample, which BatchNorm at 64 px cannot train on, must be
    # dropped (the split's 6 would not need it)
    full = fit(_cfg(data, tmp_path / "a", num_epochs=3, epoch_samples=5), set(), show_progress=False)
    assert seen == [epoch_indices(6, 5, e, 3) for e in range(3)]
    seen.clear()
    fit(_cfg(data, tmp_path / "b", num_epochs=3, epoch_samples=5), set(), show_progress=False, stop_after=1)
    resumed = fit(_cfg(data, tmp_path / "b", num_epochs=3, epoch_samples=5,
                       ckpt=str(tmp_path / "b" / "hg_ckpt_0.pth")), {"ckpt"}, show_progress=False)
    assert seen[1:] == [epoch_indices(6, 5, e, 3) for e in (1, 2)]
    assert [h["train_loss"] for h in resumed["history"]] == [h["train_loss"] for h in full["history"]]
    # 0 or a count of at least the split: the whole split each epoch, as before
    seen.clear()
    fit(_cfg(data, tmp_path / "c", num_epochs=1, epoch_samples=6), set(), show_progress=False)
    assert seen == []


def test_a_run_on_tips_records_them_and_is_scored_against_the_labels(tmp_path, monkeypatch, capsys):
    from data.synthetic.generate import GenParams, generate
    from utils.training import train as train_mod

    data = tmp_path / "towels"
    generate(data, GenParams(num=4, seed=4324, engine="procedural", profile="wide", val_fraction=0.5), progress=False)
    seen = []
    real = train_mod.evaluate

    def spy(model, loader, device, precision, stack_loss, ev, **kw):
        seen.append(ev.tape_shift_mm)
        return real(model, loader, device, precision, stack_loss, ev, **kw)

    monkeypatch.setattr(train_mod, "evaluate", spy)
    args = ["--data_dir", str(data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path / "ck"), *TINY,
            "--depth_norm", "plane", "--target", "tip"]
    assert cli.main(args) == 0
    ck = read_checkpoint(tmp_path / "ck" / "best_ckpt" / "model.pth")
    assert ck["data_config"]["target"] == "tip"
    # validation moved the tip model's peaks inward onto the 20-30 mm tapes' centroids, as evaluation does
    assert seen and all(s == pytest.approx(-25.0 / np.sqrt(2), abs=1e-5) for s in seen)
    capsys.readouterr()
    assert cli.main(["--train", "False", "--ckpt", str(tmp_path / "ck" / "best_ckpt" / "model.pth"),
                     "--data_dir", str(data)]) == 0
    assert "labels at 25 mm tapes: peaks moved 17.7 mm inward" in capsys.readouterr().out
