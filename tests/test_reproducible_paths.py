"""The results and the docs name files inside the project (or say how to get them), never a path of the machine a
command ran on: such a command does not run in anyone else's clone."""

from __future__ import annotations

import re

from tests.helpers.cli import ROOT
from tests.helpers.sources import project_files

# an absolute path into a user's, a scratch or a mount folder (not preceded by a path character, so r3/tmp/ and
# $OUT/tmp/ are relative), or a Windows drive
MACHINE_PATH = re.compile(r"(?<![\w.~$/-])/(?:work|tmp|root|home|Users|mnt|scratch|srv|var|opt|usr)/"
                          r"|(?<![\w])[A-Za-z]:\\\\?[\w.]")
# system paths that are the same on every machine they apply to: the system Python's and ROS's install
# locations, which docs/realtime.md names to explain where ROS's packages come from
SYSTEM = ("/usr/bin/python3", "/usr/lib/python3/dist-packages", "/opt/ros/")


def machine_paths(text: str) -> list[str]:
    """The lines of ``text`` that name a machine's path (besides SYSTEM's)."""
    found = []
    for line in text.splitlines():
        for m in MACHINE_PATH.finditer(line):
            if not line.startswith(SYSTEM, m.start()):
                found.append(line.strip()[:160])
                break
    return found


def test_results_and_docs_name_no_machine_paths():
    bad = []
    for p in project_files("results/*", "docs/*", "README.md"):
        data = p.read_bytes()
        if b"\0" in data:  # a picture
            continue
        bad += [f"{p.relative_to(ROOT)}: {line}" for line in machine_paths(data.decode("utf-8", errors="replace"))]
    assert bad == [], "absolute paths of a machine (name a file in the project, or say how to get it):\n" + \
        "\n".join(bad)


def test_the_check_sees_what_it_is_for():
    for line in ("--ckpt /work/old_model.pth", '"cache": "/work/gbcache"', "--out /tmp/gb", "cp /root/x .",
                 "`/home/me/clone/model.pth`", "open /Users/me/a.pth", r"C:\Users\me\model.pth", "(/mnt/data/x)"):
        assert machine_paths(line), line
    for line in ("--out r3/tmp/x", "$OUT/tmp/x", "data/val_dataset", "https://example.org/home/x",
                 "`/usr/lib/python3/dist-packages`", "source /opt/ros/noetic/setup.bash", "/dev/video0",
                 "results/input-size/", "a:b", "ratio 3:4"):
        assert not machine_paths(line), line
