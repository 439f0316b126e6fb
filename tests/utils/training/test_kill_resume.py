"""Killed and interrupted training runs resume to exactly the weights and losses of an uninterrupted run.

Kept apart from test_reliability.py: it starts seven training processes, which alone takes most of a
minute on two shared cores.

Where each run is stopped is decided by its progress, never by the clock: either the run kills itself
inside its Nth ``atomic_write_bytes`` (the test hook ``CORNERS_TEST_KILL_AT_WRITE``, half of the file
written), or the test reads the run's output and sends the signal when a given log line appears.
"""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from data.files.atomic import KILL_AT_WRITE_ENV
from tests.helpers.cli import ENV, ROOT, TINY
from utils.checkpoint import read_checkpoint
from utils.config import parse_config

# --- 2. checkpoints: killed runs resume bit-exactly --------------------------------------
RUN = ["--num_epochs", "10", "--max_samples", "3", "--stacks", "1", "--lr", "1e-3", "--seed", "7", *TINY]
EPOCH_LINE = r"Epoch: \[\d+\] \["  # the training log line, printed before the epoch's validation
VAL_LINE = r" \* Recall"  # after validation, before the epoch's checkpoints are written
F1_LINE = r" \* F1@"  # the last line before the checkpoint writes
SAFETY_TIMEOUT = 300  # seconds without the awaited line: the run hangs (not a kill decision)

# (what, argument, count): "write" = the run kills itself in its Nth atomic write; "kill"/"sigint" = the test
# sends SIGKILL/SIGINT when the run prints its count-th line matching the pattern.
PLAN = [
    ("write", None, 1),  # epoch 0 improves the score: its first write is best_ckpt/model.pth
    ("kill", EPOCH_LINE, 2),  # in epoch 1's validation, epoch 0 saved
    ("write", None, 1),  # the resumed run's first write: a periodic hg_ckpt
    ("sigint", VAL_LINE, 2),  # Ctrl-C after the second resumed epoch's validation
    ("write", None, 3),  # in the third write (a later epoch)
    ("kill", F1_LINE, 1),  # racing the first epoch's checkpoint writes
    ("write", None, 2),
]


def _newest(ck: Path) -> int:
    eps = [int(m.group(1)) for p in ck.glob("hg_ckpt_*.pth") if (m := re.fullmatch(r"hg_ckpt_(\d+)\.pth", p.name))]
    return max(eps, default=-1)


def _temps(ck: Path) -> list[Path]:
    return list(ck.glob(".*.tmp*")) + list((ck / "best_ckpt").glob(".*.tmp*"))


class Run:
    """A training process whose merged stdout/stderr is read line by line as it comes."""

    def __init__(self, args: list[str], env: dict):
        self.p = subprocess.Popen([sys.executable, str(ROOT / "main.py"), *args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, env={**env, "PYTHONUNBUFFERED": "1"}, cwd=ROOT,
                                  text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def _next(self) -> str | None:
        try:
            line = self.lines.get(timeout=SAFETY_TIMEOUT)
        except queue.Empty:
            raise TimeoutError(f"no output for {SAFETY_TIMEOUT} s:\n{self.text()}") from None
        if line is not None:
            self.log.append(line)
        return line

    def wait_for(self, pattern: str, count: int) -> bool:
        """Block until the count-th line matching ``pattern``; False if the run ended first."""
        seen = 0
        while (line := self._next()) is not None:
            if re.match(pattern, line):
                seen += 1
                if seen == count:
                    return True
        return False

    def finish(self) -> int:
        rc = self.p.wait(timeout=SAFETY_TIMEOUT)
        while self._next() is not None:  # the rest of the output, for the messages below
            pass
        return rc

    def text(self) -> str:
        return "".join(self.log)[-3000:]


@pytest.fixture
def sigint_reaches_children():
    """A job started in the background (``cmd &``, nohup, some CI runners) inherits SIGINT ignored, and so
    would the runs it starts: Python keeps an ignored SIGINT ignored. A handler here is reset to the default
    in each child, whose Python then raises KeyboardInterrupt on Ctrl-C as in a terminal."""
    old = signal.getsignal(signal.SIGINT)
    if old == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def test_killed_runs_resume_bit_exact(tmp_path, sigint_reaches_children, tiny_dataset):
    data = tiny_dataset(n_train=3, n_val=1, seed=2)
    base = ["--data_dir", str(data), *RUN]
    # Reference: one uninterrupted run, in this process (same single thread as the children).
    from utils.training.train import fit

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg, given = parse_config([*base, "--ckpt_dir", str(tmp_path / "ref")])
        fit(cfg, given, show_progress=False)
    finally:
        torch.set_num_threads(threads)
    ref = read_checkpoint(tmp_path / "ref" / "hg_ckpt_9.pth")
    ref_best = read_checkpoint(tmp_path / "ref" / "best_ckpt" / "model.pth")

    ck = tmp_path / "ck"
    torn: list[str] = []  # the temp files the self-killed writers left, one per "write" step
    for what, pattern, count in [*PLAN, ("finish", None, 0)]:
        newest = _newest(ck)
        resume = ["--ckpt", str(ck / f"hg_ckpt_{newest}.pth")] if newest >= 0 else []
        env = {**ENV, KILL_AT_WRITE_ENV: str(count)} if what == "write" else ENV
        run = Run([*base, "--ckpt_dir", str(ck), *resume], env)
        try:
            if what == "write":
                rc = run.finish()
                assert rc == -signal.SIGKILL, f"the run should have killed itself in write {count}:\n{run.text()}"
            elif what == "finish":
                assert run.finish() == 0, run.text()
            else:
                assert run.wait_for(pattern, count), f"the run ended before line {count} of {pattern!r}:\n{run.text()}"
                if what == "kill":
                    run.p.kill()
                    assert run.finish() == -signal.SIGKILL, run.text()
                else:
                    run.p.send_signal(signal.SIGINT)
                    assert run.finish() == 130, run.text()
                    m = re.search(r"interrupted: the last completed epoch is saved in (\S+);", run.text())
                    assert m, run.text()
                    assert read_checkpoint(m.group(1))["epoch"] == _newest(ck)
        finally:
            if run.p.poll() is None:
                run.p.kill()
                run.p.wait()
        for f in [*ck.glob("hg_ckpt_*.pth"), *ck.glob("best_ckpt/*.pth")]:
            read_checkpoint(f)  # nothing torn: every checkpoint on disk loads
        if what == "write":  # it died inside atomic_write_bytes: half a temp file, the target untouched
            temps = _temps(ck)
            assert len(temps) == 1 and temps[0].stat().st_size > 0, temps
            torn.append(re.sub(r"\.tmp\d+$", "", temps[0].name))
    assert not _temps(ck), "temp files of killed writers are cleaned up"
    assert ".model.pth" in torn and any(t.startswith(".hg_ckpt_") for t in torn), torn
    final = read_checkpoint(ck / "hg_ckpt_9.pth")
    for k, v in ref["model_state_dict"].items():
        assert torch.equal(v, final["model_state_dict"][k]), k
    assert all(torch.equal(v, read_checkpoint(ck / "best_ckpt" / "model.pth")["model_state_dict"][k])
               for k, v in ref_best["model_state_dict"].items())

    def losses(h):
        return [{k: v for k, v in row.items() if k != "seconds"} for row in h]

    assert losses(final["history"]) == losses(ref["history"])
    assert len(final["history"]) == 10


def test_kill_hook_dies_in_the_nth_write_and_leaves_the_target_alone(tmp_path):
    """The hook itself: the 2nd write dies with half of its data in the temp file; the 1st is complete."""
    code = ("import sys; from data.files.atomic import atomic_write_bytes as w; "
            "w(sys.argv[1] + '/a', b'first'); w(sys.argv[1] + '/b', b'0123456789'); print('not reached')")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env={**ENV, KILL_AT_WRITE_ENV: "2"},
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == -signal.SIGKILL and "not reached" not in p.stdout, (p.returncode, p.stderr)
    assert (tmp_path / "a").read_bytes() == b"first" and not (tmp_path / "b").exists()
    (tmp,) = tmp_path.glob(".b.tmp*")
    assert tmp.read_bytes() == b"01234"
