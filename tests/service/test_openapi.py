"""openapi/openapi.json matches the app, and a bounded schemathesis run (every check, with the bearer token
configured) against a live server finds nothing: no 5xx, no response or header that breaks the document, no
accepted invalid input, no ignored auth."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

DEV_EXTRA = "needs the dev extra (pip install -e '.[dev]'): schemathesis and hypothesis fuzz the API"
pytest.importorskip("schemathesis", reason=DEV_EXTRA)
pytest.importorskip("hypothesis", reason=DEV_EXTRA)

import schemathesis  # noqa: E402
from hypothesis import HealthCheck, Phase, settings  # noqa: E402
from schemathesis.config import SchemathesisConfig  # noqa: E402

from .support import ROOT, free_port, start_uvicorn, wait_ready  # noqa: E402

SPEC_FILE = ROOT / "openapi" / "openapi.json"
TOKEN = "fuzz-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_committed_openapi_matches_the_app() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_openapi.py"), "--check"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr + "\n(regenerate with: python3 scripts/gen_openapi.py)"


def test_operation_ids_are_stable_names() -> None:
    doc = json.loads(SPEC_FILE.read_text())
    ids = {op["operationId"] for path in doc["paths"].values() for op in path.values()}
    assert {"solve", "constrained", "pareto", "sustaining_bound", "simulate", "create_model", "get_model",
            "list_presets", "get_preset", "get_job", "cancel_job", "healthz", "readyz",
            "metrics_endpoint", "create_controller", "get_controller", "step_controller", "start_episode",
            "batch", "task_m0", "task_weighted", "task_pareto", "task_budget", "task_sustain", "task_simulate"} == ids
    for path in doc["paths"].values():
        for op in path.values():
            for code, resp in op["responses"].items():
                if code.startswith(("4", "5")):
                    assert list(resp["content"]) == ["application/problem+json"], (op["operationId"], code)



def _refs(schema: dict) -> set[str]:
    """The component names a schema refers to directly (itself or through anyOf / oneOf)."""
    options = schema.get("anyOf") or schema.get("oneOf") or [schema]
    return {o["$ref"].rsplit("/", 1)[1] for o in options if "$ref" in o}


def test_job_status_types_the_result_of_every_kind() -> None:
    """JobStatus is one view per kind, selected by ``kind``, whose result is the response model of the route
    the job answers for: every planning route's 200 model is some kind's job result."""
    doc = json.loads(SPEC_FILE.read_text())
    schemas = doc["components"]["schemas"]
    views = [schemas[name] for name in _refs(schemas["JobStatus"])]
    typed = {v["properties"]["kind"]["const"]: _refs(v["properties"]["result"]) for v in views
             if "const" in v["properties"]["kind"]}
    assert typed == {"solve": {"SolveResponse"}, "constrained": {"ConstrainedResponse"},
                     "pareto": {"ParetoResponse"}, "sustaining_bound": {"SustainingBoundResponse"},
                     "simulate": {"SimulateResponse"}, "task_m0": {"TaskM0Response"},
                     "task_weighted": {"TaskWeightedResponse"}, "task_pareto": {"TaskParetoResponse"},
                     "task_budget": {"TaskBudgetResponse"}, "task_sustain": {"TaskSustainResponse"},
                     "task_simulate": {"TaskSimulateResponse"}}
    for v in views:
        assert v["properties"]["result"]["anyOf"][-1] == {"type": "null"}  # null until it succeeds
    # what the planning routes answer synchronously is exactly what their jobs hold
    planning = {op["operationId"]: _refs(op["responses"]["200"]["content"]["application/json"]["schema"])
                for path in doc["paths"].values() for op in path.values() if "planning" in op.get("tags", [])}
    assert {name for refs in planning.values() for name in refs} == {m for refs in typed.values() for m in refs}
    assert set(planning) == set(typed)
    # any other kind (a batch) has one untyped view, which excludes the typed kinds (exactly one view matches)
    (other,) = [v for v in views if "const" not in v["properties"]["kind"]]
    assert set(other["properties"]["kind"]["not"]["enum"]) == set(typed)
    # every answer that is a job refers to JobStatus, a planning route's 202 to the view of its own kind (whose
    # result is that route's 200 model)
    view_of = {name: schemas[name]["properties"]["kind"].get("const") for name in _refs(schemas["JobStatus"])}
    for path, ops in doc["paths"].items():
        for op in ops.values():
            for code, resp in op["responses"].items():
                if not code.startswith("2") or not (code == "202" or path.startswith("/v1/jobs")):
                    continue
                refs = _refs(resp["content"]["application/json"]["schema"])
                if "planning" in op.get("tags", []):
                    (name,) = refs
                    ok = _refs(schemas[name]["properties"]["result"]) == planning[op["operationId"]]
                    assert view_of.get(name) is not None and ok, (path, code, name)
                else:
                    assert refs == {"JobStatus"}, (path, code)


# Every check runs.  One is told one more thing: a model spec is an object in the document (its kind-specific
# content is validated by the solver, with a JSON pointer), so a schema-valid request may still be a 422.
CONFIG = SchemathesisConfig.from_dict({"checks": {"positive_data_acceptance": {
    "expected-statuses": ["2xx", "401", "403", "404", "409", "422", "429"]}}})
schema = schemathesis.openapi.from_dict(json.loads(SPEC_FILE.read_text()), config=CONFIG)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory):
    """A real server for the fuzzer (small limits keep each example cheap)."""
    port = free_port()
    # Small limits keep every example cheap: paper-4x4 (3,150 states) is over the state limit here, so the
    # fuzzer's preset examples are 422s and its solves run on the tiny example models only.
    proc = start_uvicorn(port, tmp_path_factory.mktemp("fuzz"), ATTNPLAN_MAX_T="3", ATTNPLAN_MAX_STATES="1000",
                         ATTNPLAN_API_TOKEN=TOKEN,
                         ATTNPLAN_SOLVER_WORKERS="2", ATTNPLAN_MAX_EPISODES="500", ATTNPLAN_SOLVE_TIMEOUT_S="60")
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=60, headers=AUTH) as c:
            wait_ready(c)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


@schema.parametrize()
@settings(max_examples=8, deadline=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck), derandomize=True)
def test_fuzz_no_5xx_and_schema_conformance(case, live) -> None:
    case.call_and_validate(base_url=live, timeout=90, headers=AUTH)  # every check schemathesis has

