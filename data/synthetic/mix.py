"""Combine datasets in the report's layout into one, by links, without copying a byte.

``python -m data.synthetic.mix --out DIR SRC [SRC ...]`` makes ``DIR/train_dataset`` from every source's
train split and ``DIR/val_dataset`` from the val splits of the sources named with ``--val`` (all of
them by default). Sample ``imageN`` of source ``k`` becomes ``s{k}_imageN``, so names never collide,
and ``DIR/mix.json`` records which source each prefix stands for.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from data.files.errors import DatasetError
from data.files.layout import natural_key

SAMPLE_EXTS = (".tif", ".tiff", ".png", ".csv", ".npy")


def _link_split(src: Path, dst: Path, prefix: str) -> int:
    n = 0
    for f in sorted(src.iterdir(), key=lambda p: natural_key(p.name)):
        if f.suffix.lower() not in SAMPLE_EXTS or f.name.startswith("."):
            continue
        target = dst / f"{prefix}{f.name}"
        os.symlink(f.resolve(), target)
        n += f.suffix == ".csv"
    return n


def mix(out: Path, sources: list[Path], val_sources: list[Path] | None = None, force: bool = False) -> dict:
    """Link the sources' splits into ``out``; returns the record also written as ``out/mix.json``."""
    out = Path(out)
    val_sources = sources if val_sources is None else val_sources
    for s in list(sources) + list(val_sources):  # before anything of an earlier mix is removed
        if not (Path(s) / "train_dataset").is_dir() and not (Path(s) / "val_dataset").is_dir():
            raise DatasetError(f"{s}: no train_dataset/ or val_dataset/ folder")
    if out.exists() and any(out.iterdir()):
        if not force:
            raise DatasetError(f"{out}: already exists and is not empty; use --force to replace it")
        # --force replaces a mix: links and its mix.json, never a dataset's own files
        real = [f for sub in ("train_dataset", "val_dataset") if (out / sub).is_dir()
                for f in (out / sub).iterdir() if not f.is_symlink()]
        if real or not (out / "mix.json").is_file():
            what = f"{real[0]} is a file, not a link" if real else "it has no mix.json"
            raise DatasetError(f"{out}: not a mix ({what}); --force replaces only a mix's links, so choose "
                               f"another --out")
        for sub in ("train_dataset", "val_dataset"):
            d = out / sub
            if d.is_dir():
                for f in d.iterdir():
                    f.unlink()
    (out / "train_dataset").mkdir(parents=True, exist_ok=True)
    (out / "val_dataset").mkdir(parents=True, exist_ok=True)
    record = {"sources": {}, "train": 0, "val": 0}
    for k, s in enumerate(dict.fromkeys([Path(p) for p in list(sources) + list(val_sources)])):
        prefix = f"s{k}_"
        entry = {"path": str(Path(s).resolve()), "train": 0, "val": 0}
        if s in [Path(p) for p in sources] and (s / "train_dataset").is_dir():
            entry["train"] = _link_split(s / "train_dataset", out / "train_dataset", prefix)
        if s in [Path(p) for p in val_sources] and (s / "val_dataset").is_dir():
            entry["val"] = _link_split(s / "val_dataset", out / "val_dataset", prefix)
        record["sources"][prefix] = entry
        record["train"] += entry["train"]
        record["val"] += entry["val"]
    tmp = out / ".mix.json.tmp"
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(tmp, out / "mix.json")
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m data.synthetic.mix", description=__doc__.splitlines()[0],
                                 allow_abbrev=False)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("sources", nargs="+", type=Path, help="dataset folders (each with train_dataset/, val_dataset/)")
    ap.add_argument("--val", nargs="+", type=Path, default=None,
                    help="the sources whose val split forms the mix's val split (default: all)")
    ap.add_argument("--force", action="store_true", help="replace the links of an existing mix in --out")
    a = ap.parse_args(argv)
    try:
        rec = mix(a.out, a.sources, a.val, a.force)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"mixed {len(rec['sources'])} sources into {a.out}: {rec['train']} train + {rec['val']} val samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
