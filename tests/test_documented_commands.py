"""Every ``python -m <module>`` the README, the docs, the scripts and the tests name is a runnable module of the
project: a module with a ``__main__`` block, or a package with a ``__main__.py``. A module moved without its
commands renamed everywhere fails here, without running anything."""

from __future__ import annotations

import re

from tests.helpers.cli import ROOT
from tests.helpers.sources import project_files

COMMAND = re.compile(r"python3? -m ([A-Za-z_][\w.]*)|\"-m\", \"([A-Za-z_][\w.]*)\"")
OTHERS = ("pytest", "pip", "venv", "torch.distributed.run")  # not the project's


def documented_commands() -> dict[str, set[str]]:
    """Module -> the files naming it in a ``python -m`` command."""
    files = project_files("README.md", "docs/*.md", "docs/*.py", "data/get_dataset.sh", "checkpoints/get_weights.sh",
                          ".ci/run", "tests/*.py", "utils/ros_launch/*")
    found: dict[str, set[str]] = {}
    for f in files:
        for shell, listed in COMMAND.findall(f.read_text(encoding="utf-8", errors="replace")):
            found.setdefault((shell or listed).rstrip("."), set()).add(str(f.relative_to(ROOT)))
    return {m: v for m, v in found.items() if m.split(".")[0] not in OTHERS and m not in OTHERS}


def runnable(module: str) -> bool:
    path = ROOT.joinpath(*module.split("."))
    if (path / "__main__.py").is_file():
        return True
    src = path.with_suffix(".py")
    return src.is_file() and re.search(r'^if __name__ == "__main__":', src.read_text(), re.M) is not None


def test_the_documented_commands_are_found():
    cmds = documented_commands()
    assert {"data.synthetic", "data.capture", "utils.live.export", "utils.tools.benchmark", "tests.ros_peer",
            "utils.config", "data.files.layout", "utils.tools.memory_soak"} <= set(cmds)


def test_every_documented_command_runs_a_module_of_the_project():
    bad = {m: sorted(where) for m, where in documented_commands().items() if not runnable(m)}
    assert bad == {}


def test_a_moved_module_is_caught():
    assert not runnable("data.format") and not runnable("data.files.format")  # moved to data.files.layout
    assert runnable("data.files.layout") and runnable("data.synthetic")
    assert not runnable("utils.tools.soak") and runnable("utils.tools.memory_soak")  # renamed to say what it measures
