"""The import graph, read from the source (every import, also those inside functions): the
directions the architecture promises (SPEC / STYLE: models/ knows nothing of data or training,
deploy/ imports evla_jax and never the reverse, evaluation and export use training only for its
checkpoints) and no import cycles among evaluation's or deploy's modules."""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _module_files() -> dict[str, str]:
    out = {}
    for top in ("evla_jax", "deploy"):
        for d, _, files in os.walk(os.path.join(ROOT, top)):
            for f in files:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(d, f), ROOT)[:-3].split(os.sep)
                    if rel[-1] == "__init__":
                        rel = rel[:-1]
                    out[".".join(rel)] = os.path.join(d, f)
    return out


def import_graph() -> dict[str, set[str]]:
    """{module: modules of this repository it imports}; `from pkg import name` counts as an import
    of pkg.name when that is a module, else of pkg."""
    files = _module_files()
    graph = {}
    for mod, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(open(path).read(), path)):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    deps.add(full if full in files else node.module)
        graph[mod] = {d for d in deps if d in files and d != mod}
    return graph


def _cycles(graph: dict[str, set[str]], within: tuple[str, ...]) -> list[list[str]]:
    nodes = {m for m in graph if m.startswith(within)}
    found, state = [], {}

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m] & nodes):
            if state.get(d) == 1:
                found.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(nodes):
        if m not in state:
            visit(m, [])
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_graph_reader_sees_lazy_imports(graph):
    # imports inside functions count: policy.load_policy imports restore_policy lazily
    assert "evla_jax.training.checkpoints" in graph["evla_jax.evaluation.policy"]
    assert "evla_jax.evaluation.rollout" in graph["evla_jax.evaluation.sweep"]
    # and a cycle is found when there is one
    assert _cycles({"a.x": {"a.y"}, "a.y": {"a.x"}}, ("a.",)) == [["a.x", "a.y", "a.x"]]


def test_evaluation_and_export_use_training_only_for_its_checkpoints(graph):
    users = [m for m in graph if m.startswith("evla_jax.evaluation") or m == "evla_jax.export"]
    bad = {m: sorted(d for d in graph[m] if d.startswith("evla_jax.training") and d != "evla_jax.training.checkpoints")
           for m in users}
    assert not {m: d for m, d in bad.items() if d}
    # and the checkpoint module itself pulls in no other part of training
    assert not [d for d in graph["evla_jax.training.checkpoints"] if d.startswith("evla_jax.training")]


def test_directions(graph):
    for m, deps in graph.items():
        if m.startswith("evla_jax"):
            assert not [d for d in deps if d.startswith("deploy")], m
        if m.startswith("evla_jax.models"):
            assert not [d for d in deps if d.startswith(("evla_jax.data", "evla_jax.training", "evla_jax.sim",
                                                         "evla_jax.evaluation"))], m


@pytest.mark.parametrize("package", ["evla_jax.evaluation", "deploy"])
def test_no_import_cycles(graph, package):
    assert _cycles(graph, (package,)) == []
