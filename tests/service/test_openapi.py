"""openapi/openapi.json matches the app, and a bounded schemathesis run against a live server finds no 5xx
and no response that breaks the schema."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    status_code_conformance,
)
from schemathesis.specs.openapi.checks import response_schema_conformance

from .support import ROOT, free_port, start_uvicorn, wait_ready

SPEC_FILE = ROOT / "openapi" / "openapi.json"


def test_committed_openapi_matches_the_app() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_openapi.py"), "--check"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr + "\n(regenerate with: python3 scripts/gen_openapi.py)"


def test_operation_ids_are_stable_names() -> None:
    doc = json.loads(SPEC_FILE.read_text())
    ids = {op["operationId"] for path in doc["paths"].values() for op in path.values()}
    assert {"solve", "constrained", "pareto", "sustaining_bound", "simulate", "create_model", "get_model",
            "list_presets", "get_preset", "get_job", "cancel_job", "healthz", "readyz",
            "metrics_endpoint"} == ids
    for path in doc["paths"].values():
        for op in path.values():
            for code, resp in op["responses"].items():
                if code.startswith(("4", "5")):
                    assert list(resp["content"]) == ["application/problem+json"], (op["operationId"], code)


schema = schemathesis.openapi.from_dict(json.loads(SPEC_FILE.read_text()))


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory):
    """A real server for the fuzzer (small limits keep each example cheap)."""
    port = free_port()
    # Small limits keep every example cheap: paper-4x4 (3,150 states) is over the state limit here, so the
    # fuzzer's preset examples are 422s and its solves run on the tiny example models only.
    proc = start_uvicorn(port, tmp_path_factory.mktemp("fuzz"), ATTNPLAN_MAX_T="3", ATTNPLAN_MAX_STATES="1000",
                         ATTNPLAN_SOLVER_WORKERS="2", ATTNPLAN_MAX_EPISODES="500", ATTNPLAN_SOLVE_TIMEOUT_S="60")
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


@schema.parametrize()
@settings(max_examples=8, deadline=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck), derandomize=True)
def test_fuzz_no_5xx_and_schema_conformance(case, live) -> None:
    case.call_and_validate(base_url=live, timeout=90, checks=[
        not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
        response_schema_conformance])

