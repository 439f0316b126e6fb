"""Tests of the synthetic towel dataset (procedural engine and a tiny physics mesh; fast)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data.files.crop import DEFAULT_CROP
from data.files.errors import UserError
from data.files.images import read_depth, read_raw_array, read_rgb
from data.files.labels import read_corners_csv
from data.synthetic.generate import GenParams, generate, generate_sample, labels_from_render
from data.synthetic.procedural import make_state, tuck_corner
from data.synthetic.render import Camera, render
from data.synthetic.sensor import SensorParams, apply_sensor, axial_sigma
from tests.helpers.cli import ROOT


def _params(**kw) -> GenParams:
    return GenParams(**{"num": 5, "seed": 3, "engine": "procedural", **kw})


def _files(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth1")
    generate(out, _params(), workers=1, progress=False)
    return out


def test_same_files_with_one_and_two_workers(small_dataset, tmp_path):
    generate(tmp_path, _params(), workers=2, progress=False)
    assert _files(small_dataset) == _files(tmp_path)


def test_loader_reads_every_file_and_split(small_dataset):
    meta = json.loads((small_dataset / "meta.json").read_text())
    assert len(meta["samples"]) == 5 and meta["seed"] == 3
    n = 0
    for split in ("train", "val"):
        for i in meta["split"][split]:
            base = small_dataset / f"{split}_dataset" / f"image{i}"
            assert read_depth(base.with_suffix(".tif")).shape == DEFAULT_CROP.shape
            assert read_rgb(base.with_suffix(".png")).shape == DEFAULT_CROP.shape + (3,)
            names, pts = read_corners_csv(base.with_suffix(".csv"))
            assert names == ["red", "green", "yellow", "blue"]
            assert np.isfinite(pts[:, 0]).sum() >= 1
            n += 1
    assert n == 5
    assert not (small_dataset / ".synthetic").exists()


def test_default_split_is_312_88():
    from data.synthetic.generate import _split

    train, val = _split(GenParams())
    assert (len(train), len(val)) == (312, 88) and not set(train) & set(val)


def test_labels_on_cloth_near_geometric_corner():
    p = _params(num=30)
    checked = 0
    for i in range(12):
        arrays, meta = generate_sample(p, i)
        rend, cam, cloth = arrays["render"], arrays["camera"], arrays["cloth"]
        corners_z = cam.project(cloth.corners())[:, 2]
        for k, name in enumerate(("red", "green", "yellow", "blue")):
            lab = arrays["labels"][k]
            if not np.isfinite(lab[0]):
                continue
            r, c = int(round(lab[0])) + DEFAULT_CROP.top, int(round(lab[1])) + DEFAULT_CROP.left
            # on the cloth: the ideal depth there is nearer than the bare table
            assert rend.table_depth[r, c] - rend.depth[r, c] > 0.001, (i, name)
            tape_px = cloth.tape * p.fx / corners_z[k]
            geo = np.array(meta["corners"][name]["geometric"])
            dist = float(np.hypot(*(lab - geo)))
            # the centroid of a square tape at the corner: 0.71 tape widths when fully seen,
            # never further than its diagonal
            limit = tape_px if meta["corners"][name]["seen_fraction"] > 0.9 else tape_px * 1.42
            assert dist <= limit + 1.0, (i, name, dist, tape_px)
            checked += 1
    assert checked >= 20


def _flat_scene(tuck: int | None = None):
    rng = np.random.default_rng(0)
    cloth = make_state("flat", 0.45, 0.35, 0.025, rng)
    cloth.verts[..., 2] = 0.002
    if tuck is not None:
        cloth.verts = tuck_corner(cloth.verts, tuck, 0.07)
    cam = Camera.looking_down(570.0, 570.0, np.array([0.0, 0.0, 1.1]), 0.0, 0.0)
    return cloth, cam


def test_corner_folded_under_is_invisible(tmp_path):
    cloth, cam = _flat_scene()
    labels, _ = labels_from_render(render(cloth, cam).tape, 6)
    assert np.isfinite(labels).all()
    cloth, cam = _flat_scene(tuck=2)
    labels, counts = labels_from_render(render(cloth, cam).tape, 6)
    assert np.isnan(labels[2]).all() and counts[2] < 6
    assert np.isfinite(labels[[0, 1, 3]]).all()
    from data.files.labels import write_corners_csv

    write_corners_csv(tmp_path / "a.csv", labels)
    assert "yellow,0,0" in (tmp_path / "a.csv").read_text()


def test_hsv_annotation_agrees_with_labels():
    from data.capture.annotate import annotate_rgb

    p = _params(num=30)
    agree = total = 0
    for i in range(10):
        arrays, meta = generate_sample(p, i)
        crop = DEFAULT_CROP
        rgb = arrays["rgb"][crop.top:crop.top + crop.height, crop.left:crop.left + crop.width]
        found = annotate_rgb(rgb)
        for k, name in enumerate(("red", "green", "yellow", "blue")):
            lab = arrays["labels"][k]
            n_px = meta["corners"][name]["tape_px_in_crop"]
            if np.isfinite(lab[0]) and n_px >= 40:
                total += 1
                agree += bool(np.isfinite(found[k, 0]) and np.hypot(*(found[k] - lab)) < 3.0)
            elif n_px == 0:
                total += 1
                agree += bool(np.isnan(found[k, 0]))
    assert total >= 25 and agree / total >= 0.95, (agree, total)


def test_sensor_noise_at_one_metre():
    rng = np.random.default_rng(1)
    sp = SensorParams(holes=0, border=(0, 0, 0, 0))
    flat = np.full((240, 320), 1.0)
    meas = apply_sensor(flat, 570.0, rng, sp)
    valid = meas > 0
    assert valid.mean() > 0.99
    sd = float(np.std(meas[valid] - 1.0))
    # Nguyen et al. (2012), Kinect axial noise: 1.2 mm + 1.9 mm * (z - 0.4 m)^2, worked by hand
    at_1m = 0.0012 + 0.0019 * 0.6 ** 2  # = 1.884 mm
    at_2m = 0.0012 + 0.0019 * 1.6 ** 2  # = 6.064 mm
    assert float(axial_sigma(1.0)) == pytest.approx(0.001884, abs=1e-9) == pytest.approx(at_1m)
    assert float(axial_sigma(2.0)) == pytest.approx(0.006064, abs=1e-9) == pytest.approx(at_2m)
    assert abs(sd - 0.001884) <= 0.2 * 0.001884, sd  # the simulated noise has that spread


def test_missing_readings_are_zero_or_nan(tmp_path):
    generate(tmp_path / "u", _params(num=2), progress=False)
    generate(tmp_path / "f", _params(num=2, depth_format="float"), progress=False)
    for name in ("u", "f"):
        tifs = sorted((tmp_path / name).rglob("*.tif"))
        assert tifs
        for t in tifs:
            raw = read_raw_array(t)
            if name == "u":
                assert raw.dtype == np.uint16 and np.count_nonzero(raw == 0) > 50
            else:
                assert raw.dtype == np.float32 and np.isnan(raw).sum() > 50 and not np.any(raw == 0)


def test_shadow_and_edges_drop_readings():
    depth = np.full((50, 80), 1.2)
    depth[10:40, 30:50] = 1.0  # a box 20 cm above the floor
    sp = SensorParams(holes=0, edge_drop=1.0, border=(0, 0, 0, 0))
    out = apply_sensor(depth, 570.0, np.random.default_rng(0), sp)
    shadow_w = 570.0 * 0.075 * (1 / 1.0 - 1 / 1.2)  # ~7 px right of the box
    assert np.all(out[15:35, 51:51 + int(shadow_w) - 2] == 0)
    assert np.all(out[15:35, 60:] > 0)


def test_refuses_existing_dataset(small_dataset):
    before = _files(small_dataset)
    with pytest.raises(UserError, match="already holds a dataset"):
        generate(small_dataset, _params(), progress=False)
    assert _files(small_dataset) == before


def test_cli_refuses_existing_dataset_in_one_line_exit_2(small_dataset, capsys):
    from data.synthetic.generate import main

    before = _files(small_dataset)
    assert main(["--out", str(small_dataset), "--num", "1", "--engine", "procedural", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {small_dataset} already holds a dataset") and err.count("\n") == 1
    assert _files(small_dataset) == before


def test_resume_after_kill_gives_same_files(small_dataset, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "data.synthetic", "--out", str(out), "--num", "5", "--seed", "3",
           "--engine", "procedural", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        done = list((out / ".synthetic" / "samples").glob("*.json")) if out.exists() else []
        if len(done) >= 2 or proc.poll() is not None:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "meta.json").exists(), "the run finished before it could be killed"
    # nothing half-written is visible: every sample is either complete or absent
    for split in ("train_dataset", "val_dataset"):
        for csv in (out / split).glob("*.csv"):
            assert csv.with_suffix(".tif").is_file() and csv.with_suffix(".png").is_file()
    subprocess.run(cmd + ["--resume"], cwd=ROOT, check=True)
    assert _files(out) == _files(small_dataset)


def test_resume_of_a_finished_dataset_does_nothing_and_says_so(small_dataset, capsys):
    before = _files(small_dataset)
    meta = generate(small_dataset, _params(), progress=False, resume=True)
    assert meta["params"]["num"] == 5 and _files(small_dataset) == before
    assert "already complete (5 samples with these parameters); nothing to do" in capsys.readouterr().err
    with pytest.raises(UserError, match="holds a finished dataset made with other parameters; rerun with its flags"):
        generate(small_dataset, _params(num=6), progress=False, resume=True)
    assert _files(small_dataset) == before


def test_an_interrupt_keeps_the_finished_samples_and_says_how_to_resume(small_dataset, tmp_path, capsys,
                                                                          monkeypatch):
    from data.synthetic import generate as gen

    real, calls = gen._worker, []

    def worker(job):
        calls.append(job)
        if len(calls) == 3:
            raise KeyboardInterrupt  # Ctrl-C (SIGTERM raises the same) while the third sample is made
        return real(job)

    monkeypatch.setattr(gen, "_worker", worker)
    out = tmp_path / "cut"
    argv = ["--out", str(out), "--num", "5", "--seed", "3", "--engine", "procedural", "--quiet"]
    assert gen.main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"interrupted: 2 of 5 samples are finished and kept; complete them with "
                       f"`python -m data.synthetic {' '.join(argv)} --resume`"), err
    monkeypatch.setattr(gen, "_worker", real)
    assert gen.main([*argv, "--resume"]) == 0
    assert _files(out) == _files(small_dataset)


def test_get_dataset_refuses_wrong_checksum(tmp_path):
    import tarfile

    src = tmp_path / "src"
    (src / "train_dataset").mkdir(parents=True)
    (src / "val_dataset").mkdir()
    (src / "train_dataset" / "image0.csv").write_text("red,0,0\ngreen,0,0\nyellow,0,0\nblue,1,1\n")
    arc = tmp_path / "ds.tar.gz"
    with tarfile.open(arc, "w:gz") as t:
        t.add(src / "train_dataset", "train_dataset")
        t.add(src / "val_dataset", "val_dataset")
    dest = tmp_path / "dest"
    script = str(ROOT / "data" / "get_dataset.sh")
    bad = subprocess.run(["bash", script, "--url", arc.as_uri(), "--sha256", "0" * 64, "--out", str(dest)],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "checksum" in bad.stderr
    assert not dest.exists()  # a failed download leaves nothing, not even the --out it made
    good_sha = hashlib.sha256(arc.read_bytes()).hexdigest()
    ok = subprocess.run(["bash", script, "--url", arc.as_uri(), "--sha256", good_sha, "--out", str(dest)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert (dest / "train_dataset" / "image0.csv").is_file()
    again = subprocess.run(["bash", script, "--url", arc.as_uri(), "--sha256", good_sha, "--out", str(dest)],
                           capture_output=True, text=True)
    assert again.returncode != 0 and "--force" in again.stderr
    # --force replaces a dataset with its record: the old meta.json must not describe the new samples
    (dest / "meta.json").write_text('{"samples": "the old ones"}')
    forced = subprocess.run(["bash", script, "--url", arc.as_uri(), "--sha256", good_sha, "--out", str(dest),
                             "--force"], capture_output=True, text=True)
    assert forced.returncode == 0, forced.stderr
    assert not (dest / "meta.json").exists() and (dest / "train_dataset" / "image0.csv").is_file()
    # a relative --out is relative to where the command is given
    rel = subprocess.run(["bash", script, "--url", arc.as_uri(), "--sha256", good_sha, "--out", "rel"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert rel.returncode == 0 and (tmp_path / "rel" / "train_dataset" / "image0.csv").is_file(), rel.stderr


def test_get_dataset_generates_into_a_relative_out_where_it_is_given(tmp_path):
    script = str(ROOT / "data" / "get_dataset.sh")
    r = subprocess.run(["bash", script, "--out", "rel", "--engine", "procedural", "--num", "2", "--workers", "1",
                        "--quiet"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "rel").glob("*_dataset/*.csv"))) == 2 and not (ROOT / "rel").exists()


def test_tiny_physics_mesh_settles():
    pytest.importorskip("mujoco")
    from data.synthetic.physics import RADIUS, SETTLE_SPEED
    from data.synthetic.physics import make_state as physics_state

    cloth = physics_state("crumple", 0.16, 0.12, 0.02, np.random.default_rng(0), spacing=0.04, timestep=0.02)
    assert cloth.verts.shape == (4, 5, 3)
    assert np.isfinite(cloth.verts).all()
    # settled: every vertex slower than SETTLE_SPEED at the end, and the cloth lies on the table
    assert cloth.info["max_speed_end"] < SETTLE_SPEED, cloth.info["max_speed_end"]
    assert RADIUS * 0.5 <= cloth.verts[..., 2].min() <= RADIUS + 0.001
    assert cloth.verts[..., 2].max() < 0.1
