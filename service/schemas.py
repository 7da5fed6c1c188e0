"""Pydantic models of the HTTP boundary, named for their role (requests reject unknown fields)."""

from __future__ import annotations

import operator
from functools import reduce
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    GetJsonSchemaHandler,
    RootModel,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    Tag,
    create_model,
    field_serializer,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue, SkipJsonSchema
from pydantic_core import CoreSchema

from solver.common.params import TOL_MIN as TOL_MIN  # the service's floor of a tolerance, read here by tests
from solver.common.params import param

from .problems import FieldError, Problem, ProblemError

TINY_CAPTURE: dict[str, Any] = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                                "agents": [[2, 2]]}
PAPER_X0: dict[str, Any] = {"robot": "(1,0)", "agent1": "(3,2)", "agent2": "(0,3)"}

# Work a request may ask for is bounded by its fields, checked before any work: every query parameter's default,
# range and meaning come from the solver's one table (``solver.common.params``: a relative tolerance below
# TOL_MIN cannot be certified in double precision, so a solve would only run into its time limit), and a weight
# is 0 or within [WEIGHT_MIN, WEIGHT_MAX] (a subnormal weight slows every product it enters; two huge ones
# overflow their normalisation).  The schema says the same (``not`` the open interval (0, WEIGHT_MIN)).
WEIGHT_MIN, WEIGHT_MAX = 1e-12, 1e12


def query_field(query: str, name: str, **extra: Any) -> Any:
    """The request field of a query parameter: default, bounds (the library's and the service's) and meaning
    from ``solver.common.params``."""
    p = param(query, name)
    default = list(p.default) if isinstance(p.default, tuple) else p.default
    kwargs: dict[str, Any] = {"default": default, "description": p.meaning, **p.bounds(service=True), **extra}
    return Field(**kwargs)


def _weight_floor(w: float) -> float:
    if 0 < w < WEIGHT_MIN:
        raise ValueError(f"a weight is 0 or at least {WEIGHT_MIN:g}, got {w!r}")
    return w


Weight = Annotated[float, Field(ge=0, le=WEIGHT_MAX, allow_inf_nan=False,
                                json_schema_extra={"not": {"exclusiveMinimum": 0, "exclusiveMaximum": WEIGHT_MIN}}),
                   AfterValidator(_weight_floor)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
ObjectiveName = Literal["G", "I", "K"]
StateValues = dict[str, str | int]
RunMode = Literal["sync", "async"]


def _not_null(v: Any) -> Any:
    if v is None:
        raise ValueError("must not be null (leave the field out for its default)")
    return v


T_ = TypeVar("T_")
# The one rule of optional request fields whose schema does not allow null: None is only the default of a field
# left out; an explicit null is refused at the field's pointer (the schema and the code agree).
Omittable = Annotated[T_ | SkipJsonSchema[None], BeforeValidator(_not_null)]


class _Request(BaseModel):
    # strict: no coercion of booleans or strings into numbers ("T": true and "T": "4" are 422s)
    model_config = ConfigDict(extra="forbid", strict=True, protected_namespaces=())


def _text_problems(value: Any, pointer: str) -> list[FieldError]:
    """Strings (keys included) that are not valid Unicode text: a lone UTF-16 surrogate (JSON "\\ud800") has no
    UTF-8 form, so it could be neither stored nor answered."""
    out: list[FieldError] = []
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError as exc:
            out.append(FieldError(pointer=pointer or "/", detail=f"not valid Unicode text ({exc.reason} at "
                                                                  f"character {exc.start})"))
    elif isinstance(value, dict):
        for k, v in value.items():
            key = str(k).replace("~", "~0").replace("/", "~1")
            out += _text_problems(k, f"{pointer}/{key}") or _text_problems(v, f"{pointer}/{key}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _text_problems(v, f"{pointer}/{i}")
    return out


class _Body(_Request):
    """A whole request body: its text is checked before any field (a 422 naming the pointer, never a 500)."""

    @model_validator(mode="before")
    @classmethod
    def _valid_text(cls, data: Any) -> Any:
        errors = _text_problems(data, "")
        if errors:
            raise ProblemError(422, "invalid-text", "Invalid text in the request",
                               "; ".join(f"{e.pointer}: {e.detail}" for e in errors[:5]), errors[:20])
        return data


class _Response(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())


# ------------------------------------------------------------------------------------------- models
SOURCES = ("model", "model_id", "preset")


class ModelSource(_Body):
    """Exactly one of ``model`` (inline spec), ``model_id`` (stored with POST /v1/models) or ``preset``."""

    # None is the "not given" default only: an explicit null is refused (the schema says object / string).
    model: Omittable[dict[str, Any]] = Field(
        default=None, description="A model spec: {'kind': 'capture' | 'explicit' | 'factored', ...}.",
        examples=[TINY_CAPTURE])
    model_id: Omittable[Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$")]] \
        = Field(default=None, description="Id returned by POST /v1/models.")
    preset: Omittable[Annotated[str, Field(min_length=1, max_length=64)]] = Field(
        default=None, description="Name of a built-in model.", examples=["paper-4x4"])

    @model_validator(mode="after")
    def _exactly_one(self) -> ModelSource:
        given = [k for k in SOURCES if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of model, model_id, preset (got {given or 'none'})")
        return self

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        schema = handler(core_schema)
        schema = handler.resolve_ref_schema(schema)
        # Exactly one source, in the document too.  Wrapped in allOf: the same rule for a validator, while a
        # client generator (openapi-python-client) still makes a typed class of the properties.
        schema["allOf"] = [{"oneOf": [{"required": [k]} for k in SOURCES]}]
        return schema


class PolicyQuery(_Request):
    """How much of the policy to return, on the user's variable values."""

    lookups: list[StateValues] = Field(
        default_factory=list, description="States (variable -> value) whose chosen option to report.",
        examples=[[PAPER_X0]])
    table_limit: int = Field(default=0, ge=0, le=1_000_000,
                             description="Return the policy table, at most this many rows (0: no table).")


class SolveRequest(ModelSource, PolicyQuery):
    """A weighted attention-shift solve (SPEC §4)."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3], "lookups": [PAPER_X0]},
        {"model": TINY_CAPTURE, "T": 2, "weights": [0.5, 0.5], "table_limit": 5}]})

    T: int = query_field("solve", "T")
    weights: list[Weight] = query_field("solve", "weights", min_length=2, max_length=2)
    backend: Literal["auto", "dp", "lp"] = query_field("solve", "backend")
    tol: float = query_field("solve", "tol")


class BoundConstraint(_Request):
    """One bound of a constrained query, e.g. K <= 20."""

    objective: ObjectiveName
    op: Literal["<=", ">="]
    value: Finite


class ConstrainedRequest(ModelSource, PolicyQuery):
    """Maximise one objective subject to bounds on the others (SPEC §5)."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"preset": "paper-4x4", "T": 4, "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 70}]}]})

    T: int = query_field("constrained", "T")
    maximize: ObjectiveName = query_field("constrained", "maximize")
    bounds: list[BoundConstraint] = Field(default_factory=list, max_length=16)
    method: Literal["auto", "lp", "colgen"] = query_field("constrained", "method")
    tol: float = query_field("constrained", "tol")


class ParetoRequest(ModelSource, PolicyQuery):
    """All vertices of the Pareto boundary of the achievable objective set (SPEC §5)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": "paper-4x4", "T": 2,
                                                               "objectives": ["G", "I"]}]})

    T: int = query_field("pareto", "T")
    objectives: list[ObjectiveName] = query_field("pareto", "objectives", min_length=2, max_length=3)
    tol: float = query_field("pareto", "tol")


class SustainingBoundRequest(ModelSource):
    """Smallest T after which more sustaining does not pay (SPEC §5)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": "paper-4x4", "T_max": 8}]})

    T_max: int = query_field("sustaining_bound", "T_max")
    tol: float = query_field("sustaining_bound", "tol")
    weights: list[Weight] = query_field("sustaining_bound", "weights", min_length=2, max_length=2)


class OnlineQuery(_Request):
    """The online planner's parameters (SPEC §10; ``solver.common.params``' ``online`` entries): a controller or a
    simulation then plans each decision from the observed state (``solver.queries.online.OnlinePlanner``) in the
    model kept factored, so the model may be far beyond what the offline queries enumerate."""

    simulations: int = query_field("online", "simulations")
    time_limit: Omittable[Annotated[float, Field(allow_inf_nan=False)]] = query_field("online", "time_limit")
    depth: Omittable[int] = query_field("online", "depth")
    batch: int = query_field("online", "batch")
    race: float = query_field("online", "race", allow_inf_nan=False)
    levels: int = query_field("online", "levels")
    width: int = query_field("online", "width")
    full_observation: bool = query_field("online", "full_observation")


class SimulateRequest(ModelSource):
    """Monte-Carlo estimates of the objectives of the weighted policy, with 95% intervals."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": "paper-4x4", "T": 4, "episodes": 200}]})

    T: int = query_field("simulate", "T")
    weights: list[Weight] = query_field("simulate", "weights", min_length=2, max_length=2)
    episodes: int = query_field("simulate", "episodes")
    seed: int = query_field("simulate", "seed")
    online: Omittable[OnlineQuery] = Field(default=None, description="Episodes of the online planner instead of the "
                                           "weighted optimum (a model with a DBN, any size; seed then also seeds "
                                           "the planner's draws).")


class ModelCreateRequest(_Body):
    """A model spec to validate and store."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"model": TINY_CAPTURE}]})

    model: dict[str, Any] = Field(description="A model spec: {'kind': 'capture' | 'explicit' | 'factored', ...}.")


# ---------------------------------------------------------------------------------------- responses
# Every planning response is typed to the leaf and closed (``extra="forbid"``: additionalProperties false), so a
# client generated from openapi/openapi.json reads every field through typed attributes.  The only open maps are
# those keyed by the user's own names (a state: variable -> value).
SolverStatus = Literal["optimal", "optimal_inaccurate", "infeasible", "unbounded", "max_iterations", "time_limit",
                       "solver_error"]
BoundKind = Literal["bellman-residual", "lp-gap", "lagrangian", "none"]
OptFloat = float | None  # the solver reports NaN / inf (not JSON) as null


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())


class ChosenOption(_Closed):
    """The option (mode, t): follow the mode's sub-policy for t steps, then observe everything."""

    mode: str
    t: int


class TerminalOption(_Closed):
    """A terminal state: nothing to choose."""

    terminal: Literal[True]


class UnreachedOption(_Closed):
    """A state the randomized policy never reaches (its occupancy is zero)."""

    unreached: Literal[True]


class WeightedOption(_Closed):
    mode: str
    t: int
    probability: float


class RandomizedOption(_Closed):
    """Several options with their probabilities (a randomized policy)."""

    randomized: list[WeightedOption]


Option = ChosenOption | RandomizedOption | TerminalOption | UnreachedOption


class PolicyLookup(_Closed):
    state: StateValues
    option: Option


class PolicyTableRow(_Closed):
    """One decision state and its option, flattened as the solver's ``policy.table()`` rows."""

    state: StateValues
    mode: str | None = None
    t: int | None = None
    terminal: bool | None = None
    unreached: bool | None = None
    randomized: list[WeightedOption] | None = None


class PolicyView(_Closed):
    """The policy on the user's variable values."""

    option_at_x0: Option | None = Field(default=None, description="Option chosen at the initial state.")
    lookups: list[PolicyLookup] = Field(default_factory=list)
    table: list[PolicyTableRow] | None = Field(default=None, description="Decision states in flat-state order.")
    table_truncated: bool = False


class Objectives(_Closed):
    """G (task reward), I (sensor-deactivating reward), K (information cost paid) at the initial distribution."""

    G: OptFloat
    I: OptFloat  # noqa: E741 - the paper's name
    K: OptFloat


class WeightedObjectives(Objectives):
    weighted: OptFloat = Field(description="w_G G + w_I I (normalised weights).")


class BaselineValue(_Closed):
    """Task value of the full-observation baseline M_0."""

    G: OptFloat


class Residuals(_Closed):
    """The raw numbers a bound was derived from (which ones depends on the backend and the query)."""

    bellman_residual: OptFloat = None
    value_iteration_sweeps: OptFloat = None
    policy_iterations: OptFloat = None
    bellman_residual_of_policy: OptFloat = None
    evaluation_error: OptFloat = None
    objective_error: OptFloat = None
    primal_residual: OptFloat = None
    dual_residual: OptFloat = None
    gap: OptFloat = None
    lp_gap: OptFloat = None
    colgen_gap: OptFloat = None


class Bound(_Closed):
    """What accuracy is certified: ``value_error`` bounds the distance to the optimum (null: none certified)."""

    kind: BoundKind
    value_error: OptFloat
    residuals: Residuals


class Timings(_Closed):
    """Seconds per stage: the solver's (when it ran) and the service's (model, queue, run, total)."""

    model_s: OptFloat = Field(default=None, description="Building or fetching the model's planner.")
    queue_s: OptFloat = Field(default=None, description="Waiting for a solver process.")
    run_s: OptFloat = Field(default=None, description="In the solver process.")
    total_s: OptFloat = Field(default=None, description="The whole request, as seen by the server.")
    subpolicies: OptFloat = None
    option_model: OptFloat = None
    solve: OptFloat = None
    total: OptFloat = None
    solve_time: OptFloat = None
    time_per_vertex: OptFloat = None
    time_per_solve: OptFloat = None
    dp_time: OptFloat = None
    evaluation_time: OptFloat = None
    lp_time: OptFloat = None


class _Answer(_Closed):
    model_id: str = Field(description="Id of the model (hash of its canonical spec).")
    timings: Timings = Field(default_factory=Timings)
    cache_hit: bool = Field(False, description="Served from a cache: the model's planner was already built, or this "
                            "identical query was answered before (then the timings are those of the first answer).")


class _Solved(_Answer):
    status: SolverStatus = Field(description="What the solver certified (optimal: within the asked tolerance).")


class OptionUsage(_Closed):
    mode: str
    t: int
    decision_states: int = Field(description="How many decision states choose this option.")


class SolveResponse(_Solved):
    """Objectives, policy, backend, accuracy bound and timings of a weighted solve."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "model_id": "76f867df0716735b001d085811b8869d7242975d46dd471538037b135b48781d", "status": "optimal",
        "T": 4, "weights": [0.7, 0.3], "convention": "decision-full",
        "objectives": {"G": 64.78007, "I": 17.86216, "K": 67.61392, "weighted": 50.70470}, "m0": {"G": 66.48247},
        "option_at_x0": {"mode": "f2", "t": 4}, "option_usage": [{"mode": "f2", "t": 4, "decision_states": 2944}],
        "policy": {"option_at_x0": {"mode": "f2", "t": 4},
                   "lookups": [{"state": PAPER_X0, "option": {"mode": "f2", "t": 4}}],
                   "table": None, "table_truncated": False},
        "backend": "dp", "message": "",
        "bound": {"kind": "bellman-residual", "value_error": 8.3e-10, "residuals": {"bellman_residual": 1e-12}},
        "iterations": 2, "solve_time": 0.009, "cache_hit": True,
        "timings": {"solve": 0.009, "queue_s": 0.0001, "run_s": 0.075, "total_s": 0.076}}]})

    T: int
    weights: list[float]
    convention: str
    objectives: WeightedObjectives
    m0: BaselineValue = Field(description="Full-observation baseline M_0.")
    option_at_x0: Option
    option_usage: list[OptionUsage]
    policy: PolicyView
    backend: str
    message: str = Field(description="What to try when the status is not optimal ('' otherwise).")
    bound: Bound
    iterations: int
    solve_time: float


class BoundSlack(_Closed):
    objective: ObjectiveName
    op: Literal["<=", ">="]
    value: float
    slack: OptFloat = Field(description="How far inside the bound the answer lies (>= 0 when it holds).")


class BestAchievable(_Closed):
    """For an infeasible query: the best value any policy achieves for one bounded objective."""

    objective: ObjectiveName
    op: Literal["<=", ">="]
    value: OptFloat = Field(description="min over policies for '<=', max for '>='.")


class ConstrainedDiagnostics(_Closed):
    """Counters of the method (column generation, occupancy LP)."""

    dp_solves: int | None = None
    dp_sweeps: int | None = None
    columns: int | None = None
    dp_inaccurate_solves: int | None = None
    phase1_iterations: int | None = None
    min_violation: OptFloat = None
    violation_lower_bound: OptFloat = None
    bound_slack: list[BoundSlack] | None = None
    lp_iterations: int | None = None
    lp_variables: int | None = None
    lp_value: OptFloat = None
    lp_objectives: Objectives | None = None
    mixture_vs_lp: OptFloat = None


class MixtureItem(_Closed):
    """One deterministic policy of the mixture, drawn with ``probability`` once at t = 0."""

    probability: float
    objectives: Objectives
    option_at_x0: Option
    policy: PolicyView


class ConstrainedResponse(_Solved):
    """Optimal value, achieved objectives, the mixture and the randomized policy of a constrained query."""

    T: int
    maximize: ObjectiveName
    direction: Literal["max", "min"]
    bounds: list[BoundConstraint]
    value: OptFloat = Field(description="Optimum of `maximize` (null when infeasible).")
    objectives: Objectives
    mixture: list[MixtureItem]
    option_at_x0: Option | None
    randomized_states: int
    dual_bound: OptFloat = Field(description="Certified bound on the optimum (upper for G/I, lower for K).")
    bound: Bound
    best_achievable: list[BestAchievable] | None
    method: str
    iterations: int
    solve_time: float
    info: ConstrainedDiagnostics
    policy: PolicyView = Field(description="The equivalent stationary randomized policy.")


class ParetoVertex(_Closed):
    objectives: Objectives
    point: list[float] = Field(description="The chosen objectives, in their own units.")
    weight_interval: list[float] | None = Field(description="Two objectives: [lo, hi] of the first one's weight.")
    weight_region: list[list[float]] = Field(description="Vertices of the set of weights selecting this vertex.")
    option_at_x0: Option
    policy: PolicyView


class ParetoFace(_Closed):
    """Vertices tied at one weight: every mixture of them lies on the front."""

    weight: list[float]
    vertices: list[int]


class OuterHalfspace(_Closed):
    """``weight . z <= offset`` for every achievable z (in the objectives' directions)."""

    weight: list[float]
    offset: float


class ParetoDiagnostics(_Closed):
    points_found: int | None = None
    dp_sweeps: int | None = None
    scale: OptFloat = None
    tol_abs: OptFloat = None
    dp_inaccurate_solves: int | None = None
    bounded_solves: int | None = Field(None, description="Weights answered by a bound alone: a few Bellman sweeps "
                                                         "from a certified upper start proved they cannot improve "
                                                         "the front by the tolerance (no policy, no evaluation).")


class ParetoResponse(_Solved):
    """Vertices of the Pareto boundary (each with its policy and weight interval), faces, outer approximation."""

    T: int
    objectives: list[ObjectiveName]
    directions: list[Literal["max", "min"]]
    n_vertices: int
    vertices: list[ParetoVertex]
    faces: list[ParetoFace]
    outer: list[OuterHalfspace]
    error: OptFloat = Field(description="Certified largest weighted distance between this front and the true one.")
    relative_error: OptFloat
    tol: float
    method: str
    n_solves: int
    iterations: int
    solve_time: float
    info: ParetoDiagnostics


class SustainStepTimings(_Closed):
    warm: float
    cold: float


class SustainStep(_Closed):
    T: int
    status: SolverStatus
    objectives: WeightedObjectives
    max_increment: OptFloat
    min_increment: OptFloat
    sweeps_warm: int
    sweeps_cold: int
    timings: SustainStepTimings
    option_at_x0: Option


class SustainDiagnostics(_Closed):
    dp_tol: OptFloat = None
    warm_vs_cold_max_diff: OptFloat = None


class SustainingBoundResponse(_Solved):
    """The T found and the value curve."""

    T: int
    converged: bool
    T_max: int
    tol: float
    weights: list[float]
    values: list[SustainStep]
    sweeps_warm: int
    sweeps_cold: int
    sweeps_saved: int
    monotone: bool
    solve_time: float
    info: SustainDiagnostics


class Estimate(_Closed):
    mean: OptFloat
    std_err: OptFloat
    ci95: list[OptFloat] = Field(description="[lo, hi] of the 95% confidence interval.")


class Estimates(_Closed):
    G: Estimate
    I: Estimate  # noqa: E741
    K: Estimate
    weighted: Estimate


class ComputedValues(_Closed):
    """The simulated policy's exactly evaluated values, when known (for comparison with the estimates)."""

    G: OptFloat = None
    I: OptFloat = None  # noqa: E741
    K: OptFloat = None
    weighted: OptFloat = None


class TraceStep(_Closed):
    time: int
    mode: str
    t: int = Field(description="Length of the running option.")
    step: int = Field(description="1: the option's decision step; 2..t: sustaining steps.")
    full_sensing: bool
    state: StateValues
    action: str


class SimulationDiagnostics(_Closed):
    steps_simulated: int | None = None
    sampler: str | None = None
    decisions: int | None = Field(default=None, description="Online: decisions planned in all episodes.")
    mean_decision_seconds: float | None = None
    mean_decision_simulations: float | None = None
    planner: dict[str, Any] | None = Field(default=None, description="Online: the planner's parameters.")


class SimulateResponse(_Answer):
    """Monte-Carlo estimates with 95% confidence intervals: an estimate, not a certified solve (no status)."""

    kind: Literal["estimate"] = Field(default="estimate", description="Always 'estimate'.")
    T: int
    weights: list[float]
    episodes: int
    seed: int
    horizon: int
    truncation_bound: float
    estimates: Estimates
    computed: ComputedValues
    trace: list[TraceStep]
    trace_terminal: bool
    policy_kind: str
    convention: str
    solve_time: float
    info: SimulationDiagnostics


class ModelInfo(_Response):
    """A stored model."""

    id: str
    summary: dict[str, Any] = Field(description="States, actions, transitions, variables, modes, ...")
    spec: dict[str, Any]
    location: str


class Preset(_Response):
    """A built-in model as its full spec, with the query the paper ran on it."""

    name: str
    id: str
    spec: dict[str, Any]
    query: dict[str, Any] = Field(default_factory=dict)


class PresetList(_Response):
    presets: list[Preset]


# ------------------------------------------------------------------------------------- temporal tasks
# The undiscounted queries of a temporal task (SPEC §9, ``solver.queries.temporal``): requests with the fields of
# the parameter table's "task" entry, and closed answers.  A model of kind "temporal" (or a task preset such as
# paper-4x4-task) is required; any other model is a 422 at its source's /kind.
PAPER_TASK = "paper-4x4-task"


class TaskM0Request(ModelSource):
    """Full observation (M_0): the largest probability of satisfying the task, or the smallest expected number of
    steps until it ends (SPEC §9)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "objective": "probability"}]})

    objective: Literal["probability", "time"] = query_field("task", "objective")
    tol: float = query_field("task", "tol")


class TaskWeightedRequest(ModelSource, PolicyQuery):
    """M_T with gamma = 1: the largest w_P P(satisfy) - w_K K over deterministic policies (SPEC §9)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "T": 2,
                                                               "weights": [0.9, 0.1]}]})

    T: int = query_field("task", "T")
    weights: list[Weight] = query_field("task", "weights", min_length=2, max_length=2)
    tol: float = query_field("task", "tol")


class TaskParetoRequest(ModelSource, PolicyQuery):
    """The exact Pareto front of (P(satisfy), K) over M_T's policies (SPEC §9)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "T": 1, "tol": 1e-4}]})

    T: int = query_field("task", "T")
    tol: float = query_field("task", "tol")


class TaskBudgetRequest(ModelSource, PolicyQuery):
    """The largest P(satisfy) with K <= budget: a mixture of at most two deterministic policies (SPEC §9)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "T": 1, "budget": 100.0,
                                                               "tol": 1e-4}]})

    T: int = query_field("task", "T")
    budget: Finite = query_field("task", "budget", default=...)  # required (the table's None: no default)
    tol: float = query_field("task", "tol")


class TaskSustainRequest(ModelSource):
    """The smallest T after which longer options stop paying, with the curve of values (SPEC §9)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "T_max": 3}]})

    weights: list[Weight] = query_field("task", "weights", min_length=2, max_length=2)
    T_max: int = query_field("task", "T_max")
    increment: float = query_field("task", "increment")


class TaskSimulateRequest(ModelSource):
    """Monte-Carlo episodes of the weighted M_T policy until the task ends, with the DFA state in the trace."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"preset": PAPER_TASK, "T": 2, "episodes": 200}]})

    T: int = query_field("task", "T")
    weights: list[Weight] = query_field("task", "weights", min_length=2, max_length=2)
    tol: float = query_field("task", "tol")
    episodes: int = query_field("task", "episodes")
    seed: int = query_field("task", "seed")
    horizon: int = query_field("task", "horizon")


class TaskWeights(_Closed):
    """The reward weights a solve maximised, normalised (a cost's weight is negative: -w_K, or -1 on steps)."""

    P: OptFloat = None
    K: OptFloat = None
    steps: OptFloat = None


class TaskObjectives(_Closed):
    """At mu0: P = P(satisfy); K (M_T) the information cost paid until the task ends, or steps (M_0) the expected
    number of steps; each the midpoint of its certified bracket."""

    P: OptFloat
    K: OptFloat = None
    steps: OptFloat = None


class TaskBrackets(_Closed):
    """[lo, hi] certified for each objective of the returned policy."""

    P: list[OptFloat]
    K: list[OptFloat] | None = None
    steps: list[OptFloat] | None = None


class ActionChoice(_Closed):
    """The action of a full-observation policy."""

    action: str


class _TaskSolved(_Solved):
    """One undiscounted solve (``solver.queries.temporal.TaskResult``)."""

    where: Literal["M_0", "M_T"]
    T: int | None
    weights: TaskWeights
    value: OptFloat = Field(description="The returned policy's weighted value at mu0 (its certified lower end).")
    upper: OptFloat = Field(description="Certified upper bound on the optimum at mu0.")
    value_error: OptFloat = Field(description="upper - value: how far from optimal the policy may be.")
    objectives: TaskObjectives
    brackets: TaskBrackets
    sweeps: int
    collapsed_end_components: int
    solve_time: float


class TaskM0Response(_TaskSolved):
    """The full-observation optimum of a temporal task and its policy's action at x0."""

    objective: Literal["probability", "time"]
    decision_at_x0: ActionChoice | TerminalOption


class TaskWeightedResponse(_TaskSolved):
    """The weighted optimum of M_T (gamma = 1), its objectives and its policy on the user's values."""

    option_at_x0: Option
    policy: PolicyView


class TaskVertex(_Closed):
    """A vertex of the (P, K) front: a deterministic policy and the weights that found it."""

    P: OptFloat
    K: OptFloat
    weights: list[float] = Field(description="[w_P, w_K] of the weighted solve that found it.")
    option_at_x0: Option
    policy: PolicyView


class TaskHalfspace(_Closed):
    """w_P P - w_K K <= bound for every policy (the outer approximation)."""

    w_P: float
    w_K: float
    bound: OptFloat


class TaskParetoResponse(_Solved):
    """The vertices of the (P(satisfy), K) front, K increasing, and the certified error."""

    T: int
    tol: float
    error: OptFloat = Field(description="Certified largest gap between this front and the outer approximation.")
    n_vertices: int
    vertices: list[TaskVertex]
    outer: list[TaskHalfspace]
    n_solves: int
    solve_time: float


class TaskMixtureItem(_Closed):
    """One deterministic policy of the budget answer, drawn with ``probability`` once at the start."""

    probability: float
    P: OptFloat
    K: OptFloat
    option_at_x0: Option
    policy: PolicyView


class TaskBudgetResponse(_Solved):
    """The largest P(satisfy) with K <= budget (null when infeasible) and the mixture that attains it."""

    T: int
    budget: float
    P: OptFloat
    K: OptFloat
    error: OptFloat = Field(description="The front's certified error.")
    mixture: list[TaskMixtureItem]


class TaskSustainStep(_Closed):
    T: int
    status: SolverStatus
    value: OptFloat
    upper: OptFloat
    objectives: TaskObjectives


class TaskSustainResponse(_Solved):
    """The T found (T_max when not converged) and the curve of weighted optima."""

    T: int
    converged: bool
    T_max: int
    increment: float
    weights: list[float]
    curve: list[TaskSustainStep]


class TaskEstimate(_Closed):
    mean: OptFloat
    ci95: list[OptFloat] = Field(description="[lo, hi] of the 95% confidence interval.")


class TaskEstimates(_Closed):
    P: TaskEstimate
    K: TaskEstimate
    steps: TaskEstimate


class TaskTraceStep(_Closed):
    """One step of the first episode: the state (the DFA state ``task`` included), the option started there (at a
    decision) and the action; the last entry is the state where the task ended, with ``accepted``."""

    step: int
    state: StateValues
    task: str = Field(description="The DFA state after reading this state.")
    option: ChosenOption | None
    action: str | None
    accepted: bool | None = None


class TaskSimulateResponse(_Answer):
    """Monte-Carlo estimates (95% intervals) beside the simulated policy's certified values: an estimate, no status."""

    kind: Literal["estimate"] = Field(default="estimate", description="Always 'estimate'.")
    T: int
    weights: list[float]
    episodes: int
    seed: int
    horizon: int
    estimates: TaskEstimates
    computed: TaskObjectives = Field(description="The policy's certified P and K (midpoints of their brackets).")
    unfinished: int = Field(description="Episodes still running at the horizon.")
    trace: list[TaskTraceStep]
    solve_time: float


# -------------------------------------------------------------------------------------------- jobs
# The one rule of what a finished job holds: the response model of its kind (the route it was submitted to).  The
# service conforms a job's result to it before storing it (service.planning.conform), and JobStatus types it so.
RESPONSE_MODELS: dict[str, type[_Answer]] = {
    "solve": SolveResponse, "constrained": ConstrainedResponse, "pareto": ParetoResponse,
    "sustaining_bound": SustainingBoundResponse, "simulate": SimulateResponse,
    "task_m0": TaskM0Response, "task_weighted": TaskWeightedResponse, "task_pareto": TaskParetoResponse,
    "task_budget": TaskBudgetResponse, "task_sustain": TaskSustainResponse, "task_simulate": TaskSimulateResponse}

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled", "timed_out", "rejected"]


class _Job(_Response):
    """The fields of every job, in the order of its JSON body."""

    id: str
    kind: str
    status: JobState
    progress: float = Field(ge=0, le=1)
    message: str = ""
    reason: str | None = Field(default=None, description="Why it ended so: crashed, interrupted, solver-error "
                               "(failed), invalid, too-large (rejected), timeout (timed_out), cancelled.")
    cancel_requested: bool = False
    attempts: int = Field(ge=0, description="Times a solver process started it (a crash re-queues it).")
    max_attempts: int = Field(ge=1, description="Attempts allowed before it fails.")
    created: float = Field(description="Unix time.")
    started: float | None = None
    finished: float | None = None
    result: dict[str, Any] | None = None
    error: Problem | None = None
    location: str


class _TypedJob(_Job):
    """A job whose result is typed (by ``_job_of``)."""

    @field_serializer("result", mode="wrap")
    def _as_stored(self, value: Any, handler: SerializerFunctionWrapHandler, info: SerializationInfo) -> Any:
        """The result as it was conformed and stored: an optional field the solver did not report stays absent
        (as the synchronous route answers it, ``response_model_exclude_unset``), whatever the job is dumped with."""
        if isinstance(value, BaseModel):
            return value.model_dump(mode="json" if info.mode_is_json() else "python", exclude_unset=True)
        return handler(value)


def _job_of(kind: str, model: type[_Answer]) -> type[_Job]:
    """The job view of one kind: ``kind`` selects it, ``result`` is the kind's response model."""
    route = "/v1/" + kind.replace("_", "-")
    kind_type: Any = Literal[kind]  # types made at run time (typed Any: a type checker cannot follow them)
    result_type: Any = model | None
    return create_model(
        model.__name__.removesuffix("Response") + "Job", __base__=_TypedJob, __module__=__name__,
        __doc__=f"A job of POST {route} (asked with ?mode=async, or work above the server's threshold): once "
                f"succeeded, its result is the {model.__name__} that the route answers at once.",
        kind=(kind_type, Field(description=f"Always '{kind}'.")),
        result=(result_type, Field(default=None, description=f"The {model.__name__}, once succeeded.")))


TYPED_JOBS: dict[str, type[_Job]] = {kind: _job_of(kind, model) for kind, model in RESPONSE_MODELS.items()}


class OtherJob(_Job):
    """A job of a kind whose result has no response model here: a batch (``POST /v1/batch``: one outcome per
    item, as that route documents)."""

    kind: str = Field(description="Not one of the typed kinds.",
                      json_schema_extra={"not": {"enum": list(RESPONSE_MODELS)}})


def _job_tag(value: Any) -> str:
    """Which view validates or dumps a job: its kind's, or OtherJob for any other kind (and for a stored result
    that its kind's model rejects, served as stored: ``service.planning.PlanningService.job_status``)."""
    if isinstance(value, OtherJob):
        return "other"
    kind = value.get("kind") if isinstance(value, dict) else getattr(value, "kind", None)
    return kind if isinstance(kind, str) and kind in TYPED_JOBS else "other"


if TYPE_CHECKING:  # the union is built from RESPONSE_MODELS at run time; a type checker sees the common fields
    AnyJob = _Job
else:
    AnyJob = Annotated[reduce(operator.or_, (Annotated[v, Tag(k)] for k, v in {**TYPED_JOBS, "other": OtherJob}
                                             .items())), Discriminator(_job_tag)]


class JobStatus(RootModel[AnyJob]):
    """A job: its state, progress and, once succeeded, the result the synchronous route would have given, typed
    by the job's ``kind`` (``solve``: SolveResponse, ``pareto``: ParetoResponse, ...)."""


class Health(_Response):
    status: str


class Readiness(_Response):
    status: str
    solver_processes: int
    ready_processes: int
    solver_threads: list[int] = Field(description="Threads each ready solver process uses (ATTNPLAN_THREADS).")
