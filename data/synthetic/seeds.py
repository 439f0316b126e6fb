"""The seed registry: which generator seeds make training data and which are kept for testing.

One place, so that no training set can share a seed with a benchmark set:

- training and validation sets (``data.synthetic.generate --seed``, ``get_dataset.sh``, every recipe in the docs)
  use seeds ``0 <= seed < TRAIN_SEED_LIMIT`` (100000);
- the generalisation benchmark (:mod:`utils.tools.generalization`) generates row ``k`` with seed
  ``BENCHMARK_SEED_BASE + k`` (900000 + k); each row's number ``k`` is fixed in that module and never
  reused for another row.

A sample's randomness is drawn from ``(seed, index, attempt)`` only, so two sets with different seeds
share no sample.
"""

from __future__ import annotations

TRAIN_SEED_LIMIT = 100_000
BENCHMARK_SEED_BASE = 900_000
BENCHMARK_ROWS = 100_000  # row numbers 0..99999, so benchmark seeds are 900000..999999


def benchmark_seed(row_number: int) -> int:
    """The seed of benchmark row ``row_number``."""
    if not 0 <= row_number < BENCHMARK_ROWS:
        raise ValueError(f"benchmark row number {row_number} outside 0..{BENCHMARK_ROWS - 1}")
    return BENCHMARK_SEED_BASE + row_number


def is_training_seed(seed: int) -> bool:
    return 0 <= seed < TRAIN_SEED_LIMIT


def is_benchmark_seed(seed: int) -> bool:
    return BENCHMARK_SEED_BASE <= seed < BENCHMARK_SEED_BASE + BENCHMARK_ROWS
