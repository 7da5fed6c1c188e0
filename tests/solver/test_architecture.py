"""The shape of the pipeline: no import circle in ``solver/`` (function-level imports included), and ``solver/``
never imports the web stack."""

from __future__ import annotations

import ast
from pathlib import Path

SOLVER = Path(__file__).resolve().parents[2] / "solver"


def _module_name(path: Path) -> str:
    parts = path.relative_to(SOLVER.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Every ``import``/``from ... import`` anywhere in each module (inside functions too), resolved to modules."""
    files = {_module_name(p): p for p in SOLVER.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            deps |= {t for t in targets if t in files}
        graph[name] = deps - {name}
    return graph


def find_cycle(graph: dict[str, set[str]], ignore: set[str]) -> list[str] | None:
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph[u] - ignore):
            if state.get(v) == 1:
                return path[path.index(v):] + [v]
            if v not in state and (c := visit(v)):
                return c
        state[u] = 2
        path.pop()
        return None

    for u in sorted(graph):
        if u not in state and u not in ignore and (c := visit(u)):
            return c
    return None


def test_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}, set()) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}, set()) is None


def test_no_import_circle_in_solver() -> None:
    graph = import_graph()
    assert "solver.planner" in graph and "solver.multi" in graph  # the parser sees the package
    # the package __init__ re-exports the public API: importing it from a submodule would be a circle too, so it
    # is checked as an ordinary module except that nothing may import it
    importers = sorted(m for m, deps in graph.items() if "solver" in deps)
    assert importers == [], f"submodules import the package __init__: {importers}"
    assert find_cycle(graph, ignore={"solver"}) is None, find_cycle(graph, ignore={"solver"})


def test_queries_do_not_depend_on_the_planner() -> None:
    # the facade is for front ends (the package's public API, the CLI, the paper reproduction, batches of
    # (model spec, query) items), never for a step
    graph = import_graph()
    users = sorted(m for m, deps in graph.items() if "solver.planner" in deps)
    assert users == ["solver", "solver.batch", "solver.cli", "solver.reproduce"], users


def test_solver_never_imports_the_web_stack() -> None:
    for path in SOLVER.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            for n in names:
                top = n.split(".")[0]
                assert top not in {"fastapi", "pydantic", "pydantic_settings", "starlette", "uvicorn"}, (path, n)
