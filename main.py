"""Corner detection of deformable fabric: `python main.py` trains, `--train False --ckpt PATH` evaluates."""

from __future__ import annotations

import sys

from data.files.errors import DatasetError, UserError
from utils.checkpoint import CheckpointError
from utils.config import ConfigError, parse_config

EXIT_BAD_INPUT = 2
# input the user can fix, told from bugs by type: a flag, a dataset or checkpoint file, a training that diverged
# (FloatingPointError names the fix), a file the system refuses
USER_ERRORS = (UserError, DatasetError, CheckpointError, FloatingPointError, OSError)


def main(argv: list[str] | None = None) -> int:
    try:
        cfg, given = parse_config(argv)
    except ConfigError as e:  # an unknown, abbreviated, malformed or out-of-range flag
        print(f"error: {one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        if cfg.run.train:
            from utils.training.train import fit

            fit(cfg, given)
        else:
            from utils.training.evaluate import run_evaluation

            run_evaluation(cfg, given)
    except USER_ERRORS as e:
        if cfg.run.debug:
            raise
        print(f"error: {one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def one_line(e: BaseException) -> str:
    """The error's message on one line; a DataLoader worker's re-raised error keeps only its own message."""
    msg = str(e)
    if "Original Traceback" in msg:  # torch wraps worker exceptions with the worker's traceback
        last = msg.strip().splitlines()[-1]
        msg = last.split(": ", 1)[1] if ": " in last and "Error" in last.split(": ", 1)[0] else last
    return " ".join(msg.split())


if __name__ == "__main__":
    sys.exit(main())
