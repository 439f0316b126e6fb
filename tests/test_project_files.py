"""tests/helpers/sources.py: the tests that read the project's source and docs see the project's files only, never
what a user's clone holds besides (a virtual environment, the dataset, caches, outputs), with git or without."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.helpers.sources import TOP_LEVEL, git_files, project_files

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _clone_like(root: Path) -> None:
    """A tree as a user's clone has it after the README's steps: the project's files and the rest."""
    for rel, text in {"utils/mod.py": "import numpy\n", "docs/a.md": "doc\n", "main.py": "",
                      # what the README's steps and runs add, none of it the project's
                      ".venv/lib/python3.11/site-packages/OpenGL/__pyinstaller/hook-OpenGL.py": "import PyInstaller\n",
                      "env/pyvenv.cfg": "home = /usr/bin\n", "env/lib/hook.py": "import PyInstaller\n",
                      "data/val_dataset/stray.py": "import PyInstaller\n", "output/x.py": "import PyInstaller\n",
                      "utils/__pycache__/mod.py": "import PyInstaller\n", ".cache/generalization/x.md": "cache\n",
                      "results/runs/a/tensorboard/x.py": "import PyInstaller\n"}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def _rel(paths: list[Path], root: Path) -> list[str]:
    return [p.relative_to(root).as_posix() for p in paths]


@needs_git
def test_the_fallback_walks_every_top_level_entry_git_tracks():
    """TOP_LEVEL is what the fallback (no git) reads: a tracked entry missing from it would go unchecked there."""
    tracked = git_files()
    if tracked is None:
        pytest.skip("this copy is not a git work tree")
    assert sorted({f.split("/", 1)[0] for f in tracked}) == sorted(TOP_LEVEL)


@needs_git
def test_with_git_only_tracked_files_of_the_project(tmp_path):
    _clone_like(tmp_path)
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(["git", "add", "utils/mod.py", "docs/a.md", "main.py"], cwd=tmp_path, check=True)
    (tmp_path / "utils" / "new.py").write_text("")  # untracked: not the committed project CI checks
    assert _rel(project_files("*.py", root=tmp_path), tmp_path) == ["main.py", "utils/mod.py"]
    assert _rel(project_files(root=tmp_path), tmp_path) == ["docs/a.md", "main.py", "utils/mod.py"]
    (tmp_path / "main.py").unlink()  # tracked but deleted in the work tree: nothing to read
    assert _rel(project_files("*.py", root=tmp_path), tmp_path) == ["utils/mod.py"]


def test_without_git_the_walk_skips_environments_data_and_generated_folders(tmp_path):
    _clone_like(tmp_path)
    (tmp_path / "utils" / "new.py").write_text("")
    assert _rel(project_files("*.py", root=tmp_path, use_git=False), tmp_path) == ["main.py", "utils/mod.py",
                                                                                    "utils/new.py"]
    assert _rel(project_files("docs/*.md", root=tmp_path, use_git=False), tmp_path) == ["docs/a.md"]


@needs_git
def test_a_copy_inside_another_repository_is_walked_not_asked_of_that_repository(tmp_path):
    """A tarball unpacked inside some other git work tree: that repository's ls-files would not list the copy."""
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    copy = tmp_path / "unpacked"
    copy.mkdir()
    _clone_like(copy)
    assert git_files(copy) is None
    assert _rel(project_files("*.py", root=copy), copy) == ["main.py", "utils/mod.py"]

