"""One training round in one command: fresh generated data, a fine-tune from a checkpoint, an evaluation.

``python -m utils.tools.train_round --out DIR --init CKPT --minutes M --seed S [--wide N] [--wide_physics N]
[--report N] [--add DIR ...] [--default DIR] [--workers W] [-- main.py flags]``

What the shipped model's rounds did by hand (docs/results.md), sized to a time budget, so that a machine
lent for minutes (a GPU, a faster CPU) spends them training rather than being set up:

1. generates, with seeds never used before (``S``, ``S+1``, ``S+2``; training seeds are < 100000), a wide
   procedural set (its validation split selects the best epoch), a wide physics set and a report-profile
   procedural set, into ``DIR/wide_proc``, ``DIR/wide_phys`` and ``DIR/rep_proc``; a set already complete
   with the same parameters is kept, one with other parameters is refused;
2. links them, any ``--add`` datasets (your own labelled frames, an earlier round's sets) and the default
   dataset (``--default``, generated into ``DIR/default`` when absent) with ``data.synthetic.mix`` into
   ``DIR/mix`` (training splits; the validation split is the wide procedural set's);
3. runs ``main.py`` to fine-tune ``CKPT`` on the mix with the wide recipe's flags (any given after ``--`` win)
   in two phases of what is left of ``M`` minutes less ``--reserve``: lr 5e-4 for 70% of it, then the run
   resumed at 5e-5 (optimizer state and epoch count kept) for the rest, each ended by ``--time_limit``;
   checkpoints in ``DIR/ckpts`` (an earlier run's folder is kept as ``ckpts.prevK``, with its round.json), the
   best epoch chosen on the wide set's validation split;
4. compares the round's best epoch with ``CKPT`` itself on that validation split (evaluated before training),
   says when the round did not improve on it, evaluates the best checkpoint on the default dataset's
   validation split (the report profile; the wide split it was chosen on is not the one reported) and writes
   ``DIR/round.json``.

The physics sets need MuJoCo; without it they are left out, and the round says so.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

from data.files.atomic import atomic_write_bytes
from data.files.errors import DatasetError, UserError
from data.synthetic.seeds import TRAIN_SEED_LIMIT
from utils.checkpoint import CheckpointError, read_checkpoint
from utils.training.train import best_score

ROOT = Path(__file__).resolve().parents[2]
# the wide recipe of the shipped model's rounds (docs/results.md); the preprocessing and network size come
# from the checkpoint being fine-tuned
RECIPE = ["--batch_size", "4", "--rotate", "180", "--scale_aug", "0.3", "--warp_aug", "0.04", "--noise_aug", "0.03",
          "--lr_step", "100000", "--log_dir", ""]
# the rounds' schedule, lr 5e-4 then 5e-5, as phases of the time budget rather than epochs: how many epochs
# fit is known only once training runs (a GPU, a fast or a slow CPU); (learning rate, share of the time)
PHASES = ((5e-4, 0.7), (5e-5, 0.3))
# the round sets these itself; given after `--` they would break the chaining of its phases
OWN_FLAGS = ("--ckpt", "--ckpt_dir", "--data_dir", "--finetune", "--time_limit", "--train", "--num_epochs")
NO_EPOCH_CAP = 100_000
MIN_LIMIT = 0.001  # minutes: --time_limit 0 means none
# the report's log line; its recall and 1-precision are what training selects on
REPORT_LINE = re.compile(r"^ \* Recall\(%\): *(\S+)\t \* Precision\(%\): *\( *([^,]+),.*$", re.M)


def _sets(a: argparse.Namespace) -> list[dict]:
    """The generated sets of the round: name, generator parameters (as data.synthetic takes them)."""
    from data.synthetic.generate import GenParams

    out = []
    for name, num, engine, profile, seed, val in (("wide_proc", a.wide, "procedural", "wide", a.seed, a.val),
                                                  ("wide_phys", a.wide_physics, "physics", "wide", a.seed + 1, 0),
                                                  ("rep_proc", a.report, "procedural", "report", a.seed + 2, 0)):
        if num > 0:
            frac = min(0.5, val / num) if val else 0.0
            out.append({"name": name, "params": GenParams(num=num, seed=seed, engine=engine, profile=profile,
                                                          val_fraction=frac)})
    return out


def _complete(folder: Path, params) -> bool:
    """True when ``folder`` holds a finished set of exactly ``params``; a set of others, finished or
    interrupted, is refused."""
    want = json.loads(json.dumps(params.to_dict()))
    from data.synthetic.generate import STATE_DIR

    meta, partial = folder / "meta.json", folder / STATE_DIR / "run.json"
    old = (json.loads(meta.read_text()).get("params") if meta.is_file()
           else json.loads(partial.read_text()) if partial.is_file() else want)
    if old != want:
        raise UserError(f"{folder} holds a generated set with other parameters; give another --out or remove it")
    return meta.is_file()


def _generate(folder: Path, params, workers: int, log) -> float:
    from data.synthetic.generate import STATE_DIR, generate

    if _complete(folder, params):
        log(f"{folder.name}: complete, kept ({params.num} samples, seed {params.seed})")
        return 0.0
    t0 = time.perf_counter()
    resume = (folder / STATE_DIR / "run.json").is_file()  # an interrupted round: finish its set
    generate(folder, params, workers=workers, resume=resume, progress=True)
    return time.perf_counter() - t0


def _score(line: str | None) -> float:
    """The validation score of a report line, as training selects on it: the mean of recall and 1-precision
    (a NaN counting as 0); NaN without a line."""
    m = REPORT_LINE.match(line or "")
    if not m:
        return math.nan
    r, p1 = (float(v) for v in m.groups())
    return best_score({"recall": r, "precision1": p1})


def _last_checkpoint(ckpts: Path) -> Path:
    """The newest epoch checkpoint of a phase's folder (hg_ckpt_N.pth, largest N)."""
    # hg_ckpt_N.prevK.pth are an earlier run's, kept aside by the checkpoint writer
    found = sorted((p for p in ckpts.glob("hg_ckpt_*.pth") if re.fullmatch(r"hg_ckpt_\d+\.pth", p.name)),
                   key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not found:
        raise UserError(f"{ckpts}: the phase wrote no checkpoint")
    return found[-1]


def _has_samples(folder: Path, split: str | None = None) -> bool:
    """Labelled samples in ``folder``'s split (either split when None), by the loader's own rule."""
    from data.files.layout import list_samples

    for s in [split] if split else ["train_dataset", "val_dataset"]:
        try:
            if (folder / s).is_dir() and list_samples(folder / s):
                return True
        except (DatasetError, OSError):
            continue
    return False


def _fresh_folder(folder: Path, log) -> None:
    """An earlier run's checkpoint folder is kept, renamed ``NAME.prevK``; this run starts an empty one."""
    if folder.is_dir() and any(folder.iterdir()):
        k = 1
        while folder.with_name(f"{folder.name}.prev{k}").exists():
            k += 1
        aside = folder.with_name(f"{folder.name}.prev{k}")
        folder.rename(aside)
        log(f"{folder} held an earlier run's checkpoints: kept as {aside}")
        record = folder.parent / "round.json"  # and its record beside them, which this run rewrites
        if record.is_file():
            record.rename(aside / "round.json")
            log(f"{record} of that run: kept as {aside / 'round.json'}")


def _epoch_seconds(ckpt: dict, since_epoch: int) -> list[float]:
    """Seconds of each epoch from ``since_epoch`` on, from a checkpoint's history."""
    return [float(h["seconds"]) for h in ckpt.get("history", []) if h["epoch"] >= since_epoch]


def _run(cmd: list[str], log) -> str:
    """Run ``cmd`` (a main.py invocation) with its output passed through; its stdout, or UserError on failure."""
    log("$ " + shlex.join(cmd))
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True, bufsize=1)
    lines = []
    for line in p.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        lines.append(line)
    if p.wait() != 0:
        raise UserError(f"{cmd[1]} exited with {p.returncode}; the round stops here (rerun the same command to "
                        f"continue: complete sets are kept)")
    return "".join(lines)


def _evaluate(ckpt: str | Path, data_dir: Path, workers: int, log) -> str | None:
    """``main.py --train False`` of ``ckpt`` on ``data_dir``'s validation split: its report line (None if none)."""
    out = _run([sys.executable, "main.py", "--train", "False", "--ckpt", str(ckpt), "--data_dir", str(data_dir),
                "--workers", str(min(workers, 8))], log)
    found = [m.group(0) for m in REPORT_LINE.finditer(out)]
    return found[-1] if found else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1:]
    ap = argparse.ArgumentParser(prog="python -m utils.tools.train_round", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="the round's folder (data, mix, checkpoints, round.json)")
    ap.add_argument("--init", required=True, help="checkpoint to fine-tune (its preprocessing and size are kept)")
    ap.add_argument("--minutes", type=float, required=True, help="the whole round's budget: generation, training "
                                                                 "and evaluation")
    ap.add_argument("--seed", type=int, required=True,
                    help=f"seed of the first set (S, S+1, S+2 for the three); < {TRAIN_SEED_LIMIT} and not one an "
                         "earlier round used (docs/results.md lists them)")
    ap.add_argument("--wide", type=int, default=6000, help="wide procedural samples (default 6000)")
    ap.add_argument("--wide_physics", type=int, default=600, help="wide physics samples (default 600; 0 = none)")
    ap.add_argument("--report", type=int, default=600, help="report-profile procedural samples (default 600)")
    ap.add_argument("--val", type=int, default=200, help="validation samples, from the wide procedural set")
    ap.add_argument("--default", type=Path, default=ROOT / "data",
                    help="the default dataset (its train split is mixed in, its val split reported); generated "
                         "into OUT/default when it holds no samples")
    ap.add_argument("--add", type=Path, action="append", default=[], metavar="DIR",
                    help="a dataset of your own (or an earlier round's set) whose train split is mixed in too; "
                         "repeatable")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="processes for generation and the data loader (default: all cores)")
    ap.add_argument("--reserve", type=float, default=1.0, help="minutes kept for the final evaluation")
    ap.add_argument("--max_epochs", type=int, default=0,
                    help="at most this many epochs a phase (default 0: as many as the time allows)")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()

    def log(s: str) -> None:
        print(f"[round {(time.perf_counter() - t_start) / 60:5.1f} min] {s}", flush=True)

    try:
        if not 0 <= a.seed or a.seed + 2 >= TRAIN_SEED_LIMIT:
            raise UserError(f"--seed {a.seed}: the round uses seeds S..S+2, which must lie in "
                            f"0..{TRAIN_SEED_LIMIT - 1} (larger seeds are kept for the benchmark)")
        if a.minutes <= a.reserve:
            raise UserError(f"--minutes {a.minutes:g} leaves nothing to train after --reserve {a.reserve:g}")
        if min(a.wide_physics, a.report, a.max_epochs) < 0 or a.val < 1 or a.wide < 2 * a.val or a.workers < 1:
            raise UserError(f"--val must be at least 1 and --wide at least twice --val (the best epoch is chosen on "
                            f"the wide set's validation split), --workers at least 1, --wide_physics, --report and "
                            f"--max_epochs 0 or more; got --wide {a.wide} --val {a.val} --workers {a.workers}")
        bad = [f for f in extra if f.split("=")[0] in OWN_FLAGS]
        if bad:
            raise UserError(f"{bad[0].split('=')[0]} after `--`: the round sets it (use --out, --init, --default)")
        a.out, a.default = a.out.resolve(), a.default.resolve()
        a.add = [d.resolve() for d in a.add]
        if not Path(a.init).is_file():
            raise UserError(f"--init {a.init}: no such checkpoint")
        a.init = str(Path(a.init).resolve())
        read_checkpoint(a.init)  # a broken file is refused now, not after the generation
        for d in a.add:
            if not _has_samples(d):
                raise UserError(f"--add {d}: no labelled samples in {d}/train_dataset or {d}/val_dataset")
        if _has_samples(a.default, "train_dataset") and not _has_samples(a.default, "val_dataset"):
            raise UserError(f"--default {a.default}: no labelled samples in val_dataset/, the split the round "
                            f"reports")
        a.out.mkdir(parents=True, exist_ok=True)
        has_mujoco = importlib.util.find_spec("mujoco") is not None
        sets = _sets(a)
        if not has_mujoco and any(s["params"].engine == "physics" for s in sets):
            log(f"mujoco is not installed: the wide physics set ({a.wide_physics} samples) is left out")
            sets = [s for s in sets if s["params"].engine != "physics"]
        record: dict = {"init": str(a.init), "seed": a.seed, "minutes": a.minutes, "sets": {}, "workers": a.workers,
                        "added": [str(d) for d in a.add]}
        for s in sets:
            took = _generate(a.out / s["name"], s["params"], a.workers, log)
            record["sets"][s["name"]] = {"num": s["params"].num, "seed": s["params"].seed,
                                         "engine": s["params"].engine, "profile": s["params"].profile,
                                         "seconds": round(took, 1)}
        default = a.default
        if not _has_samples(default):
            if not has_mujoco:
                raise UserError(f"--default {default} holds no samples, and generating the default dataset needs "
                                f"mujoco; give a dataset folder with --default")
            from data.synthetic.generate import GenParams

            default = a.out / "default"
            log(f"{a.default} holds no samples: generating the default dataset into {default}")
            _generate(default, GenParams(), a.workers, log)  # seed 0, physics: what get_dataset.sh makes
        from data.synthetic.mix import mix

        mixed = a.out / "mix"
        sources = [a.out / s["name"] for s in sets] + list(a.add) + [default]
        rec = mix(mixed, sources, val_sources=[a.out / "wide_proc"], force=mixed.exists())
        record["mix"] = {k: rec[k] for k in ("train", "val") if k in rec}
        # the starting point on the split the round selects on: a round that does not beat it says so
        init_line = _evaluate(a.init, mixed, a.workers, log)
        record["init_val"], record["init_score"] = init_line, _score(init_line)
        left = a.minutes - a.reserve - (time.perf_counter() - t_start) / 60
        if left <= 0:
            raise UserError(f"generation used the whole budget ({(time.perf_counter() - t_start) / 60:.1f} min of "
                            f"{a.minutes:g}): rerun with a larger --minutes (the sets are kept) or fewer samples")
        log(f"training for at most {left:.1f} min")
        ckpts = a.out / "ckpts"
        _fresh_folder(ckpts, log)
        record["train"] = []
        start, first_epoch, overhead, longest = str(a.init), 0, 0.0, 0.0
        for k, (lr, share) in enumerate(PHASES):
            # each phase gets its share of what is left now (an earlier one may have ended early)
            left = a.minutes - a.reserve - (time.perf_counter() - t_start) / 60
            limit = left * share / sum(sh for _, sh in PHASES[k:]) - overhead / 60
            if k and limit < longest / 60:  # a phase runs one epoch whatever its limit: it would overrun
                log(f"phase {k + 1} skipped: {max(limit, 0):.1f} min left, an epoch takes {longest / 60:.1f}")
                record["train"].append({"phase": k + 1, "skipped": True})
                break
            # phase 1 fine-tunes --init with a fresh optimizer; later ones resume the run (its optimizer
            # state, epoch count and best checkpoint) with the lower rate
            how = ["--finetune", "True"] if k == 0 else []
            epochs = first_epoch + (a.max_epochs or NO_EPOCH_CAP)
            cmd = [sys.executable, "main.py", "--data_dir", str(mixed), "--ckpt", start, *how, "--ckpt_dir",
                   str(ckpts), "--workers", str(min(a.workers, 16)), *RECIPE, "--num_epochs", str(epochs), "--lr",
                   f"{lr:g}", "--time_limit", f"{max(limit, MIN_LIMIT):.3f}", *extra]
            t_phase = time.perf_counter()
            log(f"phase {k + 1}: lr {lr:g} for at most {limit:.1f} min")
            _run(cmd, log)
            last = _last_checkpoint(ckpts)
            wall = time.perf_counter() - t_phase
            last_ckpt = read_checkpoint(last)
            secs = _epoch_seconds(last_ckpt, first_epoch)
            longest = max([longest, *secs])
            overhead = max(0.0, wall - sum(secs))  # start-up, validation bookkeeping, checkpoint writes
            record["train"].append({"phase": k + 1, "command": cmd[1:], "seconds": round(wall, 1),
                                    "epochs": len(secs), "last": str(last)})
            start, first_epoch = str(last), int(last_ckpt["epoch"]) + 1
        best = ckpts / "best_ckpt" / "model.pth"
        record["best"] = str(best)
        record["best_score"] = float(read_checkpoint(best).get("best_score", math.nan))
        record["improved"] = bool(record["best_score"] > record["init_score"])
        log(f"validation score (mean of recall and 1-precision on {record['mix']['val']} wide samples): --init "
            f"{record['init_score']:.3f}, the round's best epoch {record['best_score']:.3f}"
            + ("" if record["improved"] else ": no better than --init, which stays the one to use"))
        atomic_write_bytes(a.out / "round.json", (json.dumps(record, indent=1) + "\n").encode())  # before the eval
        record["default_val"] = _evaluate(best, default, a.workers, log)
        record["seconds"] = round(time.perf_counter() - t_start, 1)
        atomic_write_bytes(a.out / "round.json", (json.dumps(record, indent=1) + "\n").encode())
        log(f"done: best checkpoint {best}; on the default val split:{record['default_val'] or ' (no report line)'}")
    except (UserError, DatasetError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
