"""The generalisation benchmark: rows vary the factor they name, seeds, cache, columns, leave-one-out, errors."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import cv2
import pytest
import torch

from data.synthetic.seeds import TRAIN_SEED_LIMIT, is_benchmark_seed, is_training_seed
from tests.helpers.cli import ROOT
from tests.helpers.sources import project_files
from utils.builders import model_from_config
from utils.checkpoint import save_checkpoint
from utils.config import Config
from utils.tools import generalization as gb


def tiny_ckpt(path: Path, seed: int, data_dir: str = "") -> Path:
    """An untrained 16-feature hourglass at 64 px; ``seed`` sets its weights."""
    torch.manual_seed(seed)
    cfg = Config.of(features=16, input_size=64, depth_norm="height", data_dir=data_dir)
    model = model_from_config(cfg)
    save_checkpoint(path, {"model_state_dict": model.state_dict(), "model_config": cfg.model_config(),
                           "data_config": cfg.data_config(), "config": cfg.to_dict()})
    return path


@pytest.fixture(scope="module")
def all_rows(tmp_path_factory):
    """Every row generated with 2 samples (1 for the physics rows, the slow ones)."""
    cache = tmp_path_factory.mktemp("rows")
    return {r.key: gb.ensure_row(r, 1 if r.engine == "physics" else 2, cache)[0] for r in gb.ROWS}


# the WideParams field each factor narrows
PARAM = {"height": "height_range", "tilt": "tilt_range_deg", "size": "size_range", "sensor": "sensor_mix",
         "clutter": "clutter_prob"}


def test_rows_vary_exactly_the_factor_they_name(all_rows):
    for row in gb.ROWS:
        folder = all_rows[row.key]
        meta = json.loads((folder / "meta.json").read_text())
        params = meta["params"]
        assert params["seed"] == row.seed and params["profile"] == row.profile
        # only the named factor is narrowed; everything else is drawn as the wide profile draws it
        assert set(params["wide"]) == ({PARAM[row.factor]} if row.factor in PARAM else set()), row.key
        assert params["engine"] == ("physics" if row.key in ("engine=physics", "profile=report") else "procedural")
        samples = meta["samples"]
        assert samples and all(s["split"] == "val" for s in samples)
        names, other = gb.row_selection(row, folder)
        assert len(names) == len(samples) - other
        if row.key != "clutter=on":  # only there can the generator's table edge remove every object
            assert other == 0, row.key
        for s in samples:
            if row.profile == "report":
                assert "factors" not in s
                continue
            f = s["factors"]
            if f"image{s['index']}" not in names:
                continue
            if row.factor in gb.RANGE_KEYS:
                lo, hi = (float(v) for v in row.value.split("-"))
                assert lo <= f[gb.RANGE_KEYS[row.factor]] <= hi, (row.key, f)
            elif row.factor == "clutter":
                assert f["clutter"] is (row.value == "on")
            else:
                assert f[row.factor] == row.value
    # the brief's two examples, read straight from meta.json
    tilts = [s["factors"]["tilt_deg"] for s in gb.row_samples(all_rows["tilt=25-40"])]
    assert tilts and all(25 <= t <= 40 for t in tilts)
    assert {s["factors"]["sensor"] for s in gb.row_samples(all_rows["sensor=time_of_flight"])} == {"time_of_flight"}
    assert {s["factors"]["engine"] for s in gb.row_samples(all_rows["engine=physics"])} == {"physics"}


def test_row_seeds_are_disjoint_from_training_seeds():
    seeds = [r.seed for r in gb.ROWS]
    assert len(set(seeds)) == len(seeds) and len({r.number for r in gb.ROWS}) == len(gb.ROWS)
    assert all(is_benchmark_seed(s) and not is_training_seed(s) and s >= TRAIN_SEED_LIMIT for s in seeds)
    assert len({r.key for r in gb.ROWS}) == len(gb.ROWS)
    # every training set the project documents or scripts uses a training seed
    found = []
    for p in project_files("README.md", "data/get_dataset.sh", "docs/*.md"):
        found += [int(m) for m in re.findall(r"--seed[ =](\d+)", p.read_text())]
    assert found and all(is_training_seed(s) for s in found)


def test_report_paths_inside_the_project_are_relative_to_its_root(tmp_path, monkeypatch):
    """The report's command and paths name no machine's prefix, wherever the tool ran from (results/ is shared)."""
    monkeypatch.chdir(tmp_path)  # not the root: paths relative to the working folder would stay absolute
    assert gb.shown(gb.default_cache()) == ".cache/generalization"
    assert gb.shown(ROOT / "checkpoints" / "best_ckpt" / "model.pth") == "checkpoints/best_ckpt/model.pth"
    assert gb.shown(tmp_path / "x.pth") == str(tmp_path / "x.pth")  # outside the project: as given
    assert gb.shown("rel/x.pth") == "rel/x.pth"
    argv = ["--ckpt", str(ROOT / "checkpoints" / "a.pth"), "--loo", f"{ROOT}/l.pth:sensor=time_of_flight",
            "--cache", str(tmp_path)]
    assert gb.command_line(argv) == ("python -m utils.tools.generalization --ckpt checkpoints/a.pth "
                                     f"--loo l.pth:sensor=time_of_flight --cache {tmp_path}")


def test_cached_row_is_reused_and_a_changed_parameter_regenerates(tmp_path):
    row = gb.ROW_BY_KEY["clutter=off"]
    folder, made = gb.ensure_row(row, 2, tmp_path)
    assert made
    stamp = (folder / "meta.json").stat().st_mtime_ns
    folder2, made = gb.ensure_row(row, 2, tmp_path)
    assert folder2 == folder and not made and (folder / "meta.json").stat().st_mtime_ns == stamp
    # another sample count is another set
    _, made = gb.ensure_row(row, 3, tmp_path)
    assert made and len(gb.row_samples(folder)) == 3
    # any stored parameter that differs (here: the generator's code) regenerates it
    rec = json.loads((folder / gb.ROW_FILE).read_text())
    rec["code"] = "something else"
    (folder / gb.ROW_FILE).write_text(json.dumps(rec))
    _, made = gb.ensure_row(row, 3, tmp_path)
    assert made and json.loads((folder / gb.ROW_FILE).read_text()) == gb.row_record(row, 3)
    # an interrupted generation (no meta.json) is not taken for a complete one
    (folder / "meta.json").unlink()
    _, made = gb.ensure_row(row, 3, tmp_path)
    assert made and (folder / "meta.json").is_file()


def test_interrupted_row_is_completed_not_restarted(tmp_path, monkeypatch):
    import data.synthetic.generate as syn

    row = gb.ROW_BY_KEY["clutter=off"]
    real_worker, calls = syn._worker, []

    def dies_on_second(job):
        calls.append(job)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_worker(job)

    monkeypatch.setattr(syn, "_worker", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        gb.ensure_row(row, 3, tmp_path)
    folder = tmp_path / row.slug
    first = folder / "val_dataset" / "image0.tif"
    stamp = first.stat().st_mtime_ns
    assert not (folder / gb.ROW_FILE).exists()
    monkeypatch.setattr(syn, "_worker", real_worker)
    _, made = gb.ensure_row(row, 3, tmp_path)
    assert made and first.stat().st_mtime_ns == stamp and len(gb.row_samples(folder)) == 3
    fresh, _ = gb.ensure_row(row, 3, tmp_path / "fresh")
    assert (fresh / "val_dataset" / "image2.tif").read_bytes() == (folder / "val_dataset" / "image2.tif").read_bytes()


def test_median_and_worst_on_hand_made_numbers():
    nan = float("nan")
    s = gb.column_summary([("a", 80.0, 95.0), ("b", 70.0, 91.0), ("c", 90.0, 85.0), ("d", nan, nan)],
                          [("loo", 60.0, 50.0)])
    assert s["median_recall"] == 80.0 and s["median_precision1"] == 91.0  # medians of 3 values, NaN skipped
    assert s["worst_row"] == "loo" and s["worst_recall"] == 60.0 and s["worst_precision1"] == 50.0
    assert s["targets"]["median_recall"]["met"] and s["targets"]["median_precision1"]["met"]
    assert not s["targets"]["worst_recall"]["met"]
    # an even count: the mean of the two middle values; the targets are inclusive
    s = gb.column_summary([("a", 70.0, 90.0), ("b", 80.0, 100.0), ("c", 65.0, 80.0), ("e", 90.0, 96.0)])
    assert s["median_recall"] == 75.0 and s["median_precision1"] == 93.0
    assert s["worst_row"] == "c" and s["worst_recall"] == 65.0
    assert all(t["met"] for t in s["targets"].values())
    # a tie keeps the first row; the leave-one-out rows do not move the median
    s = gb.column_summary([("x", 50.0, 1.0), ("y", 50.0, 2.0)], [("z", 50.0, 3.0), ("w", 10.0, 0.0)])
    assert s["worst_row"] == "w" and s["median_recall"] == 50.0 and s["median_precision1"] == 1.5
    s = gb.column_summary([("x", 50.0, 1.0), ("y", 50.0, 2.0)])
    assert s["worst_row"] == "x"
    s = gb.column_summary([])
    assert math.isnan(s["median_recall"]) and s["worst_row"] is None
    assert not any(t["met"] for t in s["targets"].values())


def test_benchmark_metrics_equal_main_evaluation(tmp_path, tiny_dataset):
    data = tiny_dataset(1, 4, seed=21)
    ck = tiny_ckpt(tmp_path / "a.pth", 1)
    from utils.training.evaluate import run_evaluation

    losses = {}
    # a column's peaks are main.py's with the same --subpixel, its input main.py's with the same --input_size
    for subpixel, size in ((True, 0), (False, 0), (True, 128)):
        cfg = Config.of(train=False, ckpt=str(ck), data_dir=str(data), subpixel=subpixel, input_size=size or 64)
        ref = run_evaluation(cfg, {"input_size"} if size else set(), show_progress=False)["val"]
        col = gb.load_column("a", str(ck), "auto", "auto", 1, subpixel=subpixel, input_size=size)
        assert col.evaluator.ev.subpixel is subpixel
        assert col.evaluator.cfg.data.input_size == (size or 64) and col.trained_input_size == 64
        got = gb.evaluate_folder(col, data / "val_dataset")
        for k in ("recall", "precision1", "precision2", "precision3", "precision4", "images", "loss"):
            assert got[k] == ref[k] or (math.isnan(got[k]) and math.isnan(ref[k])), k
        losses[size] = got["loss"]
    assert losses[128] != losses[0]  # the network did run at the other size


def test_quick_run_two_columns_loo_real_and_reference(tmp_path, capsys, tiny_dataset):
    a = tiny_ckpt(tmp_path / "old.pth", 1)
    b = tiny_ckpt(tmp_path / "new.pth", 2)
    loo = tiny_ckpt(tmp_path / "loo_tilt.pth", 3)
    default = tiny_dataset(1, 2, seed=22)
    real = tiny_dataset(0, 2, seed=23)
    flat = tmp_path / "flat"
    shutil.copytree(tiny_dataset(0, 2, seed=24) / "val_dataset", flat)
    out, cache = tmp_path / "results", tmp_path / "cache"
    args = ["--ckpt", str(a), "--ckpt", str(b), "--label", "old", "--label", "new", "--quick", "--cache", str(cache),
            "--data_dir", str(default), "--real", str(real), "--real", str(flat),
            "--loo", f"{loo}:tilt=25-40", "--loo_column", "new", "--out", str(out), "--no_progress",
            "--integer", "old", "--input_size", "new=128"]
    assert gb.main(args) == 0
    printed = capsys.readouterr().out
    md = (out / "generalization.md").read_text()
    rep = json.loads((out / "generalization.json").read_text())
    png = cv2.imread(str(out / "generalization.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 300
    assert "| row | seed | images | corners | old: recall / 1-prec (%) | new: recall / 1-prec (%) |" in md
    assert md.split("| row |")[1].split("\n\n")[0] in printed  # the table is printed
    assert [c["label"] for c in rep["checkpoints"]] == ["old", "new"]
    assert [c["peaks"] for c in rep["checkpoints"]] == ["integer", "sub-pixel"]
    assert [(x["peaks"], x["input_size"]) for x in rep["loo"]] == [("sub-pixel", 128)]  # read as its column is
    assert "depth_norm height; integer peaks)" in md and "depth_norm height; sub-pixel peaks)" in md
    # --input_size new=128: that column (and the leave-one-out row it counts) runs at 128, the other at its own 64
    assert [(c["data_config"]["input_size"], c["trained_input_size"]) for c in rep["checkpoints"]] == [(64, 64),
                                                                                                       (128, 64)]
    assert "input 64, channels" in md and "input 128 (trained at 64; --input_size)" in md
    kinds = [r["kind"] for r in rep["rows"]]
    assert kinds == ["generated"] * len(gb.QUICK_ROWS) + ["reference"] * 3 + ["loo"]
    for r in rep["rows"]:
        want = {"new"} if r["kind"] == "loo" else {"old", "new"}
        assert set(r["results"]) == want
        if r["kind"] == "generated":
            assert is_benchmark_seed(r["seed"]) and r["images"] == 3 == r["results"]["old"]["images"]
    assert {r["path"] for r in rep["rows"] if r["kind"] == "reference"} == {
        str(default / "val_dataset"), str(real / "val_dataset"), str(flat)}
    # the leave-one-out row: the given checkpoint on exactly the tilt 25-40 row
    (lr,) = [r for r in rep["rows"] if r["kind"] == "loo"]
    tilt = next(r for r in rep["rows"] if r["key"] == "tilt=25-40")
    assert lr["factor"] == "tilt" and lr["value"] == "25-40" and lr["ckpt"] == str(loo)
    assert lr["path"] == tilt["path"] and lr["seed"] == tilt["seed"]
    direct = gb.evaluate_folder(gb.load_column("x", str(loo), "auto", "auto", 1, input_size=128),  # as "new" is read
                                Path(tilt["path"]) / "val_dataset")
    assert lr["results"]["new"]["loss"] == direct["loss"] != tilt["results"]["new"]["loss"]
    assert all(25 <= s["factors"]["tilt_deg"] <= 40 for s in gb.row_samples(Path(lr["path"])))
    # median over the generated rows, worst with the leave-one-out row, for each column
    for lab in ("old", "new"):
        gen = [(r["title"], r["results"][lab]["recall"], r["results"][lab]["precision1"])
               for r in rep["rows"] if r["kind"] == "generated"]
        extra = [(lr["title"], lr["results"]["new"]["recall"], lr["results"]["new"]["precision1"])] * (lab == "new")
        want = json.loads(json.dumps(gb.column_summary(gen, extra)))
        got = {k: v for k, v in rep["summary"][lab].items() if k != "median_recall_change"}
        assert json.dumps(got, sort_keys=True) == json.dumps(want, sort_keys=True)
    assert "leave-one-out tilt=25-40 (loo_tilt.pth)" in md
    met = ["MET" if rep["summary"][lab]["targets"]["worst_recall"]["met"] else "MISSED" for lab in ("old", "new")]
    assert f"| target: worst recall >= 65% | {met[0]} | {met[1]} |" in md
    # the later column's median change against the first, with its bootstrap interval, on the generated rows
    mc = rep["summary"]["new"]["median_recall_change"]
    assert "median_recall_change" not in rep["summary"]["old"] and mc["against"] == "old"
    med = {lab: rep["summary"][lab]["median_recall"] for lab in ("old", "new")}
    assert mc["change"] == pytest.approx(med["new"] - med["old"])
    gen_rows = [r for r in rep["rows"] if r["kind"] == "generated"]
    assert all(len(r["results"][lab]["image_recall"]) == r["images"] for r in gen_rows for lab in ("old", "new"))
    assert f"| median recall change vs `old` (points; 95% interval, paired bootstrap over each row's images) | - | " \
           f"{mc['change']:+.1f} ({mc['low']:+.1f} to {mc['high']:+.1f}) |" in md
    # a second run generates nothing (and replaces the first's outputs only with --force)
    assert gb.main([*args, "--force"]) == 0
    assert json.loads((out / "generalization.json").read_text())["rows_generated_now"] == 0


def _error(args: list[str], capsys) -> str:
    rc = gb.main(args)
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    return lines[0]


def test_bad_input_gives_one_line_errors(tmp_path, capsys, tiny_dataset):
    ck = tiny_ckpt(tmp_path / "a.pth", 1)
    base = ["--quick", "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"), "--no_progress"]
    missing = tmp_path / "nope.pth"
    assert f"{missing}: checkpoint not found" in _error(["--ckpt", str(missing), *base], capsys)
    assert "not found" in _error(["--ckpt", str(ck), "--loo", f"{missing}:sensor=time_of_flight", *base], capsys)
    for bad in ("nocolon", f"{ck}:sensor", f"{ck}:=x", ":sensor=time_of_flight"):
        assert "expected CKPT:FACTOR=VALUE" in _error(["--ckpt", str(ck), "--loo", bad, *base], capsys)
    msg = _error(["--ckpt", str(ck), "--loo", f"{ck}:colour=red", *base], capsys)
    assert "unknown factor 'colour'" in msg and "sensor" in msg
    msg = _error(["--ckpt", str(ck), "--loo", f"{ck}:sensor=lidar", *base], capsys)
    assert "time_of_flight" in msg
    assert "label" in _error(["--ckpt", str(ck), "--label", "a", "--label", "b", *base], capsys)
    assert "--integer 'b': not one of the labels (a)" in _error(["--ckpt", str(ck), "--label", "a", "--integer", "b",
                                                                  *base], capsys)
    for spec, want in (("b=128", "'b' is not one of the labels (a)"), ("128", "expected LABEL=SIZE"),
                       ("a=32", "the size must be an integer of at least 64"), ("a=big", "the size must be")):
        assert f"--input_size {spec!r}: {want}" in _error(["--ckpt", str(ck), "--label", "a", "--input_size", spec,
                                                            *base], capsys)
    assert "--input_size 'a=320': 'a' was given a size already (128)" in _error(
        ["--ckpt", str(ck), "--label", "a", "--input_size", "a=128", "--input_size", "a=320", *base], capsys)
    assert "folder not found" in _error(["--ckpt", str(ck), "--real", str(tmp_path / "none"), *base], capsys)
    trunc = tmp_path / "trunc.pth"
    trunc.write_bytes(ck.read_bytes()[:3000])
    assert str(trunc) in _error(["--ckpt", str(trunc), *base], capsys)
    # a broken file of a --real folder fails before the generated rows, not after them
    broken = tiny_dataset(0, 3, seed=25) / "val_dataset"
    tif = sorted(broken.glob("image*.tif"))[1]
    tif.write_bytes(tif.read_bytes()[:500])
    assert str(tif) in _error(["--ckpt", str(ck), "--real", str(broken), *base], capsys)
    assert not (tmp_path / "c").exists()  # nothing generated before the input was checked
    # an earlier run's outputs are kept unless --force (checked before any work)
    done = tmp_path / "done"
    done.mkdir()
    (done / "generalization.json").write_text("{}")
    msg = _error(["--ckpt", str(ck), "--quick", "--cache", str(tmp_path / "c"), "--out", str(done), "--no_progress"],
                 capsys)
    assert msg == (f"error: {done / 'generalization.json'}: an earlier run's output is there; pass --force to replace "
                   f"it, or choose another --out")
    assert (done / "generalization.json").read_text() == "{}" and not (tmp_path / "c").exists()


def test_loo_spec_parsing():
    ck, row = gb.parse_loo("runs/x:y/model.pth:height=1.4-2")  # the last ':' splits; 1.4-2 names 1.4-2.0
    assert ck == "runs/x:y/model.pth" and row.key == "height=1.4-2.0"
    assert gb.parse_loo("m.pth:sensor=time_of_flight")[1].seed == gb.ROW_BY_KEY["sensor=time_of_flight"].seed


def test_training_data_checks(tmp_path):
    data = tmp_path / "train"
    data.mkdir()
    samples = [{"index": 0, "factors": {"sensor": "time_of_flight"}}, {"index": 1, "factors": {"sensor": "x"}}]
    (data / "meta.json").write_text(json.dumps({"seed": 900013, "split": {"train": [0, 1], "val": []},
                                                "samples": samples}))
    ck = {"config": {"data_dir": str(data)}}
    warns = gb.checkpoint_warnings("m.pth", ck, gb.ROW_BY_KEY["sensor=time_of_flight"])
    assert any("benchmark seed" in w for w in warns) and any("not a leave-one-out" in w for w in warns)
    assert gb.checkpoint_warnings("m.pth", {"config": {"data_dir": str(tmp_path / "gone")}}) == []


def test_factors_of_a_report_profile_sample():
    # optical axis 15 deg from straight down: the rotation's third row is (-sin 15, 0, -cos 15)
    cam = {"centre": [0.1, 0.0, 1.62], "rot": [[0.965926, 0, -0.258819], [0, -1, 0], [-0.258819, 0, -0.965926]]}
    f = gb.sample_factors({"camera": cam, "towel": {"length": 0.48}}, {"engine": "procedural"})
    assert f["tilt_deg"] == pytest.approx(15.0, abs=1e-3)
    assert f == {**f, "sensor": "structured_light", "engine": "procedural", "height": 1.62, "size": 0.48,
                 "clutter": False}
    assert gb.sample_factors({"factors": {"sensor": "x"}}) == {"sensor": "x"}  # recorded ones win
    assert gb.sample_factors({"camera": {"cx": 1}, "towel": {}}) is None


def test_training_data_checks_follow_a_mix_to_its_sources(tmp_path):
    """Models are trained on data.synthetic.mix folders (mix.json, no meta.json): each source is checked."""
    from data.synthetic.mix import mix

    def source(name, samples, params=None, meta=True):
        d = tmp_path / name
        for split in ("train_dataset", "val_dataset"):
            (d / split).mkdir(parents=True)
        (d / "train_dataset" / "image0.csv").write_text("red,1,1\n")
        if meta:
            (d / "meta.json").write_text(json.dumps({"seed": 7, "params": params or {}, "samples": samples,
                                                     "split": {"train": [0], "val": [1]}}))
        return d

    tof = {"factors": {"sensor": "time_of_flight", "height": 1.0}}
    wide = source("wide", [{"index": 0, "factors": {"sensor": "active_stereo", "height": 1.0}}, {"index": 1, **tof}])
    # a report-profile sample records its camera and towel, not factors: 1.57 m high, 4.7 deg of tilt
    cam = {"centre": [0.0, 0.0, 1.5746], "rot": [[1, 0, 0], [0, -1, 0], [-0.0796, -0.0168, -0.9967]]}
    report = source("report", [{"index": 0, "camera": cam, "towel": {"length": 0.5}}], {"engine": "physics"})
    data = tmp_path / "mix"
    mix(data, [wide, report], [wide])
    ck = {"config": {"data_dir": str(data)}}
    row = gb.ROW_BY_KEY
    assert gb.checkpoint_warnings("m.pth", ck, row["sensor=time_of_flight"]) == []  # its ToF sample is in val
    for key, src in (("sensor=active_stereo", wide), ("sensor=structured_light", report), ("height=1.4-2.0", report),
                     ("engine=physics", report), ("tilt=0-10", report)):
        warns = gb.checkpoint_warnings("m.pth", ck, row[key])
        assert len(warns) == 1 and f"source {src}: 1 of its training samples have {key}" in warns[0], (key, warns)
    warns = gb.checkpoint_warnings("m.pth", ck, row["height=0.6-1.0"])  # the wide training sample, 1.0 m
    assert len(warns) == 1 and f"source {wide}: 1 of" in warns[0]
    for key in ("tilt=10-25", "clutter=on", "engine=procedural", "size=0.9-1.4"):
        assert gb.checkpoint_warnings("m.pth", ck, row[key]) == [], key
    bare = source("bare", [], meta=False)
    mix(tmp_path / "mix2", [wide, bare], [wide])
    ck2 = {"config": {"data_dir": str(tmp_path / "mix2")}}
    warns = gb.checkpoint_warnings("m.pth", ck2, row["sensor=time_of_flight"])
    assert warns == [f"m.pth: training source {bare} has no meta.json: its seed and whether it holds "
                     "sensor=time_of_flight samples unchecked"]
    assert gb.checkpoint_warnings("m.pth", ck2) == [f"m.pth: training source {bare} has no meta.json: its seed "
                                                    "unchecked"]
    mix(tmp_path / "mix3", [data, wide], [wide])  # a mix of a mix: followed to the sources
    warns = gb.checkpoint_warnings("m.pth", {"config": {"data_dir": str(tmp_path / "mix3")}}, row["height=1.4-2.0"])
    assert warns == [f"m.pth: training source {report}: 1 of its training samples have height=1.4-2.0: not a "
                     "leave-one-out model"]


def test_the_generator_code_hash_reads_files_that_exist():
    """A renamed generator module must not drop out of the hash silently (it would then miss code changes)."""
    missing = [n for n in gb.GENERATOR_SOURCES if not (ROOT / "data" / n).is_file()]
    assert missing == []
