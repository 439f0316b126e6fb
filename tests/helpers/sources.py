"""The project's own files, for the tests that read its source and documentation.

A user's clone also holds a virtual environment (``python -m venv .venv``, the README's advice), the generated
dataset, ``.cache/``, ``output/`` and whatever else runs leave there. A test that walked the folder tree would
judge those too (a package's PyInstaller hook inside ``.venv`` "imports" a package no requirement names), so
these tests read what git tracks, and only under the project's own top-level entries. Without git (an unpacked
tarball) they walk those entries, skipping what runs generate.
"""

from __future__ import annotations

import fnmatch
import os
import subprocess
from pathlib import Path

from tests.helpers.cli import ROOT

# Every top-level entry the repository tracks (a test checks this list against ``git ls-files``): the only
# places the fallback walks. A new top-level folder of the project must be added here.
TOP_LEVEL = (".ci", ".gitignore", "README.md", "assets", "checkpoints", "constraints.txt", "data", "docs", "main.py",
             "models", "pyproject.toml", "realtime.py", "requirements-dev.txt", "requirements.txt", "results", "tests",
             "utils")
# folders runs write inside the project's entries (.gitignore's): the fallback never reads them
GENERATED = {"__pycache__", "train_dataset", "val_dataset", "checkpoints", "tensorboard"}


def git_files(root: Path = ROOT) -> list[str] | None:
    """The files git tracks in ``root`` (relative, posix), or None when ``root`` is not the top of a git work tree
    (no git, a tarball, or a copy unpacked inside some other repository)."""
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        if Path(top).resolve() != Path(root).resolve():
            return None
        out = subprocess.run(["git", "ls-files", "-z", "--cached"], cwd=root, capture_output=True, text=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return [f for f in out.split("\0") if f]


def _walked(root: Path) -> list[str]:
    found = []
    for entry in TOP_LEVEL:
        top = root / entry
        if top.is_file():
            found.append(entry)
            continue
        for folder, dirs, files in os.walk(top):
            # a virtual environment of any name (pyvenv.cfg), hidden folders (.cache, .pytest_cache), generated ones
            dirs[:] = [d for d in dirs if not (d.startswith(".") or d in GENERATED
                                               or (Path(folder, d) / "pyvenv.cfg").exists())]
            rel = Path(folder).relative_to(root)
            found += [(rel / f).as_posix() for f in files]
    return found


def project_files(*patterns: str, root: Path = ROOT, use_git: bool = True) -> list[Path]:
    """The project's files whose root-relative path matches one of ``patterns`` (``fnmatch``: ``*`` crosses
    folders, so ``docs/*.md`` takes docs/ and below), sorted. Tracked files that are missing on disk are left out."""
    listed = git_files(root) if use_git else None
    if listed is None:
        listed = _walked(root)
    keep = [f for f in listed if f.split("/", 1)[0] in TOP_LEVEL
            and (not patterns or any(fnmatch.fnmatchcase(f, p) for p in patterns))]
    return sorted(root / f for f in keep if (root / f).is_file())
