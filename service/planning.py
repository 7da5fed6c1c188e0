"""What the routes call: resolve the model source, run one solver task (now or as a job), convert the answer.

The HTTP-facing half of the pipeline; the solver half is ``service.worker`` (inside the solver processes).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Any

from cachetools import LRUCache
from fastapi.responses import JSONResponse
from limits import RateLimitItem, parse_many
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter
from pydantic import BaseModel, ValidationError

from . import metrics
from .answers import Answer, Deferred, Failed, Solved, TaskError, typed_result
from .pool import PoolClosed, QueueFull, SolverPool, WorkCancelled, WorkerCrashed, WorkTimeout
from .problems import TYPE_BASE, FieldError, ProblemError
from .schemas import RESPONSE_MODELS, TINY_CAPTURE, JobStatus, ModelSource, OtherJob, Timings
from .settings import Settings
from .store import ClaimLost, IdempotencyKey, body_hash
from .store_pg import open_store
from .tasks import SleepParams, SolveParams, Task, cache_scope, params_of

log = logging.getLogger("attnplan.service")

SOURCE_FIELDS = {"model", "model_id", "preset"}
# Every solver query is deterministic (simulation is seeded), so identical queries can share one answer.
CACHEABLE_OPS = {"solve", "constrained", "pareto", "sustaining_bound", "simulate",
                 "task_m0", "task_weighted", "task_pareto", "task_budget", "task_sustain", "task_simulate"}


def _dropped(raw: Any, kept: Any, path: str = "") -> list[str]:
    """Pointers of the keys of ``raw`` that are not in ``kept`` (what the response model does not declare)."""
    if isinstance(raw, dict) and isinstance(kept, dict):
        out = [f"{path}/{k}" for k in raw if k not in kept]
        return out + [p for k in raw if k in kept for p in _dropped(raw[k], kept[k], f"{path}/{k}")]
    if isinstance(raw, list) and isinstance(kept, list):
        return [p for i, (a, b) in enumerate(zip(raw, kept)) for p in _dropped(a, b, f"{path}/{i}")]
    return []


def conform(model: type[BaseModel], body: dict[str, Any], op: str) -> dict[str, Any]:
    """A *stored* result (a job's row, possibly of an older version) validated against its closed response model:
    a key the model does not declare is dropped here, logged and counted, so an old row is still served.  A fresh
    answer never comes here: ``body_of`` validates it strictly, and a key the model does not declare is the
    solver's error, answered as one (500 ``solver-error``, a failed job), never dropped."""
    kept = model.model_validate(body, extra="ignore").model_dump(mode="json", exclude_unset=True)
    dropped = _dropped(body, kept)
    if dropped:
        log.warning("%s: solver keys not in %s dropped: %s", op, model.__name__, dropped)
        metrics.DROPPED_KEYS.labels(kind=op).inc(len(dropped))
    return kept


@dataclass(frozen=True)
class Caller:
    """Who asks: the tenant named by the bearer token ('' when anonymous) and the request's Idempotency-Key."""

    tenant: str = ""
    idempotency_key: str | None = None


@dataclass(frozen=True)
class Claim:
    """A request's idempotency key; ``held``: the request holds its pending claim (it runs; a job it makes
    completes the claim), else the key is claimed by the job's own transaction."""

    key: IdempotencyKey
    held: bool


class _NoSharedAnswer(Exception):
    """The request that others waited on ended without a response body to share."""


class PlanningService:
    """The pool of solver processes, the store, and the conversions between HTTP and solver tasks."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        url = settings.database_url.get_secret_value() if settings.database_url is not None else None
        self.store = open_store(url, settings.db_path, settings.heartbeat_s)
        self.pool = SolverPool(settings.solver_workers, settings.queue_size, {
            "cache_size": settings.planner_cache_size,
            "limits": {"max_states": settings.max_states, "max_transitions": settings.max_transitions,
                       "max_objectives": settings.max_objectives},
            "warm_presets": list(settings.warm_presets), "preload": ["cvxpy", "clarabel"],
            "threads": settings.threads, "executor": settings.executor, "ray_address": settings.ray_address,
            "hold": settings.test_hold if settings.test_hooks else None},
            max_batch=settings.solve_batch_max, affinity=settings.solver_affinity)
        self.ready = False
        self._tasks: set[asyncio.Task[Any]] = set()
        self._responses: LRUCache[str, dict[str, Any]] = LRUCache(settings.response_cache_size)
        self._inflight: dict[str, asyncio.Future[dict[str, Any]]] = {}
        # per-tenant request rates (settings.tenant_rate), counted by the limits library in moving windows
        self._rates: list[RateLimitItem] = parse_many(settings.tenant_rate) if settings.tenant_rate else []
        self._limiter = MovingWindowRateLimiter(MemoryStorage())
        self._solving: dict[str, int] = {}  # tenant -> synchronous solves in flight in this process

    # ---------------------------------------------------------------------------------- life cycle
    async def start(self) -> None:
        self.store.register()
        self.pool.start()
        self._spawn(self._heartbeat())
        self._spawn(self._become_ready())
        self._spawn(self._dispatch())

    async def stop(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        await asyncio.to_thread(self.pool.close)
        self.store.unregister()
        self.store.close()

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _heartbeat(self) -> None:
        n = 0
        while True:
            await asyncio.sleep(self.settings.heartbeat_s)
            try:
                await asyncio.to_thread(self._beat, n % 100 == 0)
            except Exception:  # noqa: BLE001 - a failed beat is retried next time
                log.exception("store heartbeat failed")
            n += 1

    def _beat(self, purge: bool) -> None:
        self.store.heartbeat()
        self.store.reap()
        if purge:
            self.store.purge(self.settings.job_retention_s)

    async def _become_ready(self) -> None:
        """Ready once a tiny model has been solved end to end in a solver process."""
        task = Task("solve", {"spec": TINY_CAPTURE, "where": "/model"},
                    SolveParams(T=1, weights=[0.5, 0.5], backend="dp", tol=1e-8))
        while not self.ready:
            try:
                answer = await self.pool.run(task, timeout=max(60.0, self.settings.solve_timeout_s))
                if answer.ok:
                    self.ready = True
                    return
                log.error("start-up solve failed: %s", answer)
            except (QueueFull, WorkTimeout, WorkerCrashed, WorkCancelled) as exc:
                log.warning("start-up solve: %r; retrying", exc)
            await asyncio.sleep(1.0)

    # ------------------------------------------------------------------------------- the sources
    def source_of(self, req: ModelSource, tenant: str = "") -> dict[str, Any]:
        """The task's model source, or a 422 naming the field.  A stored model is the tenant's own (another
        tenant's id is unknown here, answered exactly as an id that was never stored); a source that is not a
        preset carries its tenant, which keys every cache it warms (``service.tasks.cache_scope``)."""
        if req.preset is not None:
            from solver import preset_names

            if req.preset not in preset_names():
                raise ProblemError(422, "unknown-preset", "Unknown preset", f"known: {preset_names()}",
                                   [FieldError(pointer="/preset", detail=f"unknown preset {req.preset!r}")])
            return {"preset": req.preset, "where": "/preset"}
        if req.model_id is not None:
            stored = self.store.get_model(tenant, req.model_id)
            if stored is None:
                raise ProblemError(422, "unknown-model", "Unknown model id", "store it with POST /v1/models",
                                   [FieldError(pointer="/model_id", detail=f"no model {req.model_id!r}")])
            return {"spec": stored["spec"], "id": req.model_id, "where": "/model_id", "tenant": tenant}
        return {"spec": req.model, "where": "/model", "tenant": tenant}

    def _check_limits(self, params: dict[str, Any]) -> None:
        s = self.settings
        errors = []
        for key in ("T", "T_max"):
            if isinstance(params.get(key), int) and params[key] > s.max_T:
                errors.append(FieldError(pointer=f"/{key}", detail=f"{params[key]} exceeds the limit {s.max_T}"))
        if len(params.get("lookups") or []) > s.max_lookups:
            errors.append(FieldError(pointer="/lookups", detail=f"more than {s.max_lookups} states"))
        if (params.get("table_limit") or 0) > s.max_table_limit:
            errors.append(FieldError(pointer="/table_limit", detail=f"exceeds the limit {s.max_table_limit}"))
        if (params.get("episodes") or 0) > s.max_episodes:
            errors.append(FieldError(pointer="/episodes", detail=f"exceeds the limit {s.max_episodes}"))
        if len(params.get("objectives") or []) > s.max_objectives:
            errors.append(FieldError(pointer="/objectives", detail=f"more than {s.max_objectives} objectives"))
        if errors:
            raise ProblemError(422, "limit-exceeded", "Query exceeds a configured limit",
                               "; ".join(f"{e.pointer}: {e.detail}" for e in errors), errors)

    # ------------------------------------------------------------------------- tenants and keys
    def admit(self, caller: Caller) -> None:
        """Per-tenant limits: request rate (``settings.tenant_rate``: every rate holds in its moving window, counted
        by ``limits``; a refused request is not counted) and concurrent solves (synchronous ones in flight here
        plus the tenant's queued or running jobs in the store); beyond either, 429 with Retry-After."""
        full = [r for r in self._rates if not self._limiter.test(r, "tenant", caller.tenant)]
        if full:
            now = time.time()
            wait = max(self._limiter.get_window_stats(r, "tenant", caller.tenant).reset_time - now for r in full)
            metrics.TENANT_REJECTED.labels(tenant=caller.tenant, limit="rate").inc()
            raise ProblemError(429, "rate-limited", "Too many requests",
                               f"tenant {caller.tenant or 'anonymous'!r} exceeds {self.settings.tenant_rate}",
                               headers={"Retry-After": str(max(1, math.ceil(wait)))})
        for r in self._rates:
            self._limiter.hit(r, "tenant", caller.tenant)

    def _check_concurrency(self, tenant: str) -> None:
        limit = self.settings.tenant_max_solves
        if limit is None:
            return
        active = self._solving.get(tenant, 0) + self.store.count_active(tenant)
        if active >= limit:
            metrics.TENANT_REJECTED.labels(tenant=tenant, limit="solves").inc()
            raise ProblemError(429, "too-many-solves", "Too many concurrent solves",
                               f"tenant {tenant or 'anonymous'!r} has {active} solves in flight (limit {limit})",
                               headers={"Retry-After": str(self.settings.retry_after_s)})

    async def idempotent(self, caller: Caller, route: str, body: Any, run: Callable[[Claim | None], Awaitable[Any]],
                         job: bool = False) -> Any:
        """``run(claim)`` once per ``Idempotency-Key`` of the tenant on ``route``: the same key and body give the
        same job (202) or answer (replayed); the same key with another body is a 422.  The key is claimed by the
        store's unique index, never by a lookup before an insert: a request that only makes a job (``job``)
        claims it in the job's own transaction (``submit_job``); any other request holds a pending claim while it
        runs, and a concurrent request with the key waits (up to the synchronous time limit) for its answer.
        Errors are not recorded (a retry may succeed)."""
        if caller.idempotency_key is None:
            return await run(None)
        key = IdempotencyKey(caller.tenant, route, caller.idempotency_key, body_hash(route, body))
        if job:
            return await run(Claim(key, held=False))
        deadline = time.monotonic() + self.settings.solve_timeout_s
        delay = 0.02
        while True:
            seen = await asyncio.to_thread(self.store.claim_key, key)
            if seen is None:
                break  # this request holds the key
            # another request holds it: wait (reading, bounded) for its answer; if it fails, claim the key again
            while seen is not None and seen["state"] == "pending" and seen["body_hash"] == key.digest:
                if time.monotonic() + delay > deadline:  # the holder outlived the time limit
                    raise self._key_in_use()
                await asyncio.sleep(delay)
                delay = min(0.25, delay * 2)
                seen = await asyncio.to_thread(self.store.get_key, key)
            if seen is not None:
                return self.replay(key, seen)
        try:
            out = await run(Claim(key, held=True))
        except BaseException:
            await asyncio.shield(asyncio.to_thread(self.store.release_key, key))
            raise
        if isinstance(out, JSONResponse) and out.status_code == 202:
            return out  # a job: submit_job completed the claim in the job's transaction
        if isinstance(out, JSONResponse):
            status, response = out.status_code, json.loads(bytes(out.body))
        else:
            status, response = 200, out.model_dump(mode="json", exclude_unset=True)
        await asyncio.to_thread(self.store.complete_key, key, status, response)
        return out

    def _key_in_use(self) -> ProblemError:
        return ProblemError(409, "idempotency-key-in-use", "Idempotency-Key in use",
                            "a request with this key is still running; retry later",
                            [FieldError(pointer="header:Idempotency-Key", detail="in use by a request that has not "
                                        "ended")], headers={"Retry-After": str(self.settings.retry_after_s)})

    def replay(self, key: IdempotencyKey, seen: dict[str, Any]) -> JSONResponse:
        """The answer recorded for ``key`` (its job's current view, or the stored answer); a 422 when ``seen``
        was recorded for another body."""
        if seen["body_hash"] != key.digest:
            raise ProblemError(422, "idempotency-key-reused", "Idempotency-Key reused",
                               f"the key was used with another request body on {key.route}",
                               [FieldError(pointer="header:Idempotency-Key", detail="used with another body")])
        if seen["state"] == "pending":  # a synchronous request with this key is still running (e.g. a job now)
            raise self._key_in_use()
        metrics.CACHE.labels(result="idempotent-replay").inc()
        if seen["job_id"] is not None:
            job = self.store.get_job(seen["job_id"])
            if job is None:
                raise ProblemError(409, "idempotency-key-expired", "Idempotency-Key expired",
                                   "the job this key made no longer exists (finished jobs are deleted after "
                                   "ATTNPLAN_JOB_RETENTION_S); use a new key",
                                   [FieldError(pointer="header:Idempotency-Key", detail="its job was deleted")])
            view = self.job_status(job).model_dump(mode="json")
            return JSONResponse(view, status_code=202, headers={"Location": view["location"]})
        headers = {"Idempotent-Replayed": "true"}
        if isinstance(seen["response"], dict) and isinstance(seen["response"].get("location"), str):
            headers["Location"] = seen["response"]["location"]
        return JSONResponse(seen["response"], status_code=int(seen["status_code"] or 200), headers=headers)

    # --------------------------------------------------------------------------------- the calls
    async def query(self, op: str, req: ModelSource, mode: str, response_model: type[BaseModel],
                    caller: Caller | None = None) -> Any:
        """Run ``op`` for a request: at once (200), or as a job (202) when asked or when the work is large;
        once per idempotency key, within the caller's tenant limits."""
        caller = caller or Caller()
        self.admit(caller)

        async def run(claim: Claim | None) -> Any:
            self._check_concurrency(caller.tenant)
            self._solving[caller.tenant] = self._solving.get(caller.tenant, 0) + 1
            try:
                return await self._query(op, req, mode, response_model, caller.tenant, claim)
            finally:
                self._solving[caller.tenant] -= 1

        return await self.idempotent(caller, f"/v1/{op}", req.model_dump(mode="json", exclude_unset=True), run,
                                     job=mode == "async")

    async def _query(self, op: str, req: ModelSource, mode: str, response_model: type[BaseModel],
                     tenant: str, claim: Claim | None = None) -> Any:
        params = req.model_dump(exclude=SOURCE_FIELDS)
        self._check_limits(params)
        task = Task(op, self.source_of(req, tenant), params_of(op, params))
        if mode == "async":
            return self.submit_job(op, task, req.model_dump(mode="json"), tenant, claim)
        key = self._cache_key(op, task)
        if key is not None:
            if key in self._responses:
                metrics.CACHE.labels(result="response-hit").inc()
                return response_model.model_validate({**self._responses[key], "cache_hit": True})
            pending = self._inflight.get(key)
            if pending is not None:  # the same query is being solved: wait for that answer, don't queue another
                try:
                    body = await asyncio.shield(pending)
                    metrics.CACHE.labels(result="coalesced").inc()
                    return response_model.model_validate({**body, "cache_hit": True})
                except _NoSharedAnswer:
                    pass  # the first request ended without a body (a job, an error): answer this one on its own
        own: asyncio.Future[dict[str, Any]] | None = None
        if key is not None and key not in self._inflight:
            own = asyncio.get_running_loop().create_future()
            own.add_done_callback(lambda f: f.exception())  # waiters may be none: mark the outcome as seen
            self._inflight[key] = own
        try:
            answer = await self._run_now(replace(task, async_threshold=self.settings.async_threshold),
                                         self.settings.solve_timeout_s)
            if isinstance(answer, Deferred):
                return self.submit_job(op, task, req.model_dump(mode="json"), tenant, claim)
            try:
                body = self.body_of(op, answer)
            except ValidationError as exc:  # the solver's answer does not fit its model: its error, said loudly
                log.error("the %s answer does not fit its response model: %s", op, exc)
                raise ProblemError(500, "solver-error", "Solver failed", f"the solver's answer does not fit the {op} "
                                   f"response model ({exc.error_count()} errors)") from exc
            if key is not None and self._responses.maxsize > 0:  # 0: no answer is kept
                self._responses[key] = body
            if own is not None:
                own.set_result(body)
            return response_model.model_validate(body)
        finally:
            if own is not None and key is not None:
                if not own.done():
                    own.set_exception(_NoSharedAnswer())
                self._inflight.pop(key, None)

    @staticmethod
    def _cache_key(op: str, task: Task) -> str | None:
        """Responses are deterministic functions of (content-addressed model, query): cache those whose model
        is named by preset or id (an inline spec would need hashing in the request path), per tenant for a
        stored model (``service.tasks.cache_scope``: one tenant's answers never serve another)."""
        scope = cache_scope(task.source or {})
        if op not in CACHEABLE_OPS or scope is None:
            return None
        return json.dumps([op, scope, task.params.to_dict()], sort_keys=True, default=str)

    async def sleep(self, seconds: float, ignore_cancel: bool, mode: str, caller: Caller | None = None,
                    extra: dict[str, Any] | None = None) -> Any:
        """Test hook: a solver-independent task of known length (sync, or as a job), once per idempotency key."""
        caller = caller or Caller()
        params: dict[str, Any] = {"seconds": seconds, "ignore_cancel": ignore_cancel, **(extra or {})}
        task = Task("sleep", None, SleepParams.of(params))

        async def run(claim: Claim | None) -> Any:
            if mode == "async":
                return self.submit_job("sleep", task, params, caller.tenant, claim)
            return JSONResponse(self.body_of("sleep", await self.run_solved(task, self.settings.solve_timeout_s)))

        return await self.idempotent(caller, "/v1/_test/sleep", params, run, job=mode == "async")

    async def describe(self, spec: dict[str, Any]) -> tuple[str, dict[str, Any], dict[str, Any]]:
        """Validate a model in a solver process; (id, summary, canonical spec)."""
        answer = await self.run_solved(Task("describe", {"spec": spec, "where": "/model"}),
                                       self.settings.solve_timeout_s)
        return answer.meta.model_id, dict(answer.meta.summary or {}), answer.spec or spec

    async def run_solved(self, task: Task, timeout: float) -> Solved:
        """``_run_now`` of a task without an ``async_threshold`` (never deferred): its result."""
        answer = await self._run_now(task, timeout)
        if not isinstance(answer, Solved):
            raise ProblemError(500, "solver-error", "Solver failed", f"a {task.op} task was deferred")
        return answer

    async def _run_now(self, task: Task, timeout: float) -> Solved | Deferred:
        t0 = time.perf_counter()
        try:
            answer = await self._run_retrying(task, timeout)
        except QueueFull as exc:
            raise self._busy(exc) from exc
        except WorkTimeout as exc:
            metrics.SOLVES.labels(kind=task.op, backend="", outcome="timeout").inc()
            raise ProblemError(504, "timeout", "Solve timed out",
                               f"{exc}. Ask with ?mode=async for a job") from exc
        except WorkerCrashed as exc:
            raise ProblemError(503, "solver-crashed", "Solver process died",
                               f"{exc} ({self.settings.sync_retries + 1} attempts); the process was replaced, retry",
                               headers={"Retry-After": str(self.settings.retry_after_s)}) from exc
        except PoolClosed as exc:
            raise ProblemError(503, "shutting-down", "Shutting down", str(exc)) from exc
        except WorkCancelled as exc:
            raise ProblemError(409, "cancelled", "Cancelled", "the request was cancelled") from exc
        answer = replace(answer, meta=replace(answer.meta, total_s=time.perf_counter() - t0))
        self._count(task.op, answer)
        if isinstance(answer, Failed):
            raise self.problem_of(answer.error)
        return answer

    async def _run_retrying(self, task: Task, timeout: float) -> Answer:
        """``pool.run``, again (``sync_retries`` times) when the solver process died under the task: solves are
        deterministic, so a transparent retry gives the answer the first attempt would have given."""
        for attempt in range(self.settings.sync_retries + 1):
            try:
                return await self.pool.run(task, timeout)
            except WorkerCrashed:
                metrics.SOLVES.labels(kind=task.op, backend="", outcome="crash").inc()
                if attempt == self.settings.sync_retries:
                    raise
                log.warning("solver process died under a %s request; retrying (attempt %d)", task.op,
                            attempt + 2)
        raise AssertionError("unreachable")

    def _busy(self, exc: Exception) -> ProblemError:
        return ProblemError(429, "queue-full", "Too many requests", f"the solver queue is full ({exc})",
                            headers={"Retry-After": str(self.settings.retry_after_s)})

    @staticmethod
    def _count(op: str, answer: Answer) -> None:
        meta = answer.meta
        if meta.model_id:  # the planner was built or fetched
            metrics.CACHE.labels(result="hit" if meta.cache_hit else "miss").inc()
        if op == "describe":
            return
        result = answer.result if isinstance(answer, Solved) else {}
        backend = str(result.get("backend", "") if isinstance(result, dict) else getattr(result, "backend", ""))
        outcome = ("ok" if isinstance(answer, Solved) else answer.error.kind if isinstance(answer, Failed)
                   else "deferred")
        metrics.SOLVES.labels(kind=op, backend=backend, outcome=outcome).inc()
        if meta.run_s is not None:
            metrics.SOLVE_TIME.labels(kind=op).observe(float(meta.run_s))

    # --------------------------------------------------------------------------------- the jobs
    def _room(self) -> int:
        """Work items the pool takes now without refusing (idle processes plus free queue places)."""
        idle = max(0, len(self.pool.slots) - self.pool.running())
        return self.settings.queue_size + idle - self.pool.depth()

    def submit_job(self, op: str, task: Task, request: dict[str, Any], tenant: str = "",
                   claim: Claim | None = None) -> JSONResponse:
        """Store a job (with its idempotency key, in one transaction) and hand it to a solver process (429 if the
        queue is full); answer 202 with its Location.  A key another request claimed first answers that
        request's job instead (no job is made)."""
        if claim is not None and not claim.held:
            seen = self.store.get_key(claim.key)
            if seen is not None:  # the common case of a retry: answered without looking at the queue
                return self.replay(claim.key, seen)
        if self._room() <= 0:
            raise self._busy(QueueFull("no room for a job"))
        task = replace(task, job=True)  # a job (not a synchronous query) may run on a cluster (op_job_on_cluster)
        try:
            jid, seen = self.store.submit_job(op, request, task.to_dict(), tenant, self.settings.job_max_attempts,
                                              claim.key if claim else None, bool(claim and claim.held))
        except ClaimLost as exc:
            raise ProblemError(503, "idempotency-claim-lost", "Retry", f"{exc}; retry with the same key",
                               headers={"Retry-After": str(self.settings.retry_after_s)}) from exc
        if jid is None:
            assert claim is not None and seen is not None  # lost the race for the key: the winner's job
            return self.replay(claim.key, seen)
        try:
            self._run_job(jid, op, task)
        except QueueFull as exc:  # lost a race for the last place: the client never hears of this job
            self.store.delete_job(jid)
            raise self._busy(exc) from exc
        job = self.store.get_job(jid)
        assert job is not None  # just created
        body = self.job_status(job).model_dump(mode="json")
        return JSONResponse(body, status_code=202, headers={"Location": f"/v1/jobs/{jid}"})

    def _run_job(self, jid: str, op: str, task: Task) -> None:
        item = self.pool.submit(task, self.settings.job_timeout_s,
                                on_start=lambda: self.store.mark_running(jid),
                                on_progress=lambda f, m: self.store.set_progress(jid, f, m),
                                should_cancel=lambda: self.store.cancel_requested(jid))
        metrics.JOBS_ACTIVE.inc()
        self._spawn(self._finish_job(jid, op, item.future))

    async def _dispatch(self) -> None:
        """Claim free queued jobs from the store (re-queued after a crash, released by a stopped or dead
        instance, or left when this process restarted) while the pool has room."""
        while True:
            await asyncio.sleep(self.settings.dispatch_s)
            if not self.ready:
                continue
            try:
                jobs = await asyncio.to_thread(self.store.claim_queued, min(8, self._room()))
            except Exception:  # noqa: BLE001 - retried next time
                log.exception("claiming queued jobs failed")
                continue
            for job in jobs:
                if not job.get("task"):  # a job of the first schema: no task to run it from
                    await asyncio.to_thread(self.store.finish, job["id"], "failed", None, None, "not-resumable")
                    continue
                try:
                    task = Task.from_dict(job["task"])
                except (TypeError, ValueError) as exc:  # a row this version cannot read: said, never dropped
                    log.error("job %s: its stored task cannot be read: %s", job["id"], exc)
                    await asyncio.to_thread(self.store.finish, job["id"], "failed", None, None, "not-resumable")
                    continue
                try:
                    self._run_job(job["id"], job["kind"], task)
                except (QueueFull, PoolClosed):
                    await asyncio.to_thread(self.store.release_job, job["id"])

    async def _finish_job(self, jid: str, op: str, future: asyncio.Future[Answer]) -> None:
        """Record a job's outcome: succeeded, rejected (the client's input), failed{reason}, cancelled, timed_out;
        a crashed solver process re-queues the job while it has attempts left."""
        try:
            answer = await asyncio.shield(future)
            self._count(op, answer)
            body = None
            error = answer.error if isinstance(answer, Failed) else TaskError("internal", "a job was deferred")
            if isinstance(answer, Solved):
                try:
                    body = self.body_of(op, answer)
                except ValidationError as exc:  # a solver answer its response model rejects: the job fails, loudly
                    log.error("job %s: the %s answer does not fit its response model: %s", jid, op, exc)
                    error = TaskError("solver_error", "the solver's answer does not fit the "
                                      f"{op} response model ({exc.error_count()} errors)")
            if body is not None:
                await asyncio.to_thread(self.store.finish, jid, "succeeded", body)
                status = "succeeded"
            else:
                p = self.problem_of(error)
                kind = error.kind
                status, reason = {"cancelled": ("cancelled", "cancelled"), "invalid": ("rejected", "invalid"),
                                  "too_large": ("rejected", "too-large")}.get(kind, ("failed", "solver-error"))
                await asyncio.to_thread(self.store.finish, jid, status, None, self.problem_dict(p, jid), reason)
            metrics.JOBS.labels(kind=op, status=status).inc()
        except WorkCancelled:
            await asyncio.to_thread(self.store.finish, jid, "cancelled", None, None, "cancelled")
            metrics.JOBS.labels(kind=op, status="cancelled").inc()
        except WorkTimeout as exc:
            p = ProblemError(504, "timeout", "Job timed out", str(exc))
            await asyncio.to_thread(self.store.finish, jid, "timed_out", None, self.problem_dict(p, jid), "timeout")
            metrics.JOBS.labels(kind=op, status="timed_out").inc()
        except WorkerCrashed as exc:
            if await asyncio.to_thread(self.store.requeue, jid, "crashed"):
                metrics.JOBS.labels(kind=op, status="retried").inc()
            else:
                p = ProblemError(503, "crashed", "Job did not finish",
                                 f"{exc}; its attempts ({self.settings.job_max_attempts}) ran out")
                await asyncio.to_thread(self.store.finish, jid, "failed", None, self.problem_dict(p, jid), "crashed")
                metrics.JOBS.labels(kind=op, status="failed").inc()
        except PoolClosed:
            pass  # shutting down: the store releases the job for the next start (unregister)
        except asyncio.CancelledError:  # server shutdown: likewise
            raise
        finally:
            metrics.JOBS_ACTIVE.dec()

    @staticmethod
    def problem_dict(p: ProblemError, jid: str) -> dict[str, Any]:
        d: dict[str, Any] = {"type": TYPE_BASE + p.kind, "title": p.title, "status": p.status,
                             "detail": p.detail, "instance": f"/v1/jobs/{jid}"}
        if p.errors:
            d["errors"] = [e.model_dump() for e in p.errors]
        return d

    @staticmethod
    def job_view(job: dict[str, Any]) -> dict[str, Any]:
        keys = ("id", "kind", "status", "progress", "message", "reason", "cancel_requested", "attempts",
                "max_attempts", "created", "started", "finished", "result", "error")
        return {**{k: job[k] for k in keys}, "location": f"/v1/jobs/{job['id']}"}

    @classmethod
    def job_status(cls, job: dict[str, Any]) -> JobStatus:
        """A stored job as its kind's view, its result typed by the kind's response model.  Never a 500: a stored
        result that the model rejects (a row of an older version, a solver key the tests missed) is conformed as a
        fresh one would be (undeclared keys dropped, logged, counted), and if that is not enough it is served as
        stored (untyped), logged and counted: a bug for the service tests to find, not for the client."""
        view = cls.job_view(job)
        try:
            return JobStatus.model_validate(view)
        except ValidationError as exc:
            error = exc
        kind, result = job["kind"], view["result"]
        model = RESPONSE_MODELS.get(kind)
        if model is not None and isinstance(result, dict):
            try:
                return JobStatus.model_validate({**view, "result": conform(model, result, kind)})
            except ValidationError as exc:
                error = exc
        log.error("job %s: its stored %s result does not conform to its model, served untyped: %s", job["id"],
                  kind, error)
        metrics.UNTYPED_JOB_RESULTS.labels(kind=kind).inc()
        return JobStatus(OtherJob.model_validate(view))

    # ------------------------------------------------------------------------------ conversions
    @staticmethod
    def body_of(op: str, answer: Solved) -> dict[str, Any]:
        """The response body of a successful task: its typed result (``answers.typed_result``, made in the solver
        process) with the service's timings (queue, run, total) added, as JSON; an op without a response model
        (the test hook) as its map plus the model id and timings."""
        result, meta = answer.result, answer.meta
        if isinstance(result, dict):
            result = typed_result(op, result, meta)  # an op's map (strict for a planning query, as in the worker)
        if isinstance(result, BaseModel):
            timings = {**result.timings.model_dump(exclude_unset=True), **meta.timings()}  # type: ignore[attr-defined]
            return result.model_copy(update={"timings": Timings.model_validate(timings)}).model_dump(
                mode="json", exclude_unset=True)
        timings = {**dict(result.get("timings") or {}), **meta.timings()}
        return {**result, "model_id": meta.model_id, "cache_hit": meta.cache_hit, "timings": timings}

    @staticmethod
    def problem_of(error: TaskError) -> ProblemError:
        """A worker's error as a problem: the client's mistakes are 4xx with a pointer, the solver's 5xx."""
        kind = error.kind
        if error.client_error:
            where = error.where
            field = error.field
            if where.startswith("/lookups") or where == "":
                pointer = where or field or ""
            else:
                pointer = where + ("" if field in ("", "/") else field)
            title = "Model too large" if kind == "too_large" else "Invalid model or query"
            reason = error.reason
            return ProblemError(422, "model-too-large" if kind == "too_large" else "invalid-model", title,
                                f"{pointer or '/'}: {reason}", [FieldError(pointer=pointer, detail=reason)])
        if kind == "cancelled":
            return ProblemError(409, "cancelled", "Cancelled", error.reason)
        log.error("solver task failed: %s", error)
        return ProblemError(500, "solver-error", "Solver failed", error.reason)
