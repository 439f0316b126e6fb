"""Few-shot adaptation, measured: fine-tune the shipped model on K frames of a domain it has not seen.

``python -m utils.tools.adapt [--ckpt CKPT] [--domains far,wide_angle,thick | DIR] [--k 10,30,100]
[--steps S] [--replay both|on|off] [--out results/adaptation]``

A *domain* is generated with settings outside the wide profile's ranges (:data:`DOMAINS`: a camera at
2.2-2.6 m, a wide-angle lens near fx 300 px, cloth 12-20 mm thick) or is a folder of the user's own labelled
frames in the report's layout (``DIR/train_dataset`` gives the K frames, ``DIR/val_dataset`` the test). For each
domain and K the tool fine-tunes from ``--ckpt`` for ``--steps`` optimizer steps of batch 4 (the recipe's
augmentations, RMSprop warmed up over the first steps), with replay (half of each batch drawn from wide-profile
frames, against forgetting) or without, and scores the result on ``--test_num`` other frames of the domain and on
every benchmark row (``--bench_num`` frames each, the benchmark's own seeds): what it gains and what it forgets.
It writes ``OUT/adaptation.md`` and ``OUT/adaptation.json``; a run's fine-tuned checkpoints stay in ``--work``.

Seeds (data/synthetic/seeds.py): a domain's K frames come from ``adapt_seed(number)``, its test frames from its
benchmark seed (row numbers 901 and up), the replay frames from ``adapt_seed(900)``; no training or benchmark set
shares them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from data.synthetic.seeds import adapt_seed
from utils.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from utils.tools.campaign import shown
from utils.tools.generalization import Row

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CKPT = ROOT / "checkpoints" / "best_ckpt" / "model.pth"
DEFAULT_WORK = ROOT / ".cache" / "adapt"
DEFAULT_OUT = ROOT / "results" / "adaptation"
REPLAY_ROW = 900  # the wide profile as it trains: the replay frames' seed number
# Domains outside the wide profile's ranges (data/synthetic/wide.py: height 0.6-2.0 m, fx 360-620 px,
# thickness 1-8 mm); row numbers 901.. are theirs in the seed registry.
DOMAINS: dict[str, Row] = {
    "far": Row(901, "domain", "far", "camera 2.2-2.6 m above the table", (("height_range", [2.2, 2.6]),)),
    "wide_angle": Row(902, "domain", "wide_angle", "wide-angle lens, fx 280-320 px", (("fx_range", [280.0, 320.0]),)),
    "thick": Row(903, "domain", "thick", "cloth 12-20 mm thick", (("thickness_range", [0.012, 0.02]),)),
}
BATCH = 4
WARMUP = 20  # RMSprop's square average starts at zero: its first steps are far larger than lr without this


@dataclass
class Domain:
    name: str
    title: str
    pool: Path  # split folder of the frames fine-tuned on (the first K)
    test: Path  # split folder scored


def domain_sets(names: list[str], work: Path, k_max: int, test_num: int) -> list[Domain]:
    """Generated (or given) domains, their frames made where missing."""
    from utils.tools import generalization as gb

    out = []
    for name in names:
        if name in DOMAINS:
            row = DOMAINS[name]
            pool, _ = gb.ensure_row(row, k_max, work / "pool", workers=1, seed=adapt_seed(row.number))
            test, _ = gb.ensure_row(row, test_num, work / "test", workers=1)
            out.append(Domain(name, row.title, pool / "val_dataset", test / "val_dataset"))
            continue
        d = Path(name)
        if not (d / "train_dataset").is_dir() or not (d / "val_dataset").is_dir():
            raise UserError(f"--domains {name}: neither a generated domain ({', '.join(DOMAINS)}) nor a folder with "
                            f"train_dataset/ and val_dataset/")
        out.append(Domain(d.name, f"frames of {d}", d / "train_dataset", d / "val_dataset"))
    return out


def replay_set(work: Path, num: int) -> Path:
    from utils.tools import generalization as gb

    row = Row(REPLAY_ROW, "replay", "wide", "wide profile (replay)")
    folder, _ = gb.ensure_row(row, num, work / "replay", workers=1, seed=adapt_seed(REPLAY_ROW))
    return folder / "val_dataset"


def bench_sets(work: Path, num: int, keys: list[str] | None = None) -> list[tuple[Row, Path, list[str]]]:
    from utils.tools import generalization as gb

    sets = []
    for row in [gb.ROW_BY_KEY[k] for k in keys] if keys else gb.ROWS:
        folder, _ = gb.ensure_row(row, num, work / "bench", workers=1)
        names, _ = gb.row_selection(row, folder)
        sets.append((row, folder / "val_dataset", names))
    return sets


# --- scoring ----------------------------------------------------------------------------------------------------
def score(ckpt: Path, label: str, domain: Domain, bench, precision: str, input_size: int = 0) -> dict:
    """Recall and 1-precision on the domain's test frames, and the benchmark's median over its rows;
    ``input_size`` > 0 reads the checkpoint at that network input instead of its own."""
    from utils.tools import generalization as gb

    col = gb.load_column(label, str(ckpt), "cpu", precision, BATCH, input_size=input_size)
    res = gb.evaluate_folder(col, domain.test)
    rows = []
    for row, folder, names in bench:
        r = gb.evaluate_folder(col, folder, names=names)
        rows.append((row.key, r["recall"], r["precision1"]))
    summary = gb.column_summary(rows)
    return {"recall": res["recall"], "precision1": res["precision1"], "images": res["images"],
            "bench_median_recall": summary["median_recall"], "bench_median_precision1": summary["median_precision1"],
            "bench_rows": rows}


# --- fine-tuning ----------------------------------------------------------------------------------------------
def recipe_dataset(folder: Path, data_config: dict, seed: int, first: int = 0):
    """A split folder read with the checkpoint's preprocessing and the recipe's augmentations."""
    from data.samples.dataset import CornerDataset
    from utils.builders import data_config as make_data_config
    from utils.config import Config
    from utils.training.campaign import CampaignSettings

    s = CampaignSettings()
    cfg = Config.of(**data_config, rotate=s.rotate, scale_aug=s.scale_aug, warp_aug=s.warp_aug,
                    noise_aug=s.noise_aug, seed=seed)
    ds = CornerDataset(folder, make_data_config(cfg, train=True))
    if first:
        if len(ds.files) < first:
            raise DatasetError(f"{folder}: {len(ds.files)} samples, fewer than K = {first}")
        ds.files = ds.files[:first]
    return ds


class Cycle:
    """Endless draws from a dataset in reshuffled passes; each pass its own augmentations (the epoch)."""

    def __init__(self, ds, seed: int):
        self.ds, self.rng, self.epoch, self.order = ds, np.random.default_rng(seed), -1, []

    def take(self, n: int) -> list[dict]:
        out = []
        for _ in range(n):
            if not self.order:
                self.epoch += 1
                self.ds.set_epoch(self.epoch)
                self.order = list(self.rng.permutation(len(self.ds)))
            out.append(self.ds[int(self.order.pop())])
        return out


def batch_items(own: Cycle, wide: Cycle | None, batch: int = BATCH) -> list[dict]:
    """One batch: all from the domain's K frames, or half of it replayed from wide-profile frames."""
    n_replay = batch // 2 if wide is not None else 0
    return own.take(batch - n_replay) + (wide.take(n_replay) if wide is not None else [])


def at_input(ckpt: dict, input_size: int) -> dict:
    """The checkpoint with its preprocessing at network input ``input_size`` (0: unchanged). The hourglass is
    fully convolutional, so the same weights run at any multiple of 64; a larger input shows a small towel (a far
    camera, a wide-angle lens) at the apparent size it was trained on."""
    if not input_size or input_size == ckpt["data_config"].get("input_size"):
        return ckpt
    return {**ckpt, "data_config": {**ckpt["data_config"], "input_size": int(input_size)}}


def finetune(ckpt: dict, domain: Domain, k: int, replay: Path | None, steps: int, lr: float, precision: str,
             seed: int = 0) -> tuple[dict, dict]:
    """The fine-tuned weights and what the run cost (steps, samples, minutes, threads); the frames are read with
    ``ckpt``'s data_config (see :func:`at_input`)."""
    from data.samples.dataset import collate
    from utils.builders import model_from_dict
    from utils.runtime import resolve_precision
    from utils.training.campaign import train_step, warmup_lr

    precision = resolve_precision(precision, torch.device("cpu"))
    torch.manual_seed(seed)
    model = model_from_dict(ckpt["model_config"])
    model.load_state_dict(ckpt["model_state_dict"])
    model = model.to(memory_format=torch.channels_last).train()
    opt = torch.optim.RMSprop(model.parameters(), lr=lr)
    own = Cycle(recipe_dataset(domain.pool, ckpt["data_config"], seed, first=k), seed)
    wide = Cycle(recipe_dataset(replay, ckpt["data_config"], seed + 1), seed + 1) if replay is not None else None
    t0, losses = time.time(), []
    for step in range(steps):
        items = batch_items(own, wide)
        for g in opt.param_groups:
            g["lr"] = warmup_lr(step, lr, WARMUP)
        losses.append(train_step(model, opt, collate(items), torch.channels_last, precision))
    model.eval()
    cost = {"steps": steps, "samples": steps * BATCH, "minutes": (time.time() - t0) / 60,
            "threads": torch.get_num_threads(), "precision": precision,
            "loss_first": float(np.mean(losses[:10])) if losses else float("nan"),
            "loss_last": float(np.mean(losses[-10:])) if losses else float("nan")}
    state = {k_: v.detach().float() if v.is_floating_point() else v for k_, v in model.state_dict().items()}
    return state, cost


# --- the table ----------------------------------------------------------------------------------------------
def _f(v, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def table(results: dict) -> str:
    lines = ["| domain | K | replay | input | steps | minutes (threads) | recall before -> after "
             "| 1-precision before -> after | benchmark median recall before -> after |",
             "|---|---|---|---|---|---|---|---|---|"]
    base = results["base"]
    for r in results["runs"]:
        b = base[r["domain"]]
        lines.append(f"| {r['domain']} | {r['k']} | {'yes' if r['replay'] else 'no'} | "
                     f"{r.get('input_size', results['settings'].get('trained_input', '-'))} | {r['cost']['steps']} | "
                     f"{_f(r['cost']['minutes'])} ({r['cost']['threads']}) | {_f(b['recall'])} -> "
                     f"{_f(r['score']['recall'])} | {_f(b['precision1'])} -> {_f(r['score']['precision1'])} | "
                     f"{_f(b['bench_median_recall'])} -> {_f(r['score']['bench_median_recall'])} |")
    return "\n".join(lines)


def write_results(out: Path, results: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "adaptation.json", (json.dumps(results, indent=1) + "\n").encode())
    s = results["settings"]
    resized = results.get("base_at_input") or {}

    def line(d: dict) -> str:
        out = f"- **{d['name']}**: {d['title']}; {d['test_images']} test frames"
        if d["name"] in resized:
            r = resized[d["name"]]
            out += (f"; the model before fine-tuning read at input {s['input_size']}: recall {_f(r['recall'])}, "
                    f"1-precision {_f(r['precision1'])}, benchmark median {_f(r['bench_median_recall'])}")
        return out

    doms = "\n".join(line(d) for d in results["domains"])
    md = (f"# Few-shot adaptation\n\n`{results['command']}`\n\n"
          f"Fine-tuned from `{s['ckpt']}` on K frames of each domain: {s['steps']} steps of batch {BATCH}, lr "
          f"{s['lr']:g} (warm-up {WARMUP} steps), the recipe's augmentations; with replay half of each batch is "
          f"drawn from {s['replay_num']} wide-profile frames. Scored on the domain's test frames and on the "
          f"{len(results['base'][results['domains'][0]['name']]['bench_rows'])} benchmark rows ({s['bench_num']} "
          f"frames each; the median over the rows). Before: the model at its own input "
          f"({s.get('trained_input', '-')}); after: at the input column (the fine-tune's, stored in its checkpoint). "
          f"Machine: {s['machine']}.\n\n{doms}\n\n{table(results)}\n")
    atomic_write_bytes(out / "adaptation.md", md.encode())


def machine() -> str:
    from utils.tools.campaign import cpu_flags
    from utils.tools.campaign import machine as name

    return f"{name()}, {cpu_flags()}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m utils.tools.adapt", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", default=str(DEFAULT_CKPT), help="the model adapted")
    ap.add_argument("--domains", default=",".join(DOMAINS),
                    help=f"comma-separated: generated domains ({', '.join(DOMAINS)}) or folders of your own frames "
                         "(DIR/train_dataset for K, DIR/val_dataset scored)")
    ap.add_argument("--k", default="10,30,100", help="frames fine-tuned on, comma-separated")
    ap.add_argument("--steps", type=int, default=100, help="optimizer steps of each fine-tune (batch 4)")
    ap.add_argument("--lr", type=float, default=1e-4, help="RMSprop learning rate after the warm-up")
    ap.add_argument("--replay", default="both", choices=("both", "on", "off"),
                    help="half of each batch from wide-profile frames (on), none (off), or both runs")
    ap.add_argument("--replay_k", default="", help="with --replay both: the K values also run without replay "
                                                   "(default: every K)")
    ap.add_argument("--replay_num", type=int, default=200, help="wide-profile frames replayed")
    ap.add_argument("--test_num", type=int, default=200, help="test frames of a generated domain")
    ap.add_argument("--bench_num", type=int, default=30, help="frames per benchmark row")
    ap.add_argument("--bench_rows", default="", help="benchmark row keys scored, comma-separated (default: every "
                                                     "row; the median is over these)")
    ap.add_argument("--input_size", type=int, default=0,
                    help="fine-tune (and store in the adapted checkpoint) this network input, a multiple of 64 (0: the "
                         "checkpoint's); the model before fine-tuning is also scored at it")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--work", default=str(DEFAULT_WORK), help="generated frames and fine-tuned checkpoints")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder of adaptation.md and adaptation.json")
    args = ap.parse_args(argv)
    from utils.tools import generalization as gb

    try:
        ks = sorted({int(v) for v in args.k.split(",") if v.strip()})
        no_replay_ks = {int(v) for v in args.replay_k.split(",") if v.strip()} or set(ks)
        if not ks or min(ks) < 1:
            raise UserError(f"--k {args.k}: positive frame counts, e.g. 10,30,100")
        if args.steps < 1:
            raise UserError(f"--steps {args.steps}: at least 1")
        if args.input_size < 0 or args.input_size % 64:
            raise UserError(f"--input_size {args.input_size}: a positive multiple of 64 (the hourglass pools the "
                            f"input 64 times), or 0 for the checkpoint's")
        if args.threads:
            torch.set_num_threads(args.threads)
        work, out = Path(args.work), Path(args.out)
        ckpt = read_checkpoint(args.ckpt)
        for key in ("model_state_dict", "model_config", "data_config"):
            if key not in ckpt:
                raise CheckpointError(f"{args.ckpt}: no {key}; adaptation starts from a trained model")
        trained_input = int(ckpt["data_config"].get("input_size", 0) or 0)
        tuned = at_input(ckpt, args.input_size)
        size = int(tuned["data_config"].get("input_size", 0) or 0)
        keys = [k.strip() for k in args.bench_rows.split(",") if k.strip()]
        if unknown := [k for k in keys if k not in gb.ROW_BY_KEY]:  # before minutes of generation, not after
            raise UserError(f"--bench_rows {','.join(unknown)}: no such benchmark row (there are "
                            f"{', '.join(gb.ROW_BY_KEY)})")
        print("adapt: generating (or reusing) the frames", flush=True)
        domains = domain_sets([d.strip() for d in args.domains.split(",") if d.strip()], work, max(ks), args.test_num)
        replay = replay_set(work, args.replay_num) if args.replay != "off" else None
        bench = bench_sets(work, args.bench_num, keys)
        results = {"command": "python -m utils.tools.adapt " + " ".join(argv if argv is not None else sys.argv[1:]),
                   "settings": {"ckpt": shown(args.ckpt), "steps": args.steps, "lr": args.lr,
                                "replay_num": args.replay_num, "bench_num": args.bench_num, "machine": machine(),
                                "trained_input": trained_input, "input_size": size},
                   "domains": [], "base": {}, "base_at_input": {}, "runs": []}
        for dom in domains:
            base = score(Path(args.ckpt), "before", dom, bench, args.precision)
            results["base"][dom.name] = base
            results["domains"].append({"name": dom.name, "title": dom.title, "test_images": base["images"]})
            print(f"adapt: {dom.name} before: recall {base['recall']:.1f} 1-precision {base['precision1']:.1f}, "
                  f"benchmark median {base['bench_median_recall']:.1f}", flush=True)
            if size != trained_input:
                r = score(Path(args.ckpt), f"before@{size}", dom, bench, args.precision, input_size=size)
                results["base_at_input"][dom.name] = r
                print(f"adapt: {dom.name} before, read at input {size}: recall {r['recall']:.1f} 1-precision "
                      f"{r['precision1']:.1f}, benchmark median {r['bench_median_recall']:.1f}", flush=True)
            for k in ks:
                modes = {"both": (True, False), "on": (True,), "off": (False,)}[args.replay]
                for rep in modes:
                    if not rep and args.replay == "both" and k not in no_replay_ks:
                        continue
                    state, cost = finetune(tuned, dom, k, replay if rep else None, args.steps, args.lr,
                                           args.precision)
                    tag = f"_in{size}" if size != trained_input else ""
                    path = work / "ckpt" / f"{dom.name}_k{k}_{'replay' if rep else 'plain'}{tag}.pth"
                    save_checkpoint(path, {**tuned, "model_state_dict": state, "adapt": {
                        "domain": dom.name, "k": k, "replay": rep, "input_size": size, **cost}})
                    print(f"adapt: wrote {shown(path)}", flush=True)
                    sc = score(path, "after", dom, bench, args.precision)
                    results["runs"].append({"domain": dom.name, "k": k, "replay": rep, "input_size": size,
                                            "cost": cost, "score": sc})
                    print(f"adapt: {dom.name} K={k} replay={'on' if rep else 'off'}: recall {base['recall']:.1f} -> "
                          f"{sc['recall']:.1f}, 1-precision {base['precision1']:.1f} -> {sc['precision1']:.1f}, "
                          f"benchmark median {base['bench_median_recall']:.1f} -> {sc['bench_median_recall']:.1f} "
                          f"({cost['minutes']:.1f} min, {cost['threads']} threads)", flush=True)
                    write_results(out, results)  # a cut-off run keeps what it measured
        write_results(out, results)
        print(f"wrote {shown(out / 'adaptation.md')}")
    except (UserError, DatasetError, CheckpointError, OSError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
