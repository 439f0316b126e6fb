"""Where the project lies, and how the tests run its command lines in a child process."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# a tiny run's flags: seconds per epoch on one core
TINY = ["--precision", "fp32", "--features", "16", "--input_size", "64", "--workers", "0", "--batch_size", "2",
        "--log_dir=", "--log_images", "False"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}  # one thread: shared machine, bit-exact
