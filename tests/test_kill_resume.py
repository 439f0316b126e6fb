"""Killed and interrupted training runs resume to exactly the weights and losses of an uninterrupted run.

Kept apart from test_reliability.py: it starts seven training processes, which alone takes most of a
minute on two shared cores.
"""

from __future__ import annotations

import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from data.tiny import write_dataset
from tests.test_reliability import ENV, ROOT, TINY
from utils.checkpoint import read_checkpoint
from utils.config import parse_config

# --- 2. checkpoints: killed runs resume bit-exactly --------------------------------------
RUN = ["--num_epochs", "10", "--max_samples", "3", "--stacks", "1", "--lr", "1e-3", "--seed", "7", *TINY]


def _newest(ck: Path) -> int:
    eps = [int(m.group(1)) for p in ck.glob("hg_ckpt_*.pth") if (m := re.fullmatch(r"hg_ckpt_(\d+)\.pth", p.name))]
    return max(eps, default=-1)


def _temps(ck: Path) -> list[Path]:
    return list(ck.glob(".*.tmp*")) + list((ck / "best_ckpt").glob(".*.tmp*"))


def _wait(cond, proc: subprocess.Popen, timeout: float = 90) -> bool:
    t = time.time()
    while time.time() - t < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    raise TimeoutError("training made no progress")


def test_killed_runs_resume_bit_exact(tmp_path):
    data = write_dataset(tmp_path / "d", n_train=3, n_val=1, seed=2)
    base = ["--data_dir", str(data), *RUN]
    # Reference: one uninterrupted run, in this process (same single thread as the children).
    from utils.train import fit

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg, given = parse_config([*base, "--ckpt_dir", str(tmp_path / "ref")])
        fit(cfg, given, show_progress=False)
    finally:
        torch.set_num_threads(threads)
    ref = read_checkpoint(tmp_path / "ref" / "hg_ckpt_9.pth")
    # An epoch's length here (plus the slowed writes): kills land at a random point of the next epoch.
    epoch_s = float(np.mean([row["seconds"] for row in ref["history"]])) + 0.6
    ref_best = read_checkpoint(tmp_path / "ref" / "best_ckpt" / "model.pth")

    ck = tmp_path / "ck"
    rng = random.Random(11)
    env = {**ENV, "CORNERS_SLOW_CKPT_WRITE": "0.3"}  # widens every write so kills can land inside one
    plan = ["write", "random", "sigint", "random", "write", "random"]
    kills, in_write = 0, 0
    for step in [*plan, "finish"]:
        newest = _newest(ck)
        resume = ["--ckpt", str(ck / f"hg_ckpt_{newest}.pth")] if newest >= 0 else []
        log = open(tmp_path / f"log_{step}_{kills}.txt", "w+")
        p = subprocess.Popen([sys.executable, str(ROOT / "main.py"), *base, "--ckpt_dir", str(ck), *resume],
                             stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        try:
            if step == "finish" or not _wait(lambda n=newest: _newest(ck) > n, p):
                assert p.wait(timeout=120) == 0, (tmp_path / f"log_{step}_{kills}.txt").read_text()[-3000:]
                break
            if step == "write":  # SIGKILL in the middle of the next checkpoint write
                if _wait(lambda: bool(_temps(ck)), p):
                    p.kill()
                    in_write += 1
            elif step == "random":
                time.sleep(rng.uniform(0.0, 0.9) * epoch_s)
                p.kill()
            else:
                time.sleep(rng.uniform(0.0, 0.9) * epoch_s)
                p.send_signal(signal.SIGINT)
                assert p.wait(timeout=60) == 130
                log.seek(0)
                out = log.read()
                m = re.search(r"interrupted: the last completed epoch is saved in (\S+);", out)
                assert m, out[-2000:]
                assert read_checkpoint(m.group(1))["epoch"] == _newest(ck)
            kills += step != "sigint"
            p.wait(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            log.close()
        for f in [*ck.glob("hg_ckpt_*.pth"), *ck.glob("best_ckpt/*.pth")]:
            read_checkpoint(f)  # nothing torn: every checkpoint on disk loads
    assert kills >= 5 and in_write >= 1, (kills, in_write)
    assert not _temps(ck), "temp files of killed writers are cleaned up"
    final = read_checkpoint(ck / "hg_ckpt_9.pth")
    for k, v in ref["model_state_dict"].items():
        assert torch.equal(v, final["model_state_dict"][k]), k
    assert all(torch.equal(v, read_checkpoint(ck / "best_ckpt" / "model.pth")["model_state_dict"][k])
               for k, v in ref_best["model_state_dict"].items())

    def losses(h):
        return [{k: v for k, v in row.items() if k != "seconds"} for row in h]

    assert losses(final["history"]) == losses(ref["history"])
    assert len(final["history"]) == 10
