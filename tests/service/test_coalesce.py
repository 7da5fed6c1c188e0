"""Coalesced weighted solves (issue 12, item 3): concurrent solves on one option model answered by one solver task.

The rule of what may share a task is ``service.tasks.coalesce_key``; a batch's answers must be the bodies each
request gets alone, and time limits and cancellation stay per request (the test hook's sleeps coalesce like solves
when they carry a ``batch`` tag, so those tests do not depend on the solver's speed).
"""

from __future__ import annotations

import copy
import json
import re
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from service.answers import Answer
from service.planning import PlanningService
from service.pool import SolverPool, WorkItem
from service.tasks import SolveParams, Task, coalesce_key, model_key
from service.worker import PlannerCache, run_task, run_tasks

from .support import PAPER_X0, TINY, service_client, wait_job

LIMITS = {"max_states": 200_000, "max_transitions": 50_000_000, "max_objectives": 8}
# What legitimately differs between two answers to one query: wall-clock figures.
VOLATILE = ("timings", "solve_time")


SOLVE = SolveParams(T=1, weights=[0.5, 0.5], backend="dp", tol=1e-8)


def _solve(weights: list[float], T: int = 4, **params: Any) -> Task:
    return Task("solve", {"preset": "paper-4x4", "where": "/preset"},
                {"T": T, "weights": weights, "backend": "auto", "tol": 1e-8, "lookups": [], "table_limit": 0, **params})


def _stable(body: dict[str, Any]) -> str:
    return json.dumps({k: v for k, v in body.items() if k not in VOLATILE}, sort_keys=True)


def _no_progress(fraction: float, message: str = "") -> bool:
    return True


def _fresh_cache() -> PlannerCache:
    """A solver process's cache just after start-up: paper-4x4 warmed with its preset query (as worker_main)."""
    cache = PlannerCache(8, LIMITS)
    assert run_task(cache, _solve([0.7, 0.3]), _no_progress).ok
    return cache


def _metric(client: TestClient, name: str) -> float:
    """A sample of /metrics (the registry is the test process's: compare before and after)."""
    m = re.search(rf"^{re.escape(name)} (\S+)$", client.get("/metrics").text, re.M)
    return float(m.group(1)) if m else 0.0


BATCHED = "attnplan_solver_batched_items_total"
BLOCKED = "attnplan_solver_block_solved_items_total"


def _restarts(client: TestClient) -> float:
    return sum(_metric(client, f'attnplan_solver_restarts_total{{reason="{r}"}}')
               for r in ("timeout", "cancel", "crash", "error"))


def test_coalesce_key_is_the_option_model() -> None:
    a = coalesce_key(_solve([0.2, 0.8]))
    assert a is not None
    assert coalesce_key(_solve([0.9, 0.1], lookups=[PAPER_X0], table_limit=5)) == a  # weights and views are own
    assert coalesce_key(_solve([0.2, 0.8], T=3)) != a
    assert coalesce_key(_solve([0.2, 0.8], tol=1e-6)) != a
    assert coalesce_key(_solve([0.2, 0.8], backend="lp")) != a
    by_id = replace(_solve([0.2, 0.8]), source={"spec": {}, "id": "abc", "where": "/model_id"})
    assert coalesce_key(by_id) not in (None, a)
    inline = replace(_solve([0.2, 0.8]), source={"spec": TINY, "where": "/model"})
    assert coalesce_key(inline) is None  # an inline spec is not named: it runs alone
    assert coalesce_key(Task("pareto", {"preset": "paper-4x4", "where": "/preset"},
                             {"T": 4, "objectives": ["G", "I"], "tol": 1e-8})) is None
    assert coalesce_key(Task("sleep", None, {"seconds": 1})) is None
    assert coalesce_key(Task("sleep", None, {"batch": "x"})) is not None


def _alone_and_together(cache: PlannerCache, tasks: list[Task], in_turn: bool = False
                        ) -> tuple[list[Answer], list[Answer]]:
    """Each task run alone on a copy of ``cache`` (the solver process as the batch finds it; ``in_turn``: one copy
    for all, the tasks alone one after the other, as a batch without a block runs them), and the tasks run as one
    batch on ``cache``.  A lone solve's warm start is the nearest weights solved before it, so which solves came
    first can move its last bits."""
    copied = copy.deepcopy(cache)
    alone = [run_task(copied if in_turn else copy.deepcopy(cache), t, _no_progress) for t in tasks]
    return alone, run_tasks(cache, tasks, _no_progress)


def _assert_same_bodies(alone: list[Answer], together: list[Answer]) -> None:
    for a, b in zip(alone, together, strict=True):
        assert a.ok == b.ok
        if not a.ok:
            assert b == a
            continue
        assert b.meta.batch_size == len(together) and a.meta.batch_size is None
        assert _stable(PlanningService.body_of("solve", a)) == _stable(PlanningService.body_of("solve", b))


def test_a_batch_answers_each_task_as_alone() -> None:
    """The worker's batch path against its one-task path: each answer is, byte for byte, the one the task gets
    alone on the solver process as the batch found it; paper-4x4's ``M_T`` (joint CSR chains) answers a block's
    columns bit for bit as alone, so its valid solves are solved as one block (``Planner.solve_many``), the
    per-request views (lookups, table) kept per task, and a bad task answered alone with its own error."""
    tasks = [_solve([0.21, 0.79]), _solve([0.55, 0.45], lookups=[PAPER_X0], table_limit=3), _solve([0.0, 0.0]),
             _solve([0.93, 0.07]), _solve([0.21, 0.79])]
    cache = _fresh_cache()
    _, planner, _ = cache.get(tasks[0].source or {})
    assert planner.option_model(4).exact_block_columns
    alone, together = _alone_and_together(cache, tasks)
    assert [b.ok for b in together] == [True, True, False, True, True]
    assert alone[2].error.kind == "invalid" and alone[2].error.field == "/weights"
    _assert_same_bodies(alone, together)
    assert [b.meta.block_size for b in together] == [4, 4, None, 4, 4]  # a repeat shares its column
    assert together[1].result.policy.lookups[0].state == PAPER_X0
    assert len(together[1].result.policy.table) == 3 and together[0].result.policy.table is None


def test_a_cancelled_block_answers_each_of_its_tasks_cancelled() -> None:
    """The pool cancels a batch's work only when none of its requests waits any more; a cancel inside the block
    solve stops the block and answers each of its tasks as cancelled (as each would be alone)."""
    def cancel(fraction: float, message: str = "") -> bool:
        return False

    tasks = [_solve([0.3, 0.7]), _solve([0.6, 0.4]), _solve([0.0, 0.0])]
    cache = _fresh_cache()
    alone = [run_task(copy.deepcopy(cache), t, cancel) for t in tasks]
    together = run_tasks(cache, tasks, cancel)
    assert [a.error.kind for a in alone] == ["cancelled", "cancelled", "invalid"]
    assert [b.error for b in together] == [a.error for a in alone]
    assert run_tasks(cache, tasks[:2], _no_progress)[1].meta.block_size == 2  # the planner is still usable


def ring_spec(d: int = 4, seed: int = 0) -> dict[str, Any]:
    """A factored model of three variables of ``d`` values in a ring (each depends on itself and its neighbour,
    with random CPTs of a fixed seed): 64 states at ``d = 4``, whose joint matrices need 2 x 64 x 64 entries."""
    rng = np.random.default_rng(seed)
    names = ["x0", "x1", "x2"]

    def cpt() -> list[Any]:
        t = rng.random((d, d, d)) + 0.05
        t = (t / t.sum(axis=-1, keepdims=True)).round(6)
        t[..., -1] = 1.0 - t[..., :-1].sum(axis=-1)  # rows sum to 1 after the rounding
        return list(t.tolist())

    return {"kind": "factored", "name": "ring", "gamma": 0.9,
            "variables": [{"name": v, "values": [str(k) for k in range(d)]} for v in names],
            "actions": ["stay", "push"],
            "transitions": {v: {"parents": [v, names[i - 1]], "cpt": {"stay": cpt(), "push": cpt()}}
                            for i, v in enumerate(names)},
            "objectives": {"task": {"terms": [{"vars": [v], "table": rng.normal(0.0, 2.0, d).round(3).tolist()}
                                              for v in names]}},
            "x0": {v: "0" for v in names}, "sensing_costs": {v: 1 + i for i, v in enumerate(names)},
            "modes": [{"name": "first", "attended": names[:1]}, {"name": "rest", "attended": names[1:]}]}


# the ring's joint matrices do not fit: its DBN keeps the matrix-free operator (solver.model.dbn.dbn_transitions)
RING_LIMITS = {**LIMITS, "max_transitions": 2 * 64 + 2}


def test_a_batch_on_a_matrix_free_model_is_one_block_with_the_lone_bodies() -> None:
    """A DBN model on the matrix-free operator: its chains multiply a block column by column through the vector
    plan, so the option model says its block columns are exact (``exact_block_columns``), the batch solves its
    tasks as one block, and each answer is the bytes it gets alone."""
    from solver.model.dbn import DBNTransitions

    spec = ring_spec()
    tasks = [Task("solve", {"spec": spec, "id": "ring", "where": "/model_id"},
                  {"T": 3, "weights": [w, 1 - w], "backend": "dp", "tol": 1e-8, "lookups": [], "table_limit": 0})
             for w in (0.21, 0.55, 0.93, 0.4)]
    cache = PlannerCache(8, RING_LIMITS)
    assert run_task(cache, replace(tasks[0], params=replace(tasks[0].params, weights=[0.7, 0.3])), _no_progress).ok
    _, planner, _ = cache.get(tasks[0].source or {})
    assert type(planner.model.transitions) is DBNTransitions
    assert planner.option_model(3).exact_block_columns
    alone, together = _alone_and_together(cache, tasks)
    assert all(b.ok for b in together)
    _assert_same_bodies(alone, together)
    assert all(b.meta.block_size == len(tasks) for b in together)


def test_block_columns_are_exact_on_sparse_chains() -> None:
    """The rule (``OptionModel.exact_block_columns``) on the ring's two operators: with its joint CSR matrices and
    with the matrix-free DBN operator every column of a block is bit for bit its lone solve (objectives, values,
    certificate, policy)."""
    from solver import Planner, load_model
    from solver.model.spec import Limits

    planner = Planner(load_model(ring_spec(), limits=Limits(max_transitions=50_000_000)))
    om = planner.option_model(3)
    assert om.exact_block_columns
    planner.solve(3, (0.7, 0.3), backend="dp")
    ws = [(0.21, 0.79), (0.55, 0.45), (0.93, 0.07), (0.4, 0.6)]
    for w, res in zip(ws, copy.deepcopy(planner).solve_many(3, ws, backend="dp"), strict=True):
        alone = copy.deepcopy(planner).solve(3, w, backend="dp")
        assert res.objectives == alone.objectives and res.bound.residuals == alone.bound.residuals
        assert res.iterations == alone.iterations
        assert np.array_equal(res.weighted_values, alone.weighted_values)
        assert np.array_equal(res.policy.choice, alone.policy.choice)
    matrix_free = Planner(load_model(ring_spec(), limits=Limits(max_transitions=RING_LIMITS["max_transitions"])))
    om = matrix_free.option_model(3)
    assert type(om.chains[0]).__name__ == "DBNChain" and om.exact_block_columns
    matrix_free.solve(3, (0.7, 0.3), backend="dp")
    for w, res in zip(ws, copy.deepcopy(matrix_free).solve_many(3, ws, backend="dp"), strict=True):
        alone = copy.deepcopy(matrix_free).solve(3, w, backend="dp")
        assert res.objectives == alone.objectives and res.bound.residuals == alone.bound.residuals
        assert np.array_equal(res.weighted_values, alone.weighted_values)


def _block(client: TestClient, seconds: float) -> str:
    """Occupy the only solver process with a sleeping job; its location once it runs."""
    r = client.post(f"/v1/_test/sleep?mode=async&seconds={seconds}")
    assert r.status_code == 202, r.text
    wait_job(client, r.headers["location"], until=("running",))
    return str(r.headers["location"])


def test_queued_solves_are_coalesced_with_the_bodies_they_get_alone(tmp_path: Path) -> None:
    """Over HTTP: three distinct solves (as jobs, so that their order is known) that queue while the one solver
    process is busy run as one batch, solved as one block, and each result equals the body of the same request
    sent alone to a fresh server (its solver process as the batch found it: just started)."""
    requests = [{"preset": "paper-4x4", "T": 4, "weights": [w, 1 - w]} for w in (0.15, 0.45, 0.8)]
    requests[1]["lookups"] = [PAPER_X0]
    opts = {"solver_workers": 1, "queue_size": 8, "warm_presets": ["paper-4x4"], "response_cache_size": 0,
            "solve_batch_max": 16}
    alone = []
    for i, req in enumerate(requests):
        with service_client(tmp_path / f"alone{i}", **opts) as c:
            r = c.post("/v1/solve", json=req)
            assert r.status_code == 200, r.text
            alone.append(r.json())
    with service_client(tmp_path / "batched", **opts) as c:
        before, blocked = _metric(c, BATCHED), _metric(c, BLOCKED)
        loc = _block(c, 1.5)
        jobs = [c.post("/v1/solve?mode=async", json=req) for req in requests]
        assert [j.status_code for j in jobs] == [202, 202, 202], [j.text for j in jobs]
        assert wait_job(c, loc)["status"] == "succeeded"
        done = [wait_job(c, j.headers["location"]) for j in jobs]
        assert [d["status"] for d in done] == ["succeeded"] * 3, done
        assert _metric(c, BATCHED) - before == 3 and _metric(c, BLOCKED) - blocked == 3
    for a, d in zip(alone, done, strict=True):
        assert _stable(d["result"]) == _stable(a)
    assert done[1]["result"]["policy"]["lookups"][0]["state"] == PAPER_X0


def test_a_timed_out_request_leaves_its_batch(tmp_path: Path) -> None:
    """A synchronous request whose time limit passes inside a batch gets its 504; the batch's job runs on and
    succeeds, and the solver process is not replaced."""
    with service_client(tmp_path, solver_workers=1, solve_timeout_s=1.0, solve_batch_max=16) as c:
        batched, restarts = _metric(c, BATCHED), _restarts(c)
        loc = _block(c, 1.0)
        job = c.post("/v1/_test/sleep?mode=async&seconds=3&batch=b")
        assert job.status_code == 202
        out: dict[str, Any] = {}
        t = threading.Thread(target=lambda: out.setdefault("r", c.post("/v1/_test/sleep?seconds=2.5&batch=b")))
        t.start()
        assert wait_job(c, loc)["status"] == "succeeded"
        t.join()
        assert out["r"].status_code == 504, out["r"].text
        assert "time limit of 1 s exceeded; it left its batch" in out["r"].json()["detail"]
        done = wait_job(c, job.headers["location"])
        assert done["status"] == "succeeded" and done["result"]["slept"] == 3.0
        assert _metric(c, BATCHED) - batched == 2
        assert _restarts(c) == restarts


def test_a_cancelled_job_leaves_its_batch(tmp_path: Path) -> None:
    """Cancelling one job of a running batch cancels that job at once; its batch-mate succeeds, no process is
    replaced.  Cancelling every job of a batch stops the batch."""
    with service_client(tmp_path, solver_workers=1, solve_batch_max=16) as c:
        batched, restarts = _metric(c, BATCHED), _restarts(c)
        loc = _block(c, 1.0)
        first, second = (c.post(f"/v1/_test/sleep?mode=async&seconds={s}&batch=b").headers["location"]
                         for s in (2.0, 2.0))
        assert wait_job(c, loc)["status"] == "succeeded"
        wait_job(c, first, until=("running",))
        assert wait_job(c, second, until=("running",))["status"] == "running"  # taken together
        assert c.delete(first).status_code == 202
        cancelled = wait_job(c, first)
        assert cancelled["status"] == "cancelled"
        done = wait_job(c, second)
        assert done["status"] == "succeeded" and done["result"]["slept"] == 2.0
        assert cancelled["finished"] < done["finished"]  # answered at once, not when the batch ended
        # both of a batch cancelled: the process's work is stopped (cooperatively, so no replacement either)
        loc = _block(c, 1.0)
        a, b = (c.post("/v1/_test/sleep?mode=async&seconds=30&batch=c").headers["location"] for _ in range(2))
        assert wait_job(c, loc)["status"] == "succeeded"
        wait_job(c, a, until=("running",))
        assert c.delete(a).status_code == 202 and c.delete(b).status_code == 202
        assert wait_job(c, a)["status"] == "cancelled" and wait_job(c, b)["status"] == "cancelled"
        # the process stopped the work when asked (else it would have been killed after the grace period)
        assert _restarts(c) == restarts
        assert _metric(c, BATCHED) - batched == 4
        r = c.post("/v1/solve", json={"model": TINY, "T": 1})  # the process is free again
        assert r.status_code == 200, r.text


# ----------------------------------------------------------------------------------------------- affinity
def _pool_with_items(*models: str | None, affinity: bool = True) -> tuple[SolverPool, list[WorkItem]]:
    """A pool that is never started (no processes): two ready slots and waiting items for the given models."""
    pool = SolverPool(2, 8, {"cache_size": 8, "warm_presets": []}, affinity=affinity)
    for slot in pool.slots:
        slot.ready = True
    items = []
    for m in models:
        task = Task("solve", {"id": m} if m else {"spec": TINY}, SOLVE)
        items.append(WorkItem(task=task, timeout=60.0, loop=None, future=None,  # type: ignore[arg-type]
                              model=model_key(task)))
    pool._pending.extend(items)
    return pool, items


def test_affinity_leaves_a_warm_model_to_its_process_for_at_most_the_cold_cost() -> None:
    pool, (x, y) = _pool_with_items("X", "Y")
    cold, warm = pool.slots
    warm.warm["model:/X"] = None
    # nothing measured for X yet: no patience, the cold slot takes the oldest item
    assert pool._pick(cold) == (x, 0.0)
    pool._observe("model:/X", False, 2.0)  # a cold answer on X cost 2 s in the solver process
    pool._observe("model:/X", True, 0.5)  # a warm one 0.5 s: waiting up to 1.5 s for the warm process pays
    assert pool._patience("model:/X") == 1.5
    assert pool._pick(warm) == (x, 0.0)
    assert pool._pick(cold) == (y, 0.0)  # passes over X, takes the next item (warm nowhere)
    pool._pending.remove(y)
    item, wait = pool._pick(cold)
    assert item is None and 0.0 < wait <= 0.5  # looks again before X's patience is spent
    x.enqueued -= 1.5  # X has waited as long as a cold build costs more than a warm answer
    assert pool._pick(cold) == (x, 0.0)
    # a process takes what it holds first, before older items it would have to build
    pool, (y, z, x) = _pool_with_items("Y", "Z", "X")
    pool.slots[1].warm["model:/X"] = None
    assert pool._pick(pool.slots[1]) == (x, 0.0)
    assert pool._pick(pool.slots[0]) == (y, 0.0)


def test_affinity_ignores_dead_processes_unnamed_models_and_can_be_turned_off() -> None:
    pool, (x, inline) = _pool_with_items("X", None)
    cold, warm = pool.slots
    warm.warm["model:/X"] = None
    pool._observe("model:/X", False, 2.0)
    pool._observe("model:/X", True, 0.5)
    assert pool._pick(cold) == (inline, 0.0)  # an inline model has no affinity
    warm.ready = False  # the process holding X is being replaced: nobody holds it
    assert pool._pick(cold) == (x, 0.0)
    pool, (x, _) = _pool_with_items("X", "Y", affinity=False)
    pool.slots[1].warm["model:/X"] = None
    pool._observe("model:/X", False, 2.0)
    pool._observe("model:/X", True, 0.5)
    assert pool._pick(pool.slots[0]) == (x, 0.0)


def test_a_crash_inside_a_batch_retries_each_request(tmp_path: Path) -> None:
    """The process dies under a batch: its jobs are re-queued and its synchronous request retried, each on its own
    terms (the durable-job and retry paths), and all of them succeed."""
    with service_client(tmp_path, solver_workers=1, dispatch_s=0.1, solve_batch_max=16) as c:
        batched = _metric(c, BATCHED)
        marker = tmp_path / "crashed-once"
        loc = _block(c, 1.0)
        crashing = c.post(f"/v1/_test/sleep?mode=async&seconds=0.1&batch=b&crash_marker={marker}")
        mate = c.post("/v1/_test/sleep?mode=async&seconds=0.2&batch=b")
        out: dict[str, Any] = {}
        t = threading.Thread(target=lambda: out.setdefault("r", c.post("/v1/_test/sleep?seconds=0.3&batch=b")))
        t.start()
        assert wait_job(c, loc)["status"] == "succeeded"
        t.join()
        assert out["r"].status_code == 200 and out["r"].json()["slept"] == 0.3, out["r"].text
        jobs = [wait_job(c, r.headers["location"]) for r in (crashing, mate)]
        assert [(j["status"], j["attempts"]) for j in jobs] == [("succeeded", 2), ("succeeded", 2)], jobs
        assert marker.exists()
        assert _metric(c, BATCHED) - batched >= 3


def test_each_answer_of_a_batch_leaves_as_soon_as_it_is_ready(tmp_path: Path) -> None:
    """A request does not wait for its batch-mates: the first of two batched sleeps (0.2 s, then 2 s) finishes when
    its own sleep ends, not with the batch."""
    with service_client(tmp_path, solver_workers=1, solve_batch_max=16) as c:
        batched = _metric(c, BATCHED)
        loc = _block(c, 1.0)
        short, long_ = (c.post(f"/v1/_test/sleep?mode=async&seconds={s}&batch=b").headers["location"]
                        for s in (0.2, 2.0))
        assert wait_job(c, loc)["status"] == "succeeded"
        a, b = wait_job(c, short), wait_job(c, long_)
        assert (a["status"], b["status"]) == ("succeeded", "succeeded")
        assert _metric(c, BATCHED) - batched == 2
        assert a["finished"] + 1.0 < b["finished"]  # 2 s of batch-mate's sleep after the first answer


def test_a_slot_takes_at_most_its_share_of_a_batch() -> None:
    """Four waiting solves of one option model and two processes: a slot takes two, so the other keeps work."""
    pool = SolverPool(2, 8, {"cache_size": 8, "warm_presets": []}, max_batch=16)
    tasks = [Task("solve", {"id": "X"}, {"T": 4, "backend": "auto", "tol": 1e-8, "weights": [w, 1 - w]})
             for w in (0.1, 0.2, 0.3, 0.4)]
    items = [WorkItem(task=t, timeout=60.0, loop=None, future=None,  # type: ignore[arg-type]
                      key=coalesce_key(t), model=model_key(t)) for t in tasks]
    pool._pending.extend(items)
    assert pool._take(pool.slots[0]) == items[:2]
    assert pool._take(pool.slots[1]) == items[2:3]  # half of the two left
    assert pool._take(pool.slots[0]) == items[3:]
    pool.max_batch = 1
    pool._pending.extend(items)
    assert pool._take(pool.slots[0]) == items[:1]
