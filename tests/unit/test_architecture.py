"""The layout's rules, checked: imports run down the floors, never round a circle, and every
project exception descends from the one root (docs/architecture.md)."""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

from bus.errors import RailbrakeError

SRC = Path(__file__).resolve().parents[2] / "src"
PACKAGES = ("bus", "plant", "ecu", "hil")

#: Floors, lowest first: a module may import from its own floor or any floor below.
FLOORS: list[tuple[str, ...]] = [
    ("bus.errors", "plant.units", "hil"),
    ("bus",),
    ("plant", "ecu"),
    ("hil.scenario",),
    ("hil.results", "hil.faults"),
    ("hil.harness", "hil.analysis"),
    ("hil.sweep", "hil.faults.campaign"),
    ("hil.commands", "hil.cli", "hil.__main__"),
]
#: Entries of FLOORS that stand for that one module, not for everything under it:
#: hil/__init__.py holds only the version, which the CLI (floor 6) shows.
EXACT = {"hil"}
#: Modules of the model that must not know about CAN (design note: model and bus apart).
CAN_FREE = ("plant.model", "plant.units", "plant.errors", "ecu.controller", "ecu.observer",
            "ecu.graph", "ecu.errors", "ecu.stability", "ecu.laws", "ecu.laws.predictive",
            "plant.actuators", "plant.adhesion", "plant.wsp", "plant.brakes")


#: Extension modules: C, no Python imports (the extension's own test holds it).
COMPILED = {"hil.harness._fastref"}


def _modules() -> list[str]:
    names = []
    for package in PACKAGES:
        names.append(package)
        for info in pkgutil.walk_packages([str(SRC / package)], prefix=f"{package}."):
            if not _path(info.name).exists():  # compiled (hil.harness._fastref): C code
                assert info.name in COMPILED, f"{info.name} has no Python source"
                continue
            names.append(info.name)
    return sorted(names)


def _floor(module: str) -> int:
    best, best_len = None, -1
    for level, prefixes in enumerate(FLOORS):
        for prefix in prefixes:
            under = prefix not in EXACT and module.startswith(prefix + ".")
            if (module == prefix or under) and len(prefix) > best_len:
                best, best_len = level, len(prefix)
    assert best is not None, f"{module} is on no floor of FLOORS: add it"
    return best


def _path(module: str) -> Path:
    base = SRC / module.replace(".", "/")
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def _project_imports(module: str) -> set[str]:
    """Project modules `module` imports at run time (TYPE_CHECKING blocks excluded)."""
    tree = ast.parse(_path(module).read_text(encoding="utf-8"))
    found: set[str] = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            if isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
                return
            self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:
            found.update(a.name for a in node.names)

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.module and not node.level:
                found.add(node.module)

    Visitor().visit(tree)
    return {name for name in found if name.split(".")[0] in PACKAGES}


def test_imports_run_down_the_floors() -> None:
    wrong = []
    for module in _modules():
        for target in _project_imports(module):
            if _floor(target) > _floor(module):
                wrong.append(f"{module} imports {target} (a floor up)")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle_between_rooms() -> None:
    """No two modules import each other, directly or round a longer circle."""
    graph = {m: {t for t in _project_imports(m) if t in set(_modules())} for m in _modules()}
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                cycle = [*path[path.index(nxt):], nxt] if nxt in path else [node, nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for module in graph:
        if module not in state:
            visit(module, [module])


@pytest.mark.parametrize("module", CAN_FREE)
def test_model_code_imports_nothing_of_can(module: str) -> None:
    imports = _project_imports(module)
    tree = ast.parse(_path(module).read_text(encoding="utf-8"))
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any(n == "can" or n.startswith("can.") or n.startswith("cantools") for n in names)
    assert all(t == "bus.errors" or not t.startswith("bus") for t in imports), imports


def test_every_project_exception_descends_from_the_root() -> None:
    orphans = []
    for name in _modules():
        if name.endswith("__main__"):
            continue  # running it is its only job
        module = importlib.import_module(name)
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ != name or not issubclass(cls, BaseException):
                continue
            if not issubclass(cls, RailbrakeError):
                orphans.append(f"{name}.{cls.__name__}")
    assert not orphans, f"exceptions outside the RailbrakeError tree: {orphans}"
