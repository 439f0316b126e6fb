"""Atomic file writes: a killed process or a full disk never leaves a half-written file under the real name."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

TEMP_MARK = ".tmp"  # .NAME.tmpPID: hidden beside NAME, and its PID tells a killed writer's file from a live one's


def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = True) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    ``durable=False`` skips the fsync: still atomic against a killed process, for bulk writers
    (the synthetic generator) that sync once at the end instead of once per file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            if KILL_AT_WRITE_ENV in os.environ:
                _test_kill_point(f, data)
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:  # disk full, folder removed, Ctrl-C: leave no partial temp file behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}") from e
        raise


# Test hook (tests/utils/training/test_kill_resume.py): with CORNERS_TEST_KILL_AT_WRITE=N the process SIGKILLs itself
# in the middle of its Nth atomic_write_bytes, after half of the data reached the file.
KILL_AT_WRITE_ENV = "CORNERS_TEST_KILL_AT_WRITE"
_writes_seen = 0


def _test_kill_point(f, data: bytes) -> None:
    global _writes_seen
    _writes_seen += 1
    if _writes_seen == int(os.environ[KILL_AT_WRITE_ENV]):
        f.write(data[:len(data) // 2])
        f.flush()
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files of :func:`atomic_write_bytes` that killed writers left (their PID is gone);
    return them."""
    removed = []
    for p in Path(folder).glob(f".*{TEMP_MARK}*"):
        pid = p.name.rsplit(TEMP_MARK, 1)[-1]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue  # a live process may be writing it right now
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
