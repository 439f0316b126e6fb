"""A dataset's layout on disk: the sample files of a split folder, matched by stem, and the dataset fingerprint
(``python -m data.files.layout --fingerprint DIR``)."""

from __future__ import annotations

import hashlib
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from data.files.errors import DatasetError


def natural_key(text: str) -> list:
    """Sort key putting image2 before image10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


SAMPLE_FILE = re.compile(r"^image(\d+)(?:_[a-z]+)?\.[a-z0-9]+$", re.IGNORECASE)  # imageN.tif, imageN_rgb.png, ...
DEPTH_NAMES = ("{}.tif", "{}.tiff", "{}.npy", "{}_depth.tif", "{}_depth.png", "{}_depth.npy")
RGB_NAMES = ("{}.png", "{}_rgb.png")


def highest_sample_number(*folders: str | os.PathLike) -> int:
    """Highest N of any ``imageN*`` file in ``folders`` (a missing folder has none); -1 if none."""
    ns = [int(m.group(1)) for d in map(Path, folders) if d.is_dir() for p in d.iterdir()
          if (m := SAMPLE_FILE.match(p.name))]
    return max(ns, default=-1)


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
    for label in sorted(d.glob("*.csv"), key=lambda p: natural_key(p.name)):
        stem = label.stem
        depth = next((d / n.format(stem) for n in DEPTH_NAMES if (d / n.format(stem)).is_file()), None)
        rgb = next((d / n.format(stem) for n in RGB_NAMES if (d / n.format(stem)).is_file()), None)
        out.append(SampleFiles(stem, label, depth, rgb))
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



# --- dataset fingerprint --------------------------------------------------------
FINGERPRINT_SPLITS = ("train_dataset", "val_dataset")


def fingerprint_manifest(root: str | os.PathLike) -> str:
    """What :func:`dataset_fingerprint` hashes: one ``sha256sum`` line per sample file, in a fixed order.

    The order: split (train_dataset, then val_dataset; a missing or empty split folder is skipped), then the
    samples as the loader lists them (label CSVs in natural order of their stem: image2 before image10),
    then each sample's depth file (imageN.tif), RGB file (imageN.png) and labels (imageN.csv). A line is
    ``<SHA-256 of the file in hex>  <split>/<file name>``, exactly as ``sha256sum`` prints it.
    """
    root = Path(root)
    splits = [s for s in FINGERPRINT_SPLITS if (root / s).is_dir()]
    if not splits:
        raise DatasetError(f"{root}: no {' or '.join(FINGERPRINT_SPLITS)} folder to fingerprint")
    lines = []
    for split in splits:
        if not any((root / split).glob("*.csv")):
            continue  # an empty split has no sample files (list_samples would refuse it)
        for sample in list_samples(root / split):
            for f in (sample.depth, sample.rgb, sample.csv):
                if f is None:
                    continue
                h = hashlib.sha256()
                try:
                    with open(f, "rb") as fh:
                        for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                            h.update(block)
                except OSError as e:
                    raise DatasetError(f"{f}: cannot read ({e.strerror or e})") from e
                lines.append(f"{h.hexdigest()}  {split}/{f.name}\n")
    return "".join(lines)


def dataset_fingerprint(root: str | os.PathLike) -> str:
    """SHA-256 (hex) of :func:`fingerprint_manifest`: changes when any byte of any sample file changes.

    The same as ``cd ROOT && sha256sum FILE... | sha256sum`` over the files in the manifest's order.
    """
    return hashlib.sha256(fingerprint_manifest(root).encode()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m data.files.layout", description="Dataset files: fingerprint.")
    ap.add_argument("--fingerprint", metavar="DIR", required=True,
                    help="print the SHA-256 fingerprint of the dataset in DIR (train_dataset/, val_dataset/)")
    ap.add_argument("--manifest", action="store_true",
                    help="first print the sha256sum lines of the files it is computed from")
    args = ap.parse_args(argv)
    try:
        manifest = fingerprint_manifest(args.fingerprint)
    except DatasetError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    if args.manifest:
        print(manifest, end="")
    print(hashlib.sha256(manifest.encode()).hexdigest())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
