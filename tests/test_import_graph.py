"""The import graph, read from the source with `ast` (every import, also those inside functions and
relative ones): no import cycle anywhere (between modules, and between the packages of evla_jax),
and the arrows of the layering (docs/architecture.md):

    recipes            train_from_config: wires every stage below (nothing below imports it)
    training  evaluation  export  weights  deploy  sim  data   the stages
    trained_policy     the one trained-policy constructor (evaluation, export, weights use it)
    transforms  checkpoints  serving  atomic  actions  models  the shared layers

models import no data / training / sim / deploy / evaluation / recipes / weights / export;
evaluation, export and weights never import training (they restore through evla_jax.checkpoints);
the checkpoint layer imports no stage; sim imports no model; nothing in evla_jax imports deploy,
and nothing below recipes imports it. The reader and the checks are run on synthetic trees too,
so each of them can fail.
"""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOPS = ("evla_jax", "deploy", "configs")

_STAGES_AND_BELOW = ("evla_jax.training", "evla_jax.evaluation", "evla_jax.export", "evla_jax.export_runtime",
                     "evla_jax.weights", "evla_jax.sim", "evla_jax.data", "evla_jax.transforms",
                     "evla_jax.checkpoints", "evla_jax.trained_policy", "evla_jax.serving", "evla_jax.atomic", "evla_jax.actions",
                     "evla_jax.models", "evla_jax.types", "evla_jax.cli", "evla_jax.jax_cache")
# (modules starting with any of these, may import nothing starting with any of those)
RULES = (
    (("evla_jax",), ("deploy", "configs")),
    (_STAGES_AND_BELOW, ("evla_jax.recipes",)),
    (("evla_jax.models",), ("evla_jax.data", "evla_jax.training", "evla_jax.sim", "evla_jax.evaluation",
                            "evla_jax.weights", "evla_jax.export", "evla_jax.recipes", "evla_jax.checkpoints",
                            "evla_jax.transforms")),
    (("evla_jax.evaluation", "evla_jax.export", "evla_jax.export_runtime", "evla_jax.weights"),
     ("evla_jax.training",)),
    (("evla_jax.checkpoints",), ("evla_jax.training", "evla_jax.evaluation", "evla_jax.export",
                                 "evla_jax.weights", "evla_jax.sim", "evla_jax.data", "evla_jax.trained_policy")),
    (("evla_jax.trained_policy",), ("evla_jax.training", "evla_jax.evaluation", "evla_jax.export",
                                    "evla_jax.weights", "evla_jax.sim")),
    (("evla_jax.training",), ("evla_jax.evaluation", "evla_jax.weights", "evla_jax.export")),
    (("evla_jax.sim",), ("evla_jax.models", "evla_jax.training", "evla_jax.evaluation")),
    (("evla_jax.actions",), ("evla_jax.models", "evla_jax.data", "evla_jax.training", "evla_jax.evaluation")),
)


def _module_files(root: str, tops=TOPS) -> dict[str, str]:
    out = {}
    for top in tops:
        for d, _, files in os.walk(os.path.join(root, top)):
            for f in files:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(d, f), root)[:-3].split(os.sep)
                    if rel[-1] == "__init__":
                        rel = rel[:-1]
                    out[".".join(rel)] = os.path.join(d, f)
    return out


def _resolve(mod: str, path: str, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom names (relative imports resolved against `mod`)."""
    if not node.level:
        return node.module or ""
    package = mod.split(".") if path.endswith("__init__.py") else mod.split(".")[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(root: str = ROOT, tops=TOPS) -> dict[str, set[str]]:
    """{module: modules of this repository it imports}; `from pkg import name` counts as an import
    of pkg.name when that is a module, else of pkg. An import of a.b.c imports a and a.b too (their
    __init__ runs), which the cycle check counts only where they are this repository's."""
    files = _module_files(root, tops)
    graph = {}
    for mod, path in files.items():
        deps = set()
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, path, node)
                for a in node.names:
                    full = f"{base}.{a.name}"
                    deps.add(full if full in files else base)
        graph[mod] = {d for d in deps if d in files and d != mod}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every back edge of a depth-first walk, as the cycle it closes (empty: the graph is acyclic)."""
    found, state = [], {}

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                found.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return found


def package_graph(graph: dict[str, set[str]], depth: int = 2) -> dict[str, set[str]]:
    """The graph between packages: evla_jax.models.vla -> evla_jax.models (the first `depth` parts)."""
    unit = lambda m: ".".join(m.split(".")[:depth])  # noqa: E731
    out: dict[str, set[str]] = {}
    for m, deps in graph.items():
        out.setdefault(unit(m), set()).update(unit(d) for d in deps if unit(d) != unit(m))
    return out


def _under(m: str, prefixes) -> bool:
    return any(m == p or m.startswith(p + ".") for p in prefixes)


def violations(graph: dict[str, set[str]], rules=RULES) -> list[tuple[str, str]]:
    return sorted({(m, d) for src, banned in rules for m, deps in graph.items() if _under(m, src)
                   for d in deps if _under(d, banned)})


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_reader_sees_lazy_and_relative_imports_and_the_checks_can_fail(tmp_path):
    pkg = tmp_path / "evla_jax"
    (pkg / "models").mkdir(parents=True)
    (pkg / "training").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "models" / "__init__.py").write_text("")
    (pkg / "models" / "vla.py").write_text("def f():\n    from ..training import loop\n")
    (pkg / "training" / "__init__.py").write_text("from . import loop\n")
    (pkg / "training" / "loop.py").write_text("import evla_jax.models.vla\n")
    g = import_graph(str(tmp_path), ("evla_jax",))
    assert g["evla_jax.models.vla"] == {"evla_jax.training.loop"}  # lazy, relative, `from pkg import module`
    assert g["evla_jax.training"] == {"evla_jax.training.loop"}
    assert cycles(g) == [["evla_jax.models.vla", "evla_jax.training.loop", "evla_jax.models.vla"]]
    assert cycles(package_graph(g)) == [["evla_jax.models", "evla_jax.training", "evla_jax.models"]]
    assert ("evla_jax.models.vla", "evla_jax.training.loop") in violations(g)
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_reader_sees_the_real_lazy_imports(graph):
    assert "evla_jax.checkpoints" in graph["evla_jax.trained_policy"]  # inside a function
    assert "evla_jax.trained_policy" in graph["evla_jax.evaluation.policy"]
    assert "evla_jax.evaluation.rollout" in graph["evla_jax.evaluation.sweep"]
    assert "evla_jax.training.trainer" in graph["evla_jax.recipes.pipeline"]


def test_no_module_imports_itself_back(graph):
    assert cycles(graph) == []


def test_no_package_imports_itself_back(graph):
    assert cycles(package_graph(graph)) == []
    assert cycles(package_graph(graph, depth=1)) == []  # evla_jax, deploy, configs


def test_the_arrows_point_one_way(graph):
    assert violations(graph) == []
