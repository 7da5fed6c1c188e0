"""GET and DELETE /v1/jobs/{id}: status, progress, result typed by the job's kind; cancellation of queued and
running jobs."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from service.schemas import (
    ConstrainedResponse,
    ParetoResponse,
    SimulateResponse,
    SolveResponse,
    SustainingBoundResponse,
    TaskBudgetResponse,
    TaskM0Response,
    TaskParetoResponse,
    TaskSimulateResponse,
    TaskSustainResponse,
    TaskWeightedResponse,
)

from .support import (
    PAPER_X0,
    SLOW,
    SLOW_T,
    TINY,
    assert_problem,
    assert_same,
    service_client,
    sleep_job,
    wait_job,
)


def test_unknown_job_is_404(client) -> None:
    assert_problem(client.get("/v1/jobs/0123abcd"), 404)
    assert_problem(client.delete("/v1/jobs/0123abcd"), 404)
    assert_problem(client.get("/v1/jobs/not-hex!"), 422)


def test_job_result_and_finished_job_cannot_be_cancelled(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
    assert r.status_code == 202
    job = wait_job(client, r.headers["location"])
    assert job["status"] == "succeeded" and job["result"]["status"] == "optimal"
    assert job["finished"] >= job["started"] >= job["created"]
    assert_problem(client.delete(r.headers["location"]), 409)


def test_rejected_job_carries_the_problem(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": {**TINY, "gamma": 7}, "T": 1})
    assert r.status_code == 202
    job = wait_job(client, r.headers["location"])
    assert job["status"] == "rejected" and job["reason"] == "invalid" and job["attempts"] == 1
    assert job["error"]["status"] == 422
    assert job["error"]["errors"][0]["pointer"] == "/model/gamma"


@pytest.fixture(scope="module")
def held(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Path]]:
    """An app whose jobs wait at their first progress report until the test creates the hold file (or cancels
    them): ``ATTNPLAN_TEST_HOLD``, so a job is still running when the test cancels it, however fast the solver."""
    tmp = tmp_path_factory.mktemp("held")
    with service_client(tmp, solver_workers=1, test_hold=str(tmp / "release")) as c:
        yield c, tmp / "release"


def test_cancel_running_solve(held) -> None:
    """A solve job cancelled while it runs: it stops at its progress callback (held there by the test hook, so the
    cancel always finds it running) and ends ``cancelled``; the process then answers the next request."""
    client, release = held
    r = client.post("/v1/solve?mode=async", json={"model": SLOW, "T": SLOW_T})
    assert r.status_code == 202
    loc = r.headers["location"]
    wait_job(client, loc, until=("running",))
    d = client.delete(loc)
    assert d.status_code == 202, d.text
    assert d.json()["cancel_requested"] is True
    job = wait_job(client, loc, timeout=20)
    assert job["status"] == "cancelled" and job["reason"] == "cancelled"
    assert client.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


def test_a_held_job_runs_once_released(held) -> None:
    """The hook holds a job until the test releases it, then the job runs to its answer (the hold decides when,
    never what)."""
    client, release = held
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 2})
    loc = r.headers["location"]
    wait_job(client, loc, until=("running",))
    time.sleep(0.3)  # held: still running (a bound on nothing; the assertion below is the check)
    assert client.get(loc).json()["status"] == "running"
    release.touch()
    try:
        job = wait_job(client, loc, timeout=30)
    finally:
        release.unlink()
    assert job["status"] == "succeeded", job
    assert job["result"]["objectives"] == client.post("/v1/solve", json={"model": TINY, "T": 2}).json()["objectives"]


@pytest.mark.parametrize("ignore_cancel", [False, True], ids=["cooperative", "killed-after-grace"])
def test_cancel_running_job(client, ignore_cancel) -> None:
    loc = sleep_job(client, 60, ignore_cancel=ignore_cancel)
    t0 = time.monotonic()
    d = client.delete(loc)
    assert d.status_code == 202, d.text
    job = wait_job(client, loc, timeout=20)
    assert job["status"] == "cancelled" and job["reason"] == "cancelled"
    assert time.monotonic() - t0 < 5
    # the pool is healthy afterwards (a solver process that ignored the request was replaced)
    assert client.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


def test_progress_is_reported(client) -> None:
    loc = sleep_job(client, 3)
    deadline = time.monotonic() + 10
    while (job := client.get(loc).json())["progress"] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert 0 < job["progress"] <= 1 and job["message"] in ("sleeping", "")
    assert wait_job(client, loc)["status"] == "succeeded"


def test_cancel_queued_job(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1) as c:
        running = sleep_job(c, 60)
        queued = c.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
        assert queued.status_code == 202
        d = c.delete(queued.headers["location"])
        assert d.status_code == 202 and d.json()["status"] == "cancelled"
        c.delete(running)
        assert wait_job(c, running, timeout=20)["status"] == "cancelled"
        assert c.get(queued.headers["location"]).json()["status"] == "cancelled"


# ------------------------------------------------------------------------------------ typed results
LOOKUP = {"robot": "(0,0)", "agent1": "(2,2)"}
# Every query kind a planning route runs as a job: (route, the job's kind, the model its result must have, a query).
JOB_QUERIES: list[tuple[str, str, type[BaseModel], dict[str, Any]]] = [
    ("solve", "solve", SolveResponse, {"model": TINY, "T": 2, "lookups": [LOOKUP], "table_limit": 3}),
    ("constrained", "constrained", ConstrainedResponse,
     {"preset": "paper-4x4", "T": 2, "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 75.0}],
      "lookups": [PAPER_X0], "table_limit": 2}),
    ("pareto", "pareto", ParetoResponse,
     {"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"], "tol": 1e-3, "lookups": [PAPER_X0]}),
    ("sustaining-bound", "sustaining_bound", SustainingBoundResponse, {"model": TINY, "T_max": 3}),
    ("simulate", "simulate", SimulateResponse, {"model": TINY, "T": 2, "episodes": 50, "seed": 3}),
    # a temporal task's queries (SPEC §9) on the 3x3 world: catch the agent before entering the corner (0,2)
    *((f"task-{q}", f"task_{q}", model, {"model": {
        "kind": "temporal", "formula": "!corner U caught", "model": {**TINY, "modes": [[0], [0, 1]]},
        "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(0,2)"}]}}},
        **extra}) for q, model, extra in (
        ("m0", TaskM0Response, {}), ("weighted", TaskWeightedResponse, {"T": 2, "lookups": [LOOKUP | {"task": "q0"}]}),
        ("pareto", TaskParetoResponse, {"T": 1}), ("budget", TaskBudgetResponse, {"T": 1, "budget": 40.0}),
        ("sustain", TaskSustainResponse, {"T_max": 2}), ("simulate", TaskSimulateResponse, {"T": 2, "episodes": 50}))),
]
# Keys whose values legitimately differ between the job's run and the synchronous one: the planner-cache flag and
# the timings (assert_same also skips its VOLATILE keys: solve times, warm-start iterations, bounds).
RUN_KEYS = {"cache_hit", "timings"}


def finished_job(client, location: str, polls: int = 1200, every_s: float = 0.05) -> dict[str, Any]:
    """Poll a job until it leaves queued/running: at most ``polls`` polls (so at most ~polls * every_s seconds)."""
    for _ in range(polls):
        job = client.get(location).json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(every_s)
    raise AssertionError(f"job {location} still {job['status']} after {polls} polls")


def key_paths(value: Any, path: str = "") -> list[str]:
    """Every key of a JSON value as a pointer, in document order (the timings' own keys aside)."""
    if isinstance(value, dict):
        out = []
        for k, v in value.items():
            out.append(f"{path}/{k}")
            if k != "timings":
                out += key_paths(v, f"{path}/{k}")
        return out
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in key_paths(v, f"{path}/{i}")]
    return []


@pytest.mark.parametrize(("route", "kind", "model", "query"), JOB_QUERIES, ids=[q[1] for q in JOB_QUERIES])
def test_job_result_is_the_kinds_response(client, route, kind, model, query) -> None:
    r = client.post(f"/v1/{route}?mode=async", json=query)
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == kind and r.json()["result"] is None
    job = finished_job(client, r.headers["location"])
    assert job["status"] == "succeeded", job
    assert job["kind"] == kind
    result = job["result"]
    model.model_validate(result)  # closed models: an undeclared, missing or mistyped field fails here
    # the body carries the result exactly as stored (no key added, dropped or reordered, e.g. no null for an
    # optional field the solver did not report)
    stored = client.app.state.planning.store.get_job(job["id"])
    assert json.dumps(result) == json.dumps(stored["result"])
    sync = client.post(f"/v1/{route}", json=query)
    assert sync.status_code == 200, sync.text
    answer = sync.json()
    assert key_paths(result) == key_paths(answer)
    assert_same({k: v for k, v in result.items() if k not in RUN_KEYS},
                {k: v for k, v in answer.items() if k not in RUN_KEYS}, extra=set())


def _metric(client, name: str, kind: str) -> float:
    m = re.search(rf'^{re.escape(name)}{{kind="{kind}"}} (\S+)$', client.get("/metrics").text, re.M)
    return float(m.group(1)) if m else 0.0


def _stored_job(client, kind: str, result: dict[str, Any]) -> str:
    """A succeeded job of ``kind`` with ``result`` written straight into the store (as an older version might
    have left it); its location."""
    store = client.app.state.planning.store
    jid = store.create_job(kind, {}, None)
    store.finish(jid, "succeeded", result)
    return f"/v1/jobs/{jid}"


def test_a_stored_result_that_does_not_conform_is_never_a_500(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
    assert r.status_code == 202, r.text
    good = finished_job(client, r.headers["location"])["result"]
    # a key the model does not declare: dropped (as conform drops it from a fresh result), logged and counted
    dropped = _metric(client, "attnplan_response_dropped_keys_total", "solve")
    job = client.get(_stored_job(client, "solve", {**good, "retired_field": 1}))
    assert job.status_code == 200, job.text
    assert job.json()["result"] == good
    assert _metric(client, "attnplan_response_dropped_keys_total", "solve") == dropped + 1
    # a required field missing: served as stored (untyped), logged and counted
    untyped = _metric(client, "attnplan_untyped_job_results_total", "solve")
    broken = {k: v for k, v in good.items() if k != "objectives"}
    job = client.get(_stored_job(client, "solve", broken))
    assert job.status_code == 200, job.text
    assert job.json()["result"] == broken and job.json()["kind"] == "solve"
    assert _metric(client, "attnplan_untyped_job_results_total", "solve") == untyped + 1


def test_a_batch_job_keeps_its_untyped_result(client) -> None:
    r = client.post("/v1/batch", json={"items": [{"query": "solve", "model": TINY, "T": 1, "id": "a"}]})
    assert r.status_code == 202, r.text
    job = finished_job(client, r.headers["location"])
    assert job["status"] == "succeeded" and job["kind"] == "batch", job
    stored = client.app.state.planning.store.get_job(job["id"])
    assert json.dumps(job["result"]) == json.dumps(stored["result"])
    assert job["result"]["items"][0]["id"] == "a" and job["result"]["items"][0]["status"] == "succeeded"


def test_a_job_whose_answer_does_not_fit_its_model_fails(client, monkeypatch) -> None:
    """A solver answer that its response model rejects (a required field missing) ends the job ``failed`` with
    reason ``solver-error`` and a 500 problem, never a job left ``running`` (the job's outcome was lost before)."""
    from service.planning import PlanningService, conform
    from service.schemas import SolveResponse

    def broken(op: str, answer: Any) -> dict[str, Any]:
        body = PlanningService.body_of(op, answer)
        return conform(SolveResponse, {k: v for k, v in body.items() if k != "objectives"}, op)

    monkeypatch.setattr(client.app.state.planning, "body_of", broken)
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
    assert r.status_code == 202, r.text
    job = finished_job(client, r.headers["location"])
    assert job["status"] == "failed" and job["reason"] == "solver-error", job
    assert job["error"]["status"] == 500 and "response model" in job["error"]["detail"], job["error"]
    assert job["result"] is None


def test_a_fresh_answer_with_an_undeclared_key_is_the_solvers_error() -> None:
    """A fresh answer is validated strictly (only a stored row of an older version is conformed): the library's
    own answer fits its response model, the same answer with a key the model does not declare is refused."""
    from pydantic import ValidationError

    from service.answers import Meta, Solved, typed_result
    from service.planning import PlanningService
    from solver import Planner, build_capture
    from solver.common.results import jsonable
    from solver.model.gridworld import CaptureSpec

    planner = Planner(build_capture(CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2),))))
    result = dict(jsonable(planner.sustaining_bound(T_max=2).to_dict()))
    body = PlanningService.body_of("sustaining_bound", Solved(result, Meta(model_id="m")))
    assert body["model_id"] == "m" and body["T_max"] == 2
    with pytest.raises(ValidationError) as e:
        PlanningService.body_of("sustaining_bound", Solved({**result, "surprise": 1}))
    assert [err["type"] for err in e.value.errors()] == ["extra_forbidden"]
    # the same rule where a solver process makes the answer: the typed result, or the error
    typed = typed_result("sustaining_bound", result, Meta(model_id="m", model_s=0.5))
    assert typed.model_id == "m" and typed.timings.model_s == 0.5
    assert PlanningService.body_of("sustaining_bound", Solved(typed, Meta(model_id="m", model_s=0.5))) == body \
        | {"timings": {**body["timings"], "model_s": 0.5}}
    with pytest.raises(ValidationError):
        typed_result("sustaining_bound", {**result, "surprise": 1}, Meta())
