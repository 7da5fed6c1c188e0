"""The shape of the house: no import circle anywhere (``solver/`` and ``service/``, function-level imports
included), ``solver/``'s rooms import only downward along the pipeline, ``solver/`` never imports the web stack
and the CLI never imports the service."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("solver", "service")

# solver/'s rooms from the ground up: a module imports only from its own floor or the floors below it (a room's
# files may import each other; the circle test keeps that a tree). Each entry is a module or a package prefix.
FLOORS: tuple[tuple[str, ...], ...] = (
    ("solver.common",),  # errors, results, checks
    ("solver.model",),  # spec -> compiled form, transitions, DBNs, importers
    ("solver.attention",),  # M_k, sub-policies, the option model M_T
    ("solver.backends",),  # DP and LP behind the registry
    ("solver.run",),  # executors
    ("solver.queries",),  # weighted, evaluation, constrained / Pareto / grid, sustain, simulate, controller
    ("solver.planner", "solver.export"),  # the caching facade; Storm/PRISM files of M_0 / M_T
    ("solver.batch", "solver.reproduce", "solver.cli", "solver"),  # front ends and the public API
    ("service",),  # the web service, on top of everything
)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _files() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def import_graph() -> dict[str, set[str]]:
    """Every ``import``/``from ... import`` anywhere in each module of ``solver/`` and ``service/`` (inside
    functions too), resolved to modules of the two packages."""
    files = _files()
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


def floor_of(module: str) -> int:
    """The floor of a module: the entry of ``FLOORS`` that names it or its longest enclosing package."""
    best: tuple[int, int] | None = None
    for i, entries in enumerate(FLOORS):
        for e in entries:
            if module == e or module.startswith(e + "."):
                if best is None or len(e) > best[1]:
                    best = (i, len(e))
    assert best is not None, f"{module} stands on no floor: add it to FLOORS"
    return best[0]


def upward_imports(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    return {(m, d) for m, deps in graph.items() for d in deps if floor_of(d) > floor_of(m)}


def test_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}, set()) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}, set()) is None


def test_floor_finder() -> None:
    assert floor_of("solver.model.importers.rddl") == 1
    assert floor_of("solver.planner") == 6 and floor_of("solver") == 7 and floor_of("service.routes.ui") == 8
    graph = {"solver.common.errors": {"solver.queries.weighted"}, "solver.queries.weighted": {"solver.common.errors"}}
    assert upward_imports(graph) == {("solver.common.errors", "solver.queries.weighted")}


def test_no_import_circle_in_solver() -> None:
    graph = import_graph()
    assert "solver.planner" in graph and "solver.queries.pareto" in graph  # the parser sees the package
    assert "service.worker" in graph
    # the package __init__ re-exports the public API: importing it from a submodule would be a circle too, so it
    # is checked as an ordinary module except that nothing in solver/ may import it
    importers = sorted(m for m, deps in graph.items() if "solver" in deps and m.startswith("solver"))
    assert importers == [], f"submodules import the package __init__: {importers}"
    solver = {m: {d for d in deps if d.startswith("solver")} for m, deps in graph.items() if m.startswith("solver")}
    assert find_cycle(solver, ignore={"solver"}) is None, find_cycle(solver, ignore={"solver"})


def test_no_import_circle_anywhere() -> None:
    graph = import_graph()
    assert find_cycle(graph, ignore=set()) is None, find_cycle(graph, ignore=set())


def test_every_module_stands_on_a_floor() -> None:
    for m in import_graph():
        floor_of(m)


def test_rooms_import_only_downward() -> None:
    up = upward_imports(import_graph())
    assert up == set(), sorted(up)


def test_the_cli_does_not_import_the_service() -> None:
    graph = import_graph()
    assert not {d for d in graph["solver.cli"] if d.split(".")[0] == "service"}


def test_queries_do_not_depend_on_the_planner() -> None:
    # the facade is for front ends (the package's public API, the CLI, the paper reproduction, batches of
    # (model spec, query) items), never for a step
    graph = import_graph()
    users = sorted(m for m, deps in graph.items() if "solver.planner" in deps)
    assert users == ["solver", "solver.batch", "solver.cli", "solver.reproduce"], users


# The backends' own modules: above solver/backends/ they are reached only through the registry (the package),
# its protocol (base) and the DP kernel (kernel); inside it, only the registry and the kernel name dp.py.
BACKEND_DOORS = {"solver.backends", "solver.backends.base", "solver.backends.kernel"}
BACKEND_IMPLEMENTATIONS = {"solver.backends.dp", "solver.backends.lp"}


def past_the_registry(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """``(module, backend module)`` for every import of a backend's implementation past the registry: from outside
    ``solver/backends/``, or of ``dp.py`` from a module of the room other than the registry and the kernel."""
    out = set()
    for m, deps in graph.items():
        for d in deps & BACKEND_IMPLEMENTATIONS:
            inside = m == "solver.backends" or m.startswith("solver.backends.")
            if not inside or (d == "solver.backends.dp" and m not in {"solver.backends", "solver.backends.kernel"}):
                out.add((m, d))
    return out


def test_backends_are_reached_only_through_the_registry() -> None:
    graph = import_graph()
    assert "solver.backends.kernel" in graph and graph["solver.backends.kernel"] == {"solver.backends.dp"}
    bad = past_the_registry(graph)
    assert bad == set(), sorted(bad)
    # the rule itself: a query importing dp.py, and lp.py importing dp.py, are caught; the doors are not
    assert past_the_registry({"solver.queries.sustain": {"solver.backends.dp", "solver.backends.kernel"},
                              "solver.backends.lp": {"solver.backends.dp"},
                              "solver.queries.constrained": {"solver.backends", "solver.backends.base"}}) == {
        ("solver.queries.sustain", "solver.backends.dp"), ("solver.backends.lp", "solver.backends.dp")}


def test_solver_never_imports_the_web_stack() -> None:
    for path in (ROOT / "solver").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            for n in names:
                top = n.split(".")[0]
                assert top not in {"fastapi", "pydantic", "pydantic_settings", "starlette", "uvicorn"}, (path, n)
