"""The requirement files cover what the code imports, the lock pins what changes results, and an optional
package that is missing gives one clear line instead of a traceback."""

from __future__ import annotations

import ast
import functools
import importlib.metadata as md
import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from tests.helpers.cli import ROOT
from tests.helpers.sources import project_files

LOCAL = {"data", "utils", "models", "tests", "main", "realtime", "docs"}
# ROS's Python packages come from the system's ROS install (apt, .ci/run), not from pip; data/capture/ros_client.py
# finds them
# (ROS 1 and ROS 2 client libraries, message packages, and ROS 2's launch for utils/ros_launch/)
SYSTEM_ONLY = {"rospy", "rosgraph", "rclpy", "launch", "builtin_interfaces", "sensor_msgs", "std_msgs",
               "geometry_msgs", "visualization_msgs"}
# imported by development tools only (benchmark peer, experiment plots) and by the tests
DEV_ONLY = {"stacked_hourglass", "matplotlib", "pytest", "hypothesis", "imagecodecs"}
# packages whose version changes the generated dataset or the results: the lock must pin them
RESULT_CHANGING = {"torch", "numpy", "opencv-python-headless", "pillow", "tifffile", "mujoco", "mujoco-core",
                   "scipy", "onnx", "onnxruntime"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements(name: str) -> dict[str, Requirement]:
    out = {}
    for line in (ROOT / name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            r = Requirement(line)
            out[canonical(r.name)] = r
    return out


def _imports(path: Path) -> set[str]:
    """Top-level modules imported anywhere in the file (lazy imports inside functions and require() too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) and isinstance(
                node.args[0].value, str):  # utils.optional.require("onnx", ...), importlib.import_module("x")
            func = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if func in ("require", "import_module"):
                found.add(node.args[0].value.split(".")[0])
    return found - set(sys.stdlib_module_names) - LOCAL


def _project_files() -> list[Path]:
    """The project's Python files (tests/helpers/sources.py: never a virtualenv, a dataset or a cache)."""
    return project_files("*.py")


@functools.cache
def _module_owners() -> dict[str, list[str]]:
    return md.packages_distributions()


def _distributions(module: str) -> set[str]:
    return {canonical(d) for d in _module_owners().get(module, [])}


def test_every_imported_package_is_a_requirement():
    runtime, dev = _requirements("requirements.txt"), _requirements("requirements-dev.txt")
    missing = []
    for path in _project_files():
        is_test = path.relative_to(ROOT).parts[0] in ("tests", ".ci")  # tests and CI tools
        for module in _imports(path) - SYSTEM_ONLY:
            dists = _distributions(module)
            assert dists, f"{path.relative_to(ROOT)} imports {module}, which no installed package provides"
            listed = set(runtime) | (set(dev) if is_test or module in DEV_ONLY else set())
            if not dists & listed:
                missing.append(f"{path.relative_to(ROOT)}: {module} ({', '.join(sorted(dists))})")
    assert not missing, "imported but in no requirements file:\n" + "\n".join(sorted(set(missing)))


def test_onnx_packages_are_runtime_requirements():
    """ONNX export and the ONNX backend work after the README's install (no dev requirements)."""
    assert {"onnx", "onnxruntime"} <= set(_requirements("requirements.txt"))


def test_torch_stays_the_cpu_file_on_disk():
    assert str(_requirements("requirements.txt")["torch"].specifier) == "==2.13.0"


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not an exact pin NAME==VERSION"
            pins[canonical(name)] = version
    return pins


def test_lock_pins_every_requirement_and_what_changes_results():
    pins = _constraints()
    wanted = set(_requirements("requirements.txt")) | set(_requirements("requirements-dev.txt")) | RESULT_CHANGING
    assert not wanted - set(pins), f"not pinned in constraints.txt: {sorted(wanted - set(pins))}"
    for name, req in {**_requirements("requirements.txt"), **_requirements("requirements-dev.txt")}.items():
        assert req.specifier.contains(pins[name], prereleases=True), (name, str(req.specifier), pins[name])


def test_installed_versions_are_the_locked_ones():
    """The tests run on the lock's versions (else the README's figures need not reproduce)."""
    wrong = []
    for name, version in _constraints().items():
        try:
            have = md.version(name)
        except md.PackageNotFoundError:
            continue  # not needed on this platform or Python (a marker); pip leaves it out
        if Version(have).public != Version(version).public:
            wrong.append(f"{name}: installed {have}, locked {version}")
    assert not wrong, ("installed versions differ from constraints.txt (pip install -r requirements.txt "
                       "-r requirements-dev.txt -c constraints.txt):\n" + "\n".join(wrong))


# --- a missing optional package: one line, no traceback ------------------------------------
def test_export_without_onnx_is_one_line(monkeypatch, capsys, tmp_path):
    from utils.live import export

    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now fails as if it were not installed
    assert export.main(["--ckpt", str(tmp_path / "m.pth"), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "'onnx' package" in err, err
    assert "requirements.txt" in err and not (tmp_path / "m.onnx").exists()


def test_export_without_onnxruntime_is_one_line(monkeypatch, capsys, tmp_path):
    from utils.live import export

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    assert export.main(["--ckpt", str(tmp_path / "m.pth"), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'onnxruntime' package" in err and "--no_verify" in err, err


def test_onnx_backend_without_onnxruntime_is_one_line(monkeypatch, tmp_path):
    from utils.live.inference import onnx_network
    from utils.optional import MissingPackageError

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(MissingPackageError) as e:
        onnx_network(tmp_path / "m.onnx", None)
    assert "\n" not in str(e.value) and "--backend onnx needs the 'onnxruntime' package" in str(e.value)


def test_realtime_onnx_backend_without_onnxruntime_is_one_line(monkeypatch, capsys, tmp_path):
    import realtime
    from tests.helpers.checkpoints import tiny_checkpoint

    ckpt = tiny_checkpoint(tmp_path / "m.pth")
    (tmp_path / "m.onnx").write_bytes(b"")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    rc = realtime.main(["--ckpt", str(ckpt), "--source", str(tmp_path), "--backend", "onnx",
                        "--onnx", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "'onnxruntime' package" in err, err
