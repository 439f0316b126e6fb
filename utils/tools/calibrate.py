"""Fit a checkpoint's peak calibration (the probability that a peak is within 8 px of a visible corner).

``python -m utils.tools.calibrate --ckpt CKPT --out NEW.pth [--fit tuning|DIR[,DIR...]] [--bench_num 30]
[--results results/calibration] [--force]``

The calibration (utils/metrics/calibration.py) is fitted on the peaks of the tuning sets (the benchmark's row
definitions with seeds 80000 + row, used by no training or benchmark set; ``--fit DIR`` takes split folders of
your own instead) and written with the checkpoint's weights to ``--out``. It is then measured where it was not
fitted: the expected calibration error on every benchmark row and on the default split, and a reliability
diagram of the benchmark's peaks (``RESULTS/calibration.md``, ``RESULTS/reliability.png``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from utils.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from utils.metrics import calibration as cal

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_RESULTS = ROOT / "results" / "calibration"
DEFAULT_BENCH = ROOT / ".cache" / "adapt" / "bench"  # shared with utils.tools.adapt: the same rows, made once
DEFAULT_TUNING = ROOT / ".cache" / "tuning"


def peaks_of(evaluator, folder: Path, names: list[str] | None = None, record: dict | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features, labels (near a visible corner) and, with ``record``, probabilities of every ranked peak."""
    from utils.tools.generalization import run_folder

    res = run_folder(evaluator, folder, names)
    xs, ys, ps = [], [], []
    for (pk, vals), corners in zip(res.peaks, res.corners):
        vals = np.asarray(vals, dtype=np.float64)
        xs.append(cal.peak_features(vals))
        ys.append(cal.near_corner(pk, corners))
        if record is not None:
            ps.append(cal.probability(record, vals))
    def cat(a: list, tail: tuple) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros((0, *tail))

    return cat(xs, (len(cal.FEATURES),)), cat(ys, ()), cat(ps, ())


def fit_sets(spec: str, tuning: Path, num: int) -> list[tuple[str, Path, list[str] | None]]:
    from data.synthetic.seeds import tuning_seed
    from utils.tools import generalization as gb

    if spec == "tuning":
        out = []
        for row in gb.ROWS:
            folder, _ = gb.ensure_row(row, num, tuning, workers=1, seed=tuning_seed(row.number))
            out.append((f"tuning {row.key}", folder / "val_dataset", gb.row_selection(row, folder)[0]))
        return out
    dirs = [Path(d.strip()) for d in spec.split(",") if d.strip()]
    for d in dirs:
        if not d.is_dir():
            raise UserError(f"--fit {d}: not a folder (a split folder in the report's layout, or 'tuning')")
    return [(str(d), d, None) for d in dirs]


def draw_reliability(bins: list[tuple[float, float, float, int]], path: Path, title: str) -> None:
    """Observed frequency against predicted probability, one bar per bin (OpenCV: no plotting package needed)."""
    from data.files.opencv import cv2

    size, m = 420, 50
    img = np.full((size + 2 * m, size + 2 * m, 3), 255, np.uint8)
    def to(p: float, q: float) -> tuple[int, int]:  # (predicted, observed) -> pixel
        return int(m + p * size), int(m + size - q * size)

    for t in np.linspace(0, 1, 6):
        cv2.line(img, to(0, t), to(1, t), (225, 225, 225), 1)
        cv2.putText(img, f"{t:.1f}", (8, to(0, t)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, f"{t:.1f}", (to(t, 0)[0] - 10, size + m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    total = sum(c for *_, c in bins) or 1
    for lo, mp, fy, c in bins:
        cv2.rectangle(img, to(lo + 0.01, 0), to(lo + 0.09, fy), (200, 140, 60), -1)
        cv2.circle(img, to(mp, fy), max(2, int(12 * (c / total) ** 0.5)), (40, 40, 200), -1)
    cv2.line(img, to(0, 0), to(1, 1), (0, 0, 0), 1)
    cv2.putText(img, title, (m, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "predicted p", (m + size // 2 - 40, size + 2 * m - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1)
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def main(argv: list[str] | None = None) -> int:
    from utils.tools import generalization as gb

    ap = argparse.ArgumentParser(prog="python -m utils.tools.calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="the checkpoint calibrated")
    ap.add_argument("--out", required=True, help="the calibrated checkpoint written (its weights unchanged)")
    ap.add_argument("--fit", default="tuning", help="'tuning' (the tuning sets) or split folders, comma-separated")
    ap.add_argument("--tuning", default=str(DEFAULT_TUNING), help="folder of the tuning sets")
    ap.add_argument("--tuning_num", type=int, default=60, help="samples per tuning set")
    ap.add_argument("--bench_num", type=int, default=30, help="frames per benchmark row the error is measured on")
    ap.add_argument("--bench_cache", default=str(DEFAULT_BENCH), help="folder of the generated benchmark rows")
    ap.add_argument("--bench_rows", default="", help="benchmark row keys measured, comma-separated (default: all)")
    ap.add_argument("--data_dir", default=str(ROOT / "data"), help="default dataset: its val split is measured too")
    ap.add_argument("--results", default=str(DEFAULT_RESULTS), help="folder of calibration.md and reliability.png")
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args(argv)
    try:
        out = Path(args.out)
        if out.exists() and not args.force:
            raise UserError(f"{out}: already exists; nothing was written (pass --force to overwrite)")
        if out.resolve() == Path(args.ckpt).resolve():
            raise UserError(f"--out {out} is --ckpt; write the calibrated checkpoint beside it")
        keys = [k.strip() for k in args.bench_rows.split(",") if k.strip()]
        if unknown := [k for k in keys if k not in gb.ROW_BY_KEY]:
            raise UserError(f"--bench_rows {','.join(unknown)}: no such benchmark row")
        ckpt = read_checkpoint(args.ckpt)
        col = gb.load_column("calibrate", args.ckpt, "cpu", args.precision, 4)
        xs, ys = [], []
        for label, folder, names in fit_sets(args.fit, Path(args.tuning), args.tuning_num):
            x, y, _ = peaks_of(col.evaluator, folder, names)
            xs.append(x)
            ys.append(y)
            print(f"calibrate: {label}: {len(y)} peaks, {int(y.sum())} near a corner", flush=True)
        x, y = np.vstack(xs), np.concatenate(ys)
        w, b = cal.fit_logistic(x, y)
        record = cal.calibration_record(w, b, f"{args.fit} ({args.tuning_num} per set)" if args.fit == "tuning"
                                        else args.fit, len(y))
        save_checkpoint(out, {k: v for k, v in ckpt.items() if k != "format_version"} | {"calibration": record})
        print(f"wrote {out}: p = sigmoid({' + '.join(f'{v:.3f} {n}' for v, n in zip(w, cal.FEATURES))} "
              f"{b:+.3f}), fitted on {len(y)} peaks", flush=True)
        rows, pooled_p, pooled_y = [], [], []
        for row in [gb.ROW_BY_KEY[k] for k in keys] if keys else gb.ROWS:
            folder, _ = gb.ensure_row(row, args.bench_num, Path(args.bench_cache), workers=1)
            xx, yy, pp = peaks_of(col.evaluator, folder / "val_dataset", gb.row_selection(row, folder)[0], record)
            raw = xx[:, 0]
            rows.append({"row": row.key, "peaks": len(yy), "ece": cal.expected_calibration_error(pp, yy),
                         "ece_floor": cal.ece_floor(pp),
                         "ece_raw_value": cal.expected_calibration_error(np.clip(raw, 0, 1), yy)})
            pooled_p.append(pp)
            pooled_y.append(yy)
            print(f"calibrate: benchmark {row.key}: ECE {rows[-1]['ece']:.3f} ({len(yy)} peaks; a perfect p would "
                  f"measure {rows[-1]['ece_floor']:.3f}; the raw peak value as p: {rows[-1]['ece_raw_value']:.3f})",
                  flush=True)
        default = None
        if (Path(args.data_dir) / "val_dataset").is_dir():
            _, yy, pp = peaks_of(col.evaluator, Path(args.data_dir) / "val_dataset", None, record)
            default = {"peaks": len(yy), "ece": cal.expected_calibration_error(pp, yy)}
        pp, yy = np.concatenate(pooled_p), np.concatenate(pooled_y)
        results = Path(args.results)
        results.mkdir(parents=True, exist_ok=True)
        bins = cal.reliability(pp, yy)
        pooled = cal.expected_calibration_error(pp, yy)
        draw_reliability(bins, results / "reliability.png", f"benchmark rows ({len(yy)} peaks), ECE {pooled:.3f}")
        report = {"command": "python -m utils.tools.calibrate " + " ".join(argv if argv is not None else sys.argv[1:]),
                  "calibration": record, "benchmark": rows, "default_split": default, "reliability": bins,
                  "benchmark_pooled_ece": pooled}
        atomic_write_bytes(results / "calibration.json", (json.dumps(report, indent=1) + "\n").encode())
        lines = ["| benchmark row | peaks | ECE (calibrated p) | ECE a perfect p would measure | ECE (raw peak value "
                 "as p) |", "|---|---|---|---|---|"]
        lines += [f"| {r['row']} | {r['peaks']} | {r['ece']:.3f} | {r['ece_floor']:.3f} | {r['ece_raw_value']:.3f} |"
                  for r in rows]
        md = (f"# Peak calibration\n\n`{report['command']}`\n\nFitted on {record['peaks']} peaks of "
              f"{record['fitted_on']}; weights {', '.join(f'{n} {v:.3f}' for n, v in zip(cal.FEATURES, w))}, intercept "
              f"{b:.3f}. Measured on "
              f"{args.bench_num} frames per benchmark row (not fitted on)"
              + (f" and the default split ({default['peaks']} peaks, ECE {default['ece']:.3f})" if default else "")
              + f". Over all the rows' {len(yy)} peaks together: ECE {pooled:.3f}.\n\n" + "\n".join(lines)
              + "\n\n![reliability](reliability.png)\n")
        atomic_write_bytes(results / "calibration.md", md.encode())
        print(f"wrote {results / 'calibration.md'}")
    except (UserError, DatasetError, CheckpointError, OSError, ValueError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
