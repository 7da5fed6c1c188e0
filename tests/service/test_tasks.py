"""The solver task (service/tasks.py): its stored form round-trips, an older row reads as before, a key this
version does not know is refused (never dropped), and the rules over a task read its typed fields."""

from __future__ import annotations

import pytest

from service.tasks import Task, cache_scope, coalesce_key, model_key


def test_the_stored_form_round_trips_and_an_older_row_reads() -> None:
    t = Task("pareto", {"preset": "paper-4x4", "where": "/preset"}, {"T": 2, "tol": 1e-6}, job=True)
    assert Task.from_dict(t.to_dict()) == t
    assert Task("solve").to_dict() == {"op": "solve", "source": None, "params": {}}  # no flags left at defaults
    old = {"op": "solve", "source": {"id": "m", "spec": {}, "where": "/model_id", "tenant": "a"}, "params": {},
           "job": True}  # as the dict-task version stored a job
    assert Task.from_dict(old) == Task("solve", old["source"], {}, job=True)
    with pytest.raises(ValueError, match="colour"):
        Task.from_dict({**old, "colour": 1})


def test_scopes_and_keys() -> None:
    preset = Task("solve", {"preset": "p"}, {"T": 2, "backend": "dp", "tol": 1e-8, "weights": [1, 0]})
    assert cache_scope(preset.source or {}) == model_key(preset) == "preset:p"
    stored = Task("solve", {"id": "m", "tenant": "alice"}, preset.params)
    assert model_key(stored) == "model:alice/m"
    assert coalesce_key(stored) != coalesce_key(preset)
    assert coalesce_key(Task("solve", {"spec": {}}, preset.params)) is None  # an inline spec is not named
    assert model_key(Task("batch")) is None
