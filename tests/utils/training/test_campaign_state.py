"""The campaign's arithmetic: its position in the data stream, the warm-up, the weight average, the packed state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.synthetic.seeds import TUNING_SEED_BASE, campaign_seed, is_benchmark_seed, tuning_seed
from utils.training.campaign import (
    CampaignError,
    CampaignSettings,
    Position,
    ema_update,
    next_batch,
    pack,
    unpack,
    warmup_lr,
)


def test_position_moves_through_a_pass_then_the_next_pass_then_the_next_chunk() -> None:
    p = Position(3, 0, 0)
    assert p.advance(4, 10, 2) == Position(3, 0, 4)
    assert Position(3, 0, 8).advance(2, 10, 2) == Position(3, 1, 0)  # the pass's last, short batch
    assert Position(3, 1, 8).advance(2, 10, 2) == Position(4, 0, 0)
    assert Position(3, 0, 8).advance(2, 10, 1) == Position(4, 0, 0)  # one pass per chunk
    assert Position(3, 1, 0).epoch(2) == 7 and Position(0, 0, 5).epoch(2) == 0


def test_a_pass_shows_every_sample_once_and_a_resumed_pass_continues_it() -> None:
    size, batch, seed = 10, 4, 7
    pos, seen = Position(2, 1, 0), []
    while pos.chunk == 2 and pos.pass_ == 1:
        b = next_batch(pos, size, batch, seed)
        seen += b
        pos = pos.advance(len(b), size, 2)
    assert sorted(seen) == list(range(size))
    assert [len(next_batch(Position(2, 1, o), size, batch, seed)) for o in (0, 4, 8)] == [4, 4, 2]
    # a run resumed at offset 4 draws what the uninterrupted one drew after its first batch
    assert next_batch(Position(2, 1, 4), size, batch, seed) == seen[4:8]
    # another pass, chunk or seed is another order
    assert next_batch(Position(2, 0, 0), size, size, seed) != seen
    assert next_batch(Position(3, 1, 0), size, size, seed) != seen
    assert next_batch(Position(2, 1, 0), size, size, seed + 1) != seen


def test_warmup_is_linear_over_its_steps_then_flat() -> None:
    assert warmup_lr(0, 1e-4, 100) == pytest.approx(1e-6)
    assert warmup_lr(49, 1e-4, 100) == pytest.approx(5e-5)
    assert warmup_lr(99, 1e-4, 100) == pytest.approx(1e-4)
    assert warmup_lr(5000, 1e-4, 100) == pytest.approx(1e-4)
    assert warmup_lr(0, 1e-4, 0) == 1e-4


def test_ema_averages_parameters_and_copies_buffers() -> None:
    m = torch.nn.BatchNorm1d(2)
    with torch.no_grad():
        m.weight.copy_(torch.tensor([1.0, 3.0]))
        m.running_mean.copy_(torch.tensor([5.0, 6.0]))
    ema = {k: torch.zeros_like(v) if v.is_floating_point() else v.clone() for k, v in m.state_dict().items()}
    ema_update(ema, m, 0.9)
    assert torch.allclose(ema["weight"], torch.tensor([0.1, 0.3]))  # 0.9 * 0 + 0.1 * w
    ema_update(ema, m, 0.9)
    assert torch.allclose(ema["weight"], torch.tensor([0.19, 0.57]))  # 0.9 * 0.1 + 0.1 * 1
    assert torch.equal(ema["running_mean"], torch.tensor([5.0, 6.0]))  # the weights' own statistics
    assert torch.equal(ema["bias"], torch.zeros(2))  # bias 0 stays 0


def test_pack_halves_floats_and_keeps_integers() -> None:
    sd = {"w": torch.tensor([1.0, 1.0 + 2 ** -12, 3.14159]), "n": torch.tensor(7)}
    p = pack(sd)
    assert p["w"].dtype == torch.float16 and p["n"].dtype == torch.int64 and int(p["n"]) == 7
    back = unpack(p)
    assert back["w"].dtype == torch.float32
    assert torch.allclose(back["w"], sd["w"], rtol=2 ** -11)
    assert float(back["w"][1]) == 1.0  # below float16's resolution: rounded, as the docstring says


def test_the_shipped_model_state_fits_a_commit() -> None:
    from utils.builders import model_from_dict

    model = model_from_dict({"channels": "dec", "depth": True, "stacks": 2, "blocks": 1, "features": 128,
                             "joints": 1})
    n_bytes = 2 * sum(v.numel() * v.element_size() for v in pack(model.state_dict()).values())  # weights and EMA
    assert n_bytes < 10e6, n_bytes


def test_settings_refuse_unknown_keys() -> None:
    d = CampaignSettings().to_dict()
    assert CampaignSettings.from_dict(d) == CampaignSettings()
    with pytest.raises(CampaignError, match="unknown keys"):
        CampaignSettings.from_dict({**d, "momentum": 0.9})


def test_campaign_and_tuning_seeds_are_training_seeds_apart_from_each_other() -> None:
    chunk_seeds = {campaign_seed(k, p) for k in range(500) for p in range(3)}
    assert len(chunk_seeds) == 1500 and min(chunk_seeds) == 50_000 and max(chunk_seeds) < TUNING_SEED_BASE
    assert tuning_seed(61) == 80_061 and not is_benchmark_seed(tuning_seed(61))
    with pytest.raises(ValueError):
        campaign_seed(10_000, 0)  # would reach the tuning seeds
    with pytest.raises(ValueError):
        campaign_seed(0, 3)
    assert np.all(np.array(sorted(chunk_seeds)) == np.arange(50_000, 51_500))
