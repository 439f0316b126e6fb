"""Synthetic towel dataset in the report's layout (the project's default dataset).

``python -m data.synthetic --out DIR`` writes ``DIR/train_dataset/`` and
``DIR/val_dataset/`` (``imageN.tif`` depth, ``imageN.png`` RGB, ``imageN.csv``
labels) and ``DIR/meta.json``. Every sample draws its randomness from
``(seed, index, attempt)`` alone, so the files do not depend on ``--workers``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from data.files.crop import DEFAULT_CROP, FRAME_SHAPE
from data.files.errors import UserError
from data.files.images import write_depth_tif, write_rgb_png
from data.files.labels import COLORS, write_corners_csv
from data.synthetic.cloth import Cloth, place
from data.synthetic.common import _low_sat_colour, corner_records, labels_from_render, round_floats, sample_sidecar
from data.synthetic.render import Camera, render, shade_rgb
from data.synthetic.sensor import SensorParams, apply_sensor, still_scene

GENERATOR_VERSION = "1.2"  # 1.1: triangular RGB noise (depth and labels as in 1.0); 1.2: the same bytes on every
# CPU (physics input on a 1 nm grid, projections without BLAS, a fixed-order lateral blur): all files change a little
STATE_DIR = ".synthetic"  # run parameters, per-sample records and partial files, for --resume
FRAMES_DIR = "frames"  # with --frames N: the still scenes' frames 1..N-1 (imageK_01.tif ..), beside the splits


@dataclass
class GenParams:
    """Every parameter of the generator (all saved in meta.json)."""

    num: int = 400
    seed: int = 0
    engine: str = "physics"
    val_fraction: float = 0.22
    depth_format: str = "uint16"
    min_tape_px: int = 6
    fx: float = 570.0
    fy: float = 570.0
    cam_height: float = 1.60  # nominal camera height above the table, metres
    height_jitter: float = 0.03  # uniform +- metres
    tilt_deg: float = 2.5  # sd of the camera tilt about each image axis
    length_range: tuple[float, float] = (0.45, 0.55)  # towel's long side, metres
    width_range: tuple[float, float] = (0.31, 0.39)  # towel's short side, metres
    tape_range: tuple[float, float] = (0.02, 0.03)  # tape side, metres
    yaw_sd_deg: float = 6.0  # towels lie roughly along the image rows, long side across
    # where the towel's centre lands, as a fraction of the crop (rows, cols)
    centre_box: tuple[float, float, float, float] = (0.36, 0.64, 0.30, 0.70)
    state_mix: dict = field(default_factory=lambda: {"flat": 0.08, "fold1": 0.35, "fold2": 0.12,
                                                     "crumple": 0.45})
    physics_spacing: float = 0.02  # physics mesh spacing, metres
    physics_timestep: float = 0.02
    procedural_spacing: float = 0.01
    max_attempts: int = 30
    # chance that a corner's tape wraps round onto the back face (else top face only);
    # calibrates how often a flipped corner still counts as visible
    tape_back_prob: float = 0.5
    # "report": the calibrated profile above (the report's camera, sensor and towel); "wide": every factor
    # drawn per sample from data.synthetic.wide.WideParams, with the overrides in ``wide``
    profile: str = "report"
    wide: dict = field(default_factory=dict)
    # frames of each still scene: the sample's depth, then FRAMES_DIR/imageN_01.tif.. with the part of the
    # sensor's error that changes from frame to frame drawn anew (sensor.still_scene); the sample is the same
    frames: int = 1

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["frames"] == 1:  # the records of every single-frame dataset made before the field existed still match
            del d["frames"]
        return d


def _split(params: GenParams) -> tuple[list[int], list[int]]:
    """Train and validation indices: a seeded random split of 0..num-1."""
    n_val = int(round(params.num * params.val_fraction))
    perm = np.random.default_rng([params.seed, 1_000_003]).permutation(params.num)
    val = sorted(int(i) for i in perm[:n_val])
    train = sorted(int(i) for i in perm[n_val:])
    return train, val


def _make_cloth(params: GenParams, kind: str, length: float, width: float, tape: float,
                rng: np.random.Generator) -> Cloth:
    if params.engine == "procedural":
        from data.synthetic.procedural import make_state

        return make_state(kind, length, width, tape, rng, params.procedural_spacing)
    if params.engine == "physics":
        from data.synthetic.physics import make_state as make_physics

        return make_physics(kind, length, width, tape, rng, params.physics_spacing, params.physics_timestep)
    raise ValueError(f"unknown engine {params.engine!r}; expected physics or procedural")


def generate_sample(params: GenParams, index: int) -> tuple[dict, dict]:
    """Make sample ``index``: arrays (depth, rgb, labels, and the ideal render) and its meta record."""
    for attempt in range(params.max_attempts):
        rng = np.random.default_rng([params.seed, index, attempt])
        arrays, meta = _attempt(params, index, attempt, rng)
        if np.isfinite(arrays["labels"][:, 0]).any():
            return arrays, meta
    # all attempts hid every corner: keep the last (labels all 0,0) rather than fail the run
    return arrays, meta


def _attempt(params: GenParams, index: int, attempt: int, rng: np.random.Generator) -> tuple[dict, dict]:
    if params.profile == "wide":
        from data.synthetic.wide import attempt_wide

        return attempt_wide(params, index, attempt, rng)
    if params.profile != "report":
        raise ValueError(f"unknown profile {params.profile!r}; expected report or wide")
    kinds = list(params.state_mix)
    probs = np.array([params.state_mix[k] for k in kinds], float)
    kind = str(rng.choice(kinds, p=probs / probs.sum()))
    length = float(rng.uniform(*params.length_range))
    width = float(rng.uniform(*params.width_range))
    tape = float(rng.uniform(*params.tape_range))
    # the camera first, then the towel placed where it projects into the crop
    height = params.cam_height + rng.uniform(-params.height_jitter, params.height_jitter)
    tilt = np.radians(rng.normal(0, params.tilt_deg, 2))
    cam = Camera.looking_down(params.fx, params.fy, np.array([0.0, 0.0, height]), float(tilt[0]), float(tilt[1]))
    cb = params.centre_box
    crop = DEFAULT_CROP
    target_r = crop.top + crop.height * rng.uniform(cb[0], cb[1])
    target_c = crop.left + crop.width * rng.uniform(cb[2], cb[3])
    ray = np.array([(target_c - cam.cx) / cam.fx, (target_r - cam.cy) / cam.fy, 1.0]) @ cam.rot
    centre_xy = cam.centre[:2] + ray[:2] * (-cam.centre[2] / ray[2])
    yaw = float(np.radians(rng.normal(0, params.yaw_sd_deg)) + math.pi * rng.integers(0, 2))
    cloth = _make_cloth(params, kind, length, width, tape, rng)
    cloth.verts = place(cloth.verts, yaw, (float(centre_xy[0]), float(centre_xy[1])))
    cloth.tape_back = tuple(bool(b) for b in rng.uniform(size=4) < params.tape_back_prob)

    rend = render(cloth, cam)
    depth, still = still_scene(lambda r, fr: apply_sensor(rend.depth, params.fx, r, SensorParams(), fr), rng,
                               params.frames, (params.seed, index, attempt))
    towel_rgb = _low_sat_colour(rng, (0, 360), (0.0, 0.22), (0.55, 0.95))
    table_rgb = _low_sat_colour(rng, (15, 45), (0.05, 0.3), (0.3, 0.7))
    light = np.array([rng.normal(0, 0.35), rng.normal(0, 0.35), 1.0])
    light /= np.linalg.norm(light)
    ambient = float(rng.uniform(0.3, 0.5))
    rgb = shade_rgb(rend, towel_rgb, table_rgb, light, ambient, rng, float(rng.uniform(1.5, 4.0)))
    labels, counts = labels_from_render(rend.tape, params.min_tape_px)
    meta = {
        "index": index,
        "attempt": attempt,
        "state": round_floats(cloth.info),
        "towel": {"length": round(length, 6), "width": round(width, 6), "tape": round(tape, 6),
                  "grid": list(cloth.grid), "yaw": round(yaw, 6), "tape_back": list(cloth.tape_back),
                  "centre_xy": [round(float(v), 6) for v in centre_xy]},
        "camera": cam.to_dict(),
        "colours": {"towel": np.round(towel_rgb, 3).tolist(), "table": np.round(table_rgb, 3).tolist(),
                    "light": np.round(light, 6).tolist(), "ambient": round(ambient, 6)},
        "corners": corner_records(cloth, cam, rend, labels, counts),
    }
    return {"depth": depth, "frames": still, "rgb": rgb, "labels": labels, "render": rend, "cloth": cloth,
            "camera": cam}, meta


# --- writing ------------------------------------------------------------------
def _write_sample(out: Path, split: str, index: int, params: GenParams) -> dict:
    """Generate and write one sample; files go to a partial folder and are renamed in (CSV last)."""
    arrays, meta = generate_sample(params, index)
    meta["split"] = split
    part = out / STATE_DIR / "partial"
    name = f"image{index}"
    # no fsync per file (a third of the writing time); generate() syncs once before meta.json
    write_depth_tif(part / f"{name}.tif", arrays["depth"], params.depth_format, durable=False)
    write_rgb_png(part / f"{name}.png", arrays["rgb"], compress_level=1, fast=True, durable=False)
    write_corners_csv(part / f"{name}.csv", arrays["labels"], durable=False)
    (part / f"{name}.json").write_text(json.dumps(sample_sidecar(meta["corners"]), indent=1) + "\n")
    if arrays.get("frames"):  # the still scene's later frames, in before the CSV that completes the sample
        (out / FRAMES_DIR).mkdir(exist_ok=True)
        for k, d in enumerate(arrays["frames"], start=1):
            write_depth_tif(part / f"{name}_{k:02d}.tif", d, params.depth_format, durable=False)
            os.replace(part / f"{name}_{k:02d}.tif", out / FRAMES_DIR / f"{name}_{k:02d}.tif")
    dest = out / f"{split}_dataset"
    for ext in (".tif", ".png", ".json", ".csv"):  # the CSV last: it makes the sample
        os.replace(part / f"{name}{ext}", dest / f"{name}{ext}")
    # the record is the sample's commit mark for --resume
    rec = json.dumps(meta, sort_keys=True).encode()
    tmp = out / STATE_DIR / "samples" / f".{name}.json.tmp{os.getpid()}"
    tmp.write_bytes(rec)
    os.replace(tmp, out / STATE_DIR / "samples" / f"{name}.json")
    return meta


def _worker(job: tuple[str, str, int, dict]) -> int:
    out, split, index, pdict = job
    params = GenParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in pdict.items()})
    _write_sample(Path(out), split, index, params)
    return index


def _sample_done(out: Path, split: str, index: int) -> bool:
    name = f"image{index}"
    if not (out / STATE_DIR / "samples" / f"{name}.json").is_file():
        return False
    # files are renamed in without an fsync each: after a power cut one may be there but empty
    files = [out / f"{split}_dataset" / f"{name}{ext}" for ext in (".tif", ".png", ".csv")]
    return all(f.is_file() and f.stat().st_size > 0 for f in files)


def _existing(out: Path) -> list[Path]:
    found = []
    for sub in ("train_dataset", "val_dataset"):
        p = out / sub
        if p.is_dir() and any(p.iterdir()):
            found.append(p)
    for f in ("meta.json", STATE_DIR, FRAMES_DIR):
        if (out / f).exists():
            found.append(out / f)
    return found


def _finished_meta(out: Path) -> dict | None:
    """The meta.json of a dataset this generator finished in ``out``, or None."""
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("generator") == "data.synthetic.generate" else None


def generate(out: Path, params: GenParams, workers: int = 1, force: bool = False, resume: bool = False,
             progress: bool = True) -> dict:
    """Write the dataset to ``out``; returns the meta dictionary (also written as meta.json)."""
    out = Path(out)
    pdict = json.loads(json.dumps(params.to_dict()))
    state = out / STATE_DIR
    existing = _existing(out)
    if resume:
        run_file = state / "run.json"
        if run_file.is_file():
            old = json.loads(run_file.read_text())
            if old != pdict:
                raise UserError(f"{out} holds a run with other parameters; "
                                f"rerun with the same flags or use --force")
        elif existing:
            meta = _finished_meta(out)
            if meta is not None and meta.get("params") == pdict:
                print(f"{out}: already complete ({params.num} samples with these parameters); nothing to do",
                      file=sys.stderr)
                return meta
            what = ("a finished dataset made with other parameters" if meta is not None
                    else "a dataset that this generator's --resume did not start")
            raise UserError(f"{out} holds {what}; rerun with its flags, or use --force to replace it")
    elif existing:
        if not force:
            raise UserError(f"{out} already holds a dataset ({', '.join(str(p) for p in existing)}); "
                            f"use --force to replace it or --resume to complete it")
        for p in existing:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    for sub in ("train_dataset", "val_dataset", f"{STATE_DIR}/samples", f"{STATE_DIR}/partial"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (state / "run.json").write_text(json.dumps(pdict, sort_keys=True))
    train, val = _split(params)
    jobs = [(str(out), "val" if i in set(val) else "train", i, pdict) for i in range(params.num)]
    todo = [j for j in jobs if not (resume and _sample_done(out, j[1], j[2]))]
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=f"synthetic ({params.engine})",
               unit="sample", disable=not progress)
    try:
        if workers <= 1:
            for j in todo:
                _worker(j)
                bar.update(1)
        else:
            import multiprocessing as mp

            # spawn, not fork: a forked child inherits locks of the parent's OpenCV/OpenMP thread pools and can hang
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
                for _ in pool.imap_unordered(_worker, todo, chunksize=1):
                    bar.update(1)
    finally:
        bar.close()  # before an interrupt's message
    elapsed = time.perf_counter() - t0
    os.sync()  # the samples were written without a per-file fsync (os.sync cannot report errors; rename did)
    samples = [json.loads((state / "samples" / f"image{i}.json").read_text()) for i in range(params.num)]
    from data.files.layout import dataset_fingerprint

    fingerprint = dataset_fingerprint(out)  # SHA-256 over the sample files, in the order data/files/layout.py defines
    meta = {"generator": "data.synthetic.generate", "version": GENERATOR_VERSION, "seed": params.seed,
            "params": pdict, "sensor": SensorParams().to_dict(), "frame_shape": list(FRAME_SHAPE),
            "crop": str(DEFAULT_CROP), "colors": list(COLORS), "split": {"train": train, "val": val},
            "samples": samples, "fingerprint": fingerprint}
    tmp = out / ".meta.json.tmp"
    tmp.write_text(json.dumps(meta, sort_keys=True, indent=1) + "\n")
    os.replace(tmp, out / "meta.json")
    shutil.rmtree(state)
    rate = len(todo) / elapsed if elapsed > 0 else float("inf")
    if progress:
        print(f"wrote {len(train)} train + {len(val)} val samples to {out} "
              f"({len(todo)} generated in {elapsed:.1f} s, {rate:.2f} samples/s)")
        print(f"dataset fingerprint (SHA-256): {fingerprint}")
    return meta


def _init_worker() -> None:
    # Ctrl-C reaches the whole process group: the parent stops the pool and reports; workers stay quiet
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # one thread per process: the 2 cores are shared and the workers already fill them
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        from data.files.opencv import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a hard dependency elsewhere
        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m data.synthetic", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output folder (gets train_dataset/, val_dataset/)")
    ap.add_argument("--num", type=int, default=400, help="number of samples (default 400: 312 train / 88 val)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1, help="processes (output does not depend on it)")
    ap.add_argument("--engine", choices=("physics", "procedural"), default="physics")
    ap.add_argument("--profile", choices=("report", "wide"), default="report",
                    help="report: the calibrated camera/sensor/towel of the report; wide: camera height, tilt, "
                         "intrinsics, sensor family, towel and scene drawn per sample (docs/synthetic.md)")
    ap.add_argument("--wide", action="append", default=[], metavar="KEY=JSON",
                    help="override one wide-profile range, e.g. --wide 'height_range=[0.6,1.0]' or "
                         "--wide 'sensor_mix={\"time_of_flight\":1}' (repeatable)")
    ap.add_argument("--val_fraction", type=float, default=0.22)
    ap.add_argument("--depth_format", choices=("uint16", "float"), default="uint16",
                    help="uint16 millimetres with 0 = none, or float32 metres with NaN = none")
    ap.add_argument("--frames", type=int, default=1,
                    help="frames of each still scene: N - 1 more depth frames per sample in OUT/frames/, the "
                         "sensor's frame-to-frame noise drawn anew (for averaging; the samples stay the same)")
    ap.add_argument("--min_tape_px", type=int, default=6, help="tape pixels seen in the crop to call a corner visible")
    ap.add_argument("--cam_height", type=float, default=GenParams.cam_height)
    ap.add_argument("--physics_timestep", type=float, default=GenParams.physics_timestep,
                    help="MuJoCo timestep, s (0.01 is smoother, about twice as slow)")
    ap.add_argument("--fx", type=float, default=570.0)
    ap.add_argument("--fy", type=float, default=570.0)
    ap.add_argument("--force", action="store_true", help="replace an existing dataset in --out")
    ap.add_argument("--resume", action="store_true", help="complete an interrupted run with the same flags")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.num < 1 or not (0 <= a.val_fraction < 1) or a.workers < 1 or a.frames < 1:
        ap.error("--num, --workers and --frames must be >= 1 and --val_fraction in [0, 1)")
    if a.engine == "physics":
        try:
            import mujoco  # noqa: F401
        except ImportError:
            ap.error("the physics engine needs the 'mujoco' package (pip install mujoco); "
                     "or use --engine procedural")
    wide = {}
    for item in a.wide:
        key, sep, val = item.partition("=")
        try:
            if not sep:
                raise ValueError("expected KEY=JSON")
            wide[key.strip()] = json.loads(val)
        except ValueError as e:
            ap.error(f"--wide {item!r}: {e}")
    if wide and a.profile != "wide":
        ap.error("--wide needs --profile wide")
    try:
        from data.synthetic.wide import WideParams

        WideParams.from_overrides(wide)
    except (ValueError, TypeError) as e:
        ap.error(f"--wide: {e}")
    params = GenParams(num=a.num, seed=a.seed, engine=a.engine, val_fraction=a.val_fraction,
                       depth_format=a.depth_format, min_tape_px=a.min_tape_px, fx=a.fx, fy=a.fy,
                       cam_height=a.cam_height, physics_timestep=a.physics_timestep, profile=a.profile, wide=wide,
                       frames=a.frames)
    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    # SIGTERM (kill, systemd, a batch system) stops like Ctrl-C: the finished samples are kept for --resume
    old = signal.signal(signal.SIGTERM, stop) if threading.current_thread() is threading.main_thread() else None
    try:
        generate(a.out, params, workers=a.workers, force=a.force, resume=a.resume, progress=not a.quiet)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        done = len(list((Path(a.out) / STATE_DIR / "samples").glob("image*.json")))
        again = " ".join(arg for arg in (argv if argv is not None else sys.argv[1:]) if arg not in ("--force",))
        print(f"\ninterrupted: {done} of {a.num} samples are finished and kept; complete them with "
              f"`python -m data.synthetic {again}{'' if a.resume else ' --resume'}`", file=sys.stderr)
        return 130
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    return 0


if __name__ == "__main__":
    sys.exit(main())
