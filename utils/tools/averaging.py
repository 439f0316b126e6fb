"""What averaging a still scene's frames buys: benchmark rows scored on the median of N frames.

``python -m utils.tools.averaging [--ckpt CKPT] [--rows sensor=active_stereo,height=1.4-2.0] [--frames 1,4,16]
[--num 100] [--out results/averaging]``

Each row is generated as the benchmark generates it (same seed, same samples) with ``max(--frames)`` frames of
every still scene (``data.synthetic --frames``: the part of the sensor's error that changes from frame to frame
drawn anew). For each N the detector is scored on the per-pixel median of the first N frames, computed by
:func:`utils.live.average.valid_median`, the function ``realtime.py --average N`` runs; N = 1 is the benchmark's
own row. Writes ``OUT/averaging.md`` and ``OUT/averaging.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from utils.checkpoint import CheckpointError
from utils.tools.campaign import shown

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CKPT = ROOT / "checkpoints" / "best_ckpt" / "model.pth"
DEFAULT_WORK = ROOT / ".cache" / "averaging"
DEFAULT_OUT = ROOT / "results" / "averaging"
DEFAULT_ROWS = "sensor=active_stereo,height=1.4-2.0"  # the noisiest sensor and the far camera (docs/results.md)


def averaged_folder(row_folder: Path, n: int, out: Path) -> Path:
    """``out`` as a copy of the row with each sample's depth replaced by the median of its first ``n`` frames."""
    from data.files.images import depth_to_metres, read_raw_array, write_depth_tif
    from data.synthetic.generate import FRAMES_DIR
    from utils.live.average import valid_median

    src = row_folder / "val_dataset"
    dst = out / "val_dataset"
    done = out / ".complete"
    if done.is_file() and done.read_text() == str(n):
        return out
    if out.exists():
        shutil.rmtree(out)
    dst.mkdir(parents=True)
    shutil.copy2(row_folder / "meta.json", out / "meta.json")
    for csv in sorted(src.glob("image*.csv")):
        name = csv.stem
        frames = [src / f"{name}.tif"] + [row_folder / FRAMES_DIR / f"{name}_{k:02d}.tif" for k in range(1, n)]
        missing = [f for f in frames if not f.is_file()]
        if missing:
            raise DatasetError(f"{missing[0]}: frame missing; generate the row with --frames {n} or more")
        depths = []
        for f in frames:
            d = depth_to_metres(read_raw_array(f), f).astype(np.float32)
            depths.append(np.where(d > 0, d, np.nan))
        write_depth_tif(dst / f"{name}.tif", np.nan_to_num(valid_median(depths), nan=0.0), fmt="float",
                        durable=False)
        for suf in (".png", ".csv"):
            shutil.copy2(src / f"{name}{suf}", dst / f"{name}{suf}")
    atomic_write_bytes(done, str(n).encode())
    return out


def _f(v) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.1f}"


def write_results(out: Path, res: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "averaging.json", (json.dumps(res, indent=1) + "\n").encode())
    lines = ["| row | frames averaged | images | recall | 1-precision | recall change from 1 frame |",
             "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        base = next(x for x in r["scores"] if x["frames"] == 1)["recall"] if any(
            x["frames"] == 1 for x in r["scores"]) else float("nan")
        for x in r["scores"]:
            lines.append(f"| {r['title']} | {x['frames']} | {x['images']} | {_f(x['recall'])} | "
                         f"{_f(x['precision1'])} | {'+' if x['recall'] - base >= 0 else ''}{_f(x['recall'] - base)} |")
    md = (f"# Averaging a still scene\n\n`{res['command']}`\n\n`{res['ckpt']}` scored on the per-pixel median of "
          f"the first N frames of each still scene (`utils.live.average.valid_median`, what `realtime.py --average "
          f"N` runs), {res['num']} scenes per row generated with the benchmark's seeds; N = 1 is the benchmark's "
          f"row itself. Machine: {res['machine']}.\n\n" + "\n".join(lines) + "\n")
    atomic_write_bytes(out / "averaging.md", md.encode())


def main(argv: list[str] | None = None) -> int:
    from utils.tools import generalization as gb

    ap = argparse.ArgumentParser(prog="python -m utils.tools.averaging", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", default=str(DEFAULT_CKPT))
    ap.add_argument("--rows", default=DEFAULT_ROWS, help="benchmark row keys, comma-separated")
    ap.add_argument("--frames", default="1,4,16", help="frames averaged, comma-separated")
    ap.add_argument("--num", type=int, default=gb.DEFAULT_NUM, help="scenes per row")
    ap.add_argument("--workers", type=int, default=1, help="processes generating a row")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--work", default=str(DEFAULT_WORK), help="generated frames and averaged rows")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder of averaging.md and averaging.json")
    args = ap.parse_args(argv)
    try:
        keys = [k.strip() for k in args.rows.split(",") if k.strip()]
        if unknown := [k for k in keys if k not in gb.ROW_BY_KEY]:
            raise UserError(f"--rows {','.join(unknown)}: no such benchmark row (there are {', '.join(gb.ROW_BY_KEY)})")
        try:
            ns = sorted({int(v) for v in args.frames.split(",") if v.strip()})
        except ValueError:
            raise UserError(f"--frames {args.frames!r}: frame counts, e.g. 1,4,16") from None
        if not ns or ns[0] < 1 or args.num < 1:
            raise UserError("--frames and --num must be positive")
        from utils.tools.campaign import cpu_flags, machine

        col = gb.load_column("averaging", args.ckpt, "cpu", args.precision, 4)
        work = Path(args.work)
        res = {"command": "python -m utils.tools.averaging " + " ".join(argv if argv is not None else sys.argv[1:]),
               "ckpt": shown(args.ckpt), "num": args.num, "machine": f"{machine()}, {cpu_flags()}", "rows": []}
        for key in keys:
            row = gb.ROW_BY_KEY[key]
            folder, _ = gb.ensure_row(row, args.num, work / "frames", workers=args.workers, frames=max(ns))
            names, _ = gb.row_selection(row, folder)
            scores = []
            for n in ns:
                f = folder if n == 1 else averaged_folder(folder, n, work / "averaged" / f"{row.slug}_n{n}")
                r = gb.evaluate_folder(col, f / "val_dataset", names=names)
                scores.append({"frames": n, "recall": r["recall"], "precision1": r["precision1"],
                               "images": r["images"]})
                print(f"averaging: {key} N={n}: recall {r['recall']:.1f} 1-precision {r['precision1']:.1f} "
                      f"({r['images']} images)", flush=True)
            res["rows"].append({"key": key, "title": row.title, "scores": scores})
            write_results(Path(args.out), res)
        print(f"wrote {shown(Path(args.out) / 'averaging.md')}")
    except (UserError, DatasetError, CheckpointError, OSError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
