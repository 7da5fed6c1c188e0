"""The executor protocol on the local executor, and the queries written on it (solver/batch.py).

References: the same queries through the Planner directly (itself checked against Storm and brute force in
test_planner/test_multi), and ``solver.queries.multi.weight_grid`` /
``solver.queries.sustain.sustaining_bound``.  The Ray executor runs the same checks on a real cluster in
test_ray_cluster.py.
"""

from __future__ import annotations

import copy
import threading
import time
from functools import cache
from typing import Any

import numpy as np
import pytest

from solver import InvalidOptionError, Planner, build_capture
from solver.batch import parse_item, run_batch, sweep_T, weight_grid
from solver.model.gridworld import CaptureSpec
from solver.model.presets import preset_model
from solver.queries.multi import weight_grid as serial_weight_grid
from solver.queries.sustain import sustaining_bound
from solver.run.executor import Executor, LocalExecutor, TaskFailed, make_executor, price_block_size, price_weights
from tests.ray_support import strip_timings

TINY = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0], "agents": [[2, 2]]}
SMALL = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)))


def tiny(cost: float) -> dict[str, Any]:
    spec = copy.deepcopy(TINY)
    spec["sensing_costs"] = [cost, cost]
    return spec


@cache
def small_om() -> Any:
    return Planner(build_capture(SMALL)).option_model(3)


def _square(x: int) -> int:
    return x * x


def _add(a: int, b: int) -> int:
    return a + b


def _fail(x: int) -> int:
    raise ValueError(f"bad {x}")


# ========================================================================================= protocol
def test_local_executor_is_an_executor_and_maps_in_order() -> None:
    with LocalExecutor(workers=2) as ex:
        assert isinstance(ex, Executor)
        assert ex.parallelism == 2
        assert ex.map(_square, range(10)) == [x * x for x in range(10)]
        shared = ex.share(100)
        assert ex.map(_add, [1, 2, 3], shared) == [101, 102, 103]
        t = ex.submit(_add, 2, 3)
        assert t.result() == 5 and t.done()
        with pytest.raises(ValueError, match="bad 7"):
            ex.submit(_fail, 7).result()


def test_keyed_state_built_once_calls_in_submission_order_and_released() -> None:
    built: list[str] = []
    order: list[int] = []
    lock = threading.Lock()

    def init(key: str) -> dict[str, Any]:
        with lock:
            built.append(key)
        return {"key": key, "calls": 0}

    def call(state: dict[str, Any], i: int) -> tuple[str, int]:
        time.sleep(0.001 * (5 - i % 5))  # later calls are quicker: only the executor's ordering keeps them in line
        state["calls"] += 1
        with lock:
            order.append(i)
        return state["key"], state["calls"]

    with LocalExecutor(workers=3) as ex:
        tasks = [ex.submit_keyed("a", lambda: init("a"), call, i) for i in range(10)]
        other = ex.submit_keyed("b", lambda: init("b"), call, 99)
        assert [t.result() for t in tasks] == [("a", i + 1) for i in range(10)]
        assert other.result() == ("b", 1)
        assert sorted(built) == ["a", "b"]
        assert [i for i in order if i != 99] == list(range(10))
        ex.release("a")
        assert ex.submit_keyed("a", lambda: init("a"), call, 0).result() == ("a", 1)  # a fresh state
        assert built.count("a") == 2


def test_cancel_a_waiting_task() -> None:
    gate = threading.Event()
    with LocalExecutor(workers=1) as ex:
        first = ex.submit(gate.wait, 30)
        second = ex.submit(_square, 3)
        ex.cancel(second)
        gate.set()
        assert first.result() is True
        with pytest.raises(TaskFailed) as info:
            second.result()
        assert info.value.cancelled


def test_executor_options_are_checked() -> None:
    with pytest.raises(InvalidOptionError) as info:
        make_executor("spark")
    assert info.value.field == "/executor"
    with pytest.raises(InvalidOptionError) as info:
        LocalExecutor(workers=0)
    assert info.value.field == "/workers"


# ============================================================================================= batch
def test_batch_answers_are_the_planners() -> None:
    items = [{"query": "solve", "model": tiny(1.0), "T": 2, "weights": [0.7, 0.3], "id": "a"},
             {"query": "solve", "model": tiny(4.0), "T": 3, "weights": [0.5, 0.5]},
             {"query": "constrained", "model": tiny(1.0), "T": 2, "maximize": "G", "bounds": [["K", "<=", 8.0]]},
             {"query": "weight_grid", "model": tiny(4.0), "T": 2, "w_G": [0.2, 0.8]}]
    res = run_batch(items)
    assert res.counts == {"succeeded": 4, "failed": 0, "cancelled": 0}
    assert res.items[0].id == "a" and res.executor == "local"
    assert res.items[0].model_id == res.items[2].model_id != res.items[1].model_id
    from solver.model.spec import compile_spec

    p1, p4 = Planner(compile_spec(tiny(1.0))), Planner(compile_spec(tiny(4.0)))
    expect = [p1.solve(2, (0.7, 0.3)), p4.solve(3, (0.5, 0.5)), p1.constrained(2, "G", [("K", "<=", 8.0)]),
              p4.weight_grid(2, (0.2, 0.8))]
    from solver.common.results import jsonable

    for got, want in zip(res.items, expect):  # same queries in the same order on a fresh planner: same numbers
        assert strip_timings(got.result) == strip_timings(jsonable(want.to_dict()))


def test_batch_same_on_one_and_on_several_local_workers() -> None:
    items = [{"query": "solve", "model": tiny(c), "T": t, "weights": [0.6, 0.4]} for c in (1.0, 2.0, 5.0)
             for t in (1, 3)]
    one = run_batch(items, LocalExecutor(workers=1))
    with LocalExecutor(workers=3) as ex:
        three = run_batch(items, ex)
    assert strip_timings(one.to_dict()["items"]) == strip_timings(three.to_dict()["items"])


def test_invalid_items_fail_alone_with_their_pointer() -> None:
    items = [{"query": "solve", "model": tiny(1.0), "T": 1},
             {"query": "integrate", "model": tiny(1.0)},
             {"query": "solve", "model": tiny(1.0), "T": 1, "colour": "red"},
             {"query": "solve", "model": tiny(1.0), "preset": "paper-4x4", "T": 1},
             {"query": "solve", "preset": "paper-9x9", "T": 1},
             {"query": "solve", "model": {"kind": "capture", "rows": 0}, "T": 1},
             {"query": "solve", "model": tiny(1.0), "T": 0},
             {"query": "solve", "model": tiny(1.0)},
             "not an object"]
    res = run_batch(items)
    assert [o.status for o in res.items] == ["succeeded"] + ["failed"] * 8
    pointers = [o.error["pointer"] for o in res.items[1:] if o.error]
    assert pointers == ["/1/query", "/2/colour", "/3", "/4/preset", "/5/model/rows", "/6/T", "/7/T", "/8"]
    assert all(o.error["kind"] == "invalid" for o in res.items[1:] if o.error)


def test_parse_item_names_the_field() -> None:
    with pytest.raises(InvalidOptionError) as info:
        parse_item({"query": "solve", "preset": "paper-4x4", "T": 1, "tol": 1e-6, "bogus": 1}, "/items/3")
    assert info.value.field == "/items/3/bogus"


def test_progress_false_cancels_what_is_left() -> None:
    seen: list[float] = []

    def stop_after_first(fraction: float, message: str) -> bool:
        seen.append(fraction)
        return fraction == 0.0

    items = [{"query": "solve", "model": tiny(c), "T": 3} for c in (1.0, 2.0, 3.0, 4.0)]
    res = run_batch(items, LocalExecutor(workers=1), progress=stop_after_first)
    statuses = [o.status for o in res.items]
    assert statuses[0] == "succeeded" and "cancelled" in statuses
    assert set(statuses) <= {"succeeded", "cancelled"}
    assert seen[-1] == pytest.approx(0.25)


# ==================================================================================== sweeps on M_T
def test_weight_grid_on_an_executor_agrees_with_the_serial_grid() -> None:
    om = small_om()
    with LocalExecutor(workers=2) as ex:
        par = weight_grid(om, (0.1, 0.5, 0.9), ex)
    ser = serial_weight_grid(om, (0.1, 0.5, 0.9))
    assert [p.w_G for p in par.points] == [0.1, 0.5, 0.9]
    for a, b in zip(par.points, ser.points):
        assert a.status.ok and b.status.ok
        for k in ("G", "I", "K", "weighted"):
            assert a.objectives[k] == pytest.approx(b.objectives[k], rel=1e-7, abs=1e-7)
        assert a.policy.at_initial() == b.policy.at_initial()


def test_sweep_over_T_finds_the_sustaining_bound_of_the_warm_started_sweep() -> None:
    om = small_om()
    with LocalExecutor(workers=2) as ex:
        sw = sweep_T(om, 8, ex, weights=(0.7, 0.3), tol=1e-3)
    ref = sustaining_bound(om, T_max=8, tol=1e-3, weights=(0.7, 0.3))
    assert sw.converged == ref.converged and sw.T == ref.T
    for p, s in zip(sw.points, ref.steps):
        assert p.T == s.T
        assert p.objectives["weighted"] == pytest.approx(s.objectives["weighted"], rel=1e-8)
    assert all(b >= -1e-6 for b in sw.max_increments)  # Vhat_T is non-decreasing in T


def test_price_weights_agrees_with_the_weighted_solve() -> None:
    om = small_om()
    C = [np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.7, 0.3, 0.0])]
    with LocalExecutor(workers=2) as ex:
        cols = price_weights(ex, ex.share(om), C, 1e-10)
    from solver.queries.weighted import solve_weighted

    for c, col in zip(C, cols):
        ref = solve_weighted(om, (c[0], c[1]), backend="dp", tol=1e-10)
        assert col.status.ok
        assert float(c @ col.z) == pytest.approx(ref.objectives["weighted"] * (c[0] + c[1]), rel=1e-8)
        assert col.ub >= float(c @ col.z) - 1e-9
        assert col.V.shape == (om.model.n_states,)
        assert col.eval_bound < 1e-8


def test_priced_blocks_answer_each_weight_as_alone() -> None:
    """Weights priced as the columns of one block give, bit for bit, what each gives priced alone, on the joint
    CSR operator and on the matrix-free DBN chains (which multiply a block column by column, each as a vector:
    ``price_block_size`` lets the blocks depend on the executor's parallelism on both)."""
    spec = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)))
    dbn_om = Planner(build_capture(spec, transitions="factored")).option_model(3)
    assert type(dbn_om.chains[0]).__name__ == "DBNChain"
    C = [np.array([w, 1.0 - w, 0.0]) for w in (0.15, 0.4, 0.55, 0.8, 0.95)] + [np.array([0.6, 0.1, -0.3])]
    assert small_om().exact_block_columns and dbn_om.exact_block_columns
    assert price_block_size(small_om(), 6, 3) == 2 and price_block_size(dbn_om, 6, 3) == 2
    for om in (small_om(), dbn_om):
        with LocalExecutor() as one, LocalExecutor(workers=3) as three:
            alone = price_weights(one, om, C, 1e-10, block=1)
            block = price_weights(one, om, C, 1e-10, block=4)  # blocks of 4 and 2
            spread = price_weights(three, om, C, 1e-10, block=2)  # three tasks: blocks of 2
        for a, b, c in zip(alone, block, spread, strict=True):
            for x in (b, c):
                assert np.array_equal(a.choice, x.choice) and np.array_equal(a.z, x.z) and np.array_equal(a.V, x.V)
                assert a.ub == x.ub and a.eval_bound == x.eval_bound and a.iterations == x.iterations


# ===================================================================================== Pareto rounds
def _delayed(delay: float, fn: Any, *args: Any) -> Any:
    time.sleep(delay)
    return fn(*args)


class ReversedExecutor(LocalExecutor):
    """A local executor whose tasks finish in the reverse order of their submission (each waits a little less
    than the one before): a search that merged answers in completion order would differ from one after
    another."""

    def __init__(self) -> None:
        super().__init__(workers=8)
        self.submitted = 0  # weights priced on the executor (each task prices a block of them)
        self.tasks = 0
        self.largest_round = 0  # most weights of one round

    def submit(self, fn: Any, *args: Any) -> Any:
        self.tasks += 1
        self.submitted += len(args[-1][1])  # _price_task(om, (dp_tol, jobs, occ_tol))
        return super().submit(_delayed, max(0.0, 0.05 - 0.002 * self.tasks), fn, *args)

    def map(self, fn: Any, items: Any, *shared: Any) -> Any:
        items = list(items)
        self.largest_round = max(self.largest_round, sum(len(it[1]) for it in items))
        return super().map(fn, items, *shared)


def front_signature(res: Any) -> list[Any]:
    """Everything a front reports, bit for bit, except wall-clock times."""
    return [strip_timings(res.to_dict()), [v.policy.choice.tolist() for v in res.vertices]]


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("objectives", [("G", "I"), ("G", "K"), ("G", "I", "K")])
def test_pareto_front_is_the_same_on_every_executor_random_models(seed: int, objectives: tuple[str, ...]) -> None:
    """Rounds priced on 2 threads, or cut into blocks of 2 weights finishing in reverse order, give the front of
    the search run in this process (``executor=None``), to the last bit: same vertices, same order, same
    policies, same outer approximation and solve count (3x3 worlds with two agents and random sensing costs)."""
    import solver.run.executor as executor_mod
    from solver.queries.multi import pareto

    rng = np.random.default_rng(seed)
    spec = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)),
                       sensing_costs=tuple(float(c) for c in np.round(rng.uniform(0.5, 4.0, 3), 2)))
    om = Planner(build_capture(spec)).option_model(2 + seed % 2)
    tol = 1e-4 if len(objectives) == 2 else 1e-3
    ref = pareto(om, objectives, tol=tol)
    assert ref.status.ok and len(ref.vertices) >= 5
    with LocalExecutor(workers=2) as ex:
        two = pareto(om, objectives, tol=tol, executor=ex)
    block = executor_mod.PRICE_BLOCK
    try:
        executor_mod.PRICE_BLOCK = 2
        with ReversedExecutor() as rev:
            back = pareto(om, objectives, tol=tol, executor=rev)
    finally:
        executor_mod.PRICE_BLOCK = block
    assert front_signature(two) == front_signature(ref)
    assert front_signature(back) == front_signature(ref)
    assert rev.submitted == sum(1 for w, _ in ref.outer if min(w) > 0.0)  # every interior weight on the executor
    if len(objectives) == 2:  # (OLS corners with a zero weight are solved in the driver: often all of them here)
        assert rev.largest_round >= 2


@pytest.mark.slow
def test_paper_front_in_parallel_rounds_is_the_sequential_front() -> None:
    """paper-4x4, T = 2, tol 1e-6: the front priced two weights at a time is the sequential one, bit for bit,
    and the rounds did price several weights at once."""
    planner = Planner(preset_model("paper-4x4"))
    ref = planner.pareto(2, ("G", "I"), tol=1e-6)
    with ReversedExecutor() as rev:
        par = planner.pareto(2, ("G", "I"), tol=1e-6, executor=rev)
    assert ref.status.ok and len(ref.vertices) > 100
    assert front_signature(par) == front_signature(ref)
    assert rev.largest_round >= 16  # the dichotomic search's rounds widen as the front fills in
    assert ref.info["bounded_solves"] > 0  # segments closed by a ceiling's proof, without a policy


def test_pareto_cancelled_while_a_round_is_priced() -> None:
    """A progress callback answering False while a round's weights are priced cancels the search there."""
    from solver import CancelledError
    from solver.queries.multi import pareto

    om = small_om()
    calls: list[str] = []

    def stop_in_a_round(fraction: float, message: str) -> bool:
        calls.append(message)
        return "priced" not in message

    with ReversedExecutor() as rev, pytest.raises(CancelledError):
        pareto(om, ("G", "I"), tol=1e-9, executor=rev, progress=stop_in_a_round)
    assert any("priced" in m for m in calls)


# =============================================================================================== CLI
def test_cli_batch_writes_one_outcome_per_item(tmp_path, capsys) -> None:
    import json

    from solver.cli import main

    src = tmp_path / "items.jsonl"
    src.write_text(json.dumps({"query": "solve", "model": tiny(1.0), "T": 2, "id": "x"}) + "\n\n"
                   + json.dumps({"query": "solve", "model": tiny(1.0), "T": 2, "weights": [2, 1]}) + "\n"
                   + json.dumps({"query": "solve", "preset": "nope", "T": 1}) + "\n")
    out = tmp_path / "out.jsonl"
    assert main(["batch", str(src), "--out", str(out), "--workers", "2"]) == 1  # one item failed
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["status"] for r in rows] == ["succeeded", "succeeded", "failed"]
    assert rows[0]["id"] == "x" and rows[2]["error"]["pointer"] == "/2/preset"
    assert rows[1]["result"]["weights"] == pytest.approx([2 / 3, 1 / 3])
    assert "3 items on local" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"query": "solve"}\n{"query": \n')
    assert main(["batch", str(bad)]) == 2
    assert f"{bad}:2:" in capsys.readouterr().err
