"""The package layering: detector <- mcff_gym <- agents <- mcff, with no cycles."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("detector", "mcff_gym", "agents", "mcff")
FORBIDDEN = {
    "detector": {"pybullet", "highway_env", "gymnasium", "mcff_gym", "agents", "mcff"},
    "mcff_gym": {"agents", "mcff"},
    "agents": {"mcff"},
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {
    module_name(path): path for package in PACKAGES for path in (ROOT / package).rglob("*.py")
}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def package_imports(path: Path) -> set[str]:
    """The package modules ``path`` imports, anywhere in it (function bodies too)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module in MODULES:
                out.add(node.module)
            out.update(
                f"{node.module}.{a.name}"
                for a in node.names
                if f"{node.module}.{a.name}" in MODULES
            )
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in MODULES)
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_lower_packages_never_import_upwards(package):
    offenders = {
        str(path.relative_to(ROOT)): sorted(imported_modules(path) & FORBIDDEN[package])
        for path in (ROOT / package).rglob("*.py")
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_no_import_cycles_among_package_modules():
    graph = {name: package_imports(path) - {name} for name, path in MODULES.items()}
    # Importing a module runs its parent packages' __init__ first: that is no edge back.
    for name, deps in graph.items():
        graph[name] = {d for d in deps if not name.startswith(d + ".")}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert cycles == []


def test_every_package_module_is_reached_from_the_entry_points():
    """Nothing ships that neither ``mcff``, ``import mcff_gym`` / ``detector`` nor a
    module they reach imports (research code lives in ``studies/``)."""
    roots = {"mcff.cli", "mcff_gym", "detector", "agents", "mcff", "mcff_gym.drive_env"}
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        todo.extend(package_imports(MODULES[name]) | {p for p in parents if p in MODULES})
    assert sorted(set(MODULES) - seen) == []


def test_importing_mcff_gym_registers_the_envs_without_torch_or_pybullet():
    code = (
        "import sys, mcff_gym, gymnasium as gym;"
        "assert 'MCFFDrive-v0' in gym.registry;"
        "print(sorted(m for m in ('torch', 'pybullet') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
