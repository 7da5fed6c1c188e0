"""The solver task: one typed message from the routes through the pool to a solver process (and to a cluster's
planner actor), and the one set of rules over it — which model it names (``model_key``, its cache scope) and
which tasks may share one solver task (``coalesce_key``).

A task's ``params`` are one typed class per op (``PARAMS``: ``SolveParams``, ``ConstrainedParams``, ...), the
query's fields as its request model validated them; a mapping given to ``Task`` is read into its op's class, and a
key that class does not declare (or a required one missing) is an error naming it.

The store keeps a job's task to run it again after a crash: its dict form (``to_dict``, ``from_dict``: the params
as the same flat mapping as before they were typed), where a key this version does not know is an error, never
dropped.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

from solver.common.params import param


# ------------------------------------------------------------------------------------------ parameters
@dataclass(frozen=True, kw_only=True)
class Params:
    """The parameters of one op (a subclass per op, ``PARAMS``); ``op`` names it."""

    op: ClassVar[str] = ""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def of(cls, data: Mapping[str, Any]) -> Params:
        """The params of a mapping (a request's fields, a stored task's): every key declared, every required one
        given."""
        unknown = sorted(set(data) - set(cls.names()))
        if unknown:
            raise ValueError(f"{cls.op} task parameters this version does not know: {unknown}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(f"{cls.op} task parameters: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, kw_only=True)
class PolicyParams(Params):
    """How much of a policy an answer shows (``schemas.PolicyQuery``)."""

    lookups: list[dict[str, Any]] = field(default_factory=list)
    table_limit: int = 0


@dataclass(frozen=True, kw_only=True)
class SolveParams(PolicyParams):
    op: ClassVar[str] = "solve"
    T: int
    weights: list[float]
    backend: str
    tol: float


@dataclass(frozen=True, kw_only=True)
class ConstrainedParams(PolicyParams):
    op: ClassVar[str] = "constrained"
    T: int
    maximize: str
    bounds: list[dict[str, Any]]  # {"objective", "op", "value"} (schemas.BoundConstraint)
    method: str
    tol: float


@dataclass(frozen=True, kw_only=True)
class ParetoParams(PolicyParams):
    op: ClassVar[str] = "pareto"
    T: int
    objectives: list[str]
    tol: float


@dataclass(frozen=True, kw_only=True)
class SustainParams(Params):
    op: ClassVar[str] = "sustaining_bound"
    T_max: int
    tol: float
    weights: list[float]


@dataclass(frozen=True, kw_only=True)
class SimulateParams(Params):
    op: ClassVar[str] = "simulate"
    T: int
    weights: list[float]
    episodes: int
    seed: int
    online: dict[str, Any] | None = None  # episodes of the online planner (schemas.OnlineQuery)


@dataclass(frozen=True, kw_only=True)
class TaskM0Params(Params):
    op: ClassVar[str] = "task_m0"
    objective: str
    tol: float


@dataclass(frozen=True, kw_only=True)
class TaskWeightedParams(PolicyParams):
    op: ClassVar[str] = "task_weighted"
    T: int
    weights: list[float]
    tol: float


@dataclass(frozen=True, kw_only=True)
class TaskParetoParams(PolicyParams):
    op: ClassVar[str] = "task_pareto"
    T: int
    tol: float


@dataclass(frozen=True, kw_only=True)
class TaskBudgetParams(PolicyParams):
    op: ClassVar[str] = "task_budget"
    T: int
    budget: float
    tol: float


@dataclass(frozen=True, kw_only=True)
class TaskSustainParams(Params):
    op: ClassVar[str] = "task_sustain"
    weights: list[float]
    T_max: int
    increment: float


@dataclass(frozen=True, kw_only=True)
class TaskSimulateParams(Params):
    op: ClassVar[str] = "task_simulate"
    T: int
    weights: list[float]
    tol: float
    episodes: int
    seed: int
    horizon: int = param("task", "horizon").default  # a job stored before the field had the table's default


@dataclass(frozen=True, kw_only=True)
class DescribeParams(Params):
    op: ClassVar[str] = "describe"


@dataclass(frozen=True, kw_only=True)
class ControllerParams(Params):
    """A controller's definition (``T``, ``weights`` or ``budget``, ``randomization``, ``seed``, ``online``,
    ``task``) and one call (``action`` ``create`` / ``start`` / ``step`` with ``episode``, ``state``,
    ``observation``, ``u``)."""

    op: ClassVar[str] = "controller"
    T: int
    weights: list[float] | None = None
    budget: dict[str, Any] | None = None
    randomization: str
    seed: int
    online: dict[str, Any] | None = None  # the online planner's parameters (schemas.OnlineQuery)
    action: str = "step"
    episode: int | None = None
    state: dict[str, Any] | None = None
    observation: dict[str, Any] | None = None
    u: float | None = None
    task: dict[str, Any] | None = None  # a temporal task's query (controllers.TaskControllerQuery)


@dataclass(frozen=True, kw_only=True)
class BatchParams(Params):
    """The items of a batch job, each ``{"query", "spec", "params", "id"}`` (``routes/batch.py``)."""

    op: ClassVar[str] = "batch"
    items: list[dict[str, Any]]


@dataclass(frozen=True, kw_only=True)
class SleepParams(Params):
    """The test hook's sleep (``worker.op_sleep``)."""

    op: ClassVar[str] = "sleep"
    seconds: float = 1.0
    ignore_cancel: bool = False
    crash_marker: str | None = None
    journal: str | None = None
    tag: str = ""
    batch: str | None = None


PARAMS: dict[str, type[Params]] = {cls.op: cls for cls in (
    SolveParams, ConstrainedParams, ParetoParams, SustainParams, SimulateParams, DescribeParams, ControllerParams,
    BatchParams, SleepParams, TaskM0Params, TaskWeightedParams, TaskParetoParams, TaskBudgetParams, TaskSustainParams,
    TaskSimulateParams)}


def params_of(op: str, data: Mapping[str, Any] | Params) -> Params:
    """``op``'s params from a mapping (or the params themselves, checked to be ``op``'s)."""
    cls = PARAMS.get(op)
    if cls is None:
        raise ValueError(f"unknown task op {op!r}")
    if isinstance(data, Params):
        if not isinstance(data, cls):
            raise ValueError(f"{type(data).__name__} are not the parameters of a {op} task")
        return data
    return cls.of(data)


# ------------------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class Task:
    """One unit of solver work.

    ``op``: the solver op (``solve``, ``constrained``, ``pareto``, ``sustaining_bound``, ``simulate``, the
    temporal task's ``task_*``, ``describe``, ``controller``, ``batch``; ``sleep`` is the test hook).
    ``source``: the model, ``{"preset"}`` or ``{"spec", "id"?}``, with ``where`` (the request field it came from,
    the prefix of its errors' pointers) and ``tenant`` (whose caches it warms); ``None`` for a task without a
    model.  ``params``: the query's parameters, validated at the boundary, as the op's class (``PARAMS``).
    ``job``: run as a job (it may go to a cluster).
    ``async_threshold``: a synchronous request's work estimate above which the solver process answers
    ``deferred`` (the route then makes it a job)."""

    op: str
    source: dict[str, Any] | None = None
    params: Params = None  # type: ignore[assignment]  # none given: the op's defaults (``__post_init__``)
    job: bool = False
    async_threshold: float | None = None

    def __post_init__(self) -> None:
        # the op's class, checked; a mapping (a stored row, a test's literal) is read into it (``params_of``)
        object.__setattr__(self, "params", params_of(self.op, {} if self.params is None else self.params))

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
    if isinstance(params, SleepParams):
        return None if params.batch is None else json.dumps(["sleep", params.batch])
    if not isinstance(params, SolveParams):
        return None
    model = model_key(task)
    if model is None:
        return None
    return json.dumps([model, *(getattr(params, k) for k in SHARED_SOLVE_PARAMS)], default=str)


__all__ = ["PARAMS", "SHARED_SOLVE_PARAMS", "BatchParams", "ConstrainedParams", "ControllerParams", "DescribeParams",
           "ParetoParams", "Params", "PolicyParams", "SimulateParams", "SleepParams", "SolveParams", "SustainParams",
           "Task", "TaskBudgetParams", "TaskM0Params", "TaskParetoParams", "TaskSimulateParams", "TaskSustainParams",
           "TaskWeightedParams", "cache_scope", "coalesce_key", "model_key"]
