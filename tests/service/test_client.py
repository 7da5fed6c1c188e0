"""A Python client generated from the committed openapi/openapi.json (openapi-python-client) reads every field of
every planning answer through typed attributes, against a live server on 127.0.0.1.

The generated models of closed schemas have no ``additional_properties``; the only open maps are those keyed by
the user's own names (a state: variable -> value), which the client reads by key.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest

DEV_EXTRA = "needs the dev extra (pip install -e '.[dev]'): openapi-python-client generates the client, with attrs"
pytest.importorskip("openapi_python_client", reason=DEV_EXTRA)
pytest.importorskip("attrs", reason=DEV_EXTRA)

import attrs  # noqa: E402

from .support import PAPER_X0, ROOT, TINY, TINY_EXPLICIT, free_port, start_uvicorn, wait_ready  # noqa: E402

SPEC_FILE = ROOT / "openapi" / "openapi.json"
PACKAGE = "attnplan_generated_client"
# Generated classes that are maps on purpose: a state keyed by the model's variable names.
USER_KEYED = {"PolicyLookupState", "PolicyTableRowState", "TraceStepState", "TaskTraceStepState"}


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The client package, generated into a temporary directory and imported from there."""
    out = tmp_path_factory.mktemp("client")
    config = out / "config.yaml"
    config.write_text("post_hooks: []\n")  # no formatter run: the generated code is used, not committed
    exe = Path(sys.executable).with_name("openapi-python-client")
    r = subprocess.run([str(exe), "generate", "--path", str(SPEC_FILE), "--output-path", str(out / PACKAGE),
                        "--meta", "none", "--config", str(config), "--fail-on-warning"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(out))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    proc = start_uvicorn(port, tmp_path_factory.mktemp("client-server"), ATTNPLAN_SOLVER_WORKERS="2")
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=60) as c:
            wait_ready(c)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


def api(generated: ModuleType, name: str) -> Any:
    return importlib.import_module(f"{PACKAGE}.api.planning.{name}")


def model(generated: ModuleType, name: str) -> Any:
    return getattr(importlib.import_module(f"{PACKAGE}.models"), name)


def call(generated: ModuleType, base_url: str, op: str, request: str, body: dict[str, Any]) -> tuple[Any, Any]:
    """(parsed typed answer, raw JSON) of one planning call."""
    client = generated.Client(base_url=base_url, timeout=httpx.Timeout(300.0))
    resp = api(generated, op).sync_detailed(client=client, body=model(generated, request).from_dict(body))
    assert resp.status_code == 200, resp.content
    import json

    return resp.parsed, json.loads(resp.content)


def assert_closed(obj: Any, path: str = "") -> None:
    """Every generated object in the answer is a closed class (no ``additional_properties``), maps keyed by
    the user's names aside; and no field is left unparsed."""
    if isinstance(obj, list):
        for i, x in enumerate(obj):
            assert_closed(x, f"{path}/{i}")
        return
    if not attrs.has(type(obj)):
        return
    name = type(obj).__name__
    if name in USER_KEYED:
        return
    assert not hasattr(obj, "additional_properties"), f"{path}: {name} has additional_properties"
    for f in attrs.fields(type(obj)):
        assert_closed(getattr(obj, f.name), f"{path}/{f.name}")


def test_solve_is_typed(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "solve", "SolveRequest",
                       {"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3], "lookups": [PAPER_X0],
                        "table_limit": 2})
    assert type(parsed).__name__ == "SolveResponse"
    assert_closed(parsed)
    assert parsed.status.value == raw["status"] == "optimal"
    assert (parsed.objectives.g, parsed.objectives.i, parsed.objectives.k, parsed.objectives.weighted) == tuple(
        raw["objectives"][k] for k in ("G", "I", "K", "weighted"))
    assert parsed.m0.g == raw["m0"]["G"]
    assert (parsed.option_at_x0.mode, parsed.option_at_x0.t) == (raw["option_at_x0"]["mode"],
                                                                 raw["option_at_x0"]["t"])
    assert [(u.mode, u.t, u.decision_states) for u in parsed.option_usage] == [
        (u["mode"], u["t"], u["decision_states"]) for u in raw["option_usage"]]
    view = parsed.policy
    assert view.option_at_x0.mode == raw["policy"]["option_at_x0"]["mode"]
    assert view.lookups[0].state["robot"] == PAPER_X0["robot"]
    assert (view.lookups[0].option.mode, view.lookups[0].option.t) == (
        raw["policy"]["lookups"][0]["option"]["mode"], raw["policy"]["lookups"][0]["option"]["t"])
    assert [(row.mode, row.t) for row in view.table] == [(row["mode"], row["t"]) for row in raw["policy"]["table"]]
    assert view.table_truncated is True
    assert parsed.bound.kind.value == raw["bound"]["kind"]
    assert parsed.bound.value_error == raw["bound"]["value_error"]
    for key, value in raw["bound"]["residuals"].items():
        assert getattr(parsed.bound.residuals, key) == value
    for key, value in raw["timings"].items():
        assert getattr(parsed.timings, key) == value
    assert (parsed.backend, parsed.iterations, parsed.t, parsed.weights, parsed.convention, parsed.message) == (
        raw["backend"], raw["iterations"], raw["T"], raw["weights"], raw["convention"], raw["message"])


def test_constrained_is_typed(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "constrained", "ConstrainedRequest",
                       {"preset": "paper-4x4", "T": 2, "maximize": "G",
                        "bounds": [{"objective": "K", "op": "<=", "value": 75.0}], "lookups": [PAPER_X0],
                        "table_limit": 1})
    assert type(parsed).__name__ == "ConstrainedResponse"
    assert_closed(parsed)
    assert parsed.status.value == "optimal"
    assert parsed.value == raw["value"] and parsed.dual_bound == raw["dual_bound"]
    assert parsed.objectives.g == raw["objectives"]["G"] and parsed.objectives.k == raw["objectives"]["K"]
    assert len(parsed.mixture) == len(raw["mixture"]) >= 1
    for item, r in zip(parsed.mixture, raw["mixture"]):
        assert item.probability == r["probability"]
        assert item.objectives.k == r["objectives"]["K"]
        assert item.option_at_x0.mode == r["option_at_x0"]["mode"]
        assert item.policy.lookups[0].option.t == r["policy"]["lookups"][0]["option"]["t"]
    assert parsed.method == raw["method"] and parsed.direction.value == "max" and parsed.maximize.value == "G"
    assert [(b.objective.value, b.op.value, b.value) for b in parsed.bounds] == [("K", "<=", 75.0)]
    assert parsed.best_achievable == []
    assert parsed.bound.kind.value == raw["bound"]["kind"] and parsed.bound.value_error == raw["bound"]["value_error"]
    info = parsed.info
    for key, value in raw["info"].items():
        if key == "bound_slack":
            assert [(s.objective.value, s.op.value, s.value, s.slack) for s in info.bound_slack] == [
                (s["objective"], s["op"], s["value"], s["slack"]) for s in value]
        elif key == "lp_objectives":
            assert info.lp_objectives.g == value["G"]
        else:
            assert getattr(info, key) == value, key
    assert parsed.policy.table[0].state["robot"] == raw["policy"]["table"][0]["state"]["robot"]
    assert parsed.randomized_states == raw["randomized_states"]


def test_infeasible_budget_is_typed(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "constrained", "ConstrainedRequest",
                       {"preset": "paper-4x4", "T": 2, "maximize": "G",
                        "bounds": [{"objective": "K", "op": "<=", "value": 60.0}]})
    assert_closed(parsed)
    assert parsed.status.value == "infeasible" and parsed.value is None and parsed.mixture == []
    (best,) = parsed.best_achievable
    assert (best.objective.value, best.op.value, best.value) == ("K", "<=", raw["best_achievable"][0]["value"])
    assert best.value > 60.0


def test_pareto_is_typed(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "pareto", "ParetoRequest",
                       {"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"], "tol": 1e-3,
                        "lookups": [PAPER_X0]})
    assert type(parsed).__name__ == "ParetoResponse"
    assert_closed(parsed)
    assert parsed.n_vertices == len(parsed.vertices) == len(raw["vertices"]) >= 2
    for v, r in zip(parsed.vertices, raw["vertices"]):
        assert v.point == r["point"] and v.weight_interval == r["weight_interval"]
        assert v.weight_region == r["weight_region"]
        assert (v.objectives.g, v.objectives.i, v.objectives.k) == tuple(r["objectives"][k] for k in "GIK")
        assert v.option_at_x0.mode == r["option_at_x0"]["mode"]
        assert v.policy.lookups[0].option.mode == r["policy"]["lookups"][0]["option"]["mode"]
    assert [(f.weight, f.vertices) for f in parsed.faces] == [(f["weight"], f["vertices"]) for f in raw["faces"]]
    assert len(parsed.faces) == len(parsed.vertices) - 1
    assert [(h.weight, h.offset) for h in parsed.outer] == [(h["weight"], h["offset"]) for h in raw["outer"]]
    assert parsed.error == raw["error"] and parsed.relative_error == raw["relative_error"]
    assert [o.value for o in parsed.objectives] == ["G", "I"]
    assert [d.value for d in parsed.directions] == ["max", "max"]
    for key, value in raw["info"].items():
        assert getattr(parsed.info, key) == value, key


def test_sustaining_bound_is_typed(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "sustaining_bound", "SustainingBoundRequest",
                       {"model": TINY, "T_max": 4})
    assert type(parsed).__name__ == "SustainingBoundResponse"
    assert_closed(parsed)
    assert (parsed.t, parsed.converged, parsed.t_max, parsed.monotone) == (raw["T"], raw["converged"], 4,
                                                                          raw["monotone"])
    assert len(parsed.values) == len(raw["values"]) >= 1
    for step, r in zip(parsed.values, raw["values"]):
        assert (step.t, step.status.value, step.objectives.weighted, step.max_increment) == (
            r["T"], r["status"], r["objectives"]["weighted"], r["max_increment"])
        assert step.timings.warm == r["timings"]["warm"] and step.option_at_x0.mode == r["option_at_x0"]["mode"]
    assert parsed.info.dp_tol == raw["info"]["dp_tol"]


def test_simulation_is_an_estimate(generated, base_url) -> None:
    parsed, raw = call(generated, base_url, "simulate", "SimulateRequest",
                       {"model": TINY, "T": 2, "episodes": 100, "seed": 3})
    assert type(parsed).__name__ == "SimulateResponse"
    assert_closed(parsed)
    assert parsed.kind == "estimate" and not hasattr(parsed, "status")
    for name in ("g", "i", "k", "weighted"):
        est = getattr(parsed.estimates, name)
        key = name.upper() if name != "weighted" else name
        assert (est.mean, est.std_err, est.ci95) == (raw["estimates"][key]["mean"], raw["estimates"][key]["std_err"],
                                                     raw["estimates"][key]["ci95"])
        assert getattr(parsed.computed, name) == raw["computed"][key]
    assert len(parsed.trace) == len(raw["trace"]) >= 1
    first = parsed.trace[0]
    assert (first.time, first.mode, first.t, first.step, first.full_sensing, first.action) == tuple(
        raw["trace"][0][k] for k in ("time", "mode", "t", "step", "full_sensing", "action"))
    assert first.state["robot"] == raw["trace"][0]["state"]["robot"]
    assert (parsed.episodes, parsed.seed, parsed.horizon) == (100, 3, raw["horizon"])
    assert parsed.info.steps_simulated == raw["info"]["steps_simulated"]


# One small query of every kind that runs as a job: (route, the generated job class, its result's class, query).
JOBS = [
    ("solve", "SolveJob", "SolveResponse", {"model": TINY, "T": 2, "lookups": [{"robot": "(0,0)", "agent1": "(2,2)"}]}),
    ("constrained", "ConstrainedJob", "ConstrainedResponse",
     {"model": TINY_EXPLICIT, "T": 2, "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 12.0}]}),
    ("pareto", "ParetoJob", "ParetoResponse", {"model": TINY_EXPLICIT, "T": 2}),
    ("sustaining-bound", "SustainingBoundJob", "SustainingBoundResponse", {"model": TINY, "T_max": 3}),
    ("simulate", "SimulateJob", "SimulateResponse", {"model": TINY, "T": 2, "episodes": 20, "seed": 1}),
    ("batch", "OtherJob", None, {"items": [{"query": "solve", "model": TINY, "T": 1}]}),
]


@pytest.mark.parametrize(("route", "job_class", "result_class", "query"), JOBS, ids=[j[1] for j in JOBS])
def test_job_result_is_typed_by_its_kind(generated, base_url, route, job_class, result_class, query) -> None:
    """GET /v1/jobs/{id} parses into the job class of its kind, whose result is the route's typed answer."""
    with httpx.Client(base_url=base_url, timeout=60) as c:
        r = c.post(f"/v1/{route}?mode=async" if route != "batch" else "/v1/batch", json=query)
    assert r.status_code == 202, r.text
    get_job = importlib.import_module(f"{PACKAGE}.api.jobs.get_job")
    client = generated.Client(base_url=base_url, timeout=httpx.Timeout(60.0))
    for _ in range(600):  # at most ~30 s
        resp = get_job.sync_detailed(job_id=r.json()["id"], client=client)
        assert resp.status_code == 200, resp.content
        if resp.parsed.status.value not in ("queued", "running"):
            break
        time.sleep(0.05)
    job = resp.parsed
    assert job.status.value == "succeeded", resp.content
    assert type(job).__name__ == job_class
    if result_class is None:  # a batch: its result stays a map
        assert job.result.additional_properties["items"][0]["status"] == "succeeded"
        return
    assert type(job.result).__name__ == result_class
    assert_closed(job.result)
    raw = json.loads(resp.content)["result"]
    assert job.result.to_dict() == raw  # every field parsed, none added


# A temporal task (SPEC §8): the 3x3 capture world, catch the agent before entering the corner (0,2).
TASK = {"kind": "temporal", "formula": "!corner U caught", "model": {**TINY, "modes": [[0], [0, 1]]},
        "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(0,2)"}]}}}
TASK_CALLS = [
    ("task_m0", "TaskM0Request", {"model": TASK}),
    ("task_weighted", "TaskWeightedRequest", {"model": TASK, "T": 2, "table_limit": 2}),
    ("task_pareto", "TaskParetoRequest", {"model": TASK, "T": 1}),
    ("task_budget", "TaskBudgetRequest", {"model": TASK, "T": 1, "budget": 40.0}),
    ("task_sustain", "TaskSustainRequest", {"model": TASK, "T_max": 2}),
    ("task_simulate", "TaskSimulateRequest", {"model": TASK, "T": 2, "episodes": 50}),
]


@pytest.mark.parametrize(("op", "request_class", "body"), TASK_CALLS, ids=[c[0] for c in TASK_CALLS])
def test_task_answers_are_typed(generated, base_url, op, request_class, body) -> None:
    """Every temporal-task answer parses into its closed class, every field read (none added)."""
    parsed, raw = call(generated, base_url, op, request_class, body)
    assert type(parsed).__name__ == request_class.replace("Request", "Response")
    assert_closed(parsed)
    assert parsed.to_dict() == raw
