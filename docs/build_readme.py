"""Assemble README.md from the section files in docs/ (run from anywhere: python docs/build_readme.py)."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PARTS = ("synthetic.md", "results.md", "capture.md", "public-data.md", "realtime.md", "speed.md", "reliability.md")

head = (DOCS / "readme_head.md").read_text()
flags = subprocess.run([sys.executable, "-m", "utils.config"], cwd=ROOT, capture_output=True, text=True,
                       check=True).stdout
head = head.replace("FLAGS_TABLE", flags.strip())
for key in ("QUICKSTART_OUTPUT", "TRAIN_LOG_EXAMPLE"):
    p = DOCS / f"{key}.txt"
    if p.exists():
        head = head.replace(key, p.read_text().rstrip("\n"))
# tables written by the tools themselves, so that the README cannot drift from them
TABLES = {"RESULTS_TABLE": ROOT / "results" / "results.md", "BENCHMARK_TABLE": ROOT / "results" / "benchmark.md"}


def section(name: str) -> str:
    text = (DOCS / name).read_text()
    for key, path in TABLES.items():
        if key in text:
            text = text.replace(key, path.read_text().strip())
    return text.strip() + "\n"


parts = [head] + [section(n) for n in PARTS if (DOCS / n).exists()]
parts.append((DOCS / "readme_tail.md").read_text())
# every placeholder the docs use, filled above or by hand (an unfilled one stops the build)
PLACEHOLDERS = ("FLAGS_TABLE", "QUICKSTART_OUTPUT", "TRAIN_LOG_EXAMPLE", *TABLES, "REPORT_SIZE_LATENCY",
                "COMPARISON_NOTES")
left = [k for k in PLACEHOLDERS if re.search(rf"\b{k}\b", "\n".join(parts))]
if left:
    sys.exit(f"README.md not written: placeholders left unfilled: {', '.join(left)}")
(ROOT / "README.md").write_text("\n".join(parts))
print(f"README.md: {len(chr(10).join(parts).splitlines())} lines")
