"""Prometheus metrics of the service (one set per server process; solver processes report through it).

With several uvicorn workers, set ``PROMETHEUS_MULTIPROC_DIR`` to aggregate them (prometheus-client's
multiprocess mode); otherwise each process answers /metrics with its own counts.
"""

from __future__ import annotations

import os

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

REQUESTS = Counter("attnplan_http_requests_total", "HTTP requests answered", ["method", "route", "status"])
LATENCY = Histogram("attnplan_http_request_duration_seconds", "HTTP request latency", ["method", "route"],
                    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60))
SOLVES = Counter("attnplan_solves_total", "Solver tasks finished", ["kind", "backend", "outcome"])
SOLVE_TIME = Histogram("attnplan_solve_duration_seconds", "Time in the solver process per task", ["kind"],
                       buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300))
QUEUE_DEPTH = Gauge("attnplan_job_queue_depth", "Tasks waiting for a solver process", multiprocess_mode="livesum")
JOBS_ACTIVE = Gauge("attnplan_jobs_active", "Jobs queued or running in this process",
                    multiprocess_mode="livesum")
CACHE = Counter("attnplan_planner_cache_total", "Cache lookups: planners in solver processes (hit/miss), "
                "answers to repeated queries in the server (response-hit)", ["result"])
WORKER_RESTARTS = Counter("attnplan_solver_restarts_total", "Solver processes replaced", ["reason"])
DROPPED_KEYS = Counter("attnplan_response_dropped_keys_total", "Keys of a solver result that its response model "
                       "does not declare (dropped; extend the model)", ["kind"])
UNTYPED_JOB_RESULTS = Counter("attnplan_untyped_job_results_total", "Stored job results that their kind's response "
                              "model rejects even with undeclared keys dropped (served as stored)", ["kind"])
TENANT_REQUESTS = Counter("attnplan_tenant_requests_total", "Authenticated requests by tenant", ["tenant"])
TENANT_REJECTED = Counter("attnplan_tenant_rejected_total", "Requests refused by a tenant limit (429)",
                          ["tenant", "limit"])
BATCH_SIZE = Histogram("attnplan_solver_batch_size", "Work items per task sent to a solver process (coalesced "
                       "weighted solves on one option model)", buckets=(1, 2, 4, 8, 16, 32, 64))
BATCHED = Counter("attnplan_solver_batched_items_total", "Work items answered as part of a batch of two or more")
BLOCK_SOLVED = Counter("attnplan_solver_block_solved_items_total", "Weighted solves of a batch answered as a column "
                       "of one block solve (Planner.solve_many)")
JOBS = Counter("attnplan_jobs_total", "Jobs finished", ["kind", "status"])


def render() -> tuple[bytes, str]:
    """The exposition text and its content type."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
        return generate_latest(registry), CONTENT_TYPE_LATEST
    return generate_latest(), CONTENT_TYPE_LATEST
