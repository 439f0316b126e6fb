"""Rerun the report's comparisons (input channels, stack loss, pretrained start) and tabulate them.

``python -m utils.tools.experiments [--quick] [--out results/]`` trains every configuration with a
fixed seed, writes its per-epoch history as CSV, then a markdown table and loss / metric
plots. The default schedule is reduced for a CPU (see ``SCHEDULES``); ``--schedule report``
is the report's own (200 epochs, full resolution) for a GPU.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
import time
from pathlib import Path

from data.files.errors import UserError
from utils.config import Config
from utils.runtime import pick_device, resolve_precision
from utils.training.train import best_score

# each run: name, the report's figure it reproduces, and its settings
GRID = (
    ("dec", "Figs. 6-8", {"channels": "dec", "stack_loss": "all"}),
    ("depth", "Figs. 6-8", {"channels": "depth", "stack_loss": "all"}),
    ("conv", "Fig. 8", {"channels": "conv", "stack_loss": "all"}),
    ("dec-last-stack", "Fig. 5", {"channels": "dec", "stack_loss": "last"}),
)

SCHEDULES = {
    # a CPU budget: input 256 (the 495 canvas scaled by 0.52), half-width model, bf16 where the CPU has it
    # and two departures found to matter on the synthetic data: depth as height above the fitted table
    # plane (a towel is a fraction of a percent of the depth at 1.6 m; divided by the maximum it barely
    # shows, and a run so normalised had not left the all-zero heatmap after 4 epochs) and sigma 10
    "cpu": {"input_size": 256, "features": 128, "batch_size": 4, "num_epochs": 30, "lr": 1e-3, "lr_step": 22,
            "sigma": 10.0, "depth_norm": "height", "precision": "auto", "workers": 0},
    # the report's schedule (section 4): a GPU job
    "report": {"input_size": 495, "features": 256, "batch_size": 1, "num_epochs": 200, "lr": 5e-4, "lr_step": 30,
               "precision": "auto", "workers": 4},
    # a handful of samples and epochs, for the tests
    "quick": {"input_size": 128, "features": 16, "batch_size": 2, "num_epochs": 2, "lr": 5e-4, "lr_step": 1,
              "precision": "fp32", "workers": 0, "max_samples": 4},
}

METRICS = ("recall", "precision1", "precision2", "precision3", "precision4")


def run_grid(data_dir: str, out: Path, schedule: str, seed: int = 0, pretrained: str = "",
             only: list[str] | None = None, show_progress: bool = True) -> list[dict]:
    """Train and evaluate every configuration; return one result row per run."""
    from utils.training.train import fit

    sched = SCHEDULES[schedule]
    grid = list(GRID)
    if pretrained:
        grid.append(("dec-pretrained", "Sec. 4", {"channels": "dec", "stack_loss": "all", "pretrained": pretrained,
                                                  "features": 256, "joints": 16}))
    if only:
        grid = [g for g in grid if g[0] in only]
    rows = []
    for name, figure, settings in grid:
        run_dir = out / "runs" / name
        if run_dir.exists():
            shutil.rmtree(run_dir)  # a rerun replaces this run's own folder, nothing else
        cfg = Config.of(data_dir=data_dir, seed=seed, ckpt_dir=str(run_dir / "checkpoints"),
                        log_dir=str(run_dir / "tensorboard"), log_images=False, **{**sched, **settings})
        device = pick_device(cfg.run.device)
        precision = resolve_precision(cfg.run.precision, device)
        print(f"== {name}: {settings} | {sched}", flush=True)
        t0 = time.time()
        result = fit(cfg, set(), keep_ckpts=1, show_progress=show_progress)
        wall = time.time() - t0
        history = result["history"]
        write_history(run_dir / "history.csv", history)
        rows.append(result_row(name, figure, history, wall, precision, cfg.data.input_size, cfg.model.features,
                               schedule))
    return rows


def result_row(name: str, figure: str, history: list[dict], wall_s: float, precision: str,
               input_size: int, features: int, schedule: str) -> dict:
    """One table row: the best epoch's and the last epoch's validation metrics."""
    best = max(history, key=lambda h: best_score({"recall": h["val_recall"], "precision1": h["val_precision1"]}))
    last = history[-1]
    return {"run": name, "figure": figure, "schedule": schedule, "epochs": len(history),
            "best_epoch": int(best["epoch"]),
            "wall_min": wall_s / 60, "precision": precision, "input_size": input_size, "features": features,
            **{f"best_{m}": best[f"val_{m}"] for m in METRICS}, **{f"last_{m}": last[f"val_{m}"] for m in METRICS}}


def merge_rows(old: list[dict], new: list[dict], path: Path | str = "results.json") -> list[dict]:
    """Rows of a partial rerun (``--only``) replace their namesakes; the other runs keep their rows, in grid order.

    Rows of another schedule are not mixed into one table: that is an error naming the file.
    """
    for r in new:
        other = [o["run"] for o in old if o.get("schedule") != r["schedule"] and o["run"] != r["run"]]
        if other:
            raise UserError(f"{path} holds runs of another schedule than {r['schedule']!r} "
                            f"({', '.join(other)}); write this run elsewhere with --out")
    by_name = {r["run"]: r for r in old}
    by_name.update({r["run"]: r for r in new})
    order = [g[0] for g in GRID]
    return sorted(by_name.values(), key=lambda r: order.index(r["run"]) if r["run"] in order else len(order))


def write_history(path: Path, history: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(history[0].keys())
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)


def markdown_table(rows: list[dict], schedule: str) -> str:
    """Validation metrics of each run's best epoch, beside the report's real-data figures."""
    lines = ["| run | report figure | recall (%) | 1-prec. (%) | 2-prec. (%) | 3-prec. (%) | 4-prec. (%) "
             "| best epoch / epochs | last epoch: recall, 1-4-prec. | wall time | precision | input / features |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        vals = " | ".join(_pct(r[f"best_{m}"]) for m in METRICS)
        last = ", ".join(_pct(r[f"last_{m}"]) for m in METRICS)
        lines.append(f"| {r['run']} | {r['figure']} | {vals} | {r['best_epoch'] + 1} / {r['epochs']} | {last} "
                     f"| {r['wall_min']:.1f} min | {r.get('precision', '-')} "
                     f"| {r.get('input_size', '-')} / {r.get('features', '-')} |")
    lines.append("| report (real data, MPII-pretrained DEC) | - | 54.830 | 97.727 | 79.804 | 41.202 | 14.815 "
                 "| - / 200 | - | 170 min (GPU) | fp32 | 495 / 256 |")
    lines.append("")
    lines.append(f"Schedule `{schedule}`: {json.dumps(SCHEDULES[schedule])}; RMSprop, lr divided by 10 every "
                 f"`lr_step` epochs; best epoch chosen by validation recall + 1-precision.")
    return "\n".join(lines) + "\n"


def _pct(v: float) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def plot(out: Path, runs: list[str]) -> list[Path]:
    """Loss per epoch (train and validation) and validation recall / 1-precision per epoch."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install -r requirements-dev.txt); skipping plots", file=sys.stderr)
        return []
    hist = {}
    for name in runs:
        with open(out / "runs" / name / "history.csv") as f:
            hist[name] = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
    panels = (("loss.png", ("train_loss", "training loss"), ("val_loss", "validation loss"), True),
              ("metrics.png", ("val_recall", "validation recall (%)"), ("val_precision1", "validation 1-precision (%)"),
               False))
    written = []
    for fname, left, right, log_scale in panels:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ax, (key, title) in zip(axes, (left, right)):
            for name, h in hist.items():
                ax.plot([r["epoch"] + 1 for r in h], [r[key] for r in h], label=name)
            ax.set_title(title)
            ax.set_xlabel("epoch")
            if log_scale:
                ax.set_yscale("log")
            else:
                ax.set_ylim(0, 100)
            ax.legend()
        fig.tight_layout()
        written.append(out / fname)
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--data_dir", default="data/", help="dataset in the report's layout")
    ap.add_argument("--out", default="results/", help="where runs/, results.md and the plots go")
    ap.add_argument("--quick", action="store_true", help="a handful of samples and epochs (tests)")
    ap.add_argument("--schedule", choices=tuple(SCHEDULES), default="cpu",
                    help="cpu: reduced for a CPU; report: the report's 200 epochs at 495 px (GPU)")
    ap.add_argument("--pretrained", default="", help="MPII hg_s2_b1 weights: adds the pretrained-start run")
    ap.add_argument("--only", default="", help="comma-separated run names to train (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force", action="store_true", help="replace an earlier run's results in --out")
    args = ap.parse_args(argv)
    schedule = "quick" if args.quick else args.schedule
    out = Path(args.out)
    if (out / "results.json").is_file() and not (args.only or args.force):  # the project's own live in results/
        print(f"error: {out / 'results.json'}: an earlier run's results are there; pass --force to replace them, "
              f"--only RUN,... to add or redo runs, or another --out", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    rows = run_grid(args.data_dir, out, schedule, args.seed, args.pretrained,
                    [s for s in args.only.split(",") if s] or None, show_progress=not args.quick)
    results_json = out / "results.json"
    if args.only and results_json.is_file():
        try:
            rows = merge_rows(json.loads(results_json.read_text()), rows, results_json)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    results_json.write_text(json.dumps(rows, indent=1))
    table = markdown_table(rows, schedule)
    (out / "results.md").write_text(table)
    plots = plot(out, [r["run"] for r in rows])
    print(table)
    print(f"wrote {out / 'results.md'}, {out / 'results.json'}" + "".join(f", {p}" for p in plots))
    return 0


if __name__ == "__main__":
    sys.exit(main())
