"""A picture of dataset samples: depth, RGB and labels, one row per sample.

``python -m data.synthetic.preview DIR OUT.png [--n 8]`` (cropped frames, the
loader's view; label circles of the 8 px match radius in the tape colour).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from data.files.images import read_depth, read_rgb, write_rgb_png
from data.files.labels import read_corners_csv
from data.files.opencv import cv2
from data.synthetic.stats import find_csvs

DRAW = [(255, 0, 0), (0, 200, 0), (255, 230, 0), (0, 80, 255)]


def depth_view(depth: np.ndarray) -> np.ndarray:
    """Depth (metres, 0 = none) as an RGB image: near bright, no reading black."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        g = np.clip((hi - depth) / max(hi - lo, 1e-6), 0, 1)
        col = cv2.applyColorMap((g * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
        out[valid] = col[valid]
    return out


def sample_row(csv: Path) -> np.ndarray:
    """Depth | RGB | RGB with labels for one sample."""
    depth = read_depth(csv.with_suffix(".tif"))
    rgb = read_rgb(csv.with_suffix(".png"))
    _, pts = read_corners_csv(csv)
    lab = rgb.copy()
    dv = depth_view(depth)
    for k, (r, c) in enumerate(pts[:4]):
        if np.isfinite(r):
            for img in (lab, dv):
                cv2.circle(img, (int(round(c)), int(round(r))), 8, DRAW[k], 2)
    return np.concatenate([dv, rgb, lab], axis=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m data.synthetic.preview", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--n", type=int, default=8)
    a = ap.parse_args(argv)
    files = find_csvs(a.dir)
    if not files:
        print(f"error: no samples under {a.dir}", file=sys.stderr)
        return 2
    pick = [files[int(i)] for i in np.linspace(0, len(files) - 1, min(a.n, len(files)))]
    rows = [sample_row(p) for p in pick]
    sheet = np.concatenate([np.pad(r, ((0, 4), (0, 0), (0, 0)), constant_values=255) for r in rows], axis=0)
    sheet = cv2.resize(sheet, (sheet.shape[1] // 2, sheet.shape[0] // 2), interpolation=cv2.INTER_AREA)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_rgb_png(a.out, sheet)
    print(f"wrote {a.out} ({len(rows)} samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
