"""Assemble README.md from the section files in docs/ (run from anywhere: python docs/build_readme.py).

The README holds what a newcomer reads first (quick start, the method, training and evaluation with the flag
table, headline results, using one's own camera, limitations, layout); every longer topic is a page of its own
in docs/, linked from the README's Documentation list.
"""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# the pages, in reading order, with the line the README shows for each
PAGES = (
    ("synthetic.md", "Synthetic data: the calibrated and the wide generator profiles, statistics, the "
                     "generalisation benchmark"),
    ("data-format.md", "Data format and preprocessing in full: labels, depth encodings, crop, channels, padding"),
    ("training.md", "Checkpoints, TensorBoard, devices and precision"),
    ("results.md", "Results: the report's experiments rerun, the shipped model, the report's comparisons"),
    ("capture.md", "Creating a dataset from your own captures: record, ingest bags, annotate tapes, train"),
    ("public-data.md", "Training on real public data: ViCoS towels, COCO keypoints, comparing with published numbers"),
    ("realtime.md", "Real time and on a robot (ROS): sources, outputs, latency, the ROS node"),
    ("speed.md", "Speed: the benchmark, fast paths, several processes, targets"),
    ("reliability.md", "Reliability: atomic writes, resume, bad input"),
    ("architecture.md", "Architecture: the data flow, one paragraph per folder, where to add a sensor, a channel "
                        "mode or a dataset format"),
)

head = (DOCS / "readme_head.md").read_text()
flags = subprocess.run([sys.executable, "-m", "utils.config"], cwd=ROOT, capture_output=True, text=True,
                       check=True).stdout
head = head.replace("FLAGS_TABLE", flags.strip())
for key in ("QUICKSTART_OUTPUT", "TRAIN_LOG_EXAMPLE"):
    p = DOCS / f"{key}.txt"
    if p.exists():
        head = head.replace(key, p.read_text().rstrip("\n"))

parts = [head]
for extra in ("readme_results.md", "readme_camera.md"):
    if (DOCS / extra).exists():
        parts.append((DOCS / extra).read_text().strip() + "\n")
missing = [name for name, _ in PAGES if not (DOCS / name).exists()]
if missing:
    sys.exit(f"README.md not written: docs pages missing: {', '.join(missing)}")
parts.append("## Documentation\n\n" + "\n".join(f"- [{line.split(':')[0]}](docs/{name}){line[len(line.split(':')[0]):]}"
                                                 for name, line in PAGES) + "\n")
parts.append((DOCS / "readme_tail.md").read_text())
# every placeholder the docs use, filled above (an unfilled one stops the build)
PLACEHOLDERS = ("FLAGS_TABLE", "QUICKSTART_OUTPUT", "TRAIN_LOG_EXAMPLE")
left = [k for k in PLACEHOLDERS if re.search(rf"\b{k}\b", "\n".join(parts))]
if left:
    sys.exit(f"README.md not written: placeholders left unfilled: {', '.join(left)}")
(ROOT / "README.md").write_text("\n".join(parts))
print(f"README.md: {len(chr(10).join(parts).splitlines())} lines")
