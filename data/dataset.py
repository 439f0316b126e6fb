"""Samples of a dataset split: files -> (input channels, target heatmap, corners).

Randomness comes from a generator seeded by (seed, epoch, index), so a sample's
augmentation does not depend on the number of workers or on resuming.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from data import transforms as T
from data.channels import make_channels
from data.format import CANVAS, CropBox, DatasetError, natural_key, read_corners_csv, read_depth, read_rgb
from utils.targets import gaussian_heatmap

DEPTH_NAMES = ("{}.tif", "{}.tiff", "{}.npy", "{}_depth.tif", "{}_depth.png", "{}_depth.npy")
RGB_NAMES = ("{}.png", "{}_rgb.png")


@dataclass(frozen=True)
class SampleFiles:
    name: str
    csv: Path
    depth: Path | None
    rgb: Path | None


def list_samples(split_dir: str | os.PathLike) -> list[SampleFiles]:
    """The samples of a split folder, matched by stem, in natural order."""
    d = Path(split_dir)
    if not d.is_dir():
        raise DatasetError(f"{d}: dataset folder not found")
    out = []
    for csv in sorted(d.glob("*.csv"), key=lambda p: natural_key(p.name)):
        stem = csv.stem
        depth = next((d / n.format(stem) for n in DEPTH_NAMES if (d / n.format(stem)).is_file()), None)
        rgb = next((d / n.format(stem) for n in RGB_NAMES if (d / n.format(stem)).is_file()), None)
        out.append(SampleFiles(stem, csv, depth, rgb))
    unlabelled = _unlabelled_samples(d, {s.name for s in out})
    if not out:
        extra = f" ({len(unlabelled)} with images but no CSV)" if unlabelled else ""
        raise DatasetError(f"{d}: no samples (imageN.csv with imageN.tif / imageN.png) found{extra}")
    if unlabelled:
        print(f"warning: {d}: {len(unlabelled)} image(s) have no label CSV beside them and are not used: "
              f"{', '.join(unlabelled[:3])}{', ...' if len(unlabelled) > 3 else ''}", file=sys.stderr)
    return out


def _unlabelled_samples(d: Path, labelled: set[str]) -> list[str]:
    """Stems of the depth or RGB files (any name form above) that have no CSV, in natural order."""
    forms = [n.format("") for n in (*DEPTH_NAMES, *RGB_NAMES)]  # ".tif", "_depth.png", ...
    stems = set()
    for p in d.iterdir():
        if p.name.startswith(".") or not p.is_file():
            continue  # hidden and temporary files
        cands = [p.name[:-len(f)] for f in forms if p.name.endswith(f) and len(p.name) > len(f)]
        if cands and not any(c in labelled for c in cands):
            stems.add(min(cands, key=len))
    return sorted(stems, key=natural_key)


DEPTH_NORMS = ("max", "height", "plane")
HEIGHT_RANGE_M = 0.08  # `height` mode: 0..8 cm above the table fills [0, 1]


def table_plane(depth_m: np.ndarray, step: int = 8, iters: int = 3) -> np.ndarray:
    """Depth of the table plane at every pixel, fitted to the valid readings.

    Least squares on a subsampled grid, refitted on the points that lie on or behind the
    plane (the towel is in front of it), so the cloth does not pull the fit.
    """
    h, w = depth_m.shape
    rr, cc = np.mgrid[0:h:step, 0:w:step]
    z = depth_m[::step, ::step]
    keep = z > 0
    a = np.stack([rr.ravel(), cc.ravel(), np.ones(rr.size)], axis=1).astype(np.float64)
    zf = z.ravel().astype(np.float64)
    sel = keep.ravel()
    coef = np.zeros(3)
    for _ in range(iters):
        if sel.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(a[sel], zf[sel], rcond=None)
        resid = (a @ coef) - zf  # > 0: in front of the plane
        sel = keep.ravel() & (resid < 0.004)
    rows = (coef[0] * np.arange(h, dtype=np.float32))[:, None]
    cols = (coef[1] * np.arange(w, dtype=np.float32) + coef[2])[None, :]
    return (rows + cols).astype(np.float32)


def table_plane_inverse(depth_m: np.ndarray, step: int = 8, hypotheses: int = 96, iters: int = 3) -> np.ndarray:
    """Depth of the dominant plane (the table) at every pixel, for any camera tilt; 0 where none fits.

    A plane seen by a pinhole camera has an inverse depth that is linear in (row, col), whatever the
    intrinsics, so the fit needs none: RANSAC on a subsampled grid picks the plane that holds the most
    readings (the table, not the floor past its edge nor a box top), then least squares on the points
    on or behind it refines it (the towel lies in front). The hypotheses come from a fixed seed: the
    same frame always gives the same plane, in training, evaluation and live.
    """
    h, w = depth_m.shape
    rr, cc = np.mgrid[0:h:step, 0:w:step]
    z = depth_m[::step, ::step].astype(np.float64)
    keep = (z > 0) & np.isfinite(z)
    if keep.sum() < 3:
        return np.zeros((h, w), np.float32)
    a = np.stack([rr[keep], cc[keep], np.ones(int(keep.sum()))], axis=1).astype(np.float64)
    zk = z[keep]
    inv = 1.0 / zk
    tol = 0.006 + 0.004 * zk ** 2  # metres: a plane's readings scatter by the sensor noise, which grows with z
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(zk), (hypotheses, 3))  # a repeated point gives det 0 and is dropped
    mats = a[picks]  # (K, 3, 3)
    ok = np.abs(np.linalg.det(mats)) > 1e-12
    if not ok.any():
        return np.zeros((h, w), np.float32)
    coefs = np.linalg.solve(mats[ok], inv[picks[ok]][..., None])[..., 0]  # (K, 3)
    pred = a @ coefs.T  # (N, K) inverse depth of every reading under every hypothesis
    with np.errstate(divide="ignore"):
        zp = np.where(pred > 0, 1.0 / pred, np.inf)
    counts = np.count_nonzero(np.abs(zp - zk[:, None]) < tol[:, None], axis=0)
    best = coefs[int(np.argmax(counts))]  # the first of equals, as a loop would pick
    coef = best
    for _ in range(iters):
        pred = a @ coef
        with np.errstate(divide="ignore"):
            zp = np.where(pred > 0, 1.0 / pred, np.inf)
        resid = zp - zk  # > 0: the reading is in front of the plane
        sel = (resid < np.minimum(tol, 0.004)) & (resid > -tol)
        if sel.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(a[sel], inv[sel], rcond=None)
    rows = (coef[0] * np.arange(h, dtype=np.float64))[:, None]
    cols = (coef[1] * np.arange(w, dtype=np.float64) + coef[2])[None, :]
    pred = rows + cols
    with np.errstate(divide="ignore"):
        return np.where(pred > 0, 1.0 / pred, 0.0).astype(np.float32)


def normalise_depth(depth_m: np.ndarray, mode: str = "max") -> np.ndarray:
    """Depth in [0, 1] for the network; invalid pixels stay 0.

    ``max`` divides by the maximum valid depth, as the report does. ``height`` gives the height
    above the fitted table plane over ``HEIGHT_RANGE_M``: a towel a few millimetres thick is a
    fraction of a percent of the depth at 1.6 m, lost in the 8-bit edge and contour channels,
    but fills many grey levels as height. ``plane`` is the same height above a plane fitted in
    inverse depth (:func:`table_plane_inverse`): exact for a tilted camera, robust to the floor past
    the table's edge and to objects on it.
    """
    if mode == "max":
        return (depth_m / float(depth_m.max())).astype(np.float32)
    if mode == "height":
        valid = depth_m > 0
        hgt = (table_plane(depth_m) - depth_m) / HEIGHT_RANGE_M
        return np.where(valid, np.clip(hgt, 0.0, 1.0), 0.0).astype(np.float32)
    if mode == "plane":
        valid = depth_m > 0
        plane = table_plane_inverse(depth_m)
        hgt = (plane - depth_m) / HEIGHT_RANGE_M
        return np.where(valid & (plane > 0), np.clip(hgt, 0.0, 1.0), 0.0).astype(np.float32)
    raise ValueError(f"unknown depth normalisation {mode!r}; choose one of {', '.join(DEPTH_NORMS)}")


@dataclass
class DataConfig:
    crop: CropBox | None
    input_size: int = CANVAS
    sigma: float = 7.0
    channels: str = "dec"
    depth: bool = True
    augment: bool = False
    rotate: float = 0.0
    seed: int = 0
    depth_norm: str = "max"
    scale_aug: float = 0.0
    warp_aug: float = 0.0
    noise_aug: float = 0.0


def augment(image: np.ndarray, corners: np.ndarray, rng: np.random.Generator, rotate_deg: float,
            scale: float = 0.0, warp: float = 0.0, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The report's training augmentation (flip, 80% crop rescaled, optional rotation), then the wide ones.

    ``scale`` > 0 zooms by a log-uniform factor in [1/(1+scale), 1+scale] about a random point, ``warp`` > 0
    moves the image's corners by up to that fraction of its size (a small perspective change: another
    camera tilt), both in one homography with the corners moved along; ``noise`` > 0 adds depth noise of
    up to that standard deviation (normalised units), random holes and a slight blur: another sensor.
    The draws happen only for the steps that are on, so the report's recipe draws what it always drew.
    """
    if rng.random() < 0.5:
        image, corners = T.hflip(image, corners)
    if rng.random() < 0.5:
        h, w = image.shape[:2]
        ch, cw = int(round(0.8 * h)), int(round(0.8 * w))
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        image, corners = T.crop_rescale(image, corners, top, left, ch, cw)
    if rotate_deg > 0:
        image, corners = T.rotate(image, corners, float(rng.uniform(-rotate_deg, rotate_deg)))
    if scale > 0 or warp > 0:
        h, w = image.shape[:2]
        zoom = float(np.exp(rng.uniform(-np.log1p(scale), np.log1p(scale)))) if scale > 0 else 1.0
        centre = np.array([rng.uniform(0.3, 0.7) * (w - 1), rng.uniform(0.3, 0.7) * (h - 1)])
        src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
        dst = (src - centre) * zoom + centre
        if warp > 0:
            dst = dst + rng.uniform(-warp, warp, (4, 2)) * np.array([w, h])
        image, corners = T.homography(image, corners, src, dst)
    if noise > 0:
        image = _sensor_noise(image, rng, noise)
    return image, corners


def _sensor_noise(image: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Blur (sometimes), Gaussian noise on the valid readings and a few holes, on a normalised depth image."""
    img = image.astype(np.float32, copy=True)
    valid = img > 0
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.2)))
    sigma = float(rng.uniform(0, noise))
    img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    holes = np.zeros(img.shape[:2], np.uint8)
    for _ in range(int(rng.poisson(3))):
        r, c = int(rng.integers(0, img.shape[0])), int(rng.integers(0, img.shape[1]))
        cv2.circle(holes, (c, r), int(rng.integers(1, 7)), 1, -1)
    drop = holes.astype(bool) | ~valid
    if img.ndim == 3:
        drop = drop[..., None] & np.ones(img.shape, bool)
    img[drop] = 0.0
    return np.clip(img, 0.0, 1.0)


class CornerDataset(Dataset):
    """One split folder in the report's layout."""

    def __init__(self, split_dir: str | os.PathLike, cfg: DataConfig, max_samples: int = 0,
                 skip_bad: bool = False):
        self.split_dir = Path(split_dir)
        self.cfg = cfg
        self.files = list_samples(split_dir)
        if max_samples:
            self.files = self.files[:max_samples]
        self.epoch = 0
        self.skip_bad = skip_bad
        self.skipped: list[tuple[SampleFiles, str]] = []
        if skip_bad:
            self._drop_bad()
        else:
            for f in self.files:
                self._check_present(f)

    def _check_present(self, f: SampleFiles) -> None:
        if self.cfg.depth and f.depth is None:
            raise DatasetError(f"{f.csv}: no depth file for this sample (looked for {f.name}.tif/.npy)")
        if not self.cfg.depth and f.rgb is None:
            raise DatasetError(f"{f.csv}: no RGB file for this sample (looked for {f.name}.png)")

    def _drop_bad(self) -> None:
        """Read every sample once; drop the broken ones with one warning line each, then say how many."""
        good = []
        for f in self.files:
            try:
                self._check_present(f)
                # Fully decoded, not just the headers: a truncated file must fail here, not hours later.
                self._load_files(f)
            except DatasetError as e:
                self.skipped.append((f, str(e)))
                print(f"warning: skipping sample {f.name}: {e}", file=sys.stderr)
                continue
            good.append(f)
        if self.skipped:
            print(f"skipped {len(self.skipped)} bad sample(s) of {len(self.files)} in {self.split_dir}; "
                  f"using {len(good)}", file=sys.stderr)
        if not good:
            raise DatasetError(f"{self.split_dir}: all {len(self.files)} samples are broken (see warnings above)")
        self.files = good

    def __len__(self) -> int:
        return len(self.files)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def load(self, idx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Raw cropped sample: image (depth in [0,1] HxW, or RGB HxWx3 in [0,1]), corners, RGB uint8."""
        return self._load_files(self.files[idx])

    def _load_files(self, f: SampleFiles) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        rgb = None
        if self.cfg.depth:
            image = normalise_depth(read_depth(f.depth, self.cfg.crop), self.cfg.depth_norm)
        else:
            rgb = read_rgb(f.rgb, self.cfg.crop)
            image = rgb.astype(np.float32) / 255.0
        _, corners = read_corners_csv(f.csv, shape=image.shape[:2])
        return image, corners, rgb

    def __getitem__(self, idx: int) -> dict:
        cfg = self.cfg
        image, corners, _ = self.load(idx)
        if cfg.augment:
            rng = np.random.default_rng([cfg.seed, self.epoch, idx])
            image, corners = augment(image, corners, rng, cfg.rotate, cfg.scale_aug, cfg.warp_aug, cfg.noise_aug)
        if cfg.depth:
            chans = make_channels(image if image.ndim == 2 else image[:, :, 0], cfg.channels)
        else:
            chans = image if image.ndim == 3 else image[:, :, None]
        chans, corners = T.trim_excess(chans, corners)
        geom = T.letterbox_geometry(chans.shape[:2], cfg.input_size)
        x = T.letterbox(chans.astype(np.float32), geom)
        target = gaussian_heatmap(geom.to_input(corners), (geom.size, geom.size), cfg.sigma * geom.scale)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))),
            "target": torch.from_numpy(target)[None],
            "corners": torch.from_numpy(corners.astype(np.float32)),
            "geom": torch.from_numpy(geom.as_array()),
            "index": idx,
        }


def collate(batch: list[dict]) -> dict:
    """Stack a batch; corner lists are padded with NaN rows to the longest."""
    k = max(b["corners"].shape[0] for b in batch)
    corners = torch.full((len(batch), k, 2), float("nan"))
    for i, b in enumerate(batch):
        corners[i, : b["corners"].shape[0]] = b["corners"]
    return {
        "image": torch.stack([b["image"] for b in batch]),
        "target": torch.stack([b["target"] for b in batch]),
        "corners": corners,
        "geom": torch.stack([b["geom"] for b in batch]),
        "index": torch.tensor([b["index"] for b in batch]),
    }

