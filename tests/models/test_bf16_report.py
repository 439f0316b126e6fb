"""bf16 against fp32 over whole images: the report's metrics, scores and top-4 peaks may move by a few images
(K_IMAGES), stated and checked the same way on the default validation split (where it exists) and, on every
machine, on a small split in the detector's bf16 path (emulated where the CPU has no native bf16)."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from models import fused
from tests.helpers.cli import ROOT
from utils.heatmaps.peaks import find_peaks, find_peaks_torch
from utils.runtime import DTYPES, resolve_precision

# what the detector runs here at --precision auto: bf16 where the CPU has native bf16, else fp32 (an AVX-512 CPU
# without AVX512-BF16 has a oneDNN bf16 path, emulated, and runs fp32)
AUTO = DTYPES[resolve_precision("auto", torch.device("cpu"))]
SHIPPED = ROOT / "checkpoints" / "best_ckpt" / "model.pth"
DATA = Path(os.environ.get("TOWEL_DATA_DIR", ROOT / "data"))


# How far bf16 may move a report. bf16 keeps 8 mantissa bits through ~30 layers, which moves a heatmap by up to 0.05
# of a target's 1 (0.03 on the first model, 0.042 on the wide one). That flips the few peaks that sit on an edge:
# near the relative threshold, in a near-tie of two ranked peaks, at the 8 px match radius. On the 88 validation
# images a CPU with native bf16 changed one image's score (recall 76.610 against fp32's 76.894: one corner of a
# four-corner image, 100 / (88 * 4); that image's 2- and 3-precision with it). K_IMAGES allows one more image; a
# path that is wrong everywhere (garbage, a lost or shifted peak in every image) changes them all.
K_IMAGES = 2
HEAT_ERR = 0.05  # the heatmaps' largest difference (targets peak at 1), from the figures above
METRICS = ("recall", "precision1", "precision2", "precision3", "precision4")
COUNTED = {"recall": None, **{f"precision{n}": f"images_with_{n}_peaks" for n in range(1, 5)}}


def _val_batches(cfg):
    from utils.builders import make_dataset, make_loader

    ds = make_dataset(cfg, "val", train=False)
    return make_loader(ds, cfg, shuffle=False, device=torch.device("cpu"))


def _passes(nets: dict, cfg) -> tuple[dict, list, float]:
    """Each net's ranked peaks (crop pixels) and report scores over cfg's validation split, the corners, and the
    largest difference of the "fast" heatmaps from the "fp32" ones. The batched peak finder's peaks are checked
    against the numpy reference's on every heatmap."""
    from utils.metrics.report import score_image
    from utils.training.epoch import EvalSettings, peaks_in_image_frame

    ev = EvalSettings(cfg.peaks.min_distance, cfg.peaks.peak_threshold, cfg.eval.match_px)
    md = ev.min_distance * cfg.data.input_size / 495
    out = {k: {"peaks": [], "scores": []} for k in nets}
    corners, worst = [], 0.0
    with torch.no_grad():
        for batch in _val_batches(cfg):
            heat = {k: net(batch["image"]) for k, net in nets.items()}
            worst = max(worst, float((heat["fast"] - heat["fp32"]).abs().max()))
            corners += [c.numpy() for c in batch["corners"]]
            for k, h in heat.items():
                pk = peaks_in_image_frame(h, batch["geom"], ev)
                out[k]["peaks"] += pk
                out[k]["scores"] += [score_image(p, c.numpy(), ev.match_px) for (p, _), c in zip(pk, batch["corners"])]
                for hh, (got_pk, got_val) in zip(h[:, 0].numpy(), find_peaks_torch(h, md, ev.peak_threshold)):
                    ref_pk, ref_val = find_peaks(hh, md, ev.peak_threshold)
                    np.testing.assert_array_equal(got_pk, ref_pk)
                    np.testing.assert_array_equal(got_val, ref_val)
    return out, corners, worst


def _what_is_scored(s) -> tuple:
    """What the report reads of an image: its visible corners, how many of the top 4 peaks it has, their flags."""
    return s.n_visible, min(s.n_peaks, 4), tuple(s.tp[:4].tolist())


def _peaks_moved(a: np.ndarray, va: np.ndarray, b: np.ndarray, px: float) -> bool:
    """The top 4 peaks differ beyond rounding: another count, one moved more than 3 input px (a flat top), or a
    reordering of peaks whose fp32 values are not within 0.5% (a near-tie)."""
    a, b, va = a[:4], b[:4], va[:4]
    if len(a) != len(b):
        return True
    for i in range(len(a)):
        j = int(np.argmin(np.hypot(*(b - a[i]).T)))
        if float(np.hypot(*(b[j] - a[i]))) > 3 * px + 1e-6:
            return True
        if j != i and abs(va[i] - va[j]) > 0.005 * va[i]:
            return True
    return False


def assert_like_fp32(res: dict, worst: float, px: float, k: int = K_IMAGES) -> None:
    """The "fast" pass against the "fp32" one: at most ``k`` images scored differently or with moved peaks, each
    report metric within the weight of ``k`` images (100 / the images it averages, per image), heatmaps within
    HEAT_ERR. ``px``: cropped-frame pixels per input pixel."""
    from utils.metrics.report import summarize

    ref, fast = res["fp32"], res["fast"]
    changed = [i for i, (a, b) in enumerate(zip(ref["scores"], fast["scores"]))
               if _what_is_scored(a) != _what_is_scored(b)]
    assert len(changed) <= k, f"{len(changed)} of {len(ref['scores'])} images scored differently: {changed}"
    moved = [i for i, ((a, va), (b, _)) in enumerate(zip(ref["peaks"], fast["peaks"])) if _peaks_moved(a, va, b, px)]
    assert len(moved) <= k, f"{len(moved)} of {len(ref['peaks'])} images with other top-4 peaks: {moved}"
    s_ref, s_fast = summarize(ref["scores"]), summarize(fast["scores"])
    n_rec = sum(s.n_visible > 0 for s in ref["scores"])
    for m in METRICS:
        n = n_rec if COUNTED[m] is None else min(s_ref[COUNTED[m]], s_fast[COUNTED[m]])
        if n == 0:  # no image qualifies in one of them: both NaN, or as many images apart as the other counts
            assert max(s_ref[COUNTED[m]], s_fast[COUNTED[m]]) <= k, (m, s_ref, s_fast)
            continue
        assert abs(s_fast[m] - s_ref[m]) <= k * 100.0 / n + 1e-9, (m, s_fast[m], s_ref[m], f"{k} of {n} images")
    assert worst <= HEAT_ERR, worst


def _fast_and_plain(model, net) -> dict:
    return {"fp32": lambda x: model(x, last_only=True)[-1], "fast": net}


def test_bf16_over_a_small_split_like_fp32_on_every_machine(tmp_path) -> None:
    """The validation-split comparison below, in bf16 on every machine (CI has no dataset): the shipped model on
    four towels, through the detector's bf16 path (utils.live.inference.torch_network: the fused one where oneDNN
    has bf16, else autocast; bf16 is emulated on a CPU without native bf16, slower but rounded the same)."""
    from tests.helpers.towels import write_towel_split
    from utils.builders import load_for_inference
    from utils.config import Config
    from utils.live.inference import torch_network
    from utils.metrics.report import summarize

    write_towel_split(tmp_path / "val_dataset", 4)
    cfg = Config.of(data_dir=str(tmp_path), batch_size=4)
    model, _ = load_for_inference(str(SHIPPED), cfg, set())
    model.eval()
    # a copy: the autocast path turns the model it is given to channels_last
    bf16 = torch_network(copy.deepcopy(model), "bf16", torch.device("cpu"))
    res, corners, worst = _passes(_fast_and_plain(model, bf16), cfg)
    assert len(corners) == 4
    # fp32 finds every corner: a bf16 path that loses or moves them has something to lose
    assert summarize(res["fp32"]["scores"])["recall"] == 100.0
    assert_like_fp32(res, worst, 495 / cfg.data.input_size)


@pytest.mark.skipif(not fused.available(torch.float32), reason="needs torch with oneDNN (mkldnn)")
@pytest.mark.skipif(not (DATA / "val_dataset").is_dir(), reason="no default dataset (bash data/get_dataset.sh, "
                                                                  "or TOWEL_DATA_DIR=its folder)")
def test_shipped_model_fast_path_over_the_validation_split() -> None:
    """fp32 model against the fused path at --precision auto (bf16 where the CPU has it, else fp32) on the 88
    validation images: the report's metrics, scores and top-4 peaks within K_IMAGES images (assert_like_fp32), F1
    counts within one corner, heatmaps within HEAT_ERR; on both, the batched peak finder's peaks equal the numpy
    reference's."""
    from utils.builders import load_for_inference
    from utils.config import Config
    from utils.metrics.f1 import f1_at

    cfg = Config.of(data_dir=str(DATA))
    model, _ = load_for_inference(str(SHIPPED), cfg, set())
    model.eval()
    net = fused.FusedHourglass(model, AUTO)
    res, corners, worst = _passes(_fast_and_plain(model, lambda x: net(x)[-1]), cfg)
    assert len(corners) == 88
    assert_like_fp32(res, worst, 495 / cfg.data.input_size)
    # the F1 sweep rescans the peaks' scores at 99 thresholds, so a bf16 score moved across one of them can move
    # one match (seen on the wide model: TP 206 against 207): counts within one corner, F1 within 0.5 points,
    # the chosen threshold within two steps
    f_fast, f_ref = f1_at(res["fast"]["peaks"], corners), f1_at(res["fp32"]["peaks"], corners)
    for k in ("tp", "fp", "fn"):
        assert abs(f_fast[k] - f_ref[k]) <= 1, (k, f_fast[k], f_ref[k])
    assert abs(f_fast["f1"] - f_ref["f1"]) <= 0.5
    assert abs(f_fast["threshold"] - f_ref["threshold"]) <= 0.021
