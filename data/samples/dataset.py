"""Samples of a dataset split: files -> (input channels, target heatmap, corners).

Randomness comes from a generator seeded by (seed, epoch, index), so a sample's
augmentation does not depend on the number of workers or on resuming.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from data.files.crop import CANVAS, CropBox
from data.files.errors import DatasetError
from data.files.images import read_depth, read_rgb
from data.files.labels import read_corners_csv
from data.files.layout import SampleFiles, list_samples
from data.files.meta import frame_fx
from data.files.opencv import cv2
from data.files.sidecar import read_approach, read_tips
from data.samples import transforms as T
from data.samples.preprocess import PreprocessSpec, crop_and_normalise, preprocess
from data.samples.targets import SIGMA, gaussian_heatmap


@dataclass
class DataConfig:
    crop: CropBox | None
    input_size: int = CANVAS
    sigma: float = SIGMA
    channels: str = "dec"
    depth: bool = True
    augment: bool = False
    rotate: float = 0.0
    seed: int = 0
    depth_norm: str = "max"
    scale_aug: float = 0.0
    warp_aug: float = 0.0
    noise_aug: float = 0.0
    target: str = "label"  # what the heatmaps peak on: the labels (tape centroids) or the sidecars' cloth tips

    @property
    def spec(self) -> PreprocessSpec:
        """The preprocessing part (what a checkpoint stores and the live detector applies)."""
        return PreprocessSpec(crop=self.crop, input_size=self.input_size, channels=self.channels,
                              depth=self.depth, depth_norm=self.depth_norm)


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
        self.frame_fx = frame_fx(self.split_dir)  # a generated dataset's cameras (meta.json); {} for others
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

    def _read_each(self, progress: bool,
                   desc: str = "checking") -> Iterator[tuple[SampleFiles, DatasetError | None]]:
        """Every sample read once, fully decoded (a truncated file must fail here, not hours later), with its
        error or None."""
        from tqdm import tqdm

        for f in tqdm(self.files, desc=f"{desc} {self.split_dir}", unit="sample", leave=False, dynamic_ncols=True,
                      disable=not progress):
            try:
                self._check_present(f)
                self._load_files(f)
            except DatasetError as e:
                yield f, e
                continue
            yield f, None

    def _drop_bad(self) -> None:
        """Read every sample once; drop the broken ones with one warning line each, then say how many."""
        good = []
        for f, e in self._read_each(progress=len(self.files) >= 200 and sys.stderr.isatty()):
            if e is not None:
                self.skipped.append((f, str(e)))
                print(f"warning: skipping sample {f.name}: {e}", file=sys.stderr)
            else:
                good.append(f)
        if self.skipped:
            print(f"skipped {len(self.skipped)} bad sample(s) of {len(self.files)} in {self.split_dir}; "
                  f"using {len(good)}", file=sys.stderr)
        if not good:
            raise DatasetError(f"{self.split_dir}: all {len(self.files)} samples are broken (see warnings above)")
        self.files = good

    def verify(self, progress: bool = False, desc: str = "checking") -> None:
        """Read every sample once, fully decoded; the first broken one raises its one-line DatasetError.

        For a split that is read only after other work (validation after a training epoch, real rows after
        the generated ones): the error comes before that work, not after it.
        """
        for _f, e in self._read_each(progress, desc):
            if e is not None:
                raise e

    def __len__(self) -> int:
        return len(self.files)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def load(self, idx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Raw cropped sample: image (depth in [0,1] HxW, or RGB HxWx3 in [0,1]), corners, RGB uint8."""
        return self._load_files(self.files[idx])

    def _read_files(self, f: SampleFiles) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
        """The sample's cropped depth (metres; None in RGB mode), RGB (RGB mode only) and corners."""
        depth, rgb, corners, _ = self._read_named(f)
        return depth, rgb, corners

    def _read_named(self, f: SampleFiles) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, list[str]]:
        """:meth:`_read_files` and the corners' names (the label file's rows)."""
        depth = read_depth(f.depth, self.cfg.crop) if self.cfg.depth else None
        rgb = None if self.cfg.depth else read_rgb(f.rgb, self.cfg.crop)
        names, corners = read_corners_csv(f.csv, shape=(depth if depth is not None else rgb).shape[:2])
        if self.cfg.target == "tip":  # here, so that verify() and --skip_bad meet a missing tip too
            corners = tips_of(f.csv, names, corners)
        return depth, rgb, corners, names

    def _load_files(self, f: SampleFiles) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        depth, rgb, corners = self._read_files(f)
        return crop_and_normalise(depth, self.cfg.spec, rgb).image, corners, rgb

    def preprocessed(self, idx: int):
        """Sample ``idx`` through :func:`data.samples.preprocess.preprocess` without augmentation (for pictures)."""
        depth, rgb, corners = self._read_files(self.files[idx])
        return preprocess(depth, self.cfg.spec, rgb=rgb, corners=corners)

    def __getitem__(self, idx: int) -> dict:
        cfg = self.cfg
        f = self.files[idx]
        depth, rgb, corners, names = self._read_named(f)
        aug = None
        if cfg.augment:
            rng = np.random.default_rng([cfg.seed, self.epoch, idx])

            def aug(image: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                return augment(image, corners, rng, cfg.rotate, cfg.scale_aug, cfg.warp_aug, cfg.noise_aug)

        p = preprocess(depth, cfg.spec, rgb=rgb, corners=corners, augment=aug)
        geom, corners = p.geom, p.corners
        target = gaussian_heatmap(geom.to_input(corners), (geom.size, geom.size), cfg.sigma * geom.scale)
        # the corners' approach directions (sidecar): crop and letterbox keep angles, augmentation would not
        approach = read_approach(f.csv, names) if not cfg.augment else np.full(len(corners), np.nan)
        return {
            # for the evaluation's tape shift only: a median over the frame kept off the training loader's path
            "z_m": scene_depth(depth) if not cfg.augment else float("nan"),
            "fx": self.frame_fx.get(f.name, float("nan")),
            "image": p.x,
            "target": torch.from_numpy(target)[None],
            "corners": torch.from_numpy(corners.astype(np.float32)),
            "approach": torch.from_numpy(approach.astype(np.float32)),
            "geom": torch.from_numpy(geom.as_array()),
            "index": idx,
        }


def collate(batch: list[dict]) -> dict:
    """Stack a batch; corner lists are padded with NaN rows to the longest."""
    k = max(b["corners"].shape[0] for b in batch)
    corners = torch.full((len(batch), k, 2), float("nan"))
    approach = torch.full((len(batch), k), float("nan"))
    for i, b in enumerate(batch):
        corners[i, : b["corners"].shape[0]] = b["corners"]
        if "approach" in b:
            approach[i, : b["approach"].shape[0]] = b["approach"]
    return {
        "image": torch.stack([b["image"] for b in batch]),
        "target": torch.stack([b["target"] for b in batch]),
        "corners": corners,
        "approach": approach,
        "geom": torch.stack([b["geom"] for b in batch]),
        "index": torch.tensor([b["index"] for b in batch]),
        "z_m": torch.tensor([float(b.get("z_m", float("nan"))) for b in batch], dtype=torch.float64),
        "fx": torch.tensor([float(b.get("fx", float("nan"))) for b in batch], dtype=torch.float64),
    }


def tips_of(csv_path: Path, names: list[str], corners: np.ndarray) -> np.ndarray:
    """The visible corners' cloth tips from the sidecar, in place of their labels; a visible corner without one
    is an error naming the file (training on tips needs generated data, or sidecars that give them)."""
    tips = read_tips(csv_path, names)
    visible = np.isfinite(corners).all(axis=1)
    if (missing := visible & ~np.isfinite(tips).all(axis=1)).any():
        which = ", ".join(n for n, m in zip(names, missing) if m)
        raise DatasetError(f"{Path(csv_path).with_suffix('.json')}: no cloth tip for visible corner(s) {which} "
                           f"(--target tip reads them from the sidecar)")
    out = corners.copy()
    out[visible] = tips[visible]
    return out


def scene_depth(depth: np.ndarray | None) -> float:
    """The median valid depth of a cropped frame (metres): the table's distance, near enough to the towel's to
    turn millimetres on it into pixels; NaN without depth."""
    if depth is None:
        return float("nan")
    d = depth[np.isfinite(depth) & (depth > 0)]
    return float(np.median(d)) if d.size else float("nan")

