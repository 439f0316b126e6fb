"""Known fingerprints of the default dataset: the table, its matching, and the line get_dataset.sh prints."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from data.synthetic.fingerprints import KNOWN, describe, match_fingerprint
from data.synthetic.generate import GENERATOR_VERSION, GenParams
from tests.helpers.cli import ENV, ROOT

AVX2 = "52969e0b4ed8c4bc75e0b6a2ff91b35dcda8ffa43e2d70ccf5f126142115af74"
INTEL_README = "961495ba71d3b040af0924ae9b249c1f9dd5be63a97e2a1fed20dfa4b9126c80"  # the README's whole one
TABLE = {"1.1": [(AVX2, "AMD EPYC, AVX2 only"), ("4acfd3ae0cab", "AMD EPYC with AVX-512 and native bf16")],
         "2.0": []}


def test_the_table_holds_the_measured_fingerprints_under_their_version():
    assert match_fingerprint(AVX2, "1.1") == ("AMD EPYC, AVX2 only", False)
    assert match_fingerprint("4acfd3ae0cab" + "7" * 52, "1.1") == ("AMD EPYC with AVX-512 and native bf16", True)
    assert match_fingerprint(INTEL_README, "1.1") == ("Intel Xeon with AMX", True)
    for version, rows in KNOWN.items():
        assert re.fullmatch(r"\d+\.\d+", version)
        for fp, machine in rows:
            assert re.fullmatch(r"[0-9a-f]{12}|[0-9a-f]{64}", fp) and machine


def test_the_current_generator_version_has_a_row_in_the_table():
    # a bump of GENERATOR_VERSION changes the files, so the older entries cannot be this version's
    assert GENERATOR_VERSION in KNOWN


def test_matching_is_exact_or_by_a_recorded_prefix_and_only_within_its_version():
    assert match_fingerprint(AVX2, "1.1", TABLE) == ("AMD EPYC, AVX2 only", False)
    assert match_fingerprint(AVX2.upper() + "\n", "1.1", TABLE) == ("AMD EPYC, AVX2 only", False)
    assert match_fingerprint("4acfd3ae0cab" + "0" * 52, "1.1", TABLE) == ("AMD EPYC with AVX-512 and native bf16", True)
    assert match_fingerprint(AVX2[:-1] + "0", "1.1", TABLE) is None  # one digit off
    assert match_fingerprint("4acfd3ae0ca", "1.1", TABLE) is None  # shorter than the prefix: not that one
    assert match_fingerprint(AVX2, "2.0", TABLE) is None  # the same bytes from another version's table
    assert match_fingerprint(AVX2, "9.9", TABLE) is None


def test_the_line_for_each_case():
    exact = describe(AVX2, "1.1", True, TABLE)
    assert "exactly" in exact and "AMD EPYC, AVX2 only" in exact and "prefix" not in exact
    prefix = describe("4acfd3ae0cab" + "0" * 52, "1.1", True, TABLE)
    assert "by prefix" in prefix and "AVX-512" in prefix
    none = describe("ab" * 32, "1.1", True, TABLE)
    assert "matches none of the known ones" in none and "other code paths on this CPU" in none and "README" in none
    unrecorded = describe(AVX2, "2.0", True, TABLE)
    assert "none is recorded for generator 2.0" in unrecorded and "1.1" in unrecorded
    other = describe(AVX2, "1.1", False, TABLE)  # the files of a known machine, but other parameters
    assert "not the default dataset" in other and "AMD EPYC" not in other


def _meta(root: Path, version: str, params: dict) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "meta.json").write_text(json.dumps({"version": version, "params": params}))
    return root


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "data.synthetic.fingerprints", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("version", ["1.1", GENERATOR_VERSION])
@pytest.mark.parametrize("fp", [AVX2, "ab" * 32])
def test_cli_reads_the_version_and_parameters_from_meta_json(tmp_path, version, fp):
    defaults = json.loads(json.dumps(GenParams().to_dict()))
    r = _cli(str(_meta(tmp_path / "default", version, defaults)), fp)
    assert r.returncode == 0 and r.stdout == describe(fp, version, True) + "\n", r.stderr
    r = _cli(str(_meta(tmp_path / "other", version, {**defaults, "num": 2})), fp)
    assert r.returncode == 0 and r.stdout == describe(fp, version, False) + "\n", r.stderr


def test_cli_without_meta_json_or_with_no_fingerprint_says_it_cannot_tell(tmp_path):
    r = _cli(str(tmp_path), AVX2)
    assert r.returncode == 0 and r.stdout.startswith("known fingerprints: cannot tell"), r.stderr
    defaults = json.loads(json.dumps(GenParams().to_dict()))
    r = _cli(str(_meta(tmp_path / "d", "1.1", defaults)), "")
    assert r.returncode == 0 and r.stdout.startswith("known fingerprints: cannot tell"), r.stderr


def test_get_dataset_prints_the_known_fingerprint_line_after_the_fingerprint(tmp_path):
    # a 2-sample run is not the default dataset: that is the line it must print
    env = {**ENV, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    r = subprocess.run(["bash", str(ROOT / "data" / "get_dataset.sh"), "--out", "d", "--engine", "procedural",
                        "--num", "2", "--workers", "1", "--quiet"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[-2].startswith(f"dataset fingerprint of {tmp_path / 'd'} ")
    fp = lines[-2].rsplit(" ", 1)[1]
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    assert meta["fingerprint"] == fp and lines[-1] == describe(fp, GENERATOR_VERSION, False)
