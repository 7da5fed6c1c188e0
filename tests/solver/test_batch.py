"""Whole-solve parallel queries (solver/batch.py): batches of (model, query) items, weight grids and T sweeps.

References: each batch item is the facade's own answer to that item alone (``Planner(compile_spec(spec))`` and the
query's method), so the batch may only add order, statuses and errors; a grid point and a sweep point are the
optimum of the dense ``M_T`` written out from SPEC §4 (``tests/oracles/reference.semi_mdp``, optimised by dense
policy iteration), and the sweep's sustaining bound is read off the reference's own increments by hand.
Cancellation is made deterministic by a runner that blocks until the batch's progress callback cancels it.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from solver import Planner
from solver.batch import (
    QUERIES,
    BatchItem,
    error_of,
    parse_item,
    query_parameters,
    run_batch,
    run_query,
    sweep_T,
    weight_grid,
)
from solver.common.errors import CancelledError, InvalidModelError, InvalidOptionError, SolverError
from solver.common.results import Status
from solver.model.spec import compile_spec
from solver.run.executor import LocalExecutor, TaskFailed
from tests.oracles.reference import semi_mdp, semi_mdp_optimum
from tests.random_models import random_options

TINY: dict[str, Any] = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                        "agents": [[2, 2]]}
OTHER: dict[str, Any] = {**TINY, "robot": [0, 2]}
VOLATILE = ("solve_time", "timings", "iterations")


def _stable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _stable(v) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_stable(v) for v in x]
    return x


def _alone(spec: dict[str, Any], query: str, params: dict[str, Any]) -> dict[str, Any]:
    planner = Planner(compile_spec(spec))
    return dict(getattr(planner, QUERIES[query])(**params).to_dict())


# ------------------------------------------------------------------------------------------- items
def test_parse_item_names_the_bad_field() -> None:
    item = parse_item({"query": "solve", "model": TINY, "T": 2, "id": "a"}, "/3")
    assert item == BatchItem("solve", TINY, {"T": 2}, "a")
    cases = [("not an object", InvalidModelError, "/3"),
             ({"query": "integrate", "model": TINY}, InvalidOptionError, "/3/query"),
             ({"query": "solve", "model": TINY, "preset": "paper-4x4"}, InvalidModelError, "/3"),
             ({"query": "solve"}, InvalidModelError, "/3"),
             ({"query": "solve", "preset": 7}, InvalidModelError, "/3/preset"),
             ({"query": "solve", "preset": "no-such-preset"}, InvalidModelError, "/3/preset"),
             ({"query": "solve", "model": [1]}, InvalidModelError, "/3/model"),
             ({"query": "solve", "model": TINY, "id": 5}, InvalidModelError, "/3/id"),
             ({"query": "solve", "model": TINY, "colour": 1}, InvalidOptionError, "/3/colour")]
    for raw, kind, field in cases:
        with pytest.raises(kind) as e:
            parse_item(raw, "/3")
        assert e.value.field == field, raw
    # an item's parameters are its Planner method's, without the ones a batch decides
    assert query_parameters("solve") == ["T", "weights", "backend", "tol", "warm_start"]
    assert "executor" not in query_parameters("pareto") and "progress" not in query_parameters("pareto")


def test_error_of_by_kind() -> None:
    assert error_of(InvalidModelError("/gamma", "too big"), "/2/model") == {"kind": "invalid",
                                                                          "pointer": "/2/model/gamma",
                                                                          "reason": "too big"}
    assert error_of(InvalidModelError("/", "no"), "/2") == {"kind": "invalid", "pointer": "/2", "reason": "no"}
    assert error_of(TaskFailed("gone", cancelled=True))["kind"] == "cancelled"
    assert error_of(TaskFailed("gone"))["kind"] == "lost"
    assert error_of(CancelledError("stop"))["kind"] == "cancelled"
    assert error_of(SolverError("bad"))["kind"] == "solver"
    assert error_of(ValueError("bug"))["kind"] == "internal"


@pytest.mark.parametrize("workers", [1, 2])
def test_a_batch_answers_each_item_as_it_is_answered_alone(workers: int) -> None:
    raw = [{"query": "solve", "model": TINY, "T": 2, "weights": [0.7, 0.3], "id": "a"},
           {"query": "sustaining_bound", "model": OTHER, "T_max": 3},
           {"query": "solve", "model": {**TINY, "gamma": 7}, "T": 1},  # the model is bad: this item fails alone
           {"query": "integrate", "model": TINY},  # so is the query
           {"query": "solve", "model": TINY, "T": 3, "weights": [0.2, 0.8]},  # the first model's planner again
           {"query": "solve", "model": TINY, "weights": [0.5, 0.5]}]  # T missing
    ex = LocalExecutor(workers)
    try:
        res = run_batch(raw, ex)
    finally:
        ex.close()
    assert [o.index for o in res.items] == list(range(len(raw)))
    assert [o.status for o in res.items] == ["succeeded", "succeeded", "failed", "failed", "succeeded", "failed"]
    assert res.counts == {"succeeded": 3, "failed": 3, "cancelled": 0} and res.executor == "local"
    assert res.items[0].id == "a"
    for i in (0, 1, 4):
        want = _alone(raw[i]["model"], raw[i]["query"],
                      {k: v for k, v in raw[i].items() if k not in ("query", "model", "id")})
        assert _stable(res.items[i].result) == _stable(want), i
    assert res.items[0].model_id == res.items[4].model_id != res.items[1].model_id
    assert res.items[2].error["kind"] == "invalid" and res.items[2].error["pointer"] == "/2/model/gamma"
    assert res.items[3].error["pointer"] == "/3/query"
    assert res.items[5].error["kind"] == "invalid" and res.items[5].error["pointer"] == "/5/T"
    assert res.to_dict()["counts"] == res.counts


def test_a_batch_cancelled_while_an_item_runs_cancels_the_items_left() -> None:
    """The first item blocks until the batch's first progress report, which cancels: the items left (the blocked
    one included, whose answer comes after the cancel) end ``cancelled``; nothing depends on timing."""
    release = threading.Event()
    seen: list[float] = []

    def runner(planner: Planner, query: str, params: dict[str, Any]) -> dict[str, Any]:
        if params.get("T") == 1:
            assert release.wait(60), "the batch never reported progress"
        return run_query(planner, query, params)

    def progress(fraction: float, message: str) -> bool:
        seen.append(fraction)
        release.set()
        return False

    items = [BatchItem("solve", TINY, {"T": 1}), BatchItem("solve", TINY, {"T": 2}), BatchItem("solve", OTHER,
                                                                                              {"T": 2})]
    res = run_batch(items, runner=runner, progress=progress)
    assert res.counts == {"succeeded": 0, "failed": 0, "cancelled": 3}, res.to_dict()
    assert all(o.error["kind"] == "cancelled" for o in res.items)
    assert seen == [0.0]  # one report, before any item was done
    ok = run_batch(items, progress=lambda f, m: True)
    assert ok.counts == {"succeeded": 3, "failed": 0, "cancelled": 0}


# ------------------------------------------------------------------------------------ sweeps on M_T
@pytest.mark.parametrize("seed", range(4))
def test_weight_grid_points_are_the_optima_of_m_t(seed: int) -> None:
    _, om, sm, _ = random_options(seed, 2, "decision-full")
    w_G = (0.0, 0.25, 0.9)
    one = weight_grid(om, w_G)
    ex = LocalExecutor(2)
    try:
        two = weight_grid(om, w_G, executor=ex)
    finally:
        ex.close()
    assert one.T == 2 and [p.w_G for p in one.points] == list(w_G)
    for p, q in zip(one.points, two.points, strict=True):
        assert p.status is Status.OPTIMAL and p.objectives == q.objectives  # every executor: the same numbers
        V_star, _ = semi_mdp_optimum(sm, (p.w_G, p.w_I))
        scale = max(1.0, float(np.abs(V_star).max()))
        assert p.objectives["weighted"] == pytest.approx(float(sm.mu0 @ V_star), abs=1e-8 * scale)
        np.testing.assert_array_equal(p.policy.choice, q.policy.choice)
    with pytest.raises(InvalidOptionError):
        weight_grid(om, (1.5,))


@pytest.mark.parametrize("seed", range(4))
def test_sweep_T_values_and_its_sustaining_bound(seed: int) -> None:
    model, om, _, _ = random_options(seed, 1, "decision-full")
    w, T_max, tol = (0.6, 0.4), 4, 1e-3
    res = sweep_T(om, T_max=T_max, weights=w, tol=tol)
    modes = [(sub.abstraction.name, sub.abstraction.attended, sub.action_of_x) for sub in om.subpolicies]
    V = [semi_mdp_optimum(semi_mdp(model, modes, T), w)[0] for T in range(1, T_max + 1)]
    scale = max(1.0, max(float(np.abs(v).max()) for v in V))
    assert [p.T for p in res.points] == list(range(1, T_max + 1)) and res.weights == w
    for p, v in zip(res.points, V, strict=True):
        np.testing.assert_allclose(p.values, v, rtol=0, atol=1e-8 * scale)
    incs = [float((b - a).max()) for a, b in zip(V, V[1:])]
    np.testing.assert_allclose(res.max_increments, incs, rtol=0, atol=1e-7 * scale)
    if all(abs(i - tol) > 1e-6 * scale for i in incs):  # no increment on the fence: the bound is read by hand
        first = next((T for T, inc in enumerate(incs, start=1) if inc <= tol), None)
        assert (res.T, res.converged) == ((first, True) if first is not None else (T_max, False))
    with pytest.raises(InvalidOptionError, match="/T_max"):
        sweep_T(om, T_max=0)
