"""Many online evaluation episodes at once (``solver.batch.simulate_episodes``): ranges of episodes as tasks on an
executor give ``simulate(fm, planner)``'s answer to the last bit (timings aside), serially, on threads and on a
real two-node Ray cluster that the test starts itself inside a network namespace with only ``lo``
(``tests.ray_support``); and batch items of the online planner (``simulate`` with ``online``), on each.  The
reference is the serial ``simulate`` of the same planner: the claim is that where
the episodes run changes nothing.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from solver.batch import simulate_episodes
from solver.common.errors import CancelledError, InvalidOptionError
from solver.model.presets import preset_spec
from solver.model.spec import factored_model
from solver.queries.online import OnlinePlanner
from solver.queries.simulate import simulate
from solver.run.executor import LocalExecutor
from tests.ray_support import LocalCluster, run_scenario, scenario_main

SCENARIO_TIMEOUT_S = 600.0  # cluster start to stop (about a minute on an idle machine)


def _without_timings(res: Any) -> dict[str, Any]:
    d = res.to_dict()
    d.pop("solve_time")
    d["info"].pop("mean_decision_seconds")
    return d


def _case(seed: int = 1) -> tuple[Any, OnlinePlanner]:
    fm = factored_model(preset_spec("paper-4x4"))
    return fm, OnlinePlanner(fm, T=2, weights=(0.6, 0.4), simulations=128, seed=seed)


@pytest.mark.parametrize("workers, chunk", [(1, 3), (2, 2), (2, 1), (3, 100)])
def test_episodes_run_apart_are_the_serial_simulation(workers: int, chunk: int) -> None:
    fm, pl = _case()
    ref = simulate(fm, pl, weights=pl.weights, episodes=7, seed=3, horizon=9)
    with LocalExecutor(workers) as ex:
        got = simulate_episodes(fm, pl, episodes=7, seed=3, horizon=9, executor=ex, chunk=chunk)
    assert _without_timings(got) == _without_timings(ref)
    assert got.info["decisions"] >= 7 and len(got.trace) > 1
    assert ref.estimates["G"].std_err > 0  # the episodes differ: equality is not of one episode repeated


def test_another_seed_gives_other_episodes() -> None:
    fm, pl = _case()
    with LocalExecutor(2) as ex:
        a = simulate_episodes(fm, pl, episodes=4, seed=3, horizon=9, executor=ex, chunk=2)
        b = simulate_episodes(fm, pl, episodes=4, seed=4, horizon=9, executor=ex, chunk=2)
    assert a.estimates["G"].mean != b.estimates["G"].mean


def test_bad_arguments_name_the_field() -> None:
    fm, pl = _case()
    for kw, field in [({"chunk": 0}, "/chunk"), ({"episodes": 0}, "/episodes"), ({"seed": -1}, "/seed"),
                      ({"horizon": 0}, "/horizon")]:
        with pytest.raises(InvalidOptionError) as ei:
            simulate_episodes(fm, pl, **{"episodes": 2, "horizon": 2, **kw})
        assert ei.value.field == field, kw
    with pytest.raises(InvalidOptionError) as ei:
        simulate_episodes(factored_model(preset_spec("paper-4x4")), pl, episodes=2)
    assert ei.value.field == "/policy"


def test_progress_can_cancel() -> None:
    fm, pl = _case()
    with pytest.raises(CancelledError):
        simulate_episodes(fm, pl, episodes=6, horizon=4, chunk=1, progress=lambda f, m: False)


# ============================================================================ online items of a batch
ONLINE_ITEMS: list[dict[str, Any]] = [
    {"query": "simulate", "preset": "paper-4x4", "T": 2, "weights": [0.6, 0.4], "episodes": 3, "seed": 2,
     "horizon": 8, "online": {"simulations": 128}, "id": "online"},
    {"query": "simulate", "preset": "paper-4x4", "T": 2, "weights": [0.6, 0.4], "episodes": 50, "seed": 2,
     "id": "offline"},
    {"query": "simulate", "preset": "paper-4x4", "T": 2, "episodes": 1, "online": {"simulations": 0}, "id": "bad"},
    {"query": "simulate", "preset": "paper-4x4", "T": 2, "episodes": 1, "online": {"nope": 1}, "id": "unknown"},
    {"query": "simulate", "preset": "paper-4x4", "T": 2, "seed": 3, "episodes": 2, "horizon": 6,
     "online": {"simulations": 64, "full_observation": True}, "id": "full"},
]


def _items_answer(items: list[dict[str, Any]], workers: int) -> list[dict[str, Any]]:
    from solver.batch import run_batch

    with LocalExecutor(workers) as ex:
        res = run_batch(items, ex)
    return _strip(res)


def _strip(res: Any) -> list[dict[str, Any]]:
    """The items' outcomes without their timings (the online decisions' mean seconds among them)."""
    from tests.ray_support import strip_timings

    out = strip_timings([o.to_dict() for o in res.items])
    for o in out:
        ((o.get("result") or {}).get("info") or {}).pop("mean_decision_seconds", None)
    return out


def test_online_simulations_are_batch_items() -> None:
    """A batch item ``simulate`` with ``online`` runs the online planner on the model kept factored, next to the
    offline items of the same model: its result is the library's ``simulate(fm, planner)``, its bad parameters
    fail alone at ``/<i>/online/<name>``, and threads answer what one worker answers."""
    got = _items_answer(ONLINE_ITEMS, 1)
    assert [o["status"] for o in got] == ["succeeded", "succeeded", "failed", "failed", "succeeded"], got
    fm = factored_model(preset_spec("paper-4x4"))
    ref = simulate(fm, OnlinePlanner(fm, T=2, weights=(0.6, 0.4), simulations=128, seed=2), weights=(0.6, 0.4),
                   episodes=3, seed=2, horizon=8).to_dict()
    assert got[0]["result"]["estimates"] == ref["estimates"] and got[0]["result"]["trace"] == ref["trace"]
    assert got[0]["result"]["policy_kind"] == "online" and got[1]["result"]["policy_kind"] == "deterministic"
    assert got[2]["error"]["pointer"] == "/2/online/simulations"
    assert got[3]["error"]["pointer"] == "/3/online"
    assert got[4]["result"]["estimates"]["K"]["mean"] == 0.0
    assert _items_answer(ONLINE_ITEMS, 2) == got


def test_an_online_item_of_a_model_beyond_enumeration() -> None:
    """SysAdmin 10 (2^50 states): its online simulation succeeds, an offline solve of it fails at /model."""
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    spec = {"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "10", "gamma": 0.9}
    got = _items_answer([{"query": "simulate", "model": spec, "T": 2, "episodes": 1, "horizon": 2,
                          "online": {"simulations": 64, "depth": 3}},
                         {"query": "solve", "model": spec, "T": 2}], 1)
    assert got[0]["status"] == "succeeded" and got[0]["result"]["info"]["decisions"] >= 1, got[0]
    assert got[1]["status"] == "failed" and got[1]["error"]["pointer"].startswith("/1/model"), got[1]


# ==================================================================================== on a Ray cluster
def scenario(tmp: Path) -> dict[str, Any]:
    import ray

    from solver.run.executor import RayExecutor

    out: dict[str, Any] = {}
    cluster = LocalCluster(tmp)
    try:
        cluster.start_head()
        cluster.add_node()
        ray.init(address=cluster.address, namespace="attnplan", log_to_driver=False)
        cluster.wait_nodes(2)
        out["cpus"] = ray.cluster_resources().get("CPU")
        fm, pl = _case()
        ref = simulate(fm, pl, weights=pl.weights, episodes=10, seed=5, horizon=10)
        ex = RayExecutor(cluster.address)
        t0 = time.monotonic()
        got = simulate_episodes(fm, pl, episodes=10, seed=5, horizon=10, executor=ex, chunk=2)
        out["ray_s"] = time.monotonic() - t0
        out["equal"] = _without_timings(got) == _without_timings(ref)
        out["weighted"] = [got.estimates["weighted"].mean, ref.estimates["weighted"].mean]
        out["decisions"] = got.info["decisions"]
        from solver.batch import run_batch

        rb = run_batch(ONLINE_ITEMS, ex)
        out["items_equal"] = _strip(rb) == _items_answer(ONLINE_ITEMS, 1)
        out["items_statuses"] = [o.status for o in rb.items]
        ex.close()
    finally:
        cluster.stop()
    return out


@pytest.mark.slow
def test_episodes_on_a_two_node_ray_cluster_are_the_serial_simulation() -> None:
    found = run_scenario("tests.solver.test_online_batch", SCENARIO_TIMEOUT_S, "attnplan-ray-online-")
    print(json.dumps(found, indent=1))
    assert found["cpus"] == 2.0
    assert found["equal"], found["weighted"]
    assert found["decisions"] >= 10
    assert found["items_equal"], found["items_statuses"]  # the batch's online items, on the cluster


if __name__ == "__main__":
    scenario_main(scenario, "tests.solver.test_online_batch")
