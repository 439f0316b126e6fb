"""Reliability: broken samples through the CLI, killed and interrupted runs, safe checkpoints, write failures."""

from __future__ import annotations

import errno
import io
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch

import main as cli
from data.files.atomic import atomic_write_bytes
from data.files.crop import CROP_SHAPE
from data.files.labels import format_corners_csv
from data.synthetic.tiny import make_sample, write_dataset
from tests.helpers.cli import ENV, ROOT, TINY
from utils.checkpoint import CheckpointError, read_checkpoint
from utils.config import parse_config


def _cli(args: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "main.py"), *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT, **kw)


def _lines(stderr: str) -> list[str]:
    """stderr without tqdm's progress bars (they redraw with carriage returns)."""
    out = []
    for seg in re.split(r"[\r\n]", stderr):
        if seg.strip() and not re.search(r"\d+/\d+ \[|it/s|s/it", seg):
            out.append(seg)
    return out


# --- 1. bad input: 200 broken samples through the CLI --------------------------------------
def _tiff(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr)
    return buf.getvalue()


def _write_broken(d: Path, k: int, good_csv: str, depth_mm: np.ndarray) -> None:
    """Sample ``broken{k}``: one of 20 ways a capture or label goes wrong."""
    name = d / f"broken{k}"
    kind = k % 20
    csv_text = {0: "garbage \x01\x02 text", 1: None, 2: "", 3: "red,1,1\ngreen,2,2\nyellow,3,3\n",
                4: good_csv.replace("green", "green", 1).split("\n", 1)[1] + "red,nan,5\n",
                5: "red,1e308,1\ngreen,2,2\nyellow,3,3\nblue,4,4\n", 6: "color,row,col\n" + good_csv,
                7: "red,1\ngreen,2,2\nyellow,3,3\nblue,4,4\n"}.get(kind, good_csv)
    if kind == 1:
        Path(f"{name}.csv").write_bytes(b"\xff\xfe\x00\xd8 not text" * 3)
    else:
        Path(f"{name}.csv").write_text(csv_text)
    if kind < 8:
        Path(f"{name}.tif").write_bytes(_tiff(depth_mm))
        return
    tif = Path(f"{name}.tif")
    if kind == 8:
        return  # no depth file at all
    if kind == 9:
        tif.write_bytes(b"")
    elif kind == 10:
        raw = _tiff(depth_mm)
        tif.write_bytes(raw[: len(raw) // 2])
    elif kind == 11:
        tif.write_bytes(b"II*\x00" + os.urandom(64))
    elif kind == 12:
        np.save(f"{name}.npy", depth_mm.astype(np.int8))
    elif kind == 13:
        np.save(f"{name}.npy", depth_mm.astype(np.float16))
    elif kind == 14:
        from PIL import Image

        Image.fromarray(np.zeros(CROP_SHAPE + (3,), np.uint8)).save(f"{name}_depth.png")
    elif kind == 15:
        tif.write_bytes(_tiff(np.ones((1, 1), np.uint16)))
    elif kind == 16:
        np.save(f"{name}.npy", np.ones((3,) + CROP_SHAPE, np.uint16))
    elif kind == 17:
        tif.write_bytes(_tiff(np.zeros(CROP_SHAPE, np.uint16)))  # every pixel invalid
    elif kind == 18:
        from tests.helpers.headers import tiff_header

        tif.write_bytes(tiff_header(10000, 10000))
    else:
        tif.write_bytes(_tiff(np.ones((100, 100), np.uint16)))


@pytest.fixture(scope="module")
def broken_data(tmp_path_factory) -> Path:
    root = write_dataset(tmp_path_factory.mktemp("broken"), n_train=5, n_val=2, seed=1)
    d = root / "train_dataset"
    rng = np.random.default_rng(5)
    depth, _, labels = make_sample(rng, hide=False)
    # Good labels with a BOM and Windows line endings must parse.
    (d / "image5.csv").write_bytes(b"\xef\xbb\xbf" + format_corners_csv(labels).replace("\n", "\r\n").encode())
    (d / "image5.tif").write_bytes(_tiff(np.round(depth * 1000).astype(np.uint16)))
    mm = np.round(depth * 1000).astype(np.uint16)
    for k in range(200):
        _write_broken(d, k, format_corners_csv(labels), mm)
    return root


def test_cli_stops_at_first_bad_sample(broken_data, tmp_path):
    r = _cli(["--data_dir", str(broken_data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path), *TINY])
    lines = _lines(r.stderr)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and "/broken" in lines[0], lines


def test_cli_skip_bad_warns_and_counts(broken_data, tmp_path):
    r = _cli(["--data_dir", str(broken_data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path), "--skip_bad", *TINY])
    assert r.returncode == 0, r.stderr[-2000:]
    warns = [ln for ln in _lines(r.stderr) if ln.startswith("warning: skipping sample")]
    assert len(warns) == 200
    named = {re.match(r"warning: skipping sample (broken\d+):", w).group(1) for w in warns}
    assert named == {f"broken{k}" for k in range(200)}
    assert all(str(broken_data) in w for w in warns), "each warning names the file"
    assert re.search(r"skipped 200 bad sample\(s\) of 206 in \S+train_dataset; using 6", r.stderr)
    assert "training on 6 samples" in r.stdout


def test_cli_debug_shows_traceback(broken_data, tmp_path):
    args = ["--data_dir", str(broken_data), "--num_epochs", "1", "--ckpt_dir", str(tmp_path), *TINY]
    from data.files.errors import DatasetError

    with pytest.raises(DatasetError):
        cli.main([*args, "--debug"])


# --- 2. checkpoints: safe loading -----------------------------------------------------------
class _Evil:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))  # would create a file when unpickled


@pytest.fixture(scope="module")
def good_ckpt(tmp_path_factory) -> tuple[Path, Path]:
    """A real checkpoint of a tiny run (1 epoch) and its data folder."""
    root = tmp_path_factory.mktemp("good")
    data = write_dataset(root / "d", n_train=2, n_val=1, seed=3)
    from utils.training.train import fit

    cfg, given = parse_config(["--data_dir", str(data), "--num_epochs", "1", "--ckpt_dir", str(root / "ck"),
                               "--stacks", "1", *TINY])
    fit(cfg, given, show_progress=False)
    return root / "ck" / "hg_ckpt_0.pth", data


def test_pickled_code_is_refused(tmp_path, good_ckpt, capsys):
    marker = tmp_path / "pwned"
    payload = read_checkpoint(good_ckpt[0])
    payload["extra"] = _Evil(str(marker))
    evil = tmp_path / "evil.pth"
    torch.save(payload, evil)
    with pytest.raises(CheckpointError, match="refused") as e:
        read_checkpoint(evil)
    assert str(evil) in str(e.value) and not marker.exists()
    rc = cli.main(["--train", "False", "--ckpt", str(evil), "--data_dir", str(good_ckpt[1]), *TINY])
    err = capsys.readouterr().err
    assert rc == 2 and "refused" in err and str(evil) in err and not marker.exists()


@pytest.mark.parametrize("kind", ["truncated", "empty", "text", "random", "npy", "list", "bare_state_dict"])
def test_bad_checkpoint_is_named(tmp_path, good_ckpt, kind, capsys):
    raw = good_ckpt[0].read_bytes()
    path = tmp_path / f"{kind}.pth"
    if kind == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not a checkpoint\n")
    elif kind == "random":
        path.write_bytes(os.urandom(4096))
    elif kind == "npy":
        np.save(path.with_suffix(".npy"), np.zeros(3))
        path.write_bytes(path.with_suffix(".npy").read_bytes())
    elif kind == "list":
        torch.save([1, 2, 3], path)
    else:
        torch.save(read_checkpoint(good_ckpt[0])["model_state_dict"], path)
    rc = cli.main(["--train", "False", "--ckpt", str(path), "--data_dir", str(good_ckpt[1]), *TINY])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and str(path) in err[0], err


def test_a_legacy_format_checkpoint_still_loads(tmp_path, good_ckpt):
    payload = read_checkpoint(good_ckpt[0])
    old = tmp_path / "legacy.pth"
    torch.save(payload, old, _use_new_zipfile_serialization=False)  # a pickle, not a zip archive
    assert old.read_bytes()[:1] == b"\x80"
    assert read_checkpoint(old)["model_config"] == payload["model_config"]


def test_a_file_that_is_no_checkpoint_is_named_for_what_it_is(tmp_path):
    from data.files.images import write_rgb_png

    write_rgb_png(tmp_path / "image4.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "image6.csv").write_text("red,1,2\n")
    np.save(tmp_path / "a.npy", np.zeros(3))
    (tmp_path / "m.onnx").write_bytes(b"\x08\x08\x12\x07pytorch")
    want = {"image4.png": "it is a PNG image", "image6.csv": "it is a text file", "a.npy": "it is a numpy .npy array",
            "m.onnx": "it looks like an ONNX export: realtime.py runs one with --backend onnx --onnx FILE "
                      "beside --ckpt"}
    for name, kind in want.items():
        with pytest.raises(CheckpointError) as e:
            read_checkpoint(tmp_path / name)
        assert str(e.value) == f"{tmp_path / name}: not a PyTorch checkpoint ({kind})"
    with pytest.raises(CheckpointError, match=r": a folder, not a checkpoint file \(e\.g\. .*best_ckpt/model\.pth\)$"):
        read_checkpoint(tmp_path)


def test_config_mismatch_names_the_setting(good_ckpt):
    from utils.builders import load_for_inference

    cfg, given = parse_config(["--train", "False", "--ckpt", str(good_ckpt[0]), "--features", "32"])
    with pytest.raises(CheckpointError, match=r"--features 16.*--features 32"):
        load_for_inference(str(good_ckpt[0]), cfg, given)


# --- 2./3. write failures -------------------------------------------------------------------
def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "out.png"
    target.write_bytes(b"old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=f"cannot write {target}: No space left"):
        atomic_write_bytes(target, b"new" * 1000)
    assert target.read_bytes() == b"old" and list(tmp_path.iterdir()) == [target]
    monkeypatch.undo()
    with pytest.raises(OSError, match="cannot write"):
        atomic_write_bytes(tmp_path / "gone" / "x.png", b"x")


def _tiny_fit(tmp_path: Path, data: Path, extra: list[str]):
    from utils.training.train import fit

    cfg, given = parse_config(["--data_dir", str(data), "--num_epochs", "3", "--ckpt_dir", str(tmp_path / "ck"),
                               "--stacks", "1", *TINY, *extra])
    return fit(cfg, given, show_progress=False)


class _HalfWrite:
    """A file whose first write stores half the bytes, then fails as a full disk does."""

    def __init__(self, f):
        self.f = f

    def write(self, data) -> int:
        self.f.write(bytes(data[: len(data) // 2]))
        self.f.flush()
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self.f.__exit__(*exc)


@pytest.mark.parametrize("hit", ["best_ckpt", "periodic"])
def test_checkpoint_disk_full_stops_clearly(tmp_path, good_ckpt, monkeypatch, hit):
    """The disk fills half-way through the real write of one of epoch 1's checkpoint files (best_ckpt/model.pth,
    which epoch 0 wrote too, or hg_ckpt_1.pth): the run stops with one clear error, every checkpoint on disk
    is byte for byte what it was, and no partial or temporary file is left."""
    import builtins

    import utils.training.train as train

    ck = tmp_path / "ck"
    scores = iter(range(100))
    monkeypatch.setattr(train, "best_score", lambda summary: float(next(scores)))  # every epoch improves
    real_open = builtins.open
    seen: dict = {}

    def opening(file, mode="r", *args, **kwargs):
        if "w" in mode and "failed" not in seen and isinstance(file, (str, os.PathLike)):
            path = Path(file)
            target = "best_ckpt" if path.parent.name == "best_ckpt" else "periodic"
            if ck in path.parents and ".pth" in path.name and (ck / "hg_ckpt_0.pth").exists() and target == hit:
                seen["failed"] = path
                seen["before"] = {p: p.read_bytes() for p in ck.rglob("*") if p.is_file()}
                return _HalfWrite(real_open(file, mode, *args, **kwargs))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", opening)
    with pytest.raises(OSError, match=r"checkpoint of epoch 1 could not be written .*No space left.*hg_ckpt_0.pth is "
                                      r"intact"):
        _tiny_fit(tmp_path, good_ckpt[1], [])
    monkeypatch.undo()
    failed, before = seen["failed"], seen["before"]
    assert failed.parent == (ck / "best_ckpt" if hit == "best_ckpt" else ck)
    after = {p: p.read_bytes() for p in ck.rglob("*") if p.is_file()}
    assert after == before  # nothing changed, nothing half-written, no temporary file left behind
    assert read_checkpoint(ck / "hg_ckpt_0.pth")["epoch"] == 0 and not (ck / "hg_ckpt_1.pth").exists()
    assert read_checkpoint(ck / "best_ckpt" / "model.pth")["epoch"] == (0 if hit == "best_ckpt" else 1)


def test_tensorboard_folder_removed_stops_with_checkpoint(tmp_path, good_ckpt, monkeypatch):
    import shutil

    import utils.training.train as train

    real = train.train_one_epoch
    logs = tmp_path / "logs"

    def removing(*args, **kwargs):
        if args[7] == 1:  # epoch 1: someone deletes the log folder mid-run
            shutil.rmtree(logs)
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "train_one_epoch", removing)
    with pytest.raises(OSError, match=r"TensorBoard logging to .* failed at epoch 1 .*was removed.*hg_ckpt_1.pth"):
        _tiny_fit(tmp_path, good_ckpt[1], ["--log_dir", str(logs)])
    assert read_checkpoint(tmp_path / "ck" / "hg_ckpt_1.pth")["epoch"] == 1
    assert not (tmp_path / "ck" / "hg_ckpt_2.pth").exists()


def test_one_line_of_worker_error():
    msg = ("Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
           '  File "x.py", line 1, in f\ndata.format.DatasetError: /d/image3.tif: file is empty\n')
    assert cli.one_line(RuntimeError(msg)) == "/d/image3.tif: file is empty"


def test_evaluation_without_checkpoint_is_one_line_exit_2(capsys):
    assert cli.main(["--train", "False"]) == 2
    assert capsys.readouterr().err == ("error: --train False needs --ckpt PATH (e.g. checkpoints/best_ckpt/model.pth)"
                                       "\n")


def test_main_tells_user_errors_from_bugs_by_type(monkeypatch, capsys):
    """A ValueError worded like a flag error is still a bug (its traceback shows); a UserError is one line."""
    import utils.training.evaluate as evaluate
    from data.files.errors import UserError

    def fail(exc):
        def run(*args, **kwargs):
            raise exc
        return run

    monkeypatch.setattr(evaluate, "run_evaluation", fail(ValueError("--crop looks like a user error")))
    with pytest.raises(ValueError, match="looks like"):
        cli.main(["--train", "False"])
    monkeypatch.setattr(evaluate, "run_evaluation", fail(UserError("--crop is a user error")))
    assert cli.main(["--train", "False"]) == 2
    assert capsys.readouterr().err == "error: --crop is a user error\n"
