"""The solver task (service/tasks.py): its stored form round-trips, an older row reads as before, a key this
version does not know is refused (never dropped), its params are the op's typed class (every request model's
query fields, no more, no fewer), and the rules over a task read its typed fields."""

from __future__ import annotations

from typing import Any

import pytest

from service.schemas import (
    ConstrainedRequest,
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
from service.tasks import (
    PARAMS,
    ParetoParams,
    SolveParams,
    Task,
    cache_scope,
    coalesce_key,
    model_key,
    params_of,
)

PARETO = {"T": 2, "objectives": ["G", "I"], "tol": 1e-6, "lookups": [], "table_limit": 0}


def test_the_stored_form_round_trips_and_an_older_row_reads() -> None:
    t = Task("pareto", {"preset": "paper-4x4", "where": "/preset"}, PARETO, job=True)
    assert isinstance(t.params, ParetoParams) and t.params.objectives == ["G", "I"]
    assert Task.from_dict(t.to_dict()) == t
    assert t.to_dict()["params"] == PARETO  # stored as the flat mapping the dict-task version stored
    assert Task("describe").to_dict() == {"op": "describe", "source": None, "params": {}}  # no flags at defaults
    old = {"op": "solve", "source": {"id": "m", "spec": {}, "where": "/model_id", "tenant": "a"},
           "params": {"T": 2, "weights": [0.5, 0.5], "backend": "dp", "tol": 1e-8, "lookups": [], "table_limit": 0},
           "job": True}  # as the dict-task version stored a job
    assert Task.from_dict(old) == Task("solve", old["source"], SolveParams(T=2, weights=[0.5, 0.5], backend="dp",
                                                                           tol=1e-8), job=True)
    with pytest.raises(ValueError, match="colour"):
        Task.from_dict({**old, "colour": 1})
    with pytest.raises(ValueError, match="colour"):  # a params key this version does not know: refused, named
        Task.from_dict({**old, "params": {**old["params"], "colour": 1}})
    with pytest.raises(ValueError, match="tol"):  # a required one missing
        Task.from_dict({**old, "params": {k: v for k, v in old["params"].items() if k != "tol"}})
    with pytest.raises(ValueError, match="parameters of a solve"):
        Task("solve", None, ParetoParams(**PARETO))


@pytest.mark.parametrize("op, request_model", [
    ("solve", SolveRequest), ("constrained", ConstrainedRequest), ("pareto", ParetoRequest),
    ("sustaining_bound", SustainingBoundRequest), ("simulate", SimulateRequest),
    ("task_m0", TaskM0Request), ("task_weighted", TaskWeightedRequest), ("task_pareto", TaskParetoRequest),
    ("task_budget", TaskBudgetRequest), ("task_sustain", TaskSustainRequest), ("task_simulate", TaskSimulateRequest)])
def test_each_query_params_class_holds_its_request_fields(op: str, request_model: Any) -> None:
    """The route builds a task's params from its request's fields (``model_dump`` without the model source): the
    op's class declares exactly those."""
    fields = set(request_model.model_fields) - {"model", "model_id", "preset"}
    assert set(PARAMS[op].names()) == fields
    example = request_model.model_config["json_schema_extra"]["examples"][0]
    params = request_model.model_validate(example).model_dump(exclude={"model", "model_id", "preset"})
    assert params_of(op, params).to_dict() == params


def test_scopes_and_keys() -> None:
    preset = Task("solve", {"preset": "p"}, {"T": 2, "backend": "dp", "tol": 1e-8, "weights": [1, 0]})
    assert cache_scope(preset.source or {}) == model_key(preset) == "preset:p"
    stored = Task("solve", {"id": "m", "tenant": "alice"}, preset.params)
    assert model_key(stored) == "model:alice/m"
    assert coalesce_key(stored) != coalesce_key(preset)
    assert coalesce_key(Task("solve", {"spec": {}}, preset.params)) is None  # an inline spec is not named
    assert model_key(Task("batch", None, {"items": []})) is None
