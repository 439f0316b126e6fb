"""Memory soak: resident memory per epoch over a small run; it must not grow after the first epoch.

``python -m utils.tools.memory_soak [--epochs 20] [--workers 0] [--limit 5]`` trains a tiny model on generated
data with TensorBoard scalars, histograms and images on, prints the RSS after every epoch and the
growth from the end of the first epoch to the end of the last, and exits 1 if it exceeds ``--limit`` %.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
from pathlib import Path

from utils.runtime import resident_mib


def soak(epochs: int = 20, workers: int = 0, samples: int = 6, input_size: int = 64, features: int = 16,
         quiet: bool = True) -> list[float]:
    """Run ``epochs`` epochs; return the RSS (MiB) measured after each one."""
    import contextlib
    import io

    import utils.training.train as train
    from data.synthetic.tiny import write_dataset
    from utils.config import parse_config

    rss: list[float] = []
    real_epoch = train.train_one_epoch

    def measured(*args, **kwargs):
        # Called at the start of each epoch, i.e. after the previous epoch's logging and checkpoints.
        if kwargs.get("epoch", args[7] if len(args) > 7 else 0) > 0:
            gc.collect()
            rss.append(resident_mib())
            print(f"epoch {len(rss) - 1:3d}: RSS {rss[-1]:8.1f} MiB", file=sys.__stdout__, flush=True)
        return real_epoch(*args, **kwargs)

    with tempfile.TemporaryDirectory(prefix="soak_") as tmp:
        data = write_dataset(Path(tmp) / "d", n_train=samples, n_val=max(2, samples // 3), seed=0)
        cfg, given = parse_config([
            "--data_dir", str(data), "--num_epochs", str(epochs), "--ckpt_dir", f"{tmp}/ck",
            "--log_dir", f"{tmp}/logs", "--log_images", "True", "--workers", str(workers), "--precision", "fp32",
            "--features", str(features), "--input_size", str(input_size), "--batch_size", "2", "--rotate", "10",
        ])
        train.train_one_epoch = measured
        try:
            out = io.StringIO()
            with contextlib.redirect_stdout(out) if quiet else contextlib.nullcontext():
                train.fit(cfg, given, show_progress=False)
        finally:
            train.train_one_epoch = real_epoch
        gc.collect()
        rss.append(resident_mib())
        print(f"epoch {len(rss) - 1:3d}: RSS {rss[-1]:8.1f} MiB", flush=True)
    return rss


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--workers", type=int, default=0, help="data loader workers (0 = load in this process)")
    p.add_argument("--samples", type=int, default=6)
    p.add_argument("--limit", type=float, default=5.0, help="allowed growth after the first epoch, percent")
    args = p.parse_args(argv)
    rss = soak(args.epochs, args.workers, args.samples)
    first, last, peak = rss[0], rss[-1], max(rss)
    growth = 100.0 * (last - first) / first
    print(f"RSS after epoch 0: {first:.1f} MiB; after epoch {len(rss) - 1}: {last:.1f} MiB; peak {peak:.1f} MiB; "
          f"growth {growth:+.2f}% (limit {args.limit:.1f}%)")
    return 0 if growth <= args.limit else 1


if __name__ == "__main__":
    sys.exit(main())
