"""The answer of a solver task: one typed message from a solver process (or a cluster's planner actor) back through
the pool to the routes, one class per kind of answer.

``Solved``: the op's result -- for the five planning queries their response model, made and validated strictly
where the answer is made, in the solver process (``typed_result``); for the other ops their JSON map -- and its
``Meta``; ``Failed``: a ``TaskError`` naming its kind and, for the client's mistakes, the request field;
``Deferred``: the work estimate of a synchronous request that is to become a job.  ``service.worker`` makes them,
``service.pool`` adds the queue and run times, ``service.planning`` and ``service.controllers`` read them.  They
travel pickled over the solver processes' pipes and Ray; nothing stores them (a job's row keeps the response body).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

from pydantic import BaseModel

from .schemas import RESPONSE_MODELS


@dataclass(frozen=True)
class Meta:
    """What the service measured and knew about a task besides its result.

    ``model_id``: the model's id once its planner was built ('' before); ``cache_hit``: the planner was cached;
    ``model_s``, ``solve_s``: seconds building or fetching the planner and answering in the solver process;
    ``queue_s``, ``run_s`` (the pool), ``total_s`` (the route): seconds waiting, in the process, in all;
    ``batch_size``: tasks sent together (one ``coalesce_key``); ``block_size``: weighted solves answered as the
    columns of one block; ``estimate``: the work estimate of a task with an ``async_threshold``; ``summary``: the
    model's summary (``CompiledMDP.summary``)."""

    model_id: str = ""
    cache_hit: bool = False
    model_s: float | None = None
    solve_s: float | None = None
    queue_s: float | None = None
    run_s: float | None = None
    total_s: float | None = None
    batch_size: int | None = None
    block_size: int | None = None
    estimate: float | None = None
    summary: dict[str, Any] | None = None

    def timings(self) -> dict[str, float]:
        """The service's stages of a response's ``timings`` (those measured)."""
        return {k: float(v) for k in ("model_s", "queue_s", "run_s", "total_s") if (v := getattr(self, k)) is not None}


@dataclass(frozen=True)
class TaskError:
    """Why a task failed.  ``kind``: ``invalid`` / ``too_large`` (the client's model or query: ``where`` is the
    request field the model came from or the query field, ``field`` the pointer inside it), ``cancelled``,
    ``solver`` (a ``PlannerError``), ``solver_error`` (an answer its response model rejects), ``internal`` (a bug:
    the last ``traceback`` lines)."""

    kind: str
    reason: str = ""
    where: str = ""
    field: str = ""
    traceback: tuple[str, ...] = ()

    @property
    def client_error(self) -> bool:
        return self.kind in ("invalid", "too_large")


@dataclass(frozen=True)
class Solved:
    """A task's result: ``result`` is the op's response model (``typed_result``: a planning query's answer, its
    model id, planner-cache flag and the solver's timings) or, for an op without one (a controller call, a
    batch, ``describe``, the test hook), its JSON map; ``PlanningService.body_of`` adds the service's timings.
    ``spec``: a ``describe`` task's canonical spec."""

    result: BaseModel | dict[str, Any]
    meta: Meta = field(default_factory=Meta)
    spec: Any = None
    ok: ClassVar[bool] = True


@dataclass(frozen=True)
class Failed:
    """A task that ended without a result (never raised: errors travel as data)."""

    error: TaskError
    meta: Meta = field(default_factory=Meta)
    ok: ClassVar[bool] = False


@dataclass(frozen=True)
class Deferred:
    """A synchronous request whose work estimate exceeds its ``async_threshold``: the route makes it a job."""

    estimate: float
    meta: Meta = field(default_factory=Meta)
    ok: ClassVar[bool] = False


Answer = Solved | Failed | Deferred


def typed_result(op: str, result: dict[str, Any], meta: Meta) -> BaseModel | dict[str, Any]:
    """The one rule of how an op's fresh JSON result becomes its answer: validated strictly against the op's closed
    response model (``schemas.RESPONSE_MODELS``) with the meta's model id, cache flag and timings (a key the
    model does not declare raises ``pydantic.ValidationError``: the solver's error, never dropped); an op without
    a response model keeps its map."""
    model = RESPONSE_MODELS.get(op)
    if model is None:
        return result
    timings = {**dict(result.get("timings") or {}), **meta.timings()}
    return model.model_validate({**result, "model_id": meta.model_id, "cache_hit": meta.cache_hit,
                                 "timings": timings})


def with_meta(answer: Answer, **changes: Any) -> Answer:
    """``answer`` with some fields of its ``Meta`` changed."""
    return replace(answer, meta=replace(answer.meta, **changes))


__all__ = ["Answer", "Deferred", "Failed", "Meta", "Solved", "TaskError", "typed_result", "with_meta"]
