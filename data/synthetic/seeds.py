"""The seed registry: which generator seeds make training data and which are kept for testing.

One place, so that no training set can share a seed with a benchmark set:

- training and validation sets (``data.synthetic.generate --seed``, ``get_dataset.sh``, every recipe in the docs)
  use seeds ``0 <= seed < TRAIN_SEED_LIMIT`` (100000);
- the training campaign (:mod:`utils.tools.campaign`) draws chunk ``k`` of its training data from seeds
  ``CAMPAIGN_SEED_BASE + 3k .. + 3k + 2`` (50000 and up), one per set of the chunk;
- few-shot adaptation (:mod:`utils.tools.adapt`) fine-tunes on the K frames of domain row ``k`` (900 and up)
  drawn from ``ADAPT_SEED_BASE + k`` (70900 and up) and scores that domain with its benchmark seed;
- tuning sets (choices made on held-out data that is not the benchmark: the campaign's curve, the study of
  configurations) generate benchmark row ``k``'s definition with seed ``TUNING_SEED_BASE + k`` (80000 + k),
  inside the training range but used by no training set;
- the generalisation benchmark (:mod:`utils.tools.generalization`) generates row ``k`` with seed
  ``BENCHMARK_SEED_BASE + k`` (900000 + k); each row's number ``k`` is fixed in that module and never
  reused for another row.

A sample's randomness is drawn from ``(seed, index, attempt)`` only, so two sets with different seeds
share no sample.
"""

from __future__ import annotations

TRAIN_SEED_LIMIT = 100_000
CAMPAIGN_SEED_BASE = 50_000
CAMPAIGN_CHUNK_SEEDS = 3  # seeds per chunk: its wide procedural, wide physics and report procedural sets
TUNING_SEED_BASE = 80_000
ADAPT_SEED_BASE = 70_000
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


def campaign_seed(chunk: int, part: int) -> int:
    """The seed of set ``part`` (0..2) of the campaign's training chunk ``chunk``."""
    seed = CAMPAIGN_SEED_BASE + CAMPAIGN_CHUNK_SEEDS * chunk + part
    if chunk < 0 or not 0 <= part < CAMPAIGN_CHUNK_SEEDS or seed >= TUNING_SEED_BASE:
        raise ValueError(f"campaign chunk {chunk} part {part} has no seed below {TUNING_SEED_BASE}")
    return seed


def tuning_seed(row_number: int) -> int:
    """The seed of the tuning set drawn like benchmark row ``row_number``."""
    if not 0 <= row_number < TRAIN_SEED_LIMIT - TUNING_SEED_BASE:
        raise ValueError(f"tuning row number {row_number} outside 0..{TRAIN_SEED_LIMIT - TUNING_SEED_BASE - 1}")
    return TUNING_SEED_BASE + row_number


def adapt_seed(row_number: int) -> int:
    """The seed of the frames a few-shot adaptation fine-tunes on, for domain row ``row_number`` (900..999)."""
    if not 900 <= row_number < 1000:
        raise ValueError(f"adaptation domain row number {row_number} outside 900..999")
    return ADAPT_SEED_BASE + row_number
