"""The general model specification format (a JSON object / Python dict), compiled to ``CompiledMDP``.

First step of the pipeline (SPEC §1–2): **spec (user names) → compiled sparse model (flat indices)**.
``model_to_spec`` is its inverse (an explicit spec that compiles back to the same model), so every answer can
be reported on the user's own variables and values.  The format is documented in ``docs/model-format.md``:

- ``"kind"``: ``"explicit"`` (transition rows listed state by state), ``"factored"`` (a two-slice DBN: one conditional
  probability or function table per variable, parents in the current and the next slice, ``solver.model.dbn``) or
  ``"capture"`` (the gridworld of SPEC §6, see ``capture_spec_from_dict``).
- Every error is an ``InvalidModelError`` whose ``field`` is a JSON pointer (RFC 6901) into the spec; size
  limits (``Limits``) are checked before anything big is built and raise ``ModelTooLargeError``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, NoReturn

import numpy as np
import scipy.sparse as sp

from ..common.errors import InvalidModelError, InvalidOptionError, ModelTooLargeError
from . import temporal
from .compiled import AttentionMode, CompiledMDP
from .dbn import DBN, DBNTransitions, Factor, dbn_transitions
from .factored import FactoredMDP, RewardTerm
from .gridworld import (
    CaptureSpec,
    build_capture,
    capture_state_count,
    capture_transition_count,
    check_capture,
)
from .importers import IMPORT_KINDS, check_table, import_source, remap_error
from .limits import Limits
from .transitions import PROB_TOL, JointTransitions, TransitionOperator

__all__ = ["FACTORED_LIMITS", "KINDS", "Limits", "canonical_spec", "capture_spec_from_dict", "compile_spec",
           "factored_model", "model_to_spec", "spec_id"]

KINDS: tuple[str, ...] = ("explicit", "factored", "capture", *IMPORT_KINDS, "temporal")

# Top-level fields of the explicit and factored kinds; ``None`` marks optional ones.
_REQUIRED_TOP = ("kind", "gamma", "variables", "actions", "transitions", "objectives", "sensing_costs")
_OPTIONAL_TOP = ("name", "description", "task", "terminal", "mu0", "x0", "modes")



# ============================================================================ small validation helpers
def _fail(where: str, reason: str) -> NoReturn:
    raise InvalidModelError(where, reason)


def _esc(part: str | int) -> str:
    """One JSON-pointer reference token (RFC 6901: ``~`` -> ``~0``, ``/`` -> ``~1``)."""
    return str(part).replace("~", "~0").replace("/", "~1")


def _at(base: str, *parts: str | int) -> str:
    return base + "".join("/" + _esc(p) for p in parts)


def _describe(v: Any) -> str:
    """The JSON type of ``v`` (and the value if short), for error messages."""
    if v is None:
        return "null"
    if isinstance(v, (bool, np.bool_)):
        return f"boolean {str(bool(v)).lower()}"
    if isinstance(v, str):
        return f"string {v[:40]!r}"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return f"number {v!r}"
    if isinstance(v, Mapping):
        return "an object"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "an array"
    return f"a {type(v).__name__}"


def _is_seq(v: Any) -> bool:
    return isinstance(v, (list, tuple)) or (isinstance(v, np.ndarray) and v.ndim > 0)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _obj(v: Any, where: str, what: str = "an object") -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        _fail(where, f"must be {what}, got {_describe(v)}")
    for k in v:
        if not isinstance(k, str):
            _fail(where, f"object keys must be strings, got {k!r}")
    return v


def _fields(d: Mapping[str, Any], where: str, required: Sequence[str], optional: Sequence[str] = ()) -> None:
    """Reject unknown fields (never ignore one silently) and name the first missing required field."""
    known = list(required) + list(optional)
    for k in d:
        if k not in known:
            _fail(_at(where, k), f"unknown field; known: {known}")
    for k in required:
        if k not in d:
            _fail(_at(where, k), "missing required field")


def _list(v: Any, where: str, nonempty: bool = False) -> list[Any]:
    if not _is_seq(v):
        _fail(where, f"must be an array, got {_describe(v)}")
    out = list(v)
    if nonempty and not out:
        _fail(where, "must not be empty")
    return out


def _str(v: Any, where: str) -> str:
    if not isinstance(v, str):
        _fail(where, f"must be a string, got {_describe(v)}")
    if not v:
        _fail(where, "must not be empty")
    return v


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _integer(v: Any, where: str) -> int:
    if not _is_int(v):
        _fail(where, f"must be an integer, got {_describe(v)}")
    return int(v)


def _num(v: Any, where: str) -> float:
    if not _is_number(v):
        _fail(where, f"must be a number, got {_describe(v)}")
    try:
        f = float(v)
    except OverflowError:
        _fail(where, "number too large")
    if not math.isfinite(f):
        _fail(where, f"must be finite, got {f}")
    return f


def _prob(v: Any, where: str) -> float:
    p = _num(v, where)
    if p < 0:
        _fail(where, f"negative probability {p}")
    if p > 1.0 + PROB_TOL:
        _fail(where, f"probability {p} > 1")
    return p


def _value_name(x: Any) -> str | None:
    """The name of a domain value given as a string or an integer (``1`` and ``1.0`` are the name ``"1"``)."""
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return None
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)) and math.isfinite(x) and float(x).is_integer():
        return str(int(x))
    return None


def _too_large(where: str, reason: str) -> NoReturn:
    raise ModelTooLargeError(where, reason)


# ============================================================================ the state space
class _Space:
    """Variables, domains and the name -> index maps of one model (flat index: X_0 most significant)."""

    def __init__(self, variables: tuple[str, ...], domains: tuple[tuple[str, ...], ...]) -> None:
        self.variables = variables
        self.domains = domains
        self.shape = tuple(len(d) for d in domains)
        self.n = int(np.prod(self.shape, dtype=np.int64))
        self.strides = [int(np.prod(self.shape[i + 1:], dtype=np.int64)) for i in range(len(self.shape))]
        self.var_index = {v: i for i, v in enumerate(variables)}
        self.lut = [{name: j for j, name in enumerate(d)} for d in domains]

    def var(self, v: Any, where: str) -> int:
        i = self.var_index.get(v) if isinstance(v, str) else None
        if i is None:
            _fail(where, f"unknown variable {v!r}; known: {list(self.variables)}")
        return i

    def value(self, i: int, x: Any, where: str) -> int:
        """Index of value name ``x`` of variable ``i`` (an int ``x`` is the name ``str(x)``, not an index)."""
        name = _value_name(x)
        if name is None:
            _fail(where, f"a value is a string or an integer name, got {_describe(x)}")
        j = self.lut[i].get(name)
        if j is None:
            dom = list(self.domains[i])
            shown = dom if len(dom) <= 12 else dom[:12] + ["..."]
            _fail(where, f"unknown value {x!r} of variable {self.variables[i]!r}; known: {shown}")
        return j

    def _fast_state(self, x: Any) -> int:
        """Flat index of a well-formed state of string values, or -1 (then ``state`` checks and explains)."""
        if type(x) is dict:
            if len(x) != len(self.variables):
                return -1
            x = [x.get(v) for v in self.variables]
        elif type(x) is not list and type(x) is not tuple or len(x) != len(self.variables):
            return -1
        idx = 0
        for lut, stride, v in zip(self.lut, self.strides, x, strict=True):
            j = lut.get(v) if type(v) is str else lut.get(str(v)) if type(v) is int else None
            if j is None:
                return -1
            idx += j * stride
        return idx

    def state(self, x: Any, where: str) -> int:
        """Flat index of a full state: ``{variable: value}`` or a list of values in model order."""
        idx = self._fast_state(x)
        if idx >= 0:
            return idx
        idx = 0
        if isinstance(x, Mapping):
            for k in x:
                if k not in self.var_index:
                    _fail(_at(where, str(k)), f"unknown variable {k!r}; known: {list(self.variables)}")
            if len(x) != len(self.variables):
                missing = [v for v in self.variables if v not in x]
                _fail(where, f"missing variable(s) {missing}: a state gives a value to every variable")
            for i, v in enumerate(self.variables):
                idx += self.value(i, x[v], _at(where, v)) * self.strides[i]
        elif _is_seq(x):
            if len(x) != len(self.variables):
                _fail(where, f"a state as an array has one value per variable in model order "
                             f"{list(self.variables)}; got {len(x)} values")
            for i, v in enumerate(x):
                idx += self.value(i, v, _at(where, i)) * self.strides[i]
        else:
            _fail(where, f"a state is an object {{variable: value}} or an array of values in model order, "
                         f"got {_describe(x)}")
        return idx

    def partial(self, x: Any, where: str) -> dict[int, int]:
        """A partial assignment ``{variable: value}`` (non-empty) as ``{variable index: value index}``."""
        d = _obj(x, where, "an object {variable: value}")
        if not d:
            _fail(where, "must name at least one variable")
        return {self.var(k, _at(where, k)): self.value(self.var_index[k], v, _at(where, k))
                for k, v in d.items()}

    def values_of(self, s: int) -> dict[str, str]:
        idx = np.unravel_index(int(s), self.shape)
        return {v: self.domains[i][int(idx[i])] for i, v in enumerate(self.variables)}


# ============================================================================ compile: entry point
def _objectives_and_task(d: Mapping[str, Any], limits: Limits) -> tuple[Mapping[str, Any], tuple[str, ...], int]:
    """The spec's ``objectives`` (at least one, within the limit), their names, and the index of ``task``."""
    objectives = _obj(d["objectives"], "/objectives", "an object {name: objective}")
    if not objectives:
        _fail("/objectives", "at least one objective")
    if len(objectives) > limits.max_objectives:
        _too_large("/objectives", f"{len(objectives)} objectives > limit {limits.max_objectives}")
    obj_names = tuple(objectives)
    task = 0
    if "task" in d:
        t = d["task"]
        if not isinstance(t, str) or t not in objectives:
            _fail("/task", f"must name an objective, one of {list(obj_names)}; got {_describe(t)}")
        task = obj_names.index(t)
    return objectives, obj_names, task


def compile_spec(spec: Mapping[str, Any], limits: Limits | None = None) -> CompiledMDP:
    """Compile a model specification (the JSON object of ``docs/model-format.md``) to a ``CompiledMDP``.

    Parameters
    ----------
    spec
        The model: ``{"kind": "explicit" | "factored" | "capture", ...}``, as parsed from JSON or built in
        Python (tuples and numpy arrays are accepted where JSON has arrays).
    limits
        Size limits, checked before anything big is built; ``Limits()`` by default.

    Returns
    -------
    CompiledMDP
        The validated model (``CompiledMDP.validate`` has passed); terminal states absorbing, zero reward.

    Raises
    ------
    InvalidModelError
        The spec is malformed; ``field`` is the JSON pointer of the offending field, e.g.
        ``/transitions/3/next/1/p``.
    ModelTooLargeError
        The model exceeds ``limits`` (``field`` names what makes it large, the reason the computed size).
    """
    if limits is None:
        limits = Limits()
    elif not isinstance(limits, Limits):
        raise InvalidOptionError("/limits", f"must be a Limits instance, got {type(limits).__name__}")
    d = _obj(spec, "", "a model spec (a JSON object)")
    kind = _kind(d)
    if kind == "temporal":
        return _compile_temporal(d, limits)
    if kind == "capture":
        return _compile_capture(d, limits)
    if kind in IMPORT_KINDS:  # RDDL / PRISM sources become an ordinary spec, compiled by the one pipeline
        gen = import_source(d, limits)
        try:
            return _compile_general(gen, gen["kind"], limits)
        except InvalidModelError as exc:
            raise remap_error(exc, kind) from exc
    return _compile_general(d, kind, limits)


def _kind(d: Mapping[str, Any]) -> str:
    if "kind" not in d:
        _fail("/kind", f"missing required field; one of {list(KINDS)}")
    kind = d["kind"]
    if kind not in KINDS:
        _fail("/kind", f"unknown model kind {kind!r}; one of {list(KINDS)}")
    return str(kind)


# ============================================================================ capture
def capture_spec_from_dict(d: Mapping[str, Any]) -> CaptureSpec:
    """Parse the JSON form of a capture spec (``{"kind": "capture", ...}``), naming unknown or bad fields.

    The field helpers are this module's (one family for every kind); the generator checks the semantics
    (cells on the grid, probabilities, mode indices) when the ``CaptureSpec`` is built.
    """
    allowed = sorted(set(CaptureSpec.__dataclass_fields__) | {"kind"})
    _fields(d, "", (), allowed)

    def cell(v: Any, where: str) -> tuple[int, int]:
        if not _is_seq(v) or len(v) != 2 or not all(_is_int(x) for x in v):
            _fail(where, f"a cell is [row, col] with integer entries, got {_describe(v)}")
        return (int(v[0]), int(v[1]))

    kw: dict[str, Any] = {}
    for k, v in d.items():
        w = _at("", k)
        if k == "kind":
            continue
        if k in ("walls", "penalty_cells", "agents"):
            kw[k] = tuple(cell(c, _at(w, i)) for i, c in enumerate(_list(v, w)))
        elif k == "robot":
            kw[k] = cell(v, w)
        elif k in ("rows", "cols"):
            kw[k] = _integer(v, w)
        elif k in ("slip", "name"):
            if not isinstance(v, str):
                _fail(w, f"must be a string, got {_describe(v)}")
            kw[k] = v
        elif k == "sensing_costs":
            kw[k] = None if v is None else tuple(_num(x, _at(w, i)) for i, x in enumerate(_list(v, w)))
        elif k == "modes":
            kw[k] = None if v is None else tuple(
                tuple(_integer(x, _at(w, i, j)) for j, x in enumerate(_list(m, _at(w, i))))
                for i, m in enumerate(_list(v, w)))
        else:
            kw[k] = _num(v, w)
    spec = CaptureSpec(**kw)
    check_capture(spec)
    return spec


def _compile_capture(d: Mapping[str, Any], limits: Limits) -> CompiledMDP:
    cs = capture_spec_from_dict(dict(d))
    n_ag = len(cs.agents)
    if 1 + n_ag > limits.max_variables:
        _too_large("/agents", f"{1 + n_ag} variables > limit {limits.max_variables}")
    n_modes = len(cs.modes) if cs.modes is not None else n_ag
    if n_modes > limits.max_modes:
        _too_large("/modes", f"{n_modes} attention modes > limit {limits.max_modes}")
    n = capture_state_count(cs)
    if n > limits.max_states:
        _too_large("/agents", f"{cs.rows}x{cs.cols} grid with {n_ag} agent(s) has {n} states > limit "
                              f"{limits.max_states}")
    nnz = capture_transition_count(cs)
    if nnz > limits.max_transitions:
        _too_large("/agents", f"{n} states need {nnz} transitions > limit {limits.max_transitions}")
    return build_capture(cs, max_joint_entries=limits.max_transitions).validate()


# ============================================================================ temporal tasks (SPEC §8)
_TEMPORAL_FIELDS = ("kind", "model", "props", "formula", "dfa", "monitor", "monitor_cost", "name")


def _compile_temporal(d: Mapping[str, Any], limits: Limits) -> CompiledMDP:
    """``{"kind": "temporal", "model": <any spec>, "props": {name: {"any_of": [...]}}, "formula": "..." or
    "dfa": {...}, "monitor": "always" | "variable", "monitor_cost": 0}``: the product model (``temporal``)."""
    _fields(d, "", ("kind", "model", "props"), _TEMPORAL_FIELDS[3:])
    if ("formula" in d) == ("dfa" in d):
        _fail("/formula", "give exactly one of \"formula\" (co-safe LTL) and \"dfa\" (an automaton)")
    inner = _obj(d["model"], "/model", "a model spec (a JSON object)")
    if inner.get("kind") == "temporal":
        _fail("/model/kind", "a temporal task is over a plain model, not another temporal task")
    try:
        base = compile_spec(inner, limits)
    except InvalidModelError as exc:
        raise type(exc)("/model" + exc.field, exc.reason) from exc
    space = _Space(base.variables, base.domains)
    props_d = _obj(d["props"], "/props", "an object {proposition: {\"any_of\": [{variable: value}, ...]}}")
    props = tuple(props_d)
    temporal.check_props(props, "/props")
    labels = []
    for p in props:
        w = _at("/props", p)
        over = _condition_vars(props_d[p], w, space)
        labels.append((over, _condition(props_d[p], w, space, over)))
    monitor = d.get("monitor", "always")
    if not isinstance(monitor, str) or monitor not in temporal.MONITORS:
        _fail("/monitor", f"must be one of {list(temporal.MONITORS)}, got {_describe(monitor)}")
    cost = _num(d.get("monitor_cost", 0.0), "/monitor_cost")
    if cost < 0:
        _fail("/monitor_cost", f"a sensing cost must be >= 0, got {cost}")
    if "formula" in d:
        dfa = temporal.formula_dfa(d["formula"], props, "/formula")
    else:
        dfa = temporal.dfa_from_dict(d["dfa"], props, "/dfa")
    if base.n_states * dfa.n_states > limits.max_states:
        _too_large("/formula" if "formula" in d else "/dfa",
                   f"{base.n_states} states x {dfa.n_states} automaton states = {base.n_states * dfa.n_states} "
                   f"> limit {limits.max_states}")
    name = _str(d["name"], "/name") if "name" in d else None
    return temporal.product_model(base, dfa, labels, monitor=monitor, monitor_cost=cost,
                                  max_joint_entries=limits.max_transitions, name=name)


# ============================================================================ explicit and factored
def _compile_general(d: Mapping[str, Any], kind: str, limits: Limits) -> CompiledMDP:
    if "limits" in d:
        _fail("/limits", "limits are not part of the spec; pass solver.model.spec.Limits to compile_spec")
    _fields(d, "", _REQUIRED_TOP, _OPTIONAL_TOP)
    name = _str(d["name"], "/name") if "name" in d and d["name"] != "" else ""
    if "description" in d and not isinstance(d["description"], str):
        _fail("/description", f"must be a string, got {_describe(d['description'])}")
    gamma = _num(d["gamma"], "/gamma")
    if not 0.0 < gamma < 1.0:
        _fail("/gamma", f"must be in (0, 1), got {gamma}")

    space = _variables(d["variables"], limits)
    actions = _actions(d["actions"], limits)
    na, n = len(actions), space.n
    if n * na > limits.max_transitions:  # every (state, action) row stores at least one entry
        _too_large("/actions", f"{n} states x {na} actions need at least {n * na} transitions > limit "
                               f"{limits.max_transitions}")
    objectives, obj_names, task = _objectives_and_task(d, limits)
    modes = _modes(d.get("modes", []), space, limits)
    costs = _sensing_costs(d["sensing_costs"], space)
    terminal = _terminal(d.get("terminal"), space)
    mu0 = _initial(d, space)

    if kind == "explicit":
        trans: TransitionOperator = JointTransitions(space.shape, _explicit_P(d["transitions"], space, actions,
                                                                              terminal, limits))
    else:
        trans = _factored_transitions(d["transitions"], space, actions, terminal, limits)
    R = np.zeros((len(obj_names), na, n))
    for j, o in enumerate(obj_names):
        R[j] = _objective(objectives[o], _at("/objectives", o), space, actions, terminal)

    model = CompiledMDP(
        variables=space.variables, domains=space.domains, actions=actions,
        transitions=trans, R=R, objectives=obj_names,
        mu0=mu0, terminal=terminal, gamma=gamma, sensing_costs=costs, modes=modes, task=task, name=name, kind=kind,
    )
    return model.validate()


def _variables(v: Any, limits: Limits) -> _Space:
    items = _list(v, "/variables", nonempty=True)
    if len(items) > limits.max_variables:
        _too_large("/variables", f"{len(items)} variables > limit {limits.max_variables}")
    names: list[str] = []
    domains: list[tuple[str, ...]] = []
    n_states = 1
    for i, item in enumerate(items):
        w = _at("/variables", i)
        e = _obj(item, w, "an object {\"name\": ..., \"values\": [...]}")
        _fields(e, w, ("name", "values"))
        nm = _str(e["name"], _at(w, "name"))
        if nm in names:
            _fail(_at(w, "name"), f"duplicate variable name {nm!r}")
        vals = _list(e["values"], _at(w, "values"), nonempty=True)
        dom: list[str] = []
        seen: set[str] = set()
        for j, x in enumerate(vals):
            wj = _at(w, "values", j)
            name = _value_name(x)
            if name is None:
                _fail(wj, f"a value name is a string or an integer, got {_describe(x)}")
            if not name:
                _fail(wj, "a value name must not be empty")
            s = name
            if s in seen:
                _fail(wj, f"duplicate value {s!r} of variable {nm!r}")
            seen.add(s)
            dom.append(s)
        names.append(nm)
        domains.append(tuple(dom))
        n_states *= len(dom)  # Python int: no overflow, checked before anything is allocated
        if n_states > limits.max_states:
            _too_large("/variables", f"the domains {[len(x) for x in domains]} give {n_states} states "
                                     f"(or more) > limit {limits.max_states}")
    return _Space(tuple(names), tuple(domains))


def _actions(v: Any, limits: Limits) -> tuple[str, ...]:
    items = _list(v, "/actions", nonempty=True)
    if len(items) > limits.max_actions:
        _too_large("/actions", f"{len(items)} actions > limit {limits.max_actions}")
    out: list[str] = []
    for i, a in enumerate(items):
        s = _str(a, _at("/actions", i))
        if s in out:
            _fail(_at("/actions", i), f"duplicate action {s!r}")
        out.append(s)
    return tuple(out)


def _action(v: Any, where: str, actions: tuple[str, ...]) -> int:
    if not isinstance(v, str) or v not in actions:
        _fail(where, f"unknown action {v!r}; known: {list(actions)}")
    return actions.index(v)


def _modes(v: Any, space: _Space, limits: Limits) -> tuple[AttentionMode, ...]:
    items = _list(v, "/modes")
    if len(items) > limits.max_modes:
        _too_large("/modes", f"{len(items)} attention modes > limit {limits.max_modes}")
    out: list[AttentionMode] = []
    for k, item in enumerate(items):
        w = _at("/modes", k)
        e = _obj(item, w, "an object {\"name\": ..., \"attended\": [...]}")
        _fields(e, w, ("name", "attended"))
        nm = _str(e["name"], _at(w, "name"))
        if any(m.name == nm for m in out):
            _fail(_at(w, "name"), f"duplicate mode name {nm!r}")
        att: list[int] = []
        for j, x in enumerate(_list(e["attended"], _at(w, "attended"), nonempty=True)):
            i = space.var(x, _at(w, "attended", j))
            if i in att:
                _fail(_at(w, "attended", j), f"variable {x!r} is listed twice")
            att.append(i)
        out.append(AttentionMode(name=nm, attended=tuple(sorted(att))))  # model order (SPEC §2)
    return tuple(out)


def _sensing_costs(v: Any, space: _Space) -> np.ndarray:
    w = "/sensing_costs"
    nv = len(space.variables)
    costs = np.zeros(nv)
    if isinstance(v, Mapping):
        _obj(v, w)
        for k in v:
            space.var(k, _at(w, k))
        missing = [x for x in space.variables if x not in v]
        if missing:
            _fail(w, f"missing cost of variable(s) {missing}; give one cost per variable")
        items = [(i, v[x], _at(w, x)) for i, x in enumerate(space.variables)]
    elif _is_seq(v):
        if len(v) != nv:
            _fail(w, f"one cost per variable in model order {list(space.variables)}; got {len(v)}")
        items = [(i, x, _at(w, i)) for i, x in enumerate(v)]
    else:
        _fail(w, f"must be an object {{variable: cost}} or an array in model order, got {_describe(v)}")
    for i, x, wi in items:
        c = _num(x, wi)
        if c < 0:
            _fail(wi, f"a sensing cost must be >= 0, got {c}")
        costs[i] = c
    return costs


def _terminal(v: Any, space: _Space) -> np.ndarray:
    w = "/terminal"
    mask = np.zeros(space.n, dtype=bool)
    if v is None:
        return mask
    if isinstance(v, Mapping):
        return _condition(v, w, space, tuple(range(len(space.shape)))).reshape(-1)
    elif _is_seq(v):
        for k, x in enumerate(v):
            mask[space.state(x, _at(w, k))] = True
    else:
        _fail(w, f"must be an array of states or an object {{\"any_of\": [...]}}, got {_describe(v)}")
    return mask


def _condition(v: Any, w: str, space: _Space, over: tuple[int, ...]) -> np.ndarray:
    """``{"any_of": [{variable: value, ...}, ...]}`` (a disjunction of partial assignments) as a boolean array over
    the joint values of the variables ``over`` (model order; every variable a conjunction names must be in it)."""
    _obj(v, w)
    _fields(v, w, ("any_of",))
    grid = np.zeros(tuple(space.shape[i] for i in over), dtype=bool)
    pos = {i: k for k, i in enumerate(over)}
    for c, conj in enumerate(_list(v["any_of"], _at(w, "any_of"))):
        fixed = space.partial(conj, _at(w, "any_of", c))
        grid[tuple(fixed.get(i, slice(None)) for i in over)] = True
        assert all(i in pos for i in fixed)
    return grid


def _condition_vars(v: Any, w: str, space: _Space) -> tuple[int, ...]:
    """The variables (model order) a condition ``{"any_of": [...]}`` names."""
    _obj(v, w)
    _fields(v, w, ("any_of",))
    names: set[int] = set()
    for c, conj in enumerate(_list(v["any_of"], _at(w, "any_of"))):
        names |= set(space.partial(conj, _at(w, "any_of", c)))
    return tuple(sorted(names))


def _initial(d: Mapping[str, Any], space: _Space) -> np.ndarray:
    if "mu0" in d and "x0" in d:
        _fail("/x0", "give exactly one of 'mu0' and 'x0'")
    mu0 = np.zeros(space.n)
    if "x0" in d:
        mu0[space.state(d["x0"], "/x0")] = 1.0
        return mu0
    if "mu0" not in d:
        _fail("/mu0", "missing: give the initial distribution 'mu0' or the initial state 'x0'")
    seen: set[int] = set()
    ps: list[float] = []
    for k, e in enumerate(_list(d["mu0"], "/mu0", nonempty=True)):
        w = _at("/mu0", k)
        e = _obj(e, w, "an object {\"state\": ..., \"p\": ...}")
        _fields(e, w, ("state", "p"))
        s = space.state(e["state"], _at(w, "state"))
        if s in seen:
            _fail(_at(w, "state"), f"duplicate initial state {space.values_of(s)}")
        seen.add(s)
        p = _prob(e["p"], _at(w, "p"))
        ps.append(p)
        mu0[s] = p
    total = math.fsum(ps)
    if abs(total - 1.0) > PROB_TOL:
        _fail("/mu0", f"probabilities sum to {total:.12g}, not 1 (tolerance {PROB_TOL})")
    return mu0


# ---------------------------------------------------------------------------- explicit transitions
def _explicit_P(v: Any, space: _Space, actions: tuple[str, ...], terminal: np.ndarray,
                limits: Limits) -> tuple[sp.csr_matrix, ...]:
    n, na = space.n, len(actions)
    rows: list[list[int]] = [[] for _ in actions]
    cols: list[list[int]] = [[] for _ in actions]
    vals: list[list[float]] = [[] for _ in actions]
    has_row = np.zeros((na, n), dtype=bool)
    count = 0
    for t, item in enumerate(_list(v, "/transitions")):
        w = _at("/transitions", t)
        e = _obj(item, w, "an object {\"state\": ..., \"action\": ..., \"next\": [...]}")
        _fields(e, w, ("state", "action", "next"))
        s = space.state(e["state"], _at(w, "state"))
        if terminal[s]:
            _fail(_at(w, "state"), f"state {space.values_of(s)} is terminal; terminal states are made "
                                   f"absorbing automatically, so they take no transition rows")
        a = _action(e["action"], _at(w, "action"), actions)
        if has_row[a, s]:
            _fail(w, f"duplicate row for state {space.values_of(s)} and action {actions[a]!r}")
        has_row[a, s] = True
        nxt = _list(e["next"], _at(w, "next"), nonempty=True)
        count += len(nxt)
        if count > limits.max_transitions:
            _too_large("/transitions", f"more than {limits.max_transitions} transitions")
        seen: set[int] = set()
        ps: list[float] = []
        for j, item2 in enumerate(nxt):
            # Fast path for a well-formed entry (builds no pointer strings); anything else: the checks below.
            if type(item2) is dict and len(item2) == 2 and "p" in item2 and "state" in item2:
                s2, p = space._fast_state(item2["state"]), item2["p"]
                if s2 >= 0 and s2 not in seen and (type(p) is float or type(p) is int) \
                        and 0.0 <= p <= 1.0 + PROB_TOL:
                    seen.add(s2)
                    ps.append(p)
                    if p > 0:
                        rows[a].append(s)
                        cols[a].append(s2)
                        vals[a].append(p)
                    continue
            wj = _at(w, "next", j)
            e2 = _obj(item2, wj, "an object {\"state\": ..., \"p\": ...}")
            _fields(e2, wj, ("state", "p"))
            s2 = space.state(e2["state"], _at(wj, "state"))
            if s2 in seen:
                _fail(_at(wj, "state"),
                      f"duplicate next state {space.values_of(s2)}; list each successor once")
            seen.add(s2)
            p = _prob(e2["p"], _at(wj, "p"))
            ps.append(p)
            if p > 0:
                rows[a].append(s)
                cols[a].append(s2)
                vals[a].append(p)
        total = math.fsum(ps)
        if abs(total - 1.0) > PROB_TOL:
            _fail(_at(w, "next"), f"probabilities sum to {total:.12g}, not 1 (tolerance {PROB_TOL})")
    missing = ~has_row & ~terminal[None, :]
    if missing.any():
        a, s = (int(x) for x in np.argwhere(missing)[0])
        _fail("/transitions", f"no row for state {space.values_of(s)} and action {actions[a]!r} "
                              f"({int(missing.sum())} (state, action) rows missing); every non-terminal "
                              f"state needs one row per action")
    term = np.flatnonzero(terminal)
    out: list[sp.csr_matrix] = []
    for a in range(na):
        r = np.concatenate([np.asarray(rows[a], dtype=np.int64), term])
        c = np.concatenate([np.asarray(cols[a], dtype=np.int64), term])
        x = np.concatenate([np.asarray(vals[a], dtype=float), np.ones(term.size)])
        Pa = sp.csr_matrix((x, (r, c)), shape=(n, n))  # no duplicates: rejected above
        Pa.sort_indices()
        out.append(Pa)
    return tuple(out)


# ---------------------------------------------------------------------------- numeric tables
def _table(v: Any, where: str, shape: tuple[int, ...], axes: str) -> np.ndarray:
    """A finite float array of exactly ``shape`` from a nested list or numpy array; errors name the entry."""
    arr: np.ndarray | None = None
    if isinstance(v, np.ndarray):
        arr = v
    elif _is_seq(v) or _is_number(v):
        try:
            arr = np.asarray(v)
        except (ValueError, TypeError, OverflowError):  # ragged nesting: the walk below names the place
            arr = None
    if arr is not None and arr.dtype.kind in "iuf" and arr.shape == shape and not _has_bool(v, len(shape)):
        out = arr.astype(np.float64)
        bad = ~np.isfinite(out)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            _fail(_at(where, *idx), f"must be finite, got {out[idx]}")
        return out
    _walk(v, where, shape, (), axes)
    return np.asarray(v, dtype=np.float64).reshape(shape)  # the walk accepted every entry


def _has_bool(v: Any, depth: int) -> bool:
    """Whether a nested list holds a boolean (numpy would silently read ``true`` as 1.0)."""
    if isinstance(v, np.ndarray):
        return False  # a numeric array holds no booleans
    leaves = [v]
    for _ in range(depth):
        leaves = list(itertools.chain.from_iterable(leaves))
    return any(issubclass(t, (bool, np.bool_)) for t in set(map(type, leaves)))


def _walk(x: Any, where: str, shape: tuple[int, ...], pos: tuple[int, ...], axes: str) -> None:
    if isinstance(x, np.ndarray) and x.ndim == 0:
        x = x.item()
    loc = "".join(f"[{p}]" for p in pos) or "the table"
    depth = len(pos)
    if depth == len(shape):
        if _is_seq(x) or isinstance(x, Mapping):
            _fail(where, f"shape mismatch: expected shape {shape} ({axes}), but {loc} is {_describe(x)}, "
                         f"not a number")
        _num(x, _at(where, *pos))
        return
    if not _is_seq(x):
        _fail(where, f"shape mismatch: expected shape {shape} ({axes}), but {loc} is {_describe(x)}, "
                     f"not an array of length {shape[depth]}")
    if len(x) != shape[depth]:
        _fail(where, f"shape mismatch: expected shape {shape} ({axes}), but {loc} has length {len(x)}, "
                     f"not {shape[depth]}")
    for k, y in enumerate(x):
        _walk(y, where, shape, pos + (k,), axes)


def _cpt_rows(arr: np.ndarray, where: str) -> np.ndarray:
    """Check a CPT (last axis = next value) and normalise its rows to sum to exactly 1."""
    neg = arr < 0
    if neg.any():
        idx = tuple(int(i) for i in np.argwhere(neg)[0])
        _fail(_at(where, *idx), f"negative probability {arr[idx]}")
    sums = arr.sum(axis=-1)
    bad = np.abs(sums - 1.0) > PROB_TOL
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        _fail(_at(where, *idx), f"probabilities of the next value sum to {sums[idx]:.12g}, not 1 "
                                f"(tolerance {PROB_TOL})")
    # Within tolerance, but a product over many variables would add the errors up: make each row exact.
    return arr / sums[..., None]


# ---------------------------------------------------------------------------- factored transitions (DBN)
def _parse_dbn(v: Any, space: _Space, actions: tuple[str, ...]) -> DBN:
    """The DBN of a factored spec: one entry per variable, next-slice graph acyclic (a cycle names its variables)."""
    w0 = "/transitions"
    tr = _obj(v, w0, "an object {variable: {\"parents\": [...], \"cpt\": {...}}} for a factored model")
    for k in tr:
        space.var(k, _at(w0, k))
    factors: list[Factor] = []
    for i, var in enumerate(space.variables):
        if var not in tr:
            _fail(w0, f"no entry for variable {var!r}; a factored model gives one CPT per variable")
        factors.append(_parse_factor(i, tr[var], _at(w0, var), space, actions))
    return DBN(space.shape, len(actions), tuple(factors), space.variables)


def _parent(p: Any, where: str, space: _Space) -> tuple[int, bool]:
    """``(variable, next slice?)`` of one entry of ``parents``: ``"door"`` (current) or ``"door'"`` (next)."""
    if isinstance(p, str) and p in space.var_index:  # an exact name wins (a name may itself end in ')
        return space.var_index[p], False
    if isinstance(p, str) and p.endswith("'") and p[:-1] in space.var_index:
        return space.var_index[p[:-1]], True
    _fail(where, f"unknown parent {p!r}; a parent is a variable of the current state ({list(space.variables)}) "
                 f"or of the next state, written with a trailing ' (e.g. \"{space.variables[0]}'\")")


def _parse_factor(i: int, v: Any, w: str, space: _Space, actions: tuple[str, ...]) -> Factor:
    """``{"parents": [...], "cpt": {action or "default": table}}`` or the same with ``"function"``."""
    var = space.variables[i]
    e = _obj(v, w, "an object {\"parents\": [...], \"cpt\": {...}} or {\"parents\": [...], \"function\": {...}}")
    kinds = [k for k in ("cpt", "function") if k in e]
    if len(kinds) != 1:
        _fields(e, w, ("parents",), ("cpt", "function"))
        _fail(w, "give exactly one of \"cpt\" (probability tables) or \"function\" (next value tables)"
              if kinds else "missing required field \"cpt\" (or \"function\" for a deterministic variable)")
    kind = kinds[0]
    _fields(e, w, ("parents", kind))
    parents: list[tuple[int, bool]] = []
    for j, p in enumerate(_list(e["parents"], _at(w, "parents"))):
        pp = _parent(p, _at(w, "parents", j), space)
        if pp in parents:
            _fail(_at(w, "parents", j), f"parent {p!r} is listed twice")
        if pp == (i, True):
            _fail(_at(w, "parents", j), f"{var}' cannot be a parent of itself (a cycle of the next slice)")
        parents.append(pp)
    pdims = tuple(space.shape[p] for p, _ in parents)
    names = [space.variables[p] + ("'" if nx else "") for p, nx in parents]
    tabs = _obj(e[kind], _at(w, kind), "an object {action or \"default\": table}")
    for k in tabs:
        if k != "default" and k not in actions:
            _fail(_at(w, kind, k), f"unknown action {k!r}; known: {list(actions)} (or \"default\")")
    parsed: dict[str, np.ndarray] = {}
    for key in tabs:  # each table once, the default too (validated even if every action has its own)
        wk = _at(w, kind, key)
        if kind == "cpt":
            arr = _cpt_rows(_table(tabs[key], wk, pdims + (space.shape[i],), ", ".join(names + [f"next {var}"])), wk)
        else:
            arr = np.eye(space.shape[i])[_function_table(tabs[key], wk, pdims, i, names, space)]
        parsed[key] = arr
    per_action: list[np.ndarray] = []
    for a in actions:
        if a in parsed:
            per_action.append(parsed[a])
        elif "default" in parsed:
            per_action.append(parsed["default"])
        else:
            _fail(_at(w, kind), f"no table for action {a!r} and no \"default\" table")
    # Canonical axis order of ``Factor``: current parents, then next-slice parents, then the own next value.
    cur = [j for j, (_, nx) in enumerate(parents) if not nx]
    nxt = [j for j, (_, nx) in enumerate(parents) if nx]
    perm = cur + nxt + [len(parents)]
    moved: dict[int, np.ndarray] = {}
    out = tuple(moved.setdefault(id(t), np.ascontiguousarray(t.transpose(perm))) for t in per_action)
    return Factor(tuple(parents[j][0] for j in cur), tuple(parents[j][0] for j in nxt), out)


def _function_table(v: Any, where: str, pdims: tuple[int, ...], i: int, names: list[str], space: _Space
                    ) -> np.ndarray:
    """Value indices of a deterministic variable: a nested array of value names, one axis per parent."""
    axes = ", ".join(names) or "no parents: a single value"
    out = np.empty(pdims, dtype=np.int64)

    def walk(x: Any, pos: tuple[int, ...]) -> None:
        if isinstance(x, np.ndarray) and x.ndim == 0:
            x = x.item()
        depth = len(pos)
        if depth == len(pdims):
            if _is_seq(x) or isinstance(x, Mapping):
                _fail(where, f"shape mismatch: expected shape {pdims} ({axes}) of value names, but "
                             f"{''.join(f'[{p}]' for p in pos) or 'the table'} is {_describe(x)}")
            out[pos] = space.value(i, x, _at(where, *pos))
            return
        if not _is_seq(x) or len(x) != pdims[depth]:
            _fail(where, f"shape mismatch: expected shape {pdims} ({axes}) of value names, but "
                         f"{''.join(f'[{p}]' for p in pos) or 'the table'} is {_describe(x)}"
                         + (f" of length {len(x)}" if _is_seq(x) else ""))
        for k, y in enumerate(x):
            walk(y, pos + (k,))

    walk(v, ())
    return out


def _factored_transitions(v: Any, space: _Space, actions: tuple[str, ...], terminal: np.ndarray,
                          limits: Limits) -> TransitionOperator:
    """The DBN's operator (``solver.model.dbn.dbn_transitions`` chooses joint matrices or matrix-free products)."""
    dbn = _parse_dbn(v, space, actions)
    op = DBNTransitions(dbn, terminal, max_joint_entries=limits.max_transitions)
    work = op.work_per_sweep  # planned once: the rule below reads the same plans
    if work > limits.max_work_per_sweep:
        _too_large("/transitions", f"the DBN needs about {work:.3g} flops a sweep over all actions > limit "
                                   f"{limits.max_work_per_sweep}")
    return dbn_transitions(dbn, terminal, limits.max_transitions, op=op)


# ---------------------------------------------------------------------------- objectives
@dataclass(frozen=True)
class _Term:
    vars: tuple[int, ...]
    actions: tuple[int, ...]
    table: np.ndarray  # axes in the order of ``vars``


def _objective(v: Any, where: str, space: _Space, actions: tuple[str, ...],
               terminal: np.ndarray) -> np.ndarray:
    """Expected reward ``r(x, a)``, shape ``(n_actions, n_states)``; non-zero on a terminal state: error."""
    na, n = len(actions), space.n
    R = np.zeros((na, n))
    if _is_seq(v):
        done: set[tuple[int, int]] = set()
        for k, item in enumerate(v):
            w = _at(where, k)
            e = _obj(item, w, "an object {\"state\": ..., \"action\": ..., \"r\": ...}")
            _fields(e, w, ("state", "r"), ("action",))
            s = space.state(e["state"], _at(w, "state"))
            acts = (_action(e["action"], _at(w, "action"), actions),) if "action" in e else tuple(range(na))
            r = _num(e["r"], _at(w, "r"))
            if terminal[s] and r != 0:
                _fail(_at(w, "r"), f"reward {r} in terminal state {space.values_of(s)}; every reward is 0 in "
                                   f"terminal states (SPEC §1)")
            for a in acts:
                if (s, a) in done:
                    _fail(w, f"a second reward for state {space.values_of(s)} and action {actions[a]!r}")
                done.add((s, a))
                R[a, s] = r
        return R
    d = _obj(v, where, "an array of {\"state\", \"action\", \"r\"} entries or an object {\"terms\": [...]}")
    _fields(d, where, ("terms",))
    terms: list[_Term] = []
    for t, item in enumerate(_list(d["terms"], _at(where, "terms"))):
        term = _term_entry(item, _at(where, "terms", t), space, actions)
        terms.append(term)
        tv, acts, tab = list(term.vars), term.actions, term.table
        # Broadcast the table over the whole state grid: its axes to model order, size-1 axes elsewhere.
        order = np.argsort(tv)
        full = [1] * len(space.shape)
        for i in tv:
            full[i] = space.shape[i]
        contrib = np.broadcast_to(np.transpose(tab, order).reshape(full), space.shape).reshape(-1)
        R[list(acts)] += contrib
    _terminal_rewards(terms, tuple(range(len(space.shape))), terminal.reshape(space.shape), space, actions, where,
                      space.n)
    return R


def _terminal_rewards(terms: Sequence[_Term], tvars: tuple[int, ...], ttable: np.ndarray, space: _Space,
                      actions: tuple[str, ...], where: str, max_points: int) -> None:
    """SPEC §1's rule on rewards, the one check of ``compile_spec`` and ``factored_model``: an objective's reward --
    the sum of its terms, for every action -- is 0 in every terminal state (``x`` terminal iff
    ``ttable[x_tvars]``).  Checked on the variables the terms and the terminal set mention, never the others:
    every terminal combination of ``tvars`` with every value of the terms' other variables, when there are at most
    ``max_points`` of them; beyond, each term must be 0 wherever the state is terminal (which implies the rule),
    and a term that is not is refused, since the sum cannot be checked without enumerating.  The error names the
    first term with a non-zero value at the first offending state."""
    if not np.any(ttable):
        return
    pos = {v: j for j, v in enumerate(tvars)}
    rest = sorted({i for t in terms for i in t.vars} - set(tvars))
    term_rows = np.argwhere(ttable)  # the terminal combinations of tvars
    n_rest = math.prod(space.shape[i] for i in rest)

    def points(rows: np.ndarray, others: list[int]) -> np.ndarray:
        """Full states (value indices; variables mentioned nowhere at 0) of every row x every value of others."""
        grid = np.indices([space.shape[i] for i in others]).reshape(len(others), -1).T if others \
            else np.zeros((1, 0), dtype=np.int64)
        X = np.zeros((rows.shape[0] * grid.shape[0], len(space.shape)), dtype=np.int64)
        X[:, list(tvars)] = np.repeat(rows, grid.shape[0], axis=0)
        if others:
            X[:, others] = np.tile(grid, (rows.shape[0], 1))
        return X

    def fail_at(t: int, a: int, x: np.ndarray, val: float, mentioned: list[int]) -> None:
        state = {space.variables[i]: space.domains[i][int(x[i])] for i in sorted(mentioned)}
        what = "terminal state" if len(mentioned) == len(space.shape) else "terminal states with"
        _fail(_at(where, "terms", t, "table"),
              f"reward {val} in {what} {state} (action {actions[a]!r}); every reward is 0 in terminal states "
              f"(SPEC §1): include the variables that define the terminal set in this term and give 0 on "
              f"terminal combinations")

    if term_rows.shape[0] * n_rest <= max_points:  # the rule itself: the sum of the terms
        X = points(term_rows, rest)
        mentioned = sorted(set(tvars) | set(rest))
        for a in range(len(actions)):
            vals = [(t, term.table[tuple(X[:, i] for i in term.vars)]) for t, term in enumerate(terms)
                    if a in term.actions]
            total = sum((v for _, v in vals), np.zeros(X.shape[0]))
            bad = np.flatnonzero(total != 0)
            if bad.size:
                k = int(bad[0])
                t, v = next((t, v) for t, v in vals if v[k] != 0)
                fail_at(t, a, X[k], float(v[k]), mentioned)
        return
    for t, term in enumerate(terms):  # too many combinations: each term alone must vanish on terminal states
        others = [i for i in term.vars if i not in pos]
        if term_rows.shape[0] * math.prod(space.shape[i] for i in others) > max_points:
            _too_large(_at(where, "terms", t), f"checking that this term is 0 in every terminal state needs "
                                               f"{term_rows.shape[0]} terminal combinations x the values of "
                                               f"{[space.variables[i] for i in others]}: more than {max_points}")
        X = points(term_rows, others)
        v = term.table[tuple(X[:, i] for i in term.vars)]
        bad = np.flatnonzero(v != 0)
        if bad.size:
            k = int(bad[0])
            fail_at(t, term.actions[0], X[k], float(v[k]), sorted(set(tvars) | set(others)))


# ============================================================================ canonical form and id
def _jsonable(v: Any, where: str) -> Any:
    """Plain JSON values: dicts with string keys, lists, str, int, finite float (-0.0 -> 0.0), bool, None."""
    if isinstance(v, Mapping):
        out: dict[str, Any] = {}
        for k, x in v.items():
            if not isinstance(k, str):
                _fail(where, f"object keys must be strings, got {k!r}")
            out[k] = _jsonable(x, _at(where, k))
        return out
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist(), where)
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, _at(where, i)) for i, x in enumerate(v)]
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            _fail(where, f"must be finite, got {f}")
        return f + 0.0  # -0.0 -> 0.0
    _fail(where, f"not a JSON value: {type(v).__name__}")


def canonical_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The canonical JSON-ready form of a spec, on which ``spec_id`` is computed.

    Parameters
    ----------
    spec
        A model spec of any kind.

    Returns
    -------
    dict
        Plain JSON values (tuples and numpy arrays as lists, numpy scalars as Python numbers, ``-0.0`` as
        ``0.0``; ints stay ints).  Defaults are written out: for ``"capture"`` every ``CaptureSpec`` field
        (``null`` sensing costs and modes resolved to the costs and modes the generator uses, walls and
        penalty cells sorted), for the other kinds ``name``, ``modes`` and ``task`` (the first objective, so
        that the key order of ``objectives`` cannot change the task without changing the id).  A general spec
        is not otherwise validated here; ``compile_spec`` does that.

    Raises
    ------
    InvalidModelError
        The spec is not a JSON object, has an unknown kind, holds non-JSON or non-finite values, or (capture)
        is invalid.
    """
    d = _obj(spec, "", "a model spec (a JSON object)")
    kind = _kind(d)
    if kind == "capture":
        cs = capture_spec_from_dict(dict(d))
        out = cs.to_dict()
        out["sensing_costs"] = list(cs.costs())
        out["modes"] = [list(m) for m in cs.mode_sets()]
        out["walls"] = sorted(set(cs.walls))
        out["penalty_cells"] = sorted(set(cs.penalty_cells))
        return _jsonable(out, "")
    if kind in IMPORT_KINDS:  # a source: its own fields are its identity (its defaults are the importer's)
        return _jsonable(d, "")
    if kind == "temporal":  # the task's fields, its defaults written out, and the inner model's canonical form
        out = _jsonable(d, "")
        if isinstance(out.get("model"), dict):
            out["model"] = canonical_spec(out["model"])
        out.setdefault("monitor", "always")
        out.setdefault("monitor_cost", 0.0)
        return out
    out = _jsonable(d, "")
    out.setdefault("name", "")
    out.setdefault("modes", [])
    objectives = out.get("objectives")
    if "task" not in out and isinstance(objectives, dict) and objectives:
        out["task"] = next(iter(objectives))
    return out


def spec_id(spec: Mapping[str, Any]) -> str:
    """A stable id of a spec: sha256 (hex) of its canonical JSON.

    Parameters
    ----------
    spec
        A model spec of any kind.

    Returns
    -------
    str
        64 hex digits of ``sha256(json.dumps(canonical_spec(spec), sort_keys=True, separators=(",", ":")))``
        (floats written by ``repr``, ASCII only): the same for specs that differ only in key order, in
        defaults written out or left implicit, or in Python vs JSON containers.
    """
    text = json.dumps(canonical_spec(spec), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


# ============================================================================ export
def model_to_spec(model: CompiledMDP) -> dict[str, Any]:
    """An explicit spec that compiles back to ``model`` (same P, R, mu0, terminal, costs, modes).

    Parameters
    ----------
    model
        Any compiled model (e.g. a capture gridworld).

    Returns
    -------
    dict
        ``{"kind": "explicit", ...}`` with states as arrays of value names in model order.  It lists every
        stored transition of every non-terminal state, so it is as large as the model (for export and
        round-trip tests).  The state arrays are shared between entries: copy before mutating one.  Rewards
        the same for every action are written once without ``"action"``; zero rewards are left out.
    """
    smat = model.state_matrix()
    names = [np.asarray(d, dtype=object)[smat[:, i]] for i, d in enumerate(model.domains)]
    states: list[list[str]] = [list(row) for row in zip(*names, strict=True)]
    live = np.flatnonzero(~model.terminal).tolist()
    transitions: list[dict[str, Any]] = []
    for a, Pa in enumerate(model.joint()):
        Pa = Pa.tocsr().sorted_indices()
        indptr, indices, data = Pa.indptr.tolist(), Pa.indices.tolist(), Pa.data.tolist()
        act = model.actions[a]
        for s in live:
            lo, hi = indptr[s], indptr[s + 1]
            nxt = [{"state": states[c], "p": p} for c, p in zip(indices[lo:hi], data[lo:hi], strict=True)
                   if p != 0]
            transitions.append({"state": states[s], "action": act, "next": nxt})
    objectives: dict[str, list[dict[str, Any]]] = {}
    for j, o in enumerate(model.objectives):
        Rj = model.R[j]
        same = (Rj == Rj[0]).all(axis=0)
        entries: list[dict[str, Any]] = []
        for s in np.flatnonzero((Rj != 0).any(axis=0) & ~model.terminal).tolist():
            if same[s]:
                entries.append({"state": states[s], "r": float(Rj[0, s])})
            else:
                entries.extend({"state": states[s], "action": model.actions[a], "r": float(Rj[a, s])}
                               for a in range(model.n_actions) if Rj[a, s] != 0)
        objectives[o] = entries
    return {
        "kind": "explicit",
        "name": model.name,
        "gamma": float(model.gamma),
        "variables": [{"name": v, "values": list(d)}
                      for v, d in zip(model.variables, model.domains, strict=True)],
        "actions": list(model.actions),
        "transitions": transitions,
        "objectives": objectives,
        "task": model.objectives[model.task],
        "terminal": [states[s] for s in np.flatnonzero(model.terminal).tolist()],
        "mu0": [{"state": states[s], "p": float(model.mu0[s])} for s in np.flatnonzero(model.mu0).tolist()],
        "sensing_costs": {v: float(c) for v, c in zip(model.variables, model.sensing_costs, strict=True)},
        "modes": [{"name": m.name, "attended": [model.variables[i] for i in m.attended]}
                  for m in model.modes],
    }


# ============================================================================ the joint-free form
# Size limits of the joint-free form: nothing state-sized is built, so the product of the domains is not a limit
# (it is still an exact integer), and a DBN of many variables (IPPC's SysAdmin 10: 50) is ordinary.  CPTs and reward
# tables stay held to ``max_transitions`` entries each, actions and modes to their limits.
FACTORED_LIMITS = Limits(max_states=2**62, max_variables=4096)


def factored_limits(limits: Limits | None) -> Limits:
    """The limits of a model kept factored under a caller's ``limits`` (a service's): its caps on the tables, the
    objectives, actions and modes, but ``FACTORED_LIMITS``' number of states and variables (nothing state-sized is
    built); ``None``: ``FACTORED_LIMITS``."""
    if limits is None:
        return FACTORED_LIMITS
    return replace(limits, max_states=FACTORED_LIMITS.max_states,
                   max_variables=max(limits.max_variables, FACTORED_LIMITS.max_variables))


def factored_model(spec: Mapping[str, Any], limits: Limits | None = None) -> FactoredMDP:
    """A model spec as a ``FactoredMDP`` (``solver.model.factored``): its DBN, reward terms, terminal table and
    initial states, without any state-sized array, for models too large to enumerate.

    Every kind with a DBN is accepted: ``factored``, ``capture`` (its ``CaptureSpec.to_factored`` spec) and
    ``rddl`` (the imported spec); ``explicit`` and ``prism`` models list their states and are refused at ``/kind``
    (compile them with ``compile_spec``).  Objectives must be written as ``{"terms": [...]}``; a terminal set as
    ``{"any_of": [...]}`` (or a list of states, over every variable: held to ``limits.max_states``).  ``limits``
    default to ``FACTORED_LIMITS``.  Errors are those of ``compile_spec``, naming the same fields.
    """
    if limits is None:
        limits = FACTORED_LIMITS
    elif not isinstance(limits, Limits):
        raise InvalidOptionError("/limits", f"must be a Limits instance, got {type(limits).__name__}")
    d = _obj(spec, "", "a model spec (a JSON object)")
    kind = _kind(d)
    if kind == "capture":
        return _factored_general(capture_spec_from_dict(dict(d)).to_factored(), limits)
    if kind == "rddl":
        gen = import_source(d, limits)
        try:
            return _factored_general(gen, limits)
        except InvalidModelError as exc:
            raise remap_error(exc, kind) from exc
    if kind != "factored":
        _fail("/kind", f"a {kind!r} model lists its states: online planning needs a DBN (kind \"factored\", "
                       f"\"capture\" or \"rddl\"); compile it with compile_spec instead")
    return _factored_general(d, limits)


def _factored_general(d: Mapping[str, Any], limits: Limits) -> FactoredMDP:
    if "limits" in d:
        _fail("/limits", "limits are not part of the spec; pass solver.model.spec.Limits")
    _fields(d, "", _REQUIRED_TOP, _OPTIONAL_TOP)
    name = _str(d["name"], "/name") if "name" in d and d["name"] != "" else ""
    gamma = _num(d["gamma"], "/gamma")
    if not 0.0 < gamma < 1.0:
        _fail("/gamma", f"must be in (0, 1), got {gamma}")
    space = _variables(d["variables"], limits)
    actions = _actions(d["actions"], limits)
    objectives, obj_names, task = _objectives_and_task(d, limits)
    modes = _modes(d.get("modes", []), space, limits)
    costs = _sensing_costs(d["sensing_costs"], space)
    tvars, ttable = _terminal_table(d.get("terminal"), space, limits)
    states, probs = _initial_states(d, space)
    dbn = _parse_dbn(d["transitions"], space, actions)
    for i, f in enumerate(dbn.factors):
        check_table(_at("/transitions", space.variables[i]), f"the CPT of {space.variables[i]}",
                    (len(actions),) + f.tables[0].shape, limits)
    rewards = tuple(_reward_terms(objectives[o], _at("/objectives", o), space, actions, limits, tvars, ttable)
                    for o in obj_names)
    return FactoredMDP(variables=space.variables, domains=space.domains, actions=actions, dbn=dbn, rewards=rewards,
                       objectives=obj_names, terminal_vars=tvars, terminal_table=ttable, initial_states=states,
                       initial_probs=probs, gamma=gamma, sensing_costs=costs, modes=modes, task=task,
                       name=name).validate()


def _digits(space: _Space, x: Any, where: str) -> list[int]:
    """Value indices of a full state (``{variable: value}`` or values in model order), without a flat index."""
    if isinstance(x, Mapping):
        for k in x:
            if k not in space.var_index:
                _fail(_at(where, str(k)), f"unknown variable {k!r}; known: {list(space.variables)}")
        missing = [v for v in space.variables if v not in x]
        if missing:
            _fail(where, f"missing variable(s) {missing}: a state gives a value to every variable")
        return [space.value(i, x[v], _at(where, v)) for i, v in enumerate(space.variables)]
    if _is_seq(x):
        if len(x) != len(space.variables):
            _fail(where, f"a state as an array has one value per variable in model order; got {len(x)} values")
        return [space.value(i, v, _at(where, i)) for i, v in enumerate(x)]
    _fail(where, f"a state is an object {{variable: value}} or an array of values in model order, got {_describe(x)}")


def _terminal_table(v: Any, space: _Space, limits: Limits) -> tuple[tuple[int, ...], np.ndarray]:
    """``(variables, table)``: ``x`` is terminal iff ``table[x_vars]`` (over the variables the set mentions)."""
    w = "/terminal"
    if v is None:
        return (), np.array(False)
    if isinstance(v, Mapping):
        _fields(v, w, ("any_of",))
        conjs = [space.partial(c, _at(w, "any_of", j)) for j, c in enumerate(_list(v["any_of"], _at(w, "any_of")))]
        tvars = tuple(sorted({i for c in conjs for i in c}))
        tshape = tuple(space.shape[i] for i in tvars)
        check_table(w, "the terminal set's table", tshape, limits)
        table = np.zeros(tshape, dtype=bool)
        for c in conjs:
            table[tuple(c.get(i, slice(None)) for i in tvars)] = True
        return tvars, table
    if _is_seq(v):
        tvars = tuple(range(len(space.variables)))
        if math.prod(space.shape) > Limits().max_states:
            _too_large(w, "a terminal set listed state by state spans every variable; write it as {\"any_of\": "
                          "[...]} for a large model")
        table = np.zeros(space.shape, dtype=bool)
        for k, x in enumerate(v):
            table[tuple(_digits(space, x, _at(w, k)))] = True
        return tvars, table
    _fail(w, f"must be an array of states or an object {{\"any_of\": [...]}}, got {_describe(v)}")


def _initial_states(d: Mapping[str, Any], space: _Space) -> tuple[np.ndarray, np.ndarray]:
    if "mu0" in d and "x0" in d:
        _fail("/x0", "give exactly one of 'mu0' and 'x0'")
    if "x0" in d:
        return np.array([_digits(space, d["x0"], "/x0")], dtype=np.int64), np.ones(1)
    if "mu0" not in d:
        _fail("/mu0", "missing: give the initial distribution 'mu0' or the initial state 'x0'")
    rows: list[list[int]] = []
    ps: list[float] = []
    for k, e in enumerate(_list(d["mu0"], "/mu0", nonempty=True)):
        w = _at("/mu0", k)
        e = _obj(e, w, "an object {\"state\": ..., \"p\": ...}")
        _fields(e, w, ("state", "p"))
        x = _digits(space, e["state"], _at(w, "state"))
        if x in rows:
            _fail(_at(w, "state"), "duplicate initial state")
        rows.append(x)
        ps.append(_prob(e["p"], _at(w, "p")))
    total = math.fsum(ps)
    if abs(total - 1.0) > PROB_TOL:
        _fail("/mu0", f"probabilities sum to {total:.12g}, not 1 (tolerance {PROB_TOL})")
    return np.array(rows, dtype=np.int64), np.array(ps) / total


def _term_entry(item: Any, w: str, space: _Space, actions: tuple[str, ...], limits: Limits | None = None
                ) -> _Term:
    """One entry ``{"vars": [...], "action": ..., "table": ...}`` of an objective's ``terms`` (the one parser of
    both model forms); ``limits``: the table's size is checked against them before it is read (the joint-free
    form, whose states are never listed)."""
    e = _obj(item, w, "an object {\"vars\": [...], \"action\": ..., \"table\": ...}")
    _fields(e, w, ("vars", "table"), ("action",))
    tv: list[int] = []
    for j, x in enumerate(_list(e["vars"], _at(w, "vars"))):
        i = space.var(x, _at(w, "vars", j))
        if i in tv:
            _fail(_at(w, "vars", j), f"variable {x!r} is listed twice")
        tv.append(i)
    acts = (_action(e["action"], _at(w, "action"), actions),) if "action" in e else tuple(range(len(actions)))
    shape = tuple(space.shape[i] for i in tv)
    if limits is not None:
        check_table(_at(w, "table"), "a reward term", (len(actions),) + shape, limits)
    tab = _table(e["table"], _at(w, "table"), shape, ", ".join(space.variables[i] for i in tv) or "a scalar")
    return _Term(vars=tuple(tv), actions=acts, table=tab)


def _reward_terms(v: Any, where: str, space: _Space, actions: tuple[str, ...], limits: Limits,
                  tvars: tuple[int, ...], ttable: np.ndarray) -> tuple[RewardTerm, ...]:
    """An objective's terms, merged by variable set: ``table[a, x_vars]`` with ``vars`` in model order."""
    if _is_seq(v):
        _fail(where, "an objective listed state by state enumerates the states; the joint-free form needs "
                     "{\"terms\": [...]}")
    e0 = _obj(v, where, "an object {\"terms\": [...]}")
    _fields(e0, where, ("terms",))
    na = len(actions)
    merged: dict[tuple[int, ...], np.ndarray] = {}
    raw: list[_Term] = []
    for t, item in enumerate(_list(e0["terms"], _at(where, "terms"))):
        term = _term_entry(item, _at(where, "terms", t), space, actions, limits)
        tv, tab = term.vars, term.table
        order = tuple(int(k) for k in np.argsort(tv))
        key = tuple(tv[k] for k in order)
        acc = merged.setdefault(key, np.zeros((na,) + tuple(space.shape[i] for i in key)))
        acc[list(term.actions)] += np.transpose(tab, order)[None]
        raw.append(term)
    # SPEC §1's zero reward in terminal states, on as many points as compile_spec may list (never the joint)
    _terminal_rewards(raw, tvars, ttable, space, actions, where, Limits().max_states)
    return tuple(RewardTerm(k, tab) for k, tab in merged.items())
