"""The package's shape: data flows one way (dcmotor_env <- agents <- experiments), `import dcmotor_env`
needs none of the learning stack, and no module reaches into another's private names."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: each installed package and the packages it may import (benchmarks and studies are not installed)
LAYERS = {"dcmotor_env": set(), "agents": {"dcmotor_env"}, "experiments": {"dcmotor_env", "agents"}}
OURS = {"dcmotor_env", "agents", "experiments", "benchmarks", "studies", "tests"}


def imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, module, names) of every import in ``path``, function-level ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module, [a.name for a in node.names]))
    return out


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_no_module_imports_a_higher_layer(package: str) -> None:
    bad = [
        f"{p.relative_to(ROOT)}:{line}: {mod}"
        for p in modules(package)
        for line, mod, _ in imports(p)
        if mod.split(".")[0] in OURS - {package} - LAYERS[package]
    ]
    assert not bad, "imports of a higher layer:\n" + "\n".join(bad)


def test_no_private_name_is_imported_from_another_module() -> None:
    bad = []
    for package in (*LAYERS, "benchmarks", "studies"):
        for p in modules(package):
            for line, mod, names in imports(p):
                if mod.split(".")[0] not in OURS:
                    continue
                private = [
                    n for n in [mod.split(".")[-1], *names] if n.startswith("_") and not n.startswith("__")
                ]
                if private:
                    bad.append(f"{p.relative_to(ROOT)}:{line}: from {mod} import {private}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def module_graph(package: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports (at the top or inside a function)."""
    names = {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in modules(package)}
    graph: dict[str, set[str]] = {}
    for name, p in names.items():
        deps = set()
        for _, mod, items in imports(p):
            deps |= {m for m in [mod, *(f"{mod}.{i}" for i in items)] if m in names and m != name}
        graph[name] = {d for d in deps if not d.endswith("__init__") and d != package}
    return graph


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_no_import_cycle_inside_a_package(package: str) -> None:
    graph = module_graph(package)
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return [*path[path.index(d) :], d]
            if d not in state and (cycle := visit(d)):
                return cycle
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            pytest.fail("import cycle: " + " -> ".join(cycle))


def test_import_dcmotor_env_needs_no_learning_stack_and_exports_the_entry_points() -> None:
    code = (
        "import sys, dcmotor_env as d\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'stable_baselines3', 'pygad',"
        " 'cma', 'matplotlib', 'dask', 'distributed', 'safetensors', 'agents', 'experiments'})\n"
        "print(heavy)\n"
        "names = ['DCMotorPIDEnv', 'DCMotorPIDVectorEnv', 'simulate', 'Scenario', 'PlantConfig',"
        " 'MotorParams', 'Controller', 'GainController', 'Task', 'evaluate', 'Run', 'metrics']\n"
        "print([n for n in names if not hasattr(d, n) or n not in d.__all__])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    heavy, missing = out.stdout.strip().splitlines()
    assert heavy == "[]", f"import dcmotor_env imported {heavy}"
    assert missing == "[]", f"dcmotor_env does not export {missing}"
