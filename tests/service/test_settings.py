"""Settings own every knob: an unknown ATTNPLAN_* variable is an error naming it; ATTNPLAN_THREADS reaches the
solver processes."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.settings import Settings

from .support import TINY, service_client


def test_misspelt_variable_is_an_error_naming_it(monkeypatch) -> None:
    monkeypatch.setenv("ATTNPLAN_MAX_STATEZ", "10")
    with pytest.raises(ValidationError, match="ATTNPLAN_MAX_STATEZ"):
        Settings()


def test_variables_are_read(monkeypatch) -> None:
    monkeypatch.setenv("ATTNPLAN_MAX_STATES", "123")
    monkeypatch.setenv("attnplan_threads", "3")
    s = Settings()
    assert s.max_states == 123 and s.threads == 3


def test_the_tenant_rate_is_a_rate_of_limits(monkeypatch) -> None:
    """``ATTNPLAN_TENANT_RATE`` takes the limits library's rate strings; anything else is refused naming the
    variable, and the settings it replaced (a per-second rate and a burst) are unknown variables now, refused too
    (a deployment that still sets them is told, never left without its limit)."""
    assert Settings(tenant_rate="2 per 4 seconds").tenant_rate == "2 per 4 seconds"
    assert Settings(tenant_rate="30/minute; 1000/day").tenant_rate == "30/minute; 1000/day"
    for bad in ("0.5/s", "lots", "0/minute", ""):
        with pytest.raises(ValidationError, match="ATTNPLAN_TENANT_RATE"):
            Settings(tenant_rate=bad)
    monkeypatch.setenv("ATTNPLAN_TENANT_RATE_PER_S", "0.5")
    with pytest.raises(ValidationError, match="ATTNPLAN_TENANT_RATE_PER_S"):
        Settings()


def test_unknown_keyword_is_an_error() -> None:
    with pytest.raises(ValidationError, match="colour"):
        Settings(colour="red")  # type: ignore[call-arg]


def test_threads_reach_the_solver_processes(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("ATTNPLAN_THREADS", raising=False)
    with service_client(tmp_path, solver_workers=1, threads=1) as c:
        assert c.get("/readyz").json()["solver_threads"] == [1]
        assert c.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


def test_every_setting_is_documented() -> None:
    from .support import ROOT

    text = (ROOT / "service" / "README.md").read_text()
    missing = [f"ATTNPLAN_{name.upper()}" for name in Settings.model_fields
               if f"`ATTNPLAN_{name.upper()}`" not in text]
    assert not missing, f"not in service/README.md: {missing}"
