"""The solver task: one typed message from the routes through the pool to a solver process (and to a cluster's
planner actor), and the one set of rules over it — which model it names (``model_key``, its cache scope) and
which tasks may share one solver task (``coalesce_key``).

The store keeps a job's task to run it again after a crash: its dict form (``to_dict``, ``from_dict``), where a
key this version does not know is an error, never dropped.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any


@dataclass(frozen=True)
class Task:
    """One unit of solver work.

    ``op``: the solver op (``solve``, ``constrained``, ``pareto``, ``sustaining_bound``, ``simulate``,
    ``describe``, ``controller``, ``batch``; ``sleep`` is the test hook).  ``source``: the model, ``{"preset"}``
    or ``{"spec", "id"?}``, with ``where`` (the request field it came from, the prefix of its errors' pointers)
    and ``tenant`` (whose caches it warms); ``None`` for a task without a model.  ``params``: the query's
    parameters, validated at the boundary.  ``job``: run as a job (it may go to a cluster).
    ``async_threshold``: a synchronous request's work estimate above which the solver process answers
    ``deferred`` (the route then makes it a job)."""

    op: str
    source: dict[str, Any] | None = None
    params: dict[str, Any] = field(default_factory=dict)
    job: bool = False
    async_threshold: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The form the store keeps (JSON)."""
        out = asdict(self)
        return {k: v for k, v in out.items() if not (k in ("job", "async_threshold") and not v)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Task:
        """A stored task (``to_dict``'s form, or an older version's, which had the same keys)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"a stored task with keys this version does not know: {unknown}")
        return cls(**data)


def cache_scope(source: dict[str, Any], mid: str | None = None) -> str | None:
    """The key of everything a model source warms (planners, option models, answers, affinity, coalescing, a
    cluster's planner actor): a preset is public and shared (``preset:<name>``); any other model is its tenant's
    (``model:<tenant>/<id>``), so two tenants that send the same spec share no cache and neither can see, from a
    ``cache_hit`` or a warm answer's speed, that the other used it.  ``mid``: the model id when known (an inline
    spec has none until hashed in the solver process); None without either."""
    if source.get("preset") is not None:
        return f"preset:{source['preset']}"
    mid = mid or source.get("id")
    if mid is None:
        return None
    return f"model:{source.get('tenant', '')}/{mid}"


def model_key(task: Task) -> str | None:
    """The named model a task's planner is built from (a preset or a stored model's id, in its tenant's scope);
    None for an inline spec (naming it would mean hashing it in the server's request path) or a task without a
    model."""
    return cache_scope(task.source or {})


SHARED_SOLVE_PARAMS = ("T", "backend", "tol")


def coalesce_key(task: Task) -> str | None:
    """The one rule of which tasks may share one solver task: weighted solves of the same named model with the same
    ``T``, backend and tolerance ask one option model ``M_T`` for different weights (``worker.run_tasks``).  Tasks
    with equal keys may be handed to a solver process as one batch; None: the task runs alone.  Everything else
    in a task (weights, lookups, table, time limit) stays its own.

    The test hook's sleep (``ATTNPLAN_TEST_HOOKS``) stands in for a solve of known length: sleeps with the same
    ``batch`` tag coalesce too (run one after the other), so the pool's per-item rules are tested without
    depending on the solver's speed."""
    params = task.params
    if task.op == "sleep":
        return None if params.get("batch") is None else json.dumps(["sleep", params["batch"]])
    if task.op != "solve":
        return None
    model = model_key(task)
    if model is None:
        return None
    return json.dumps([model, *(params.get(k) for k in SHARED_SOLVE_PARAMS)], default=str)


__all__ = ["SHARED_SOLVE_PARAMS", "Task", "cache_scope", "coalesce_key", "model_key"]
