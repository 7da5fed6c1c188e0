"""The one parameter table (solver/common/params.py) against every layer that offers a query parameter: the
library's signatures and argument checks, the service's request models, the CLI's options.  A default, a bound
or a choice that one layer changes alone fails here."""

from __future__ import annotations

import argparse
import inspect
import typing
from typing import Any

import pytest

from solver import Planner, build_capture
from solver.batch import simulate_episodes
from solver.cli import build_parser
from solver.common.errors import InvalidOptionError
from solver.common.params import QUERY_PARAMS, TOL_MIN
from solver.model.gridworld import CaptureSpec
from solver.model.presets import preset_spec
from solver.model.spec import factored_model
from solver.queries import temporal as tq
from solver.queries.constrained import constrained
from solver.queries.online import OnlinePlanner
from solver.queries.pareto import pareto
from solver.queries.simulate import simulate
from solver.queries.sustain import sustaining_bound
from solver.queries.weighted import solve_weighted

LIBRARY: dict[str, list[Any]] = {
    "solve": [solve_weighted, Planner.solve, Planner.solve_many],
    "constrained": [constrained, Planner.constrained],
    "pareto": [pareto, Planner.pareto],
    "sustaining_bound": [sustaining_bound, Planner.sustaining_bound],
    "simulate": [simulate, Planner.simulate],
    "online": [OnlinePlanner.__init__, simulate_episodes],
    "task": [tq.task_m0, tq.task_weighted, tq.task_pareto, tq.task_budget, tq.task_sustain, tq.simulate_task,
             Planner.task_m0, Planner.task_weighted, Planner.task_pareto, Planner.task_budget, Planner.task_sustain,
             Planner.simulate_task],
}
# the service's solve has no subcommand: `solve` is the sweep
CLI = {"solve": None, "constrained": "constrained", "pareto": "pareto", "sustaining_bound": "sustain",
       "simulate": "simulate", "sweep": "solve", "online": "online", "task": "task"}


def _same(a: Any, b: Any) -> bool:
    seq = (list, tuple)
    return list(a) == list(b) if isinstance(a, seq) and isinstance(b, seq) else a == b


def test_every_library_default_is_the_tables() -> None:
    seen = 0
    for query, fns in LIBRARY.items():
        for fn in fns:
            sig = inspect.signature(fn)
            for name, p in QUERY_PARAMS[query].items():
                if name not in sig.parameters:
                    continue
                d = sig.parameters[name].default
                if d is inspect.Parameter.empty:  # required in the library (T of a Planner query)
                    continue
                seen += 1
                assert _same(d, p.default), (fn.__qualname__, name, d, p.default)
    assert seen >= 15


def _request_models() -> list[tuple[str, Any]]:
    from service.schemas import (
        ConstrainedRequest,
        OnlineQuery,
        ParetoRequest,
        SimulateRequest,
        SolveRequest,
        SustainingBoundRequest,
        TaskBudgetRequest,
        TaskM0Request,
        TaskParetoRequest,
        TaskSimulateRequest,
        TaskSustainRequest,
        TaskWeightedRequest,
    )

    return [("solve", SolveRequest), ("constrained", ConstrainedRequest), ("pareto", ParetoRequest),
            ("sustaining_bound", SustainingBoundRequest), ("simulate", SimulateRequest), ("online", OnlineQuery),
            # the temporal task's routes, one per query of the table's "task" entry
            *(("task", m) for m in (TaskM0Request, TaskWeightedRequest, TaskParetoRequest, TaskBudgetRequest,
                                    TaskSustainRequest, TaskSimulateRequest))]


def _field_bounds(field: Any) -> dict[str, float]:
    names = {"Ge": "ge", "Gt": "gt", "Le": "le", "Lt": "lt"}
    out = {}
    for m in field.metadata:
        kind = names.get(type(m).__name__)
        if kind is not None:
            out[kind] = getattr(m, kind)
    return out


def test_every_request_field_is_the_tables() -> None:
    pytest.importorskip("pydantic")
    for query, model in _request_models():
        for name, p in QUERY_PARAMS[query].items():
            if name not in model.model_fields:
                continue
            f = model.model_fields[name]
            if f.is_required():  # required in the request as in the library (the table's None: no default)
                assert p.default is None, (query, name)
            else:
                assert _same(f.default, p.default), (query, name)
            assert _field_bounds(f) == p.bounds(service=True), (query, name, _field_bounds(f))
            assert f.description == p.meaning, (query, name)
            if p.choices is not None:
                assert typing.get_args(f.annotation) == p.choices, (query, name)


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_every_cli_option_is_the_tables() -> None:
    seen = 0
    for query, command in CLI.items():
        if command is None:
            continue
        actions = {a.dest: a for a in _subparser(command)._actions}
        for name, p in QUERY_PARAMS[query].items():
            if name not in actions:
                continue
            seen += 1
            a = actions[name]
            assert _same(a.default, p.default), (command, name, a.default)
            assert (tuple(a.choices) if a.choices else None) == p.choices, (command, name)
    assert seen >= 15


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner(build_capture(CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2),))))


def _outside(p: Any) -> list[float]:
    """Values just outside each of the library's own bounds."""
    out = []
    if p.ge is not None:
        out.append(p.ge - 1 if float(p.ge).is_integer() else p.ge / 2)
    if p.gt is not None:
        out.append(p.gt)
    if p.lt is not None:
        out.append(p.lt)
    if p.le is not None:
        out.append(p.le + 1)
    return out


CALLS = {  # each query on the small model with one parameter replaced
    "solve": lambda pl, kw: pl.solve(**{"T": 1, **kw}),
    "constrained": lambda pl, kw: pl.constrained(**{"T": 1, **kw}),
    "pareto": lambda pl, kw: pl.pareto(**{"T": 1, **kw}),
    "sustaining_bound": lambda pl, kw: pl.sustaining_bound(**{"T_max": 1, **kw}),
    "simulate": lambda pl, kw: pl.simulate(**{"T": 1, "episodes": 2, **kw}),
    "online": lambda pl, kw: _online(kw),
}


def _online(kw: dict[str, Any]) -> Any:
    """The online planner on paper-4x4 (kept factored), one short episode, with one parameter replaced."""
    kw = dict(kw)
    runs = {k: kw.pop(k) for k in ("episodes", "chunk") if k in kw}
    fm = factored_model(preset_spec("paper-4x4"))
    planner = OnlinePlanner(fm, **{"T": 1, "simulations": 8, "batch": 2, "depth": 2, **kw})
    return simulate_episodes(fm, planner, **{"episodes": 1, **runs}, horizon=1)


@pytest.mark.parametrize("query", sorted(CALLS))
def test_the_library_enforces_the_tables_bounds_and_choices(planner: Planner, query: str) -> None:
    checked = 0
    for name, p in QUERY_PARAMS[query].items():
        bad = _outside(p) + (["no-such-choice"] if p.choices else [])
        for value in bad:
            if name == "T" and query != "sustaining_bound":
                value = int(value)
            with pytest.raises(InvalidOptionError) as e:
                CALLS[query](planner, {name: value})
            assert e.value.field.startswith(f"/{name}"), (query, name, value, e.value.field)
            checked += 1
    assert checked >= 2


def test_the_sustaining_bound_tolerance_is_absolute(planner: Planner) -> None:
    """Its one meaning: an absolute increment, so a tolerance of 1 or more is a valid (coarse) request in the
    library and the service alike (the service's schema used to bound it as a relative one, below 1)."""
    p = QUERY_PARAMS["sustaining_bound"]["tol"]
    assert p.lt is None and p.gt == 0 and p.service_ge == TOL_MIN
    res = planner.sustaining_bound(T_max=2, tol=5.0)
    assert res.tol == 5.0 and res.status.ok
