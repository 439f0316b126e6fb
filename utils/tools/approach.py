"""How well the approach directions read: the median angle error per benchmark row and on the default split.

``python -m utils.tools.approach [--ckpt CKPT] [--num 30] [--cache DIR] [--out results/approach]``

Each benchmark row is generated (or reused from ``--cache``) with its benchmark seed; its sidecars give every
corner's true outward bisector (data/synthetic/approach.py). The checkpoint is evaluated as ``main.py --train
False`` does, and the approach estimated at each matched peak (utils/heatmaps/approach.py) is compared with the
truth. Writes ``OUT/approach.md`` and ``OUT/approach.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from utils.checkpoint import CheckpointError
from utils.metrics.calibration import approach_summary
from utils.tools.campaign import shown

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CACHE = ROOT / ".cache" / "adapt" / "bench"  # the rows utils.tools.adapt and calibrate use
DEFAULT_OUT = ROOT / "results" / "approach"


def row_figures(evaluator, folder: Path, names: list[str] | None, move_peaks: bool = True) -> dict:
    from utils.tools.generalization import run_folder

    res = run_folder(evaluator, folder, names, move_peaks=move_peaks)
    return {**approach_summary(res.approach_errors, res.approach_offsets), "recall": res.summary["recall"],
            "precision1": res.summary["precision1"], "images": res.summary["images"]}


def tape_rows():
    """Rows labelled with other tapes than the training data's 20-30 mm (a fixed fx, the one ``--fx`` assumes):
    what the peaks' offset from such labels is, and what declaring the tape size gives."""
    from data.files.camera import XTION_INTRINSICS
    from utils.tools.generalization import Row

    fx = [XTION_INTRINSICS[0]] * 2
    return [Row(911, "tape", "8-12mm", "tapes 8-12 mm", (("tape_range", [0.008, 0.012]), ("fx_range", fx))),
            Row(912, "tape", "35-45mm", "tapes 35-45 mm", (("tape_range", [0.035, 0.045]), ("fx_range", fx)))]


def tape_figures(evaluator, folder: Path) -> dict:
    """A tape row scored twice: the peaks where the checkpoint puts them, and moved for the row's declared tape
    (its meta.json's tape_range)."""
    return {"as_found": row_figures(evaluator, folder, None, move_peaks=False),
            "declared": row_figures(evaluator, folder, None)}


def main(argv: list[str] | None = None) -> int:
    from utils.tools import generalization as gb

    ap = argparse.ArgumentParser(prog="python -m utils.tools.approach", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "best_ckpt" / "model.pth"))
    ap.add_argument("--num", type=int, default=30, help="frames per benchmark row")
    ap.add_argument("--rows", default="", help="benchmark row keys, comma-separated (default: all)")
    ap.add_argument("--cache", default=str(DEFAULT_CACHE), help="folder of the generated rows")
    ap.add_argument("--data_dir", default=str(ROOT / "data"), help="default dataset: its val split too")
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--tape_num", type=int, default=100, help="frames per tape row (0: none)")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    args = ap.parse_args(argv)
    try:
        keys = [k.strip() for k in args.rows.split(",") if k.strip()]
        if unknown := [k for k in keys if k not in gb.ROW_BY_KEY]:
            raise UserError(f"--rows {','.join(unknown)}: no such benchmark row")
        col = gb.load_column("approach", args.ckpt, "cpu", args.precision, 4)
        rows = []
        for row in [gb.ROW_BY_KEY[k] for k in keys] if keys else gb.ROWS:
            folder, _ = gb.ensure_row(row, args.num, Path(args.cache), workers=1)
            fig = row_figures(col.evaluator, folder / "val_dataset", gb.row_selection(row, folder)[0])
            rows.append({"row": row.key, **fig})
            print(f"approach: {row.key}: median error {fig['approach_median_deg']:.1f} deg over "
                  f"{fig['approach_estimated']} of {fig['approach_matched']} matched corners", flush=True)
        tapes = []
        for row in tape_rows() if args.tape_num > 0 else []:
            folder, _ = gb.ensure_row(row, args.tape_num, Path(args.cache), workers=1)
            fig = tape_figures(col.evaluator, folder / "val_dataset")
            tapes.append({"row": row.key, "title": row.title, **fig})
            a, d = fig["as_found"], fig["declared"]
            print(f"approach: {row.key}: peaks {a['approach_offset_px']:+.1f} px from the labels along the approach "
                  f"(recall {a['recall']:.1f}); tape declared: {d['approach_offset_px']:+.1f} px (recall "
                  f"{d['recall']:.1f})", flush=True)
        default = None
        if (Path(args.data_dir) / "val_dataset").is_dir():
            default = row_figures(col.evaluator, Path(args.data_dir) / "val_dataset", None)
        med = sorted(r["approach_median_deg"] for r in rows if math.isfinite(r["approach_median_deg"]))
        median_row = (med[(len(med) - 1) // 2] + med[len(med) // 2]) / 2 if med else float("nan")
        worst = max(rows, key=lambda r: r["approach_median_deg"] if math.isfinite(r["approach_median_deg"]) else -1)
        res = {"command": "python -m utils.tools.approach " + " ".join(argv if argv is not None else sys.argv[1:]),
               "rows": rows, "median_row_deg": median_row, "worst_row": worst["row"],
               "worst_row_deg": worst["approach_median_deg"], "default_split": default, "tapes": tapes}
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "approach.json", (json.dumps(res, indent=1) + "\n").encode())
        lines = ["| row | frames | matched corners | with an estimate | median error (deg) |", "|---|---|---|---|---|"]
        lines += [f"| {r['row']} | {r['images']} | {r['approach_matched']} | {r['approach_estimated']} | "
                  f"{r['approach_median_deg']:.1f} |" for r in rows]
        if default and default["approach_matched"]:
            d = (f" On the default split: {default['approach_median_deg']:.1f} deg over "
                 f"{default['approach_estimated']} of {default['approach_matched']} matched corners.")
        elif default:
            d = (f" The default split ({shown(args.data_dir)}) has no sidecars to compare with: a dataset generated "
                 f"before they existed (bash data/get_dataset.sh --force makes them).")
        else:
            d = ""
        md = (f"# Approach directions\n\n`{res['command']}`\n\nMedian over the rows of each row's median error: "
              f"{median_row:.1f} deg; worst row {worst['row']} ({worst['approach_median_deg']:.1f} deg).{d}\n\n"
              + "\n".join(lines) + "\n")
        if tapes:
            md += ("\n## Labels made with other tapes\n\nEach row is labelled at the centroids of tapes of its size "
                   "(the training data's are 20-30 mm); fx is fixed at the one `--fx` assumes. Offset: the matched "
                   "peaks' median distance from the labels along the true approach direction (+ outward). "
                   "Declared: the evaluation read the row's tape size from its meta.json (or `--tape_size`) and "
                   "moved each peak along its estimated approach direction (utils/heatmaps/tip.py).\n\n"
                   "| row | frames | offset as found (px) | recall / 1-precision as found | offset, tape declared (px) "
                   "| recall / 1-precision, tape declared |\n|---|---|---|---|---|---|\n")
            md += "".join(f"| {t['title']} | {t['as_found']['images']} | {t['as_found']['approach_offset_px']:+.1f} | "
                          f"{t['as_found']['recall']:.1f} / {t['as_found']['precision1']:.1f} | "
                          f"{t['declared']['approach_offset_px']:+.1f} | {t['declared']['recall']:.1f} / "
                          f"{t['declared']['precision1']:.1f} |\n" for t in tapes)
        atomic_write_bytes(out / "approach.md", md.encode())
        print(f"wrote {out / 'approach.md'}")
    except (UserError, DatasetError, CheckpointError, OSError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
