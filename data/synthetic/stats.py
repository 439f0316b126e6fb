"""Corner statistics of a dataset in the report's layout, side by side with the original's.

``python -m data.synthetic.stats DIR`` reads every ``imageN.csv`` under ``DIR/train_dataset``
and ``DIR/val_dataset`` (or directly in ``DIR``) and prints the figures of
``original-dataset-stats.md``: visible corners per image, the span of 4-visible
towels, where corners lie, and how close corners come to each other.
"""

from __future__ import annotations

import argparse
import sys
from itertools import combinations
from pathlib import Path

import numpy as np

from data.files.errors import DatasetError
from data.files.labels import COLORS, read_corners_csv
from data.files.layout import list_samples

# Counted from the 400 CSVs published with the report (see original-dataset-stats.md).
ORIGINAL = {
    "n": 400,
    "visible_share": [0.0, 3.5, 24.0, 41.0, 31.5],
    "span_rows": 104.0,
    "span_cols": 158.0,
    "row_range": (30.0, 297.0),
    "col_range": (36.0, 485.0),
    "pair_median": 115.0,
    "pair_p5": 22.0,
    "pair_p95": 214.0,
    "pair_min": 3.2,
    "closest_median": 70.0,
    "closest_under20": 10.0,
    "closest_under10": 6.0,
    "per_colour": [308, 293, 299, 302],
}


def find_csvs(root: Path) -> list[Path]:
    """Label files of a dataset folder: its train/val subfolders, or the folder itself (the loader's own rule
    for which files make a sample, so mixed sets' prefixed names count too)."""
    splits = [d for d in (root / "train_dataset", root / "val_dataset") if d.is_dir()] or [root]
    return [s.csv for d in splits for s in list_samples(d)]


def compute(points: list[np.ndarray]) -> dict:
    """Statistics of a list of (4+, 2) label arrays (NaN rows invisible)."""
    n = len(points)
    vis = np.array([int(np.isfinite(p[:4, 0]).sum()) for p in points])
    out: dict = {"n": n, "visible_share": [100.0 * float(np.mean(vis == k)) if n else 0.0 for k in range(5)]}
    spans = np.array([np.ptp(p[:4], axis=0) for p, v in zip(points, vis) if v == 4]).reshape(-1, 2)
    out["span_rows"] = float(np.median(spans[:, 0])) if len(spans) else float("nan")
    out["span_cols"] = float(np.median(spans[:, 1])) if len(spans) else float("nan")
    allv = np.concatenate([p[:4][np.isfinite(p[:4, 0])] for p in points]) if n else np.zeros((0, 2))
    allv = allv.reshape(-1, 2)
    out["row_range"] = (float(allv[:, 0].min()), float(allv[:, 0].max())) if len(allv) else (np.nan, np.nan)
    out["col_range"] = (float(allv[:, 1].min()), float(allv[:, 1].max())) if len(allv) else (np.nan, np.nan)
    pairs, closest = [], []
    for p in points:
        q = p[:4][np.isfinite(p[:4, 0])]
        d = [float(np.hypot(*(a - b))) for a, b in combinations(q, 2)]
        pairs += d
        if d:
            closest.append(min(d))
    pairs_a, closest_a = np.array(pairs), np.array(closest)

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    out.update(pair_median=pct(pairs_a, 50), pair_p5=pct(pairs_a, 5), pair_p95=pct(pairs_a, 95),
               pair_min=float(pairs_a.min()) if len(pairs_a) else float("nan"),
               closest_median=pct(closest_a, 50))
    # shares of all images, as the original's figures are
    out["closest_under20"] = 100.0 * float(np.sum(closest_a < 20)) / n if n else float("nan")
    out["closest_under10"] = 100.0 * float(np.sum(closest_a < 10)) / n if n else float("nan")
    out["per_colour"] = [int(sum(np.isfinite(p[k, 0]) for p in points)) for k in range(4)]
    return out


def format_table(s: dict, ref: dict = ORIGINAL) -> str:
    """A Markdown table of ``s`` beside the original dataset's figures."""
    def f(v: float, nd: int = 1) -> str:
        return "n/a" if v != v else f"{v:.{nd}f}"

    rows = [("images", str(s["n"]), str(ref["n"]))]
    for k in range(5):
        rows.append((f"{k} visible (%)", f(s["visible_share"][k]), f(ref["visible_share"][k])))
    rows += [
        ("4 visible: span rows (median px)", f(s["span_rows"]), f(ref["span_rows"])),
        ("4 visible: span cols (median px)", f(s["span_cols"]), f(ref["span_cols"])),
        ("visible corner rows (min..max)", f"{f(s['row_range'][0], 0)}..{f(s['row_range'][1], 0)}",
         f"{ref['row_range'][0]:.0f}..{ref['row_range'][1]:.0f}"),
        ("visible corner cols (min..max)", f"{f(s['col_range'][0], 0)}..{f(s['col_range'][1], 0)}",
         f"{ref['col_range'][0]:.0f}..{ref['col_range'][1]:.0f}"),
        ("corner distance median (px)", f(s["pair_median"]), f(ref["pair_median"])),
        ("corner distance 5th / 95th pct (px)", f"{f(s['pair_p5'])} / {f(s['pair_p95'])}",
         f"{ref['pair_p5']:.0f} / {ref['pair_p95']:.0f}"),
        ("smallest corner distance (px)", f(s["pair_min"]), f(ref["pair_min"])),
        ("closest pair median (px)", f(s["closest_median"]), f(ref["closest_median"])),
        ("closest pair < 20 px (% of images)", f(s["closest_under20"]), f(ref["closest_under20"])),
        ("closest pair < 10 px (% of images)", f(s["closest_under10"]), f(ref["closest_under10"])),
        ("visible per colour (" + "/".join(COLORS) + ")", "/".join(map(str, s["per_colour"])),
         "/".join(map(str, ref["per_colour"]))),
    ]
    w0 = max(len(r[0]) for r in rows)
    lines = [f"| {'figure':<{w0}} | this dataset | original |", f"|{'-' * (w0 + 2)}|---|---|"]
    lines += [f"| {a:<{w0}} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m data.synthetic.stats", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="dataset folder (with train_dataset/ and val_dataset/, or imageN.csv)")
    a = ap.parse_args(argv)
    files = find_csvs(a.dir)
    if not files:
        print(f"error: no imageN.csv under {a.dir}", file=sys.stderr)
        return 2
    try:
        pts = [read_corners_csv(p)[1] for p in files]
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(compute(pts)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
