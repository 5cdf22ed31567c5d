"""The import graph of ``src/mbplan``: no circle, and no module imports a layer above its own.

Every ``import`` counts, at module level or inside a function (a deferred import is
still a dependency). The layers are the spine's (DESIGN.md): what a module may know is
its own layer and those below.
"""

import ast
import graphlib
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"

#: The layers, bottom first; each unit is a module or a package of ``mbplan``.
LAYERS: list[set[str]] = [
    {"types", "settings", "speed", "runs", "buffer", "training", "fused_adam", "video"},  # shared parts
    {"tasks"},
    {"models", "plotting"},
    {"rollout", "planners", "value"},
    {"mpc"},
    {"agents", "demos"},
    {"plan", "lab"},
    {"sweep"},
    {"cli", "mbplan"},  # the entry points: the command line and the package's front names
]
LAYER_OF = {unit: i for i, units in enumerate(LAYERS) for unit in units}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "mbplan"


def import_graph() -> dict[str, dict[str, str]]:
    """Units of ``mbplan`` and the imports between them: ``graph[importer][imported]`` is
    one import statement of it."""
    graph: dict[str, dict[str, str]] = {}
    for file in (SRC / "mbplan").rglob("*.py"):
        rel = file.relative_to(SRC).with_suffix("")
        parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
        unit = _unit(".".join(parts))
        edges = graph.setdefault(unit, {})
        for node in ast.walk(ast.parse(file.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                if name.startswith("mbplan.") and _unit(name) != unit:
                    edges.setdefault(_unit(name), f"{rel}: import {name}")
    return graph


def _below(graph: dict[str, dict[str, str]], unit: str) -> set[str]:
    """Every unit ``unit`` imports, directly or through others."""
    seen: set[str] = set()
    todo = [unit]
    while todo:
        for b in graph.get(todo.pop(), {}):
            if b not in seen:
                seen.add(b)
                todo.append(b)
    return seen


def test_every_unit_has_a_layer():
    assert set(import_graph()) <= set(LAYER_OF), set(import_graph()) - set(LAYER_OF)


def test_the_import_graph_has_no_circle():
    try:
        graphlib.TopologicalSorter(import_graph()).prepare()
    except graphlib.CycleError as err:
        pytest.fail(f"an import circle: {' -> '.join(err.args[1])}")


def test_no_unit_imports_a_layer_above_its_own():
    graph = import_graph()
    upward = [line for a, bs in graph.items() for b, line in bs.items() if LAYER_OF[b] > LAYER_OF[a]]
    assert not upward, upward


def test_the_circle_check_can_fail():
    with pytest.raises(graphlib.CycleError):
        graphlib.TopologicalSorter({"sweep": {"cli": ""}, "cli": {"sweep": ""}}).prepare()


@pytest.mark.parametrize("unit", ["planners", "rollout", "models", "tasks"])
def test_the_spines_lower_layers_know_no_agent(unit):
    assert "agents" not in _below(import_graph(), unit)
