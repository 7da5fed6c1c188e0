"""The runtime controller over HTTP: request/response models, the controllers table, signed option-state tokens.

A controller is a stored *definition* (model source, ``T``, a weighted or budget query, randomization, seed) plus
an option state (``solver.queries.controller.ControllerState``).  Every call runs in a solver process
(``service.controller_ops``), which builds the library ``Controller`` once per definition.  Two ways to keep the
option state between steps:

- **stateful**: the store holds it; each step reads it and writes the next one (a concurrent step on the same
  controller is a 409: the update is conditional on the version read);
- **stateless**: the client sends back the ``token`` of the previous answer (the state, signed and timed by
  itsdangerous under one key for every process: ``ATTNPLAN_CONTROLLER_TOKEN_KEY``, else a random key kept in the
  store; valid ``ATTNPLAN_CONTROLLER_TOKEN_TTL_S``); the store's state is then neither read nor written, so any
  process or replica sharing the store answers.  Every answer carries the token of its next state.
"""

from __future__ import annotations

import json
import math
import time
import uuid
import weakref
from typing import Annotated, Any, Literal

from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from pydantic import Field

from .planning import PlanningService
from .problems import FieldError, ProblemError
from .schemas import (
    BoundConstraint,
    Finite,
    ModelSource,
    ObjectiveName,
    Objectives,
    Omittable,
    OnlineQuery,
    Weight,
    _Closed,
    _Request,
    query_field,
)
from .store import Store
from .tasks import ControllerParams, Task


# ------------------------------------------------------------------------------------------ the boundary
class BudgetQuery(_Request):
    """A budget (constrained) query whose randomized policy the controller runs (SPEC §5)."""

    maximize: ObjectiveName = query_field("constrained", "maximize")
    bounds: list[BoundConstraint] = Field(min_length=1, max_length=16)
    method: Literal["auto", "lp", "colgen"] = query_field("constrained", "method")
    tol: float = query_field("constrained", "tol")


class TaskControllerQuery(_Request):
    """A temporal task's policy (SPEC §9): the weighted optimum of M_T with gamma = 1 (``weights``), or the budget
    answer (``budget``: a mixture of two deterministic policies, run with ``randomization: "mixture"``)."""

    weights: list[Weight] = query_field("task", "weights", min_length=2, max_length=2)
    budget: Omittable[Annotated[Finite, Field(ge=0)]] = Field(
        default=None, description="Largest information cost K allowed: run the budget answer instead.")
    tol: float = query_field("task", "tol")


class ControllerCreateRequest(ModelSource):
    """A controller of the weighted optimum (``weights``) or of a budget answer (``budget``) of ``M_T``, an online
    controller (``online``: options planned at each decision at the weights, SPEC §10), or a controller of a temporal
    task's policy (``task``)."""

    T: int = query_field("solve", "T")
    weights: Omittable[Annotated[list[Weight], Field(min_length=2, max_length=2)]] = Field(
        default=None, description="(w_G, w_I); default (0.7, 0.3) when no budget.")
    budget: Omittable[BudgetQuery] = Field(default=None, description="Run a budget answer instead.")
    task: Omittable[TaskControllerQuery] = Field(default=None, description="Run a temporal task's policy "
                                                 "(a model of kind 'temporal'); excludes weights and budget.")
    randomization: Literal["stationary", "mixture"] = Field(
        default="stationary", description="Budget answers: sample the stationary randomized policy at every "
        "decision, or draw one deterministic policy of the mixture per episode.")
    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="Seed of the draws the client does not supply "
                      "(an online controller: of its planner's draws).")
    online: Omittable[OnlineQuery] = Field(default=None, description="Plan online instead (a model with a DBN: "
                                           "factored, capture or rddl; any size).")


class ControllerStepRequest(_Request):
    """What the robot observed: every variable at a decision, only the attended ones while an option runs."""

    observation: dict[str, str] = Field(description="Variable -> value name (exactly the variables of sense_now).")
    u: Omittable[Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]] = Field(
        default=None, description="Your own uniform draw for a randomized decision (only when needs_draw).")
    token: Omittable[Annotated[str, Field(min_length=3, max_length=4096)]] = Field(
        default=None, description="Stateless step: the token of the previous answer (the store is not used).")


class ControllerResetRequest(_Request):
    """Start an episode."""

    episode: Omittable[Annotated[int, Field(ge=0, le=2**62)]] = Field(
        default=None, description="Episode number (default: the stored episode + 1).")
    u: Omittable[Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]] = Field(
        default=None, description="Your own uniform draw of the mixture policy (mixture controllers only).")
    stateless: bool = Field(default=False, description="Answer the new state's token without storing it.")


class ControllerState(_Closed):
    """The option state (``solver.queries.controller.ControllerState``)."""

    episode: int
    time: int
    option: int = Field(description="Running option index (mode major, t minor); -1 before the first decision.")
    step: int
    component: int = Field(description="Mixture policy drawn for the episode (-1: not a mixture controller).")
    done: bool
    task: int = Field(default=-1, description="A temporal task's DFA state index (-1: none, or not known).")


class ControllerMode(_Closed):
    name: str
    attended: list[str]


class ControllerOption(_Closed):
    mode: str
    t: int


class ControllerOnline(_Closed):
    """The online planner an online controller runs (``OnlinePlanner.describe``)."""

    simulations: int
    time_limit: float | None
    depth: int
    batch: int
    levels: int
    width: int
    race: float
    seed: int
    full_observation: bool
    weights: list[float]
    convention: str


class ControllerTask(_Closed):
    """The automaton of a temporal task's controller: the DFA states (values of ``variable``) and which accept."""

    variable: str
    states: list[str]
    accepting: list[str]
    props: list[str]


class ControllerTaskObjectives(_Closed):
    """P(satisfy) and the information cost K until the task ends, at mu0, of a task controller's policy."""

    P: float | None
    K: float | None


class ControllerMixtureItem(_Closed):
    probability: float
    option_at_x0: ControllerOption | None = None


class _Next(_Closed):
    state: ControllerState
    token: str = Field(description="Signed option state: send it back for a stateless step.")
    sense_now: list[str] = Field(description="The variables the next step's observation must contain.")
    needs_draw: bool = Field(description="The next step is a randomized decision (it accepts 'u').")


class ControllerResponse(_Next):
    """A stored controller."""

    id: str
    model_id: str
    T: int
    kind: Literal["deterministic", "randomized", "mixture", "online"]
    randomization: Literal["stationary", "mixture"]
    seed: int
    variables: list[str]
    modes: list[ControllerMode]
    mixture: list[ControllerMixtureItem] | None = None
    objectives: Objectives | None = Field(default=None, description="Exact G, I, K at mu0 of the policy it runs "
                                          "(null for an online controller, whose policy is planned as it runs, "
                                          "and for a task's controller: see task_objectives).")
    online: ControllerOnline | None = None
    task: ControllerTask | None = None
    task_objectives: ControllerTaskObjectives | None = Field(
        default=None, description="A task's controller: P(satisfy) and K of the policy it runs (certified midpoints).")
    created: float


class ControlStepResponse(_Next):
    """The action for this step and what to sense next (``solver.queries.controller.ControlStep``)."""

    time: int
    terminal: bool
    decision: bool = Field(description="A new option started at this step (the full state was observed).")
    mode: str | None
    t: int | None
    step: int | None = Field(description="Which step of the option this is (1 = its decision step).")
    steps_left: int | None
    action: str | None
    sense_next: list[str]
    attended: list[str]
    component: int | None
    draw: float | None
    task: str | None = Field(default=None, description="A temporal task's DFA state after this observation "
                             "(null: not a task, or not known at this step).")
    accepted: bool | None = Field(default=None, description="The step a temporal task ends: whether it was "
                                  "satisfied.")


class EpisodeResponse(_Next):
    """The state of a new episode."""


# ------------------------------------------------------------------------------------------ the tokens
# Signed and timed by itsdangerous (its canonical compact-JSON payload, a timestamp, an HMAC-SHA1 signature under
# a key derived from the secret and this salt): no hand-made encoding.
TOKEN_SALT = "attnplan-controller-token-v1"
STORE_KEY_NAME = "controller-token-key"
_STORE_KEYS: weakref.WeakKeyDictionary[Store, str] = weakref.WeakKeyDictionary()


def token_key(planning: PlanningService) -> str:
    """The one signing key of every process: ``ATTNPLAN_CONTROLLER_TOKEN_KEY``, else a random key made once and
    kept in the store (``service_keys``), which every process and replica sharing the store reads."""
    key = planning.settings.controller_token_key
    if key is not None:
        return key.get_secret_value()
    store = planning.store
    if store not in _STORE_KEYS:
        _STORE_KEYS[store] = store.service_key(STORE_KEY_NAME)
    return _STORE_KEYS[store]


def _serializer(key: str | bytes) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(key, salt=TOKEN_SALT)


def sign(key: str | bytes, cid: str, state: dict[str, Any]) -> str:
    """The token of an option state of controller ``cid`` (the payload names the controller)."""
    return str(_serializer(key).dumps({"c": cid, "s": state}))


def _bad_token(detail: str) -> ProblemError:
    return ProblemError(422, "invalid-token", "Invalid controller token", detail,
                        [FieldError(pointer="/token", detail=detail)])


def verify(key: str | bytes, cid: str, token: str, max_age_s: float | None = None) -> dict[str, Any]:
    """The state a token carries, or a 422 at ``/token`` (bad form or signature, expired, another controller)."""
    try:
        body = _serializer(key).loads(token, max_age=None if max_age_s is None else math.ceil(max_age_s))
    except SignatureExpired as exc:
        raise _bad_token(f"the token expired ({exc}); tokens are valid for {max_age_s:g} s: start an episode or "
                         "step on the stored state") from None
    except BadSignature:
        raise _bad_token("the signature does not match (a token of another server key, or altered)") from None
    if not isinstance(body, dict) or not isinstance(body.get("s"), dict):
        raise _bad_token("not a controller token")
    if body.get("c") != cid:
        raise _bad_token("the token belongs to another controller")
    return dict(body["s"])


# ------------------------------------------------------------------------------------------ the table
class ControllerTable:
    """The ``controllers`` table in the service's store (SQLite or PostgreSQL: one portable statement each),
    created on first use.  A tenant sees only its own controllers."""

    def __init__(self, store: Store) -> None:
        self.store = store  # its table is the store's (``service.store.MIGRATIONS``)

    def put(self, cid: str, tenant: str, source: dict[str, Any], definition: dict[str, Any], info: dict[str, Any],
            model_id: str, state: dict[str, Any]) -> float:
        now = time.time()
        with self.store._tx() as c:
            c.execute("INSERT INTO controllers(id, tenant, source, definition, info, model_id, state, version, "
                      "created, updated) VALUES (?, ?, ?, ?, ?, ?, ?, 0, ?, ?)",
                      (cid, tenant, json.dumps(source), json.dumps(definition), json.dumps(info), model_id,
                       json.dumps(state), now, now))
        return now

    def get(self, cid: str, tenant: str) -> dict[str, Any] | None:
        r = self.store._conn().execute("SELECT * FROM controllers WHERE id=? AND tenant=?", (cid, tenant)).fetchone()
        if r is None:
            return None
        return {"id": r["id"], "source": json.loads(r["source"]), "definition": json.loads(r["definition"]),
                "info": json.loads(r["info"]), "model_id": r["model_id"], "state": json.loads(r["state"]),
                "version": int(r["version"]), "created": float(r["created"])}

    def update_state(self, cid: str, version: int, state: dict[str, Any]) -> bool:
        """Write the next state if nobody wrote since ``version`` was read; False on a conflict."""
        with self.store._tx() as c:
            cur = c.execute("UPDATE controllers SET state=?, version=version+1, updated=? WHERE id=? AND version=?",
                            (json.dumps(state), time.time(), cid, version))
            return cur.rowcount == 1


_TABLES: weakref.WeakKeyDictionary[Store, ControllerTable] = weakref.WeakKeyDictionary()


def table_of(planning: PlanningService) -> ControllerTable:
    table = _TABLES.get(planning.store)
    if table is None:
        table = _TABLES[planning.store] = ControllerTable(planning.store)
    return table


# ------------------------------------------------------------------------------------------ the calls
async def _run(planning: PlanningService, source: dict[str, Any], definition: dict[str, Any],
               call: dict[str, Any]) -> dict[str, Any]:
    task = Task("controller", source, ControllerParams.of({**definition, **call}))
    answer = await planning.run_solved(task, planning.settings.solve_timeout_s)
    return dict(answer.result, model_id=answer.meta.model_id)


def _not_found(cid: str) -> ProblemError:
    return ProblemError(404, "unknown-controller", "Unknown controller", f"no controller {cid!r}")


def _next(planning: PlanningService, cid: str, result: dict[str, Any]) -> dict[str, Any]:
    return {"state": result["state"], "token": sign(token_key(planning), cid, result["state"]),
            "sense_now": result["sense_now"], "needs_draw": result["needs_draw"]}


def _view(planning: PlanningService, row: dict[str, Any]) -> dict[str, Any]:
    info = row["info"]
    d = row["definition"]
    nxt = _next(planning, row["id"], {"state": row["state"], "sense_now": info.pop("sense_now"),
                                      "needs_draw": info.pop("needs_draw")})
    return {"id": row["id"], "model_id": row["model_id"], "T": d["T"], "kind": info["kind"],
            "randomization": d["randomization"], "seed": d["seed"], "variables": info["variables"],
            "modes": info["modes"], "mixture": info.get("mixture"), "objectives": info.get("objectives"),
            "online": info.get("online"), "task": info.get("task"), "task_objectives": info.get("task_objectives"),
            "created": row["created"], **nxt}


async def create(planning: PlanningService, tenant: str, req: ControllerCreateRequest) -> dict[str, Any]:
    """Validate the definition by building its controller in a solver process, then store it."""
    if req.budget is not None and req.weights is not None:
        raise ProblemError(422, "invalid-query", "Weights and a budget", "a controller runs one query",
                           [FieldError(pointer="/weights", detail="give weights or a budget, not both")])
    if req.online is not None and req.budget is not None:
        raise ProblemError(422, "invalid-query", "Online and a budget", "an online controller plans at weights",
                           [FieldError(pointer="/online", detail="give online or a budget, not both")])
    if req.online is not None and req.randomization != "stationary":
        raise ProblemError(422, "invalid-query", "Online and a mixture", "an online controller draws no policy",
                           [FieldError(pointer="/randomization", detail="an online controller is \"stationary\"")])
    if req.task is not None and (req.weights is not None or req.budget is not None or req.online is not None):
        pointer = "/weights" if req.weights is not None else "/budget" if req.budget is not None else "/online"
        raise ProblemError(422, "invalid-query", "A task and another query", "a controller runs one query",
                           [FieldError(pointer=pointer, detail="a task's controller takes its weights or budget "
                                                               "in 'task'")])
    definition = {"T": req.T, "weights": None if req.budget is not None or req.task is not None
                  else (req.weights or [0.7, 0.3]),
                  "budget": None if req.budget is None else req.budget.model_dump(mode="json"),
                  "randomization": req.randomization, "seed": req.seed}
    if req.online is not None:  # only then, so an offline definition is stored as before
        definition["online"] = req.online.model_dump(mode="json")
    if req.task is not None:  # only then: a stored definition of any other controller is as before
        definition["task"] = req.task.model_dump(mode="json", exclude_none=True)
    planning._check_limits({"T": req.T})
    source = planning.source_of(req, tenant)
    res = await _run(planning, source, definition, {"action": "create"})
    info = {**res["controller"], "sense_now": res["sense_now"], "needs_draw": res["needs_draw"]}
    cid = uuid.uuid4().hex
    created = table_of(planning).put(cid, tenant, source, definition, info, res["model_id"], res["state"])
    row = table_of(planning).get(cid, tenant)
    assert row is not None and row["created"] == created
    return _view(planning, row)


def get(planning: PlanningService, tenant: str, cid: str) -> dict[str, Any]:
    row = table_of(planning).get(cid, tenant)
    if row is None:
        raise _not_found(cid)
    return _view(planning, row)


async def step(planning: PlanningService, tenant: str, cid: str, req: ControllerStepRequest) -> dict[str, Any]:
    """One step, on the token's state (stateless) or the stored one (stateful, conditional write)."""
    row = table_of(planning).get(cid, tenant)
    if row is None:
        raise _not_found(cid)
    state = verify(token_key(planning), cid, req.token, planning.settings.controller_token_ttl_s) \
        if req.token is not None else row["state"]
    res = await _run(planning, row["source"], row["definition"],
                     {"action": "step", "state": state, "observation": req.observation, "u": req.u})
    if req.token is None and not table_of(planning).update_state(cid, row["version"], res["state"]):
        raise ProblemError(409, "conflict", "Concurrent step", "another step of this controller was answered "
                           "first; observe again and retry (or use stateless tokens)")
    return {**res["step"], **_next(planning, cid, res)}


async def reset(planning: PlanningService, tenant: str, cid: str, req: ControllerResetRequest) -> dict[str, Any]:
    """A new episode (the mixture policy is drawn here); stored unless ``stateless``."""
    row = table_of(planning).get(cid, tenant)
    if row is None:
        raise _not_found(cid)
    episode = row["state"]["episode"] + 1 if req.episode is None else req.episode
    res = await _run(planning, row["source"], row["definition"], {"action": "start", "episode": episode, "u": req.u})
    if not req.stateless and not table_of(planning).update_state(cid, row["version"], res["state"]):
        raise ProblemError(409, "conflict", "Concurrent reset", "another call changed this controller first")
    return _next(planning, cid, res)
