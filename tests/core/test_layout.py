"""The shape of the code, read from its source (AST): the floors the guide sets.

- ``tubempc/`` is the pure core and never imports Zenoh; in ``services/`` only ``bus.py`` does;
- the general case stands on no robot floor: ``tubempc/systems/`` imports nothing of the
  robot, its scenario or its controllers;
- ``services/`` and ``tubempc/analysis/`` name no kind: they ask the run's kind;
- the modules' imports have no circle: neither at the top level (what loading a module
  loads) nor counting the imports inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("tubempc", "services")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path, *, top_only: bool) -> list[tuple[str, int]]:
    """``(module, line)`` of every import of ``name`` (at its top level only: ``top_only``),
    relative imports resolved; ``from P import m`` of a module ``P.m`` counts as ``P.m``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    tree.body = [n for n in tree.body  # (an annotation's import is no dependency)
                 if not (isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")]
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    if top_only:
        nodes = []
        for node in tree.body:  # (a try: around an optional import is still the top level)
            nodes += node.body if isinstance(node, ast.Try) else [node]
    else:
        nodes = list(ast.walk(tree))
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in MODULES]
            out += [(s, node.lineno) for s in subs]
            if len(subs) < len(node.names):
                out.append((mod, node.lineno))
    return out


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_modules_are_found():
    assert len(MODULES) > 100 and "services.bus" in MODULES and "tubempc.kinds.robot" in MODULES


def test_the_core_never_imports_zenoh():
    found = [(n, line) for n, p in MODULES.items() if n.startswith("tubempc")
             for mod, line in _imports(n, p, top_only=False)
             if _within(mod, ["zenoh"])]  # fmt: skip
    assert found == []


def test_only_the_bus_imports_zenoh():
    found = [n for n, p in MODULES.items() if n.startswith("services") and n != "services.bus"
             and any(_within(mod, ["zenoh"])
                     for mod, _ in _imports(n, p, top_only=False))]  # fmt: skip
    assert found == []
    assert any(mod == "zenoh" for mod, _ in _imports("services.bus", MODULES["services.bus"],
                                                     top_only=True))  # fmt: skip


ROBOT_FLOORS = ("tubempc.robot", "tubempc.scenario", "tubempc.controllers.robot",
                "tubempc.controllers.lf", "tubempc.kinds.robot", "tubempc.sim")  # fmt: skip


def test_the_general_system_stands_on_no_robot_floor():
    found = [(n, mod, line) for n, p in MODULES.items() if n.startswith("tubempc.systems")
             for mod, line in _imports(n, p, top_only=False)
             if _within(mod, ROBOT_FLOORS)]  # fmt: skip
    assert found == []


# What of the analysis still reads the robot, each with its reason (to move into the robot's
# package); nothing else of it may.
ANALYSIS_ON_THE_ROBOT = {
    "tubempc.analysis.metrics": "the robot's metrics' old module name, deprecated",
    "tubempc.analysis.figures": "the robot's paper figures' old module name, deprecated",
}


def _robot_floors_read(module: str) -> list[tuple[str, int]]:
    return [(mod, line) for mod, line in _imports(module, MODULES[module], top_only=False)
            if _within(mod, ROBOT_FLOORS)]  # fmt: skip


def test_the_analysis_reads_no_robot_floor_but_where_it_says_why():
    found = [(n, _robot_floors_read(n)) for n in MODULES
             if _within(n, ["tubempc.analysis"]) and n not in ANALYSIS_ON_THE_ROBOT]  # fmt: skip
    assert [f for f in found if f[1]] == []
    for module, why in ANALYSIS_ON_THE_ROBOT.items():
        assert why and _robot_floors_read(module), f"{module} reads no robot floor: drop it"


KINDS = ("tubempc.kinds.robot", "tubempc.kinds.system")
KIND_NAMES = {"RobotSpec", "SystemSpec"}
# (module, what it imports, why) — each an exception with its reason
ALLOWED = {
    ("tubempc.analysis.figures", "tubempc.kinds.robot.paper_figures"):
        "the module's old name, deprecated for a release",
    ("tubempc.analysis.system_figures", "tubempc.kinds.system.paper_figures"):
        "the module's old name, deprecated for a release",
    ("tubempc.analysis.system_plots", "tubempc.kinds.system.foxglove"):
        "the module's old name, deprecated for a release",
}


@pytest.mark.parametrize("floor", ["services", "tubempc.analysis"])
def test_the_services_and_the_analysis_ask_the_kind(floor):
    """No branch on robot versus system: neither imports a kind's package nor names its
    class (a kind is found by the registry, ``tubempc.kinds``)."""
    imports, names = [], []
    for n, p in MODULES.items():
        if not _within(n, [floor]):
            continue
        for mod, line in _imports(n, p, top_only=False):
            if _within(mod, KINDS) and (n, mod) not in ALLOWED:
                imports.append((n, mod, line))
        tree = ast.parse(p.read_text())
        names += [(n, node.id, node.lineno) for node in ast.walk(tree)
                  if isinstance(node, ast.Name) and node.id in KIND_NAMES]  # fmt: skip
    assert imports == [] and names == []


def test_the_exceptions_are_still_needed():
    for (module, target), why in ALLOWED.items():
        assert why
        assert any(mod == target for mod, _ in _imports(module, MODULES[module], top_only=False)), \
            f"{module} no longer imports {target}: drop it from ALLOWED"


@pytest.mark.parametrize("top_only", [True, False], ids=["top-level", "with-lazy-imports"])
def test_no_import_circle(top_only):
    """Tarjan's strongly connected components of the import graph: every one of a single
    module (a circle loads half-initialised modules, and hides which floor is which). Also
    with the imports inside functions (an import made lazy for its cost hides a circle, it
    does not remove it)."""
    graph = {n: {m for m, _ in _imports(n, p, top_only=top_only) if m in MODULES} - {n}
             for n, p in MODULES.items()}  # fmt: skip
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert circles == []
