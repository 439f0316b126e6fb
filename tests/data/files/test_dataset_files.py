"""Dataset folders: the fingerprint of a dataset's sample files, and images left without a label CSV."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data.files.errors import DatasetError
from data.files.images import write_depth_tif
from data.files.layout import dataset_fingerprint, fingerprint_manifest, list_samples
from data.synthetic.generate import GenParams, generate
from tests.helpers.cli import ROOT


# --- fingerprint ----------------------------------------------------------------------
def test_fingerprint_order_is_split_then_natural_sample_order_then_tif_png_csv(tiny_dataset):
    root = tiny_dataset(n_train=3, n_val=1, seed=0)
    tr = root / "train_dataset"
    for ext in (".tif", ".png", ".csv"):  # image10 sorts after image2 (natural order), not after image1
        shutil.copy(tr / f"image0{ext}", tr / f"image10{ext}")
    names = [line.split("  ", 1)[1] for line in fingerprint_manifest(root).splitlines()]
    stems = [f"train_dataset/image{i}" for i in (0, 1, 2, 10)] + ["val_dataset/image0"]
    assert names == [f"{s}{ext}" for s in stems for ext in (".tif", ".png", ".csv")]


def test_fingerprint_is_sha256sum_of_the_files_in_that_order(tiny_dataset):
    root = tiny_dataset(n_train=2, n_val=1, seed=1)
    manifest = fingerprint_manifest(root)
    for line in manifest.splitlines():
        digest, name = line.split("  ", 1)
        assert hashlib.sha256((root / name).read_bytes()).hexdigest() == digest
    assert dataset_fingerprint(root) == hashlib.sha256(manifest.encode()).hexdigest()
    if shutil.which("sha256sum"):  # as the docs say: cd ROOT && sha256sum FILES... | sha256sum
        files = [line.split("  ", 1)[1] for line in manifest.splitlines()]
        listing = subprocess.run(["sha256sum", *files], cwd=root, capture_output=True, text=True, check=True).stdout
        assert listing == manifest
        whole = subprocess.run(["sha256sum"], input=listing, capture_output=True, text=True, check=True).stdout
        assert whole.split()[0] == dataset_fingerprint(root)


@pytest.mark.parametrize("name", ["train_dataset/image1.tif", "train_dataset/image0.png", "val_dataset/image0.csv"])
def test_fingerprint_changes_with_one_byte_of_one_sample(name, tiny_dataset):
    root = tiny_dataset(n_train=2, n_val=1, seed=2)
    before = dataset_fingerprint(root)
    assert dataset_fingerprint(root) == before  # stable
    path = root / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit of one byte
    path.write_bytes(bytes(data))
    assert dataset_fingerprint(root) != before
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    assert dataset_fingerprint(root) == before


def test_fingerprint_ignores_what_is_not_a_sample_file(tmp_path, tiny_dataset):
    root = tiny_dataset(n_train=2, n_val=1, seed=3)
    before = dataset_fingerprint(root)
    (root / "meta.json").write_text("{}")
    (root / "train_dataset" / "notes.txt").write_text("x")
    assert dataset_fingerprint(root) == before
    with pytest.raises(DatasetError, match="no train_dataset or val_dataset"):
        dataset_fingerprint(tmp_path / "empty")


def test_fingerprint_cli_one_line_and_errors(tmp_path, tiny_dataset):
    root = tiny_dataset(n_train=1, n_val=1, seed=4)
    ok = subprocess.run([sys.executable, "-m", "data.files.layout", "--fingerprint", str(root)], cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout == dataset_fingerprint(root) + "\n", ok.stderr
    bad = subprocess.run([sys.executable, "-m", "data.files.layout", "--fingerprint", str(tmp_path / "nope")], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and str(tmp_path / "nope") in bad.stderr, bad.stderr


def _gen(out: Path, seed: int) -> dict:
    return generate(out, GenParams(num=3, seed=seed, engine="procedural"), workers=1, progress=False)


def test_generator_writes_the_fingerprint_and_it_is_stable_across_generations(tmp_path):
    a, b, c = _gen(tmp_path / "a", 5), _gen(tmp_path / "b", 5), _gen(tmp_path / "c", 6)
    assert a["fingerprint"] == b["fingerprint"] == dataset_fingerprint(tmp_path / "a") == dataset_fingerprint(
        tmp_path / "b")
    assert json.loads((tmp_path / "a" / "meta.json").read_text())["fingerprint"] == a["fingerprint"]
    assert c["fingerprint"] != a["fingerprint"]  # another seed, other files


def test_get_dataset_prints_the_fingerprint(tmp_path):
    out = tmp_path / "gen"
    p = subprocess.run(["bash", str(ROOT / "data" / "get_dataset.sh"), "--out", str(out), "--num", "2",
                        "--workers", "1", "--engine", "procedural", "--val_fraction", "0.5"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    fp = json.loads((out / "meta.json").read_text())["fingerprint"]
    # then the line saying which known fingerprint it is (tests/data/synthetic/test_fingerprints.py)
    assert p.stdout.splitlines()[-2] == f"dataset fingerprint of {out} (SHA-256 of its sample files): {fp}"
    assert p.stdout.splitlines()[-1].startswith("known fingerprints: ")
    assert fp == dataset_fingerprint(out)


# --- images without a label CSV ---------------------------------------------------------
def test_images_without_csv_are_counted_in_one_warning(capsys, tiny_dataset):
    root = tiny_dataset(n_train=2, n_val=1, seed=5)
    tr = root / "train_dataset"
    depth = np.full((304, 496), 1.0, np.float32)
    write_depth_tif(tr / "image7.tif", depth)  # depth and RGB of one unlabelled sample: counted once
    shutil.copy(tr / "image0.png", tr / "image7.png")
    write_depth_tif(tr / "image12.tif", depth)
    (tr / "image20_depth.png").write_bytes((tr / "image0.png").read_bytes())
    shutil.copy(tr / "image0.png", tr / "image1_rgb.png")  # a labelled sample's other name form: not counted
    (tr / ".image3.tif.tmp123").write_bytes(b"x")  # a killed writer's temp file: not an image
    capsys.readouterr()
    samples = list_samples(tr)
    err = capsys.readouterr().err
    assert [s.name for s in samples] == ["image0", "image1"]
    assert err.count("\n") == 1 and str(tr) in err and " 3 image(s) have no label CSV" in err, err
    assert "image7, image12, image20" in err, err


def test_no_warning_when_every_image_has_its_csv(capsys, tiny_dataset):
    root = tiny_dataset(n_train=2, n_val=1, seed=6)
    capsys.readouterr()
    list_samples(root / "train_dataset")
    assert capsys.readouterr().err == ""


def test_only_unlabelled_images_name_the_count_in_the_error(tmp_path):
    d = tmp_path / "split"
    d.mkdir()
    write_depth_tif(d / "image0.tif", np.full((304, 496), 1.0, np.float32))
    with pytest.raises(DatasetError, match=r"no samples .* \(1 with images but no CSV\)"):
        list_samples(d)
