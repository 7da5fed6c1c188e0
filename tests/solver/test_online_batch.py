"""Many online evaluation episodes at once (``solver.batch.simulate_episodes``): ranges of episodes as tasks on an
executor give ``simulate(fm, planner)``'s answer to the last bit (timings aside), serially, on threads and on a
real two-node Ray cluster that the test starts itself inside a network namespace with only ``lo``
(``tests.ray_support``).  The reference is the serial ``simulate`` of the same planner: the claim is that where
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


if __name__ == "__main__":
    scenario_main(scenario, "tests.solver.test_online_batch")
