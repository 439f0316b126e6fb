"""The import graph: no circles, no upward or sideways arrows between the folders of the data flow
(models <- data/files <- data/samples <- ... <- utils/tools <- main), product code never imports tests/.

Every project module's imports are read with ``ast``, function-level imports included, so a lazy
import inside a function counts as much as one at the top of the file.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers.cli import ROOT
from tests.helpers.sources import project_files

PACKAGES = ("models", "data", "utils", "tests")
TOP_LEVEL = ("main", "realtime")
# The layers, lowest first: a module imports only from its own folder (group) and from lower layers. Groups
# in one layer are siblings that never import each other. A folder or root module missing here fails the test.
LAYERS = (
    ("models",),
    ("data", "data.files"),
    ("data.samples",),
    ("data.synthetic",),
    ("data.capture", "data.interop"),
    ("utils", "utils.optional", "utils.runtime", "utils.checkpoint"),
    ("utils.heatmaps",),
    ("utils.metrics",),
    ("utils.config",),
    ("utils.builders", "utils.visualize"),
    ("utils.training", "utils.live"),
    ("utils.tools",),
    ("main", "realtime", "utils.ros_launch"),  # entry points (the ROS launch file starts realtime.py)
)
RANK = {g: i for i, layer in enumerate(LAYERS) for g in layer}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    mods = {}
    for p in project_files(*(f"{pkg}/*.py" for pkg in PACKAGES)):
        mods[_module_name(p)] = p
    for name in TOP_LEVEL:
        if (ROOT / f"{name}.py").is_file():
            mods[name] = ROOT / f"{name}.py"
    return mods


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The project module ``name`` refers to (``a.b.c`` may be a function of module ``a.b``)."""
    while name:
        if name in mods:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(path: Path, module: str, mods: dict[str, Path]) -> set[str]:
    """Project modules imported anywhere in the file (module level or inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".") if package else []
                anchor = anchor[: len(anchor) - (node.level - 1)] if node.level > 1 else anchor
                base = ".".join([*anchor, base] if base else anchor)
            # ``from pkg import mod`` imports the submodule pkg.mod when there is one
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
        for n in names:
            target = _resolve(n, mods)
            if target is not None and target != module:
                out.add(target)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    return {m: imports_of(p, m, mods) for m, p in mods.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _top(m: str) -> str:
    return m.split(".")[0]


def group_of(m: str) -> str:
    """The folder (``data.samples``) or root module (``utils.config``) a module belongs to; ``models`` is one."""
    parts = m.split(".")
    if parts[0] == "models":
        return "models"
    return ".".join(parts[:2])


def test_graph_is_read():
    g = import_graph()
    assert "data.samples.dataset" in g and "models.hourglass" in g and "utils.live.inference" in g
    assert "data.files.layout" in g["data.samples.dataset"]  # a module-level import is seen


def test_no_import_circles():
    assert find_cycles(import_graph()) == []


def test_models_import_nothing_from_the_project():
    bad = {m: sorted(t) for m, t in import_graph().items() if _top(m) == "models"
           and any(_top(x) != "models" for x in t)}
    assert bad == {}


def test_data_does_not_import_utils():
    bad = {m: sorted(x for x in t if _top(x) == "utils") for m, t in import_graph().items() if _top(m) == "data"}
    assert {m: v for m, v in bad.items() if v} == {}


def test_every_product_module_has_a_layer():
    assert sorted({group_of(m) for m in import_graph() if _top(m) != "tests"} - set(RANK)) == []


def test_imports_run_down_the_layers_only():
    bad = sorted(f"{m} -> {x}" for m, t in import_graph().items() if _top(m) != "tests" for x in t
                 if group_of(x) != group_of(m) and RANK.get(group_of(x), -1) >= RANK.get(group_of(m), -1))
    assert bad == []


def test_layer_rule_sees_upward_and_sideways_arrows():
    def arrows(a: str, b: str) -> bool:
        return group_of(a) != group_of(b) and RANK[group_of(b)] >= RANK[group_of(a)]

    assert arrows("data.samples.dataset", "utils.heatmaps.peaks")  # upward
    assert arrows("utils.live.inference", "utils.training.epoch")  # sideways: siblings
    assert not arrows("utils.tools.memory_soak", "utils.training.train")  # downward
    assert not arrows("data.synthetic.generate", "data.synthetic.render")  # inside one folder


def test_product_code_does_not_import_tests():
    bad = {m: sorted(x for x in t if _top(x) == "tests") for m, t in import_graph().items() if _top(m) != "tests"}
    assert {m: v for m, v in bad.items() if v} == {}


def test_cycle_finder_and_lazy_imports(tmp_path):
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from data.files.crop import CANVAS\n    import utils.config\n")
    mods = project_modules()
    assert imports_of(src, "x.m", mods) == {"data.files.crop", "utils.config"}
