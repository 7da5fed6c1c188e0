"""The controller task of the solver processes: build (once) the ``solver.queries.controller.Controller`` of a stored
definition and run one of its calls.  No numerics here: the policy comes from the planner, the step from the
library controller; this module only maps the task's parameters onto them.

Task parameters (``service.tasks.ControllerParams``, flat, so that an error's pointer lands on the request field it
names): the definition ``T``, ``weights`` or ``budget``, ``randomization``, ``seed`` and ``online`` (an online
controller: the solver process holds the model kept factored, never compiled); the call ``action``
(``"create"``, ``"start"``, ``"step"``) with ``episode``, ``state``, ``observation``, ``u``.
"""

from __future__ import annotations

import json
import weakref
from collections.abc import Callable
from typing import Any

from cachetools import LRUCache

from .tasks import ControllerParams

ProgressFn = Callable[[float, str], Any]
PER_PLANNER = 16  # controllers kept per planner (a controller holds references into cached results only)

_CONTROLLERS: weakref.WeakKeyDictionary[Any, LRUCache[str, Any]] = weakref.WeakKeyDictionary()
DEFINITION_KEYS = ("T", "weights", "budget", "randomization", "seed", "online", "task")


def _build(planner: Any, params: ControllerParams, progress: ProgressFn) -> tuple[Any, dict[str, Any]]:
    from solver.common.errors import InvalidOptionError
    from solver.queries.controller import Controller

    T = params.T
    budget = params.budget
    if params.task is not None:  # a temporal task's policy on M_T with gamma = 1 (SPEC §9)
        return _build_task(planner, params, progress)
    w = params.weights
    if budget is None and w is None:  # the definition always carries one of the two (controllers.create)
        raise InvalidOptionError("/weights", "a controller needs weights or a budget")
    if params.online is not None:  # ``planner`` is the model kept factored (``solver.batch.FactoredHost``)
        assert w is not None  # an online definition has weights, never a budget (controllers.create)
        online = planner.online_planner(T, (float(w[0]), float(w[1])), params.seed, params.online)
        return Controller(planner.model, online, seed=params.seed), {}  # (no exact objectives: planned as it runs)
    if budget is None:
        assert w is not None
        policy: Any = planner.solve(T=T, weights=(float(w[0]), float(w[1])), backend="dp", progress=progress)
        if not policy.status.ok:
            raise InvalidOptionError("/weights", f"the weighted solve ended {policy.status.value}")
    else:
        policy = planner.constrained(T=T, maximize=budget["maximize"],
                                     bounds=[(b["objective"], b["op"], b["value"]) for b in budget["bounds"]],
                                     method=budget["method"], tol=budget["tol"], progress=progress)
        if policy.policy is None:
            raise InvalidOptionError("/budget", f"the budget query has no policy: status {policy.status.value}"
                                                f" (best achievable {policy.best_achievable})")
    ctl = Controller(planner.option_model(T), policy, randomization=params.randomization, seed=params.seed)
    return ctl, {"objectives": {k: float(policy.objectives[k]) for k in ("G", "I", "K")}}


def _build_task(planner: Any, params: ControllerParams, progress: ProgressFn) -> tuple[Any, dict[str, Any]]:
    from solver.common.errors import InvalidOptionError
    from solver.queries.controller import Controller

    task = params.task or {}
    T = params.T
    if task.get("budget") is not None:
        policy: Any = planner.task_budget(T, task["budget"], tol=task["tol"], progress=progress)
        if not policy.mixture:
            raise InvalidOptionError("/task/budget", f"the task budget query has no policy: status "
                                                     f"{policy.status.value}")
        objectives = {"P": policy.P, "K": policy.K}
    else:
        w = task["weights"]
        policy = planner.task_weighted(T, (float(w[0]), float(w[1])), tol=task["tol"], progress=progress)
        if not policy.status.ok:
            raise InvalidOptionError("/task/weights", f"the weighted solve ended {policy.status.value}")
        objectives = {"P": policy.objectives["P"], "K": policy.objectives["K"]}
    ctl = Controller(planner.task_options(T), policy, randomization=params.randomization, seed=params.seed)
    return ctl, {"task_objectives": {k: float(v) for k, v in objectives.items()}}


def controller_of(planner: Any, params: ControllerParams, progress: ProgressFn) -> tuple[Any, dict[str, Any]]:
    """The controller of a definition and what its policy achieves (``{"objectives": G, I, K}``, or a task's
    ``{"task_objectives": P, K}``), built once per planner and definition."""
    key = json.dumps({k: getattr(params, k) for k in DEFINITION_KEYS}, sort_keys=True)
    cache = _CONTROLLERS.setdefault(planner, LRUCache(PER_PLANNER))
    if key in cache:
        return cache[key]
    built = cache[key] = _build(planner, params, progress)
    return built


def op_controller(planner: Any, params: ControllerParams, progress: ProgressFn) -> dict[str, Any]:
    from solver.common.results import jsonable
    from solver.queries.controller import ControllerState

    ctl, objectives = controller_of(planner, params, progress)
    action = params.action
    if action == "create":
        st = ctl.start(0)
        return dict(jsonable({"controller": {**ctl.describe(), **objectives}, "state": st.to_dict(),
                              "sense_now": list(ctl.expected_variables(st)), "needs_draw": ctl.needs_draw(st)}))
    if action == "start":
        st = ctl.start(params.episode, params.u)
        return dict(jsonable({"state": st.to_dict(), "sense_now": list(ctl.expected_variables(st)),
                              "needs_draw": ctl.needs_draw(st)}))
    state = ControllerState.from_dict(params.state or {})
    out, nxt = ctl.step(state, params.observation, params.u)
    return dict(jsonable({"step": out.to_dict(), "state": nxt.to_dict(),
                          "sense_now": [] if nxt.done else list(ctl.expected_variables(nxt)),
                          "needs_draw": bool(not nxt.done and ctl.needs_draw(nxt))}))


OPS: dict[str, Callable[[Any, ControllerParams, ProgressFn], dict[str, Any]]] = {"controller": op_controller}
