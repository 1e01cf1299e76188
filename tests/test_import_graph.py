"""The import graph of common/ and services/: common is the ground floor, and nothing imports in a circle.

Read from the source (every ``import``/``from ... import`` of a project
module, at any depth, TYPE_CHECKING blocks included), so a lazy import
inside a function counts too: a backend that imported its service's
settings "only when called" would still be a cycle in the design.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers import REPO

PACKAGES = ("common", "services")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``path`` imports (``from a.b import c`` counts as a.b.c when that is a module)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                out.add(name)
    return out


def graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {name: imports_of(path, modules) - {name} for name, path in modules.items()}


def test_common_never_imports_a_service():
    upward = {(m, d) for m, deps in graph().items() if m.startswith("common") for d in deps if d.startswith("services")}
    assert not upward, sorted(upward)


def test_no_import_cycles_between_modules():
    g = graph()
    state: dict[str, int] = {}  # 1 visiting, 2 done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(g.get(node, ())):
            if dep.startswith(f"{node}.") or node.startswith(f"{dep}."):
                continue  # a package and its own submodules (__init__ re-exports)
            if state.get(dep) == 1:
                cycles.append(path[path.index(dep):] + [dep] if dep in path else [node, dep])
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles


def test_services_do_not_import_each_other_except_through_shared_pieces():
    """A service package imports only common/ and itself, plus the few shared pieces listed here."""
    allowed = {
        # The simulator drives the real safety gate and ROS serialisation, and runs the real scorers' code.
        "services.sim": {"services.base", "services.fusion", "services.detic", "services.clip"},
        # The scorers' stand-ins live beside the backends they stand in for and read the simulator's world.
        "services.clip": {"services.detic", "services.sim"},  # the CLIP stand-in scores with the Sentence-BERT encoder
        # Detic's zero-shot classifier comes from the CLIP scorer's own text tower (one download for both).
        "services.detic": {"services.sim", "services.clip"},
        # The viewer draws the simulated room from the scene file.
        "services.view": {"services.sim"},
        # A replay leaves the robot's command keys out, named as the base names them (its ROS topics and keys).
        "services.recorder": {"services.base"},
    }
    wrong = set()
    for m, deps in graph().items():
        if not m.startswith("services."):
            continue
        own = ".".join(m.split(".")[:2])
        for d in deps:
            other = ".".join(d.split(".")[:2])
            if d.startswith("services.") and other != own and other not in allowed.get(own, set()):
                wrong.add((m, d))
    assert not wrong, sorted(wrong)
