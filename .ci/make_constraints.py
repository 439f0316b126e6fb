"""Write the lock of tested versions: every distribution that requirements.txt and requirements-dev.txt
pull in (their dependencies too), pinned to the version installed in this environment.

    python .ci/make_constraints.py > constraints.txt

Run it in the environment the README's outputs were measured in, after a change of requirements.
"""

from __future__ import annotations

import importlib.metadata as md
import re
import sys
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
FILES = ("requirements.txt", "requirements-dev.txt")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_lines(path: Path) -> list[Requirement]:
    out = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(Requirement(line))
    return out


def closure(roots: list[Requirement]) -> dict[str, str]:
    """canonical name -> installed version, over the roots and their (marker-selected) dependencies."""
    env = default_environment()
    todo, seen = list(roots), {}
    while todo:
        req = todo.pop()
        name = canonical(req.name)
        if name in seen or (req.marker is not None and not req.marker.evaluate({**env, "extra": ""})):
            continue
        try:
            dist = md.distribution(req.name)
        except md.PackageNotFoundError:
            sys.exit(f"error: {req.name} (required) is not installed in this environment")
        seen[name] = dist.version
        todo.extend(Requirement(r) for r in (dist.requires or []))
    return seen


def main() -> int:
    roots = [r for f in FILES for r in requirement_lines(ROOT / f)]
    pins = closure(roots)
    print("# Lock of the tested versions: every package that requirements.txt and requirements-dev.txt pull in,")
    print("# pinned to the version the README's outputs were measured with (numpy, OpenCV, Pillow, tifffile and")
    print("# MuJoCo change the generated dataset and the results). Used as a constraints file:")
    print("#   pip install -r requirements.txt -r requirements-dev.txt -c constraints.txt")
    print("# Written by `python .ci/make_constraints.py > constraints.txt` in that environment; do not edit by hand.")
    for name in sorted(pins):
        version = pins[name].split("+", 1)[0]  # torch 2.13.0+cpu: the local file, as requirements.txt asks
        print(f"{name}=={version}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
