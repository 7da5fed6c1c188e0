"""Test hooks, mounted only with ATTNPLAN_TEST_HOOKS=1 and never in the OpenAPI document."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query

from ..deps import CallerDep, Planning
from ..problems import StrictRoute
from ..schemas import RunMode

router = APIRouter(route_class=StrictRoute, prefix="/v1/_test", include_in_schema=False)


@router.post("/sleep", status_code=200)
async def test_sleep(planning: Planning, caller: CallerDep, seconds: float = Query(1.0, ge=0, le=600),
                     ignore_cancel: bool = False, mode: RunMode = "sync", crash_marker: str | None = None,
                     journal: str | None = None, tag: str = "", batch: str | None = None) -> Any:
    """A task that sleeps in a solver process (for time-limit, queue, cancel, crash and restart tests); sleeps
    with the same ``batch`` tag coalesce into one solver task like weighted solves on one option model."""
    return await planning.sleep(seconds, ignore_cancel, mode, caller,
                                {"crash_marker": crash_marker, "journal": journal, "tag": tag, "batch": batch})
