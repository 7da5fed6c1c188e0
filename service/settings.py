"""Service settings: one pydantic-settings class, read from ``ATTNPLAN_*`` environment variables."""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "ATTNPLAN_"
MIN_TOKEN_CHARS = 16  # bearer tokens; the controller-token key needs 32
MIN_KEY_CHARS = 32
TENANT_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
MAKE_ONE = "python3 -c 'import secrets; print(secrets.token_urlsafe(32))'"


class Settings(BaseSettings):
    """Every knob of the planning service, with its default.

    Each field is read from the environment variable ``ATTNPLAN_<FIELD>`` (case-insensitive), e.g.
    ``ATTNPLAN_MAX_STATES=100000``.  An ``ATTNPLAN_*`` variable that names no field is an error (pydantic-settings
    itself ignores unknown prefixed variables even with ``extra="forbid"``, so the check below does it).
    """

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    # --- where the server listens (``attnplan serve`` / ``scripts/run``)
    host: str = Field(default="127.0.0.1", description="Address `attnplan serve` binds.")
    port: int = Field(default=8000, ge=0, le=65535, description="Port `attnplan serve` binds.")

    # --- auth and tenants
    api_token: SecretStr | None = Field(
        default=None, description="A bearer token of the tenant 'default'. With any token set, every route except "
        "/healthz and /readyz needs 'Authorization: Bearer <token>'.")
    api_tokens: dict[str, SecretStr] = Field(
        default_factory=dict, description="Tenants and their bearer tokens, as JSON: {\"alice\": \"<token>\", ...}. "
        "A tenant sees only its own jobs; metrics and limits are per tenant.")
    allow_anonymous: bool = Field(default=False, description="Serve without a token on a non-loopback address "
                                  "(otherwise the server refuses to start there).")
    public_docs: bool = Field(default=False, description="/docs and /openapi.json stay open when tokens are set.")
    tenant_rate: str | None = Field(default=None, description="Requests a tenant may send to the planning routes, "
                                    "as rates of the `limits` library, each counted in a moving window: "
                                    "'30/minute', '2 per 4 seconds' (a burst of 2, 0.5/s sustained), or several "
                                    "separated by ';', all of which must hold (unset: no limit).")
    tenant_max_solves: int | None = Field(default=None, ge=1, description="Concurrent solves (synchronous ones in "
                                          "flight plus queued or running jobs) per tenant (unset: no limit).")

    controller_token_key: SecretStr | None = Field(
        default=None,
        description="Key (at least 32 characters) signing the option-state tokens of stateless controller steps. "
        "Unset: a random key made once and kept in the store, shared by every server process and replica on it.")
    controller_token_ttl_s: float = Field(default=86_400.0, gt=0, le=365 * 86_400.0,
                                          description="How long a controller token is valid, in seconds.")

    # --- request and model limits
    max_body_bytes: int = Field(default=2_000_000, ge=1, description="Largest request body accepted (else 413).")
    max_states: int = Field(default=200_000, ge=1, description="Largest model, in states (else 422 at /model).")
    max_transitions: int = Field(default=50_000_000, ge=1, description="Largest model, in non-zero transitions.")
    max_T: int = Field(default=20, ge=1, description="Largest horizon T of an attention-shift query.")
    max_objectives: int = Field(default=8, ge=1, description="Most objectives in a model or a multi-objective query.")
    max_lookups: int = Field(default=1000, ge=0, description="Most states a request may list for policy lookups.")
    max_table_limit: int = Field(default=10_000, ge=0, description="Most rows of a returned policy table.")
    max_episodes: int = Field(default=100_000, ge=1, description="Most Monte-Carlo episodes of one /v1/simulate.")

    # --- execution
    threads: int | None = Field(
        default=None, ge=1, description="Threads of each solver process for the per-mode products (unset: the "
        "number of CPUs). Each solver process sets it with solver.set_threads at start-up.")
    executor: Literal["local", "ray"] = Field(
        default="local", description="Where jobs run: 'local' (in the solver process) or 'ray' (the Ray cluster "
        "at ray_address: a batch's items and the jobs of the planning routes, on a planner actor per model id, "
        "a Pareto job's rounds on the cluster's CPUs; needs attnplan[ray]).")
    ray_address: str | None = Field(default=None, description="Ray cluster address host:port for executor=ray "
                                    "(unset: RAY_ADDRESS, else a private single-machine cluster).")
    solver_workers: int = Field(default=2, ge=1, description="Solver processes per server process.")
    solve_batch_max: int = Field(default=16, ge=1, description="Most waiting weighted solves on one option model "
                                 "(same named model, T, backend, tol) a solver process takes as one task, at most "
                                 "its share of them over the processes: solved as the columns of one block "
                                 "(Planner.solve_many) where the option model answers each column bit for bit "
                                 "as alone, else one after the other; each answered as alone. 1 turns "
                                 "coalescing off. A batch never waits to fill.")
    solver_affinity: bool = Field(default=True, description="A solver process leaves a request for a model that "
                                  "another process holds warm, for at most the measured cost of a cold build.")
    solve_timeout_s: float = Field(default=60.0, gt=0, description="Time limit of a synchronous solve (else 504).")
    job_timeout_s: float = Field(default=600.0, gt=0, description="Time limit of a job (else the job fails).")
    queue_size: int = Field(default=64, ge=0, description="Work items waiting for a solver process (beyond: 429).")
    retry_after_s: int = Field(default=2, ge=1, description="Retry-After of a 429 answer, in seconds.")
    async_threshold: float = Field(
        default=2e7, gt=0, description="Estimated work (states x T x modes) above which a solve becomes a job (202).")
    planner_cache_size: int = Field(default=8, ge=1, description="Planner objects kept (LRU) in each solver process.")
    response_cache_size: int = Field(default=256, ge=0, description="Answers to identical queries on a preset or "
                                     "stored model kept (LRU) in each server process; 0 turns the cache off.")

    job_max_attempts: int = Field(default=3, ge=1, description="Attempts of a job whose solver process crashed or "
                                  "whose server died (solves are deterministic), then it fails with the last reason.")
    dispatch_s: float = Field(default=0.5, gt=0, description="How often a server claims queued jobs from the store.")
    sync_retries: int = Field(default=1, ge=0, description="Transparent retries of a synchronous request whose solver "
                              "process crashed (then 503 with Retry-After).")

    # --- storage
    data_dir: Path = Field(default=Path("var"), description="Directory of the SQLite store (jobs, models).")
    database_url: SecretStr | None = Field(
        default=None, description="postgresql://user:password@host:port/db selects the PostgreSQL store, shared "
        "by several server replicas (unset: the embedded SQLite store in data_dir).")
    job_retention_s: float = Field(default=7 * 24 * 3600.0, gt=0,
                                   description="Finished jobs older than this are deleted.")
    heartbeat_s: float = Field(default=2.0, gt=0,
                               description="How often a server process says it is alive in the store.")

    # --- tests
    test_hooks: bool = Field(default=False, description="Enable POST /v1/_test/sleep (a solver-independent slow "
                                                        "task for the service's own tests). Never in production.")
    test_hold: str | None = Field(default=None, description="With test_hooks: a file path.  A job's solver task "
                                  "waits at its first progress report until this file exists or the job is "
                                  "cancelled (at most 120 s), so a test cancels a running job at a point it "
                                  "controls. Never in production.")

    # --- start-up
    warm_presets: list[str] = Field(default=["paper-4x4"], description="Presets whose planner is built at start-up.")

    @model_validator(mode="before")
    @classmethod
    def _no_unknown_variables(cls, data: Any) -> Any:
        known = {name.upper() for name in cls.model_fields}
        unknown = sorted(k for k in os.environ if k.upper().startswith(ENV_PREFIX)
                         and k.upper()[len(ENV_PREFIX):] not in known)
        if unknown:
            raise ValueError(f"unknown environment variable(s) {', '.join(unknown)}: no such setting "
                             f"(see service/README.md); known: {', '.join(ENV_PREFIX + k for k in sorted(known))}")
        return data

    @field_validator("tenant_rate")
    @classmethod
    def _a_rate_of_limits(cls, v: str | None) -> str | None:
        if v is not None:
            from limits import parse_many

            try:
                rates = parse_many(v)
            except ValueError as exc:
                raise ValueError(f"ATTNPLAN_TENANT_RATE: {exc}; write e.g. '30/minute' or '2 per 4 seconds'") from None
            if not rates or any(r.amount < 1 for r in rates):
                raise ValueError(f"ATTNPLAN_TENANT_RATE: {v!r} allows no request; write e.g. '30/minute'")
        return v

    @field_validator("api_token")
    @classmethod
    def _token_strong_enough(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None:
            _check_secret("ATTNPLAN_API_TOKEN", v.get_secret_value(), MIN_TOKEN_CHARS)
        return v

    @field_validator("api_tokens")
    @classmethod
    def _tokens_strong_and_distinct(cls, v: dict[str, SecretStr]) -> dict[str, SecretStr]:
        seen: dict[str, str] = {}
        for tenant, token in v.items():
            if not TENANT_NAME.match(tenant):
                raise ValueError(f"ATTNPLAN_API_TOKENS: tenant name {tenant!r} must be 1-64 characters of "
                                 "A-Z a-z 0-9 _ . -")
            _check_secret(f"ATTNPLAN_API_TOKENS[{tenant!r}]", token.get_secret_value(), MIN_TOKEN_CHARS)
            if token.get_secret_value() in seen:
                raise ValueError(f"ATTNPLAN_API_TOKENS: tenants {seen[token.get_secret_value()]!r} and {tenant!r} "
                                 "have the same token (a token names one tenant)")
            seen[token.get_secret_value()] = tenant
        return v

    @field_validator("controller_token_key")
    @classmethod
    def _key_strong_enough(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None:
            _check_secret("ATTNPLAN_CONTROLLER_TOKEN_KEY", v.get_secret_value(), MIN_KEY_CHARS)
        return v

    @model_validator(mode="after")
    def _one_default_tenant(self) -> Settings:
        if self.api_token is not None and "default" in self.api_tokens:
            raise ValueError("ATTNPLAN_API_TOKEN is the token of the tenant 'default', which ATTNPLAN_API_TOKENS "
                             "names too: set one of them")
        if self.api_token is not None and self.api_token.get_secret_value() in {
                t.get_secret_value() for t in self.api_tokens.values()}:
            raise ValueError("ATTNPLAN_API_TOKEN is also the token of a tenant of ATTNPLAN_API_TOKENS")
        return self

    def tokens(self) -> dict[str, str]:
        """Tenant -> token: ``api_tokens`` plus ``api_token`` as tenant 'default'."""
        out = {name: t.get_secret_value() for name, t in self.api_tokens.items()}
        if self.api_token is not None:
            out.setdefault("default", self.api_token.get_secret_value())
        return out

    @property
    def db_path(self) -> Path:
        return self.data_dir / "attnplan.sqlite3"


def _check_secret(name: str, value: str, min_chars: int) -> None:
    """Refuse a secret that would protect nothing: empty, blank or short (an empty token used to switch auth off)."""
    if not value.strip():
        raise ValueError(f"{name} is empty: that would protect nothing. Unset it, or set a random secret of at "
                         f"least {min_chars} characters, e.g. {MAKE_ONE}")
    if value != value.strip():
        raise ValueError(f"{name} starts or ends with white space (a quoting mistake?)")
    if len(value) < min_chars:
        raise ValueError(f"{name} has {len(value)} characters; at least {min_chars} are needed (a random "
                         f"secret, e.g. {MAKE_ONE})")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (read once from the environment)."""
    return Settings()
