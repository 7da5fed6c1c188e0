"""RDDL in: a domain + instance (text, or a problem of ``rddlrepository``) -> an ordinary ``"factored"`` spec.

The source object (``docs/model-format.md``, "RDDL")::

    {"kind": "rddl", "domain": "<RDDL text or rddlrepository problem name>", "instance": "<RDDL text or id>",
     "gamma": 0.95, "sensing_costs": {"running": 1, "running(c1)": 2}, "modes": "by-object",
     "int_ranges": {"level": [0, 5]}, "name": "..."}

What it becomes (parsed by ``pyRDDLGym``, grounded and evaluated here, exactly):

- every grounded state fluent is a variable (``running(c1)``; bool ``false``/``true``, enum objects, ints in the
  range ``int_ranges`` gives); every grounded intermediate fluent is a variable too, whose CPT has next-slice
  parents (an intra-slice arc, ``"level(c1)'"``), so fluents that share one sampled intermediate value stay
  correlated exactly as RDDL says;
- a fluent's CPT is its CPF evaluated *exactly* for every combination of its parents' values and every action:
  each expression node yields a finite list of outcomes (value, probability), ``Bernoulli``/``Discrete``/
  ``KronDelta`` nodes branch, every other operator combines its operands' outcomes independently (each random
  node of RDDL is its own draw); a distribution whose parameter is itself random is a nested distribution and
  rejected;
- every combination of boolean action fluents with at most ``max-nondef-actions`` non-default values is one action
  (``noop``, ``reboot(c1)``, ``set(x1,y1)+set(x2,y2)``), those violating an action-only precondition dropped;
- the reward is the ``task`` objective, split into one term per addend of its top-level sum (expected value
  where it is random); it may depend on the current state and the action only;
- ``gamma`` is the instance's discount if below 1, else the source must give one (the planner is discounted);
  the instance's horizon and discount are written into the description;
- sensing costs are 1 per variable unless ``sensing_costs`` names a lifted fluent (all its groundings) or a
  grounded one; ``modes`` is ``"by-object"`` (default: one mode per object, attending every variable that has it
  as an argument), ``"by-fluent"`` (one mode per lifted fluent), ``"none"``, or a list of
  ``{"name", "attended": [fluent names, lifted or grounded]}``.

Anything else (real-valued or continuous fluents, other distributions, observation fluents, termination
conditions, state-dependent preconditions, non-boolean actions) is an ``InvalidModelError`` (a 422) that names
the construct and where it is.
"""

from __future__ import annotations

import contextlib
import difflib
import io
import itertools
import math
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NoReturn

import numpy as np

from ...common.errors import InvalidModelError, ModelTooLargeError
from ..limits import Limits
from .sizing import check_domains, check_table
from .text import read_model_text

__all__ = ["RDDLModel", "load_rddl", "rddl_to_spec", "repository_problems"]

_SOURCE_FIELDS = ("kind", "domain", "instance", "gamma", "sensing_costs", "modes", "int_ranges", "name")
# Largest number of outcomes one expression may branch into (a guard against exponential blow-up).
_MAX_OUTCOMES = 4096
# Largest number of action combinations enumerated before the size limits of compile_spec take over.
_MAX_ACTION_COMBOS = 4096


def _fail(where: str, reason: str) -> NoReturn:
    raise InvalidModelError(where, reason)


Key = tuple[str, tuple[str, ...]]  # (lifted name, objects)


def display(key: Key) -> str:
    """``running(c1)``, ``alive(x1,y2)``, ``level`` (a fluent without parameters)."""
    name, objs = key
    return f"{name}({','.join(objs)})" if objs else name


# ============================================================================ loading
def _read_texts(d: Mapping[str, Any]) -> tuple[str, str, str]:
    """(domain text, instance text, label) of a source: RDDL text, or a problem of rddlrepository."""
    dom, inst = d.get("domain"), d.get("instance")
    if not isinstance(dom, str) or not dom.strip():
        _fail("/domain", "required: RDDL domain text, or the name of an rddlrepository problem")
    if "{" in dom and inst is None:
        return dom, "", "text"  # one text holding the domain, non-fluents and instance blocks
    if inst is None or isinstance(inst, bool) or not isinstance(inst, str | int):
        _fail("/instance", "required: RDDL instance text, or an instance id of the rddlrepository problem")
    inst = str(inst)
    if "{" in dom:
        if "{" not in inst:
            _fail("/instance", "the domain is RDDL text, so the instance must be RDDL text too (non-fluents and "
                               "instance blocks)")
        return dom, inst, "text"
    info = _repository_problem(dom)
    try:
        dpath, ipath = info.get_domain(), info.get_instance(inst)
    except Exception:
        _fail("/instance", f"no instance {inst!r} of rddlrepository problem {dom!r}; its instances: "
                           f"{', '.join(info.list_instances())}")
    dtext, itext = read_model_text(dpath), read_model_text(ipath)
    return dtext, itext, f"{dom} instance {inst}"


def _repository() -> Any:
    try:
        from rddlrepository.core.manager import RDDLRepoManager
    except ImportError:
        _fail("/domain", "rddlrepository is not installed (pip install 'attnplan[rddl]'); give the RDDL text instead")
    return RDDLRepoManager()


def _repository_problem(name: str) -> Any:
    """rddlrepository's problem ``name``, or an error that names the close ones (rddlrepository's own error lists
    every problem over many lines)."""
    manager = _repository()
    names = manager.list_problems()
    if name not in names:
        lower = {n.lower(): n for n in names}
        close = [lower[c] for c in difflib.get_close_matches(name.lower(), list(lower), n=3, cutoff=0.6)]
        _fail("/domain", f"{name!r} is neither RDDL text nor an rddlrepository problem"
                         + (f"; close: {', '.join(close)}" if close else "")
                         + " (the problems: attnplan import rddl --list)")
    with contextlib.redirect_stdout(io.StringIO()):  # rddlrepository prints as it loads
        return manager.get_problem(name)


def repository_problems() -> dict[str, list[str]]:
    """Every rddlrepository problem, by name, with its instance ids (the names a ``"domain"`` may give)."""
    manager = _repository()
    out = {}
    for name in sorted(manager.list_problems(), key=str.lower):
        with contextlib.redirect_stdout(io.StringIO()):
            out[name] = list(manager.get_problem(name).list_instances())
    return out


def _parse(domain_text: str, instance_text: str) -> Any:
    try:
        from pyRDDLGym.core.compiler.model import RDDLLiftedModel
        from pyRDDLGym.core.parser.parser import RDDLParser
        from pyRDDLGym.core.parser.reader import RDDLReader
    except ImportError:
        _fail("/kind", "RDDL models need pyRDDLGym (pip install 'attnplan[rddl]')")
    with tempfile.TemporaryDirectory() as tmp:
        dp, ip = os.path.join(tmp, "domain.rddl"), os.path.join(tmp, "instance.rddl")
        with open(dp, "w", encoding="utf-8") as fh:
            fh.write(domain_text)
        with open(ip, "w", encoding="utf-8") as fh:
            fh.write(instance_text)
        quiet = io.StringIO()
        try:
            with contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
                text = RDDLReader(dp, ip).rddltxt
                parser = RDDLParser(lexer=None, verbose=False)
                parser.build()
                ast = parser.parse(text)
                return RDDLLiftedModel(ast)
        except Exception as exc:  # pyRDDLGym's parse and type errors
            where = "/instance" if "instance" in str(exc).lower() and "domain" not in str(exc).lower() else "/domain"
            _fail(where, f"RDDL could not be read by pyRDDLGym: {type(exc).__name__}: {exc}".strip())


# ============================================================================ outcomes
# An outcome list: [(value, probability), ...]; values and probabilities are numpy arrays over the evaluation
# grid (or scalars, broadcast), probabilities summing to 1 pointwise.
Outcomes = list[tuple[Any, Any]]


def _is_zero(v: Any) -> bool:
    return v is not None and not isinstance(v, bool) and np.ndim(v) == 0 and v == 0


def _det(v: Any) -> Outcomes:
    return [(v, 1.0)]


def _nonzero(p: Any) -> bool:
    return bool(np.any(np.asarray(p) != 0))


def _combine(fn: Callable[..., Any], outs: Sequence[Outcomes], where: str) -> Outcomes:
    res: Outcomes = []
    for combo in itertools.product(*outs):
        p: Any = 1.0
        for _, q in combo:
            p = p * q
        if _nonzero(p):
            res.append((fn(*[v for v, _ in combo]), p))
        if len(res) > _MAX_OUTCOMES:
            _fail("/domain", f"{where}: the expression branches into more than {_MAX_OUTCOMES} outcomes")
    return res


def _as_det(outs: Outcomes, what: str, where: str) -> Any:
    """The value of a deterministic outcome list (one outcome, or outcomes with 0/1 masks: ``if`` over the state)."""
    if len(outs) == 1 and np.all(np.asarray(outs[0][1]) == 1):
        return outs[0][0]
    if all(np.all((np.asarray(p) == 0) | (np.asarray(p) == 1)) for _, p in outs):
        masks = [np.asarray(p) == 1 for _, p in outs]
        shape = np.broadcast_shapes(*[np.shape(m) for m in masks], *[np.shape(v) for v, _ in outs])
        return np.select([np.broadcast_to(mk, shape) for mk in masks],
                         [np.broadcast_to(np.asarray(v, float), shape) for v, _ in outs])
    _fail("/domain", f"{where}: nested distribution: the {what} is itself random (unsupported)")


def _n(x: Any) -> Any:
    """Booleans as 0/1 in arithmetic (numpy's ``+`` on booleans would be a logical or)."""
    a = np.asarray(x)
    return a.astype(np.int64) if a.dtype == bool else x


_ARITH: dict[str, Callable[[Any, Any], Any]] = {
    "+": lambda a, b: _n(a) + _n(b), "-": lambda a, b: _n(a) - _n(b), "*": lambda a, b: _n(a) * _n(b),
    "/": lambda a, b: np.divide(_n(a), _n(b)),
}
_REL: dict[str, Callable[[Any, Any], Any]] = {
    ">=": lambda a, b: a >= b, "<=": lambda a, b: a <= b, "<": lambda a, b: a < b, ">": lambda a, b: a > b,
    "==": lambda a, b: a == b, "~=": lambda a, b: a != b,
}
_BOOL: dict[str, Callable[[Any, Any], Any]] = {
    "^": np.logical_and, "&": np.logical_and, "|": np.logical_or,
    "=>": lambda a, b: np.logical_or(np.logical_not(a), b), "<=>": lambda a, b: np.equal(a, b),
}
_FUNC1: dict[str, Callable[[Any], Any]] = {
    "abs": np.abs, "sgn": np.sign, "round": np.round, "floor": np.floor, "ceil": np.ceil, "exp": np.exp,
    "ln": np.log, "sqrt": np.sqrt, "cos": np.cos, "sin": np.sin, "tan": np.tan,
}
_FUNC2: dict[str, Callable[[Any, Any], Any]] = {
    "min": np.minimum, "max": np.maximum, "pow": np.power, "div": np.floor_divide, "mod": np.mod,
}
_AGG = {"sum": "+", "prod": "*", "avg": "+", "minimum": "min", "maximum": "max", "forall": "^", "exists": "|"}


# ============================================================================ the model
@dataclass
class RDDLModel:
    """A parsed, grounded RDDL instance, with the exact evaluator of its expressions."""

    lifted: Any
    label: str
    objects: dict[str, list[str]] = field(default_factory=dict)
    # grounded fluents (key -> value) by kind
    kinds: dict[Key, str] = field(default_factory=dict)
    defaults: dict[Key, Any] = field(default_factory=dict)
    nonfluents: dict[Key, Any] = field(default_factory=dict)
    domains: dict[Key, tuple[str, ...]] = field(default_factory=dict)
    ranges: dict[str, str] = field(default_factory=dict)
    int_lo: dict[Key, int] = field(default_factory=dict)
    # static values of subexpressions under a binding (keyed by the node's id: the AST lives as long as the model)
    _static: dict[tuple[int, tuple[tuple[str, str], ...]], Any] = field(default_factory=dict)

    # ------------------------------------------------------------ helpers
    def grounded(self, name: str) -> list[Key]:
        types = self.lifted.variable_params.get(name) or []
        return [(name, tuple(objs)) for objs in itertools.product(*[self.objects[t] for t in types])]

    def _values(self, name: str, flat: Any) -> dict[Key, Any]:
        keys = self.grounded(name)
        if not isinstance(flat, list | tuple | np.ndarray):
            flat = [flat] * len(keys)
        return dict(zip(keys, list(flat), strict=True))

    def literal(self, s: str) -> tuple[str, int] | None:
        """(enum type, index) of an object literal ``@red`` / ``red``, or None."""
        name = s[1:] if s.startswith("@") else s
        for t, objs in self.objects.items():
            if name in objs:
                return t, objs.index(name)
        return None

    def key_of(self, e: Any, bind: Mapping[str, str], where: str) -> Key:
        name, params = e.args
        objs = []
        for p in params or []:
            if not isinstance(p, str):
                _fail("/domain", f"{where}: nested pvariable arguments are not supported ({name})")
            if p.startswith("?"):
                if p not in bind:
                    _fail("/domain", f"{where}: free parameter {p} in {name}")
                objs.append(bind[p])
            else:
                objs.append(p[1:] if p.startswith("@") else p)
        return name, tuple(objs)

    # ------------------------------------------------------------ scope (which grounded fluents an expression reads)
    def scope(self, e: Any, bind: Mapping[str, str], where: str, out: set[Key]) -> None:
        etype, op = e.etype
        if etype == "constant":
            return
        if etype == "pvar":
            name, params = e.args
            if params is None and (name.startswith("?") or self.literal(name) is not None) and \
                    name.rstrip("'") not in self.lifted.variable_types:
                return
            key = self.key_of(e, bind, where)
            if key[0] not in self.lifted.variable_types:
                _fail("/domain", f"{where}: unknown fluent {key[0]}")
            if self.lifted.variable_types[key[0]] != "non-fluent":
                out.add(key)
            return
        if etype == "aggregation":
            tvars = [a[1] for a in e.args if isinstance(a, tuple) and a[0] == "typed_var"]
            body = e.args[-1]
            for b in self._bindings(tvars, bind):
                self.scope(body, b, where, out)
            return
        # parts fixed by the non-fluents alone prune what is read: ``CONNECTED(?y,?x) ^ running(?y)`` reads
        # ``running(?y)`` only where the two are connected, ``if (NF) then A else B`` only one branch
        if etype == "boolean" and op in ("^", "&") and any(self.static(a, bind, where) is False for a in e.args):
            return
        if etype == "boolean" and op == "|" and any(self.static(a, bind, where) is True for a in e.args):
            return
        if etype == "arithmetic" and op == "*" and any(_is_zero(self.static(a, bind, where)) for a in e.args):
            return
        if etype == "control" and op == "if":
            c = self.static(e.args[0], bind, where)
            if c is not None:
                self.scope(e.args[1] if c else e.args[2], bind, where, out)
                return
        if etype == "control" and op == "switch":
            self.scope(e.args[0], bind, where, out)
            for case in e.args[1:]:
                self.scope(case[1][1] if case[0] == "case" else case[1], bind, where, out)
            return
        if etype == "randomvar" and op in ("Discrete", "UnnormDiscrete"):
            for a in e.args[1:]:
                self.scope(a[1][1], bind, where, out)
            return
        for a in (e.args if etype != "func" and etype != "randomvar" else e.args):
            if hasattr(a, "etype"):
                self.scope(a, bind, where, out)

    def static(self, e: Any, bind: Mapping[str, str], where: str) -> Any:
        """The value of ``e`` if the non-fluents alone fix it (a scalar), else None."""
        if not hasattr(e, "etype"):
            return None
        memo = (id(e), tuple(sorted(bind.items())))
        if memo in self._static:
            return self._static[memo]
        sc: set[Key] = set()
        self.scope(e, bind, where, sc)
        out = None
        if not sc:
            outs = self.ev(e, bind, {}, where)
            if len(outs) == 1 and np.ndim(outs[0][0]) == 0 and np.ndim(outs[0][1]) == 0:
                v = outs[0][0]
                out = bool(v) if isinstance(v, bool | np.bool_) else v
        self._static[memo] = out
        return out

    def _bindings(self, tvars: Sequence[tuple[str, str]], bind: Mapping[str, str]) -> list[dict[str, str]]:
        res = []
        for objs in itertools.product(*[self.objects[t] for _, t in tvars]):
            b = dict(bind)
            b.update({v: o for (v, _), o in zip(tvars, objs, strict=True)})
            res.append(b)
        return res

    # ------------------------------------------------------------ exact evaluation
    def ev(self, e: Any, bind: Mapping[str, str], env: Mapping[Key, Any], where: str) -> Outcomes:
        etype, op = e.etype
        if etype == "constant":
            return _det(e.args)
        if etype == "pvar":
            name, params = e.args
            if params is None and name.startswith("?"):
                obj = bind.get(name)
                lit = self.literal(obj) if obj is not None else None
                if lit is None:
                    _fail("/domain", f"{where}: free parameter {name} used as a value")
                return _det(lit[1])
            if params is None and name not in self.lifted.variable_types and name.rstrip("'") not in \
                    self.lifted.variable_types:
                lit = self.literal(name)
                if lit is None:
                    _fail("/domain", f"{where}: unknown name {name}")
                return _det(lit[1])
            key = self.key_of(e, bind, where)
            if key in self.nonfluents:
                return _det(self.nonfluents[key])
            if key not in env:
                _fail("/domain", f"{where}: {display(key)} is not available here (a fluent read out of order)")
            return _det(env[key])
        # the same pruning as ``scope``: what the non-fluents fix is not evaluated further
        if etype == "boolean" and op in ("^", "&") and any(self.static(a, bind, where) is False for a in e.args):
            return _det(False)
        if etype == "boolean" and op == "|" and any(self.static(a, bind, where) is True for a in e.args):
            return _det(True)
        if etype == "arithmetic" and op == "*" and any(_is_zero(self.static(a, bind, where)) for a in e.args):
            return _det(0)
        if etype == "control" and op == "if":
            c = self.static(e.args[0], bind, where)
            if c is not None:
                return self.ev(e.args[1] if c else e.args[2], bind, env, where)
        if etype == "arithmetic":
            args = [self.ev(a, bind, env, where) for a in e.args]
            if op == "-" and len(args) == 1:
                return _combine(lambda a: -_n(a), args, where)
            return self._fold(_ARITH[op], args, where)
        if etype == "relational":
            return _combine(_REL[op], [self.ev(a, bind, env, where) for a in e.args], where)
        if etype == "boolean":
            args = [self.ev(a, bind, env, where) for a in e.args]
            if op == "~":
                return _combine(np.logical_not, args, where)
            return self._fold(_BOOL[op], args, where)
        if etype == "aggregation":
            if op not in _AGG:
                _fail("/domain", f"{where}: aggregation {op} is not supported")
            tvars = [a[1] for a in e.args if isinstance(a, tuple) and a[0] == "typed_var"]
            body = e.args[-1]
            parts = [self.ev(body, b, env, where) for b in self._bindings(tvars, bind)]
            sym = _AGG[op]
            fn = _ARITH.get(sym) or _BOOL.get(sym) or _FUNC2[sym]
            res = self._fold(fn, parts, where)
            if op == "avg":
                res = _combine(lambda a: a / len(parts), [res], where)
            return res
        if etype == "func":
            args = [self.ev(a, bind, env, where) for a in e.args]
            if op in _FUNC1 and len(args) == 1:
                return _combine(_FUNC1[op], args, where)
            if op in _FUNC2 and len(args) == 2:
                return _combine(_FUNC2[op], args, where)
            _fail("/domain", f"{where}: function {op} with {len(args)} argument(s) is not supported")
        if etype == "control":
            return self._control(e, op, bind, env, where)
        if etype == "randomvar":
            return self._random(e, op, bind, env, where)
        _fail("/domain", f"{where}: unsupported construct {etype} {op}")

    def _fold(self, fn: Callable[[Any, Any], Any], args: list[Outcomes], where: str) -> Outcomes:
        res = args[0]
        for a in args[1:]:
            res = _combine(fn, [res, a], where)
        return res

    def _control(self, e: Any, op: str, bind: Mapping[str, str], env: Mapping[Key, Any], where: str) -> Outcomes:
        pred = self.ev(e.args[0], bind, env, where)
        if op == "if":
            branches: list[tuple[Callable[[Any], Any], Any]] = [
                (lambda v: np.asarray(v, dtype=bool), e.args[1]), (lambda v: ~np.asarray(v, dtype=bool), e.args[2])]
        else:
            branches = []
            default = None
            cases = []
            for case in e.args[1:]:
                if case[0] == "case":
                    lit = case[1][0]
                    litv = lit.args if hasattr(lit, "etype") and lit.etype[0] == "constant" else lit
                    if hasattr(litv, "etype"):
                        litv = litv.args[0]
                    if isinstance(litv, str):
                        found = self.literal(litv)
                        if found is None:
                            _fail("/domain", f"{where}: unknown switch case {litv}")
                        litv = found[1]
                    cases.append(litv)
                    branches.append(((lambda c: (lambda v: np.asarray(v) == c))(litv), case[1][1]))
                else:
                    default = case[1]
            if default is not None:
                branches.append(((lambda cs: (lambda v: ~np.isin(np.asarray(v), cs)))(cases), default))
        res: Outcomes = []
        for vc, pc in pred:
            for test, sub in branches:
                mask = test(vc)
                if not np.any(mask):
                    continue
                for v, p in self.ev(sub, bind, env, where):
                    q = pc * p * mask
                    if _nonzero(q):
                        res.append((v, q))
        if len(res) > _MAX_OUTCOMES:
            _fail("/domain", f"{where}: the expression branches into more than {_MAX_OUTCOMES} outcomes")
        return res

    def _random(self, e: Any, op: str, bind: Mapping[str, str], env: Mapping[Key, Any], where: str) -> Outcomes:
        if op in ("KronDelta", "DiracDelta"):
            return self.ev(e.args[0], bind, env, where)
        if op == "Bernoulli":
            p = np.asarray(_as_det(self.ev(e.args[0], bind, env, where), "Bernoulli parameter", where), float)
            if np.any((p < 0) | (p > 1)):
                _fail("/domain", f"{where}: Bernoulli parameter outside [0, 1]")
            return [(True, p), (False, 1.0 - p)]
        if op in ("Discrete", "UnnormDiscrete"):
            res = []
            total: Any = 0.0
            for case in e.args[1:]:
                lit, pe = case[1]
                found = self.literal(lit)
                if found is None:
                    _fail("/domain", f"{where}: unknown value {lit} in {op}")
                p = np.asarray(_as_det(self.ev(pe, bind, env, where), f"{op} probability", where), float)
                if np.any(p < 0):
                    _fail("/domain", f"{where}: negative probability in {op}")
                res.append((found[1], p))
                total = total + p
            if op == "UnnormDiscrete":
                res = [(v, p / total) for v, p in res]
            elif np.any(np.abs(np.asarray(total) - 1.0) > 1e-9):
                _fail("/domain", f"{where}: the probabilities of Discrete do not sum to 1")
            return [(v, p) for v, p in res if _nonzero(p)]
        _fail("/domain", f"{where}: unsupported distribution {op} (discrete Bernoulli, Discrete, UnnormDiscrete "
                         "and KronDelta are supported)")


def load_rddl(d: Mapping[str, Any]) -> RDDLModel:
    """Parse an ``rddl`` source and ground its fluents (no CPT is evaluated yet)."""
    dt, it, label = _read_texts(d)
    lifted = _parse(dt, it)
    m = RDDLModel(lifted=lifted, label=label)
    m.objects = {t: [o[1:] if o.startswith("@") else o for o in objs]
                 for t, objs in lifted.type_to_objects.items()}
    if lifted.observ_fluents:
        _fail("/domain", f"observation fluents (a POMDP: {sorted(lifted.observ_fluents)}) are not supported; "
                         "attnplan models full observation with a sensing cost: use the MDP version")
    if lifted.terminations:
        _fail("/domain", "termination conditions are not supported")
    int_ranges = d.get("int_ranges", {})
    if not isinstance(int_ranges, Mapping):
        _fail("/int_ranges", "must be an object {fluent: [lo, hi]}")
    for name in int_ranges:
        if name not in lifted.variable_types or lifted.variable_types[name] not in ("state-fluent", "interm-fluent"):
            _fail(f"/int_ranges/{name}", f"not a state or intermediate fluent of the domain: {name!r}")
    for name, vt in lifted.variable_types.items():
        if vt == "next-state-fluent":
            continue
        rng = lifted.variable_ranges[name]
        if vt == "non-fluent":
            for k, v in m._values(name, lifted.non_fluents[name]).items():
                m.nonfluents[k] = _value_of(m, rng, v)
            continue
        if vt in ("observ-fluent",):
            continue
        kind = {"state-fluent": "state", "interm-fluent": "interm", "derived-fluent": "interm",
                "action-fluent": "action"}.get(vt)
        if kind is None:
            _fail("/domain", f"fluent {name}: unsupported fluent type {vt}")
        store = {"state": lifted.state_fluents, "action": lifted.action_fluents}.get(kind)
        flat = store[name] if store is not None else None
        keys = m.grounded(name)
        values = m._values(name, flat) if flat is not None else dict.fromkeys(keys)
        for k in keys:
            m.kinds[k] = kind
        if kind == "action":
            if rng != "bool":
                _fail("/domain", f"action fluent {name} is {rng}: only boolean action fluents are supported")
            for k in keys:
                m.defaults[k] = bool(values[k])
            continue
        if rng == "bool":
            dom: tuple[str, ...] = ("false", "true")
        elif rng == "int":
            r = int_ranges.get(name)
            if not (isinstance(r, list | tuple) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                         for x in r) and r[0] <= r[1]):
                _fail(f"/int_ranges/{name}", f"int fluent {name} needs a finite range [lo, hi] (integers) here")
            dom = tuple(str(x) for x in range(r[0], r[1] + 1))
            for k in keys:
                m.int_lo[k] = r[0]
        elif rng in m.objects:
            dom = tuple(m.objects[rng])
        else:
            _fail("/domain", f"{kind} fluent {name} is {rng}-valued: only bool, int (with int_ranges) and enum "
                             "fluents are supported")
        m.ranges[name] = rng
        for k in keys:
            m.domains[k] = dom
            v = values[k]
            m.defaults[k] = _value_of(m, rng, v) if v is not None else None
    return m


def _value_of(m: RDDLModel, rng: str, v: Any) -> Any:
    """A fluent value as the evaluator holds it: bool, number, or the index of an enum object."""
    if isinstance(v, str):
        lit = m.literal(v)
        if lit is None:
            _fail("/instance", f"unknown object {v!r}")
        return lit[1]
    return v


# ============================================================================ to a factored spec
def _index_of(m: RDDLModel, key: Key, v: Any) -> Any:
    """Domain index of evaluated values of fluent ``key`` (bool -> 0/1, int -> v - lo, enum -> index)."""
    rng = m.ranges[key[0]]
    if rng == "bool":
        return np.asarray(v, dtype=bool).astype(np.int64)
    if rng == "int":
        a = np.asarray(v)
        if np.any(a != np.round(a)):
            _fail("/domain", f"cpf of {display(key)}: a non-integer value")
        return a.astype(np.int64) - m.int_lo[key]
    return np.asarray(v, dtype=np.int64)


def _actions(m: RDDLModel) -> tuple[list[str], list[dict[Key, bool]]]:
    fluents = [k for k, kind in m.kinds.items() if kind == "action"]
    lifted = m.lifted
    maxnd = lifted.max_allowed_actions
    n = len(fluents)
    k_max = n if not isinstance(maxnd, int) or maxnd >= n else maxnd
    count = sum(math.comb(n, k) for k in range(k_max + 1))
    if count > _MAX_ACTION_COMBOS:
        _fail("/instance", f"{n} boolean action fluents with max-nondef-actions {maxnd} give {count} actions "
                           f"(> {_MAX_ACTION_COMBOS})")
    names, assigns = [], []
    for k in range(k_max + 1):
        for combo in itertools.combinations(range(n), k):
            a = {f: m.defaults[f] for f in fluents}
            for i in combo:
                a[fluents[i]] = not m.defaults[fluents[i]]
            names.append("+".join(display(fluents[i]) for i in combo) or "noop")
            assigns.append(a)
    # preconditions that read only actions (and non-fluents) filter the combinations
    keep = list(range(len(names)))
    for j, pre in enumerate(lifted.preconditions):
        sc: set[Key] = set()
        m.scope(pre, {}, f"action precondition {j}", sc)
        if any(m.kinds[k] != "action" for k in sc):
            _fail("/domain", f"action precondition {j} reads the state ({', '.join(sorted(display(k) for k in sc))})"
                             ": state-dependent action sets are not supported")
        env = {f: np.array([assigns[i][f] for i in keep]) for f in fluents}
        outs = m.ev(pre, {}, env, f"action precondition {j}")
        ok = np.zeros(len(keep), bool)
        for v, p in outs:
            ok |= np.broadcast_to(np.asarray(v, bool) & (np.asarray(p) > 0), ok.shape)
        keep = [i for i, good in zip(keep, ok, strict=True) if good]
    if not keep:
        _fail("/domain", "the action preconditions allow no action")
    return [names[i] for i in keep], [assigns[i] for i in keep]


def _grid(m: RDDLModel, parents: Sequence[Key], acts: list[dict[Key, bool]]) -> tuple[dict[Key, Any], tuple[int, ...]]:
    """Environment arrays over the grid (action, parent_1, ..., parent_k) for the given parents."""
    dims = tuple(len(m.domains[p]) for p in parents)
    shape = (len(acts), *dims)
    env: dict[Key, Any] = {}
    idx = np.indices(shape, sparse=True)
    for j, p in enumerate(parents):
        i = idx[j + 1]
        rng = m.ranges[p[0]]
        env[p] = i.astype(bool) if rng == "bool" else (i + m.int_lo[p] if rng == "int" else i)
    for f in (k for k, kind in m.kinds.items() if kind == "action"):
        env[f] = np.array([a[f] for a in acts]).reshape((-1,) + (1,) * len(dims))
    return env, shape


def _cpt(m: RDDLModel, key: Key, expr: Any, bind: Mapping[str, str], parents: Sequence[Key],
         acts: list[dict[Key, bool]]) -> np.ndarray:
    where = f"cpf of {display(key)}"
    env, shape = _grid(m, parents, acts)
    outs = m.ev(expr, bind, env, where)
    nd = len(m.domains[key])
    table = np.zeros((*shape, nd))
    for v, p in outs:
        iv = np.broadcast_to(_index_of(m, key, v), shape)
        pb = np.broadcast_to(np.asarray(p, float), shape)
        if np.any((pb > 0) & ((iv < 0) | (iv >= nd))):
            _fail("/domain", f"{where}: a next value outside the domain {list(m.domains[key])}")
        for j in range(nd):
            table[..., j] += np.where(iv == j, pb, 0.0)
    if np.any(np.abs(table.sum(-1) - 1.0) > 1e-9):
        _fail("/domain", f"{where}: probabilities do not sum to 1 (internal consistency check)")
    return table


def _split_sum(m: RDDLModel, e: Any, bind: Mapping[str, str], sign: float,
               out: list[tuple[float, Any, dict[str, str]]]) -> None:
    """Flatten the top-level sum of the reward into signed addends (each with its own bindings)."""
    etype, op = e.etype
    if etype == "arithmetic" and op == "+":
        for a in e.args:
            _split_sum(m, a, bind, sign, out)
    elif etype == "arithmetic" and op == "-" and len(e.args) == 2:
        _split_sum(m, e.args[0], bind, sign, out)
        _split_sum(m, e.args[1], bind, -sign, out)
    elif etype == "aggregation" and op == "sum":
        tvars = [a[1] for a in e.args if isinstance(a, tuple) and a[0] == "typed_var"]
        for b in m._bindings(tvars, bind):
            _split_sum(m, e.args[-1], b, sign, out)
    else:
        out.append((sign, e, dict(bind)))


def _reward_terms(m: RDDLModel, names: list[str], acts: list[dict[Key, bool]], limits: Any) -> list[dict[str, Any]]:
    addends: list[tuple[float, Any, dict[str, str]]] = []
    _split_sum(m, m.lifted.reward, {}, 1.0, addends)
    by_scope: dict[tuple[Key, ...], np.ndarray] = {}
    for sign, e, bind in addends:
        sc: set[Key] = set()
        m.scope(e, bind, "reward", sc)
        bad = [k for k in sc if m.kinds.get(k) not in ("action", "state")]
        if bad or any(k[0].endswith("'") for k in sc):
            _fail("/domain", "reward: reads intermediate or next-state fluents "
                             f"({', '.join(display(k) for k in bad)}): the reward must depend on the current state "
                             "and the action only")
        svars = tuple(sorted((k for k in sc if m.kinds[k] == "state"), key=_order_key(m)))
        check_table("/domain", f"a reward term over {[display(k) for k in svars]} (actions x their values)",
                    (len(acts), *(len(m.domains[k]) for k in svars)), limits)
        env, shape = _grid(m, svars, acts)
        val = np.zeros(shape)
        for v, p in m.ev(e, bind, env, "reward"):
            val = val + np.broadcast_to(np.asarray(v, float) * np.asarray(p, float), shape)
        by_scope[svars] = by_scope.get(svars, 0) + sign * val
    terms: list[dict[str, Any]] = []
    for svars, tab in by_scope.items():
        vars_ = [display(k) for k in svars]
        base = tab[0]
        if np.any(base != 0):
            terms.append({"vars": vars_, "table": base})
        for a, name in enumerate(names):
            diff = tab[a] - base
            if np.any(diff != 0):
                terms.append({"vars": vars_, "action": name, "table": diff})
    if not terms:
        terms.append({"vars": [], "table": 0.0})
    return terms


def _order_key(m: RDDLModel) -> Callable[[Key], int]:
    order = {k: i for i, k in enumerate(m.domains)}
    return lambda k: order[k]


def _cost_and_modes(d: Mapping[str, Any], m: RDDLModel, variables: list[Key]) -> tuple[dict[str, float], Any]:
    names = {display(k): k for k in variables}
    lifted_names = {k[0] for k in variables}
    costs = {display(k): 1.0 for k in variables}
    sc = d.get("sensing_costs", {})
    if not isinstance(sc, Mapping):
        _fail("/sensing_costs", "must be an object {fluent (lifted or grounded): cost}")
    for name, c in sorted(sc.items(), key=lambda kv: kv[0] in names):  # lifted first, grounded override
        w = f"/sensing_costs/{name}"
        if isinstance(c, bool) or not isinstance(c, int | float) or not math.isfinite(c) or c < 0:
            _fail(w, f"must be a finite number >= 0, got {c!r}")
        if name in names:
            costs[name] = float(c)
        elif name in lifted_names:
            for k in variables:
                if k[0] == name:
                    costs[display(k)] = float(c)
        else:
            _fail(w, f"not a state or intermediate fluent: {name!r} (lifted or grounded, e.g. "
                     f"{next(iter(names))!r})")
    spec_modes = d.get("modes", "by-object")
    modes: list[dict[str, Any]] = []
    att: list[str]
    if spec_modes == "none":
        pass
    elif spec_modes == "by-object":
        for t, objs in m.objects.items():
            for o in objs:
                att = [display(k) for k in variables if o in k[1]]
                if att and len(att) < len(variables):
                    modes.append({"name": o if sum(o in ob for ob in m.objects.values()) == 1 else f"{t}:{o}",
                                  "attended": att})
    elif spec_modes == "by-fluent":
        for lf in dict.fromkeys(k[0] for k in variables):
            att = [display(k) for k in variables if k[0] == lf]
            if len(att) < len(variables):
                modes.append({"name": lf, "attended": att})
    elif isinstance(spec_modes, list):
        for i, mo in enumerate(spec_modes):
            w = f"/modes/{i}"
            if not isinstance(mo, Mapping) or set(mo) - {"name", "attended"} or "attended" not in mo:
                _fail(w, "must be an object {\"name\": ..., \"attended\": [fluent names]}")
            att_in = mo["attended"]
            if not isinstance(att_in, list) or not att_in:
                _fail(f"{w}/attended", "must be a non-empty array of fluent names")
            att = []
            for j, a in enumerate(att_in):
                if a in names:
                    att.append(a)
                elif a in lifted_names:
                    att.extend(display(k) for k in variables if k[0] == a)
                else:
                    _fail(f"{w}/attended/{j}", f"not a state or intermediate fluent: {a!r}")
            modes.append({"name": mo.get("name", f"mode{i}"), "attended": list(dict.fromkeys(att))})
    else:
        _fail("/modes", f"must be \"by-object\", \"by-fluent\", \"none\" or an array of modes, got {spec_modes!r}")
    return costs, modes


def rddl_to_spec(d: Mapping[str, Any], limits: Any = None) -> dict[str, Any]:
    """The ordinary ``"factored"`` spec of an ``{"kind": "rddl", ...}`` source (see the module docstring).

    ``limits`` (``solver.model.limits.Limits``, its defaults when None) are checked before anything state-sized is
    built: the groundings' count and the product of their domains, the actions, and the size of every CPT and
    reward table before it is allocated (``ModelTooLargeError``).

    Raises
    ------
    InvalidModelError
        The source is malformed or uses an unsupported construct (``field`` names the source field; the reason
        names the construct and the CPF it is in).
    ModelTooLargeError
        The source exceeds ``limits``.
    """
    if limits is None:
        limits = Limits()
    for k in d:
        if k not in _SOURCE_FIELDS:
            _fail(f"/{k}", f"unknown field; an rddl source has {list(_SOURCE_FIELDS)}")
    m = load_rddl(d)
    lifted = m.lifted
    variables = list(m.domains)  # state fluents, then intermediate ones, in declaration order
    if not variables:
        _fail("/domain", "no state fluents")
    check_domains("/instance", [display(k) for k in variables], [len(m.domains[k]) for k in variables], limits)
    names, acts = _actions(m)  # at most _MAX_ACTION_COMBOS; compile_spec holds them to max_actions
    cpt_entries = 0
    transitions: dict[str, Any] = {}
    for key in variables:
        lname = key[0] + "'" if m.kinds[key] == "state" else key[0]
        if lname not in lifted.cpfs:
            _fail("/domain", f"no cpf for {display(key)}")
        params, expr = lifted.cpfs[lname]
        bind = {p: o for (p, _), o in zip(params or [], key[1], strict=True)}
        sc: set[Key] = set()
        m.scope(expr, bind, f"cpf of {display(key)}", sc)
        cur = sorted((k for k in sc if m.kinds.get(k) == "state"), key=_order_key(m))
        nxt_keys = {(k[0][:-1], k[1]) for k in sc if k[0].endswith("'")}
        nxt_keys |= {k for k in sc if m.kinds.get(k) == "interm"}
        nxt = sorted(nxt_keys, key=_order_key(m))
        if key in nxt:
            _fail("/domain", f"cpf of {display(key)} reads its own next value")
        parents = cur + nxt
        # the evaluator reads next-slice parents under their RDDL names (primed state fluents, plain interm ones)
        eval_parents = cur + [((k[0] + "'", k[1]) if m.kinds[k] == "state" else k) for k in nxt]
        for ep, p in zip(eval_parents, parents, strict=True):
            m.domains.setdefault(ep, m.domains[p])
            m.int_lo.setdefault(ep, m.int_lo.get(p, 0))
            m.kinds.setdefault(ep, "next")
        # the table's size is known from the parents' domains: checked before it (or its grid) is allocated
        shape = (len(acts), *(len(m.domains[p]) for p in eval_parents), len(m.domains[key]))
        check_table("/domain", f"the CPT of {display(key)} (actions x its parents' values x its values)", shape,
                    limits)
        cpt_entries += math.prod(shape)
        if cpt_entries > limits.max_transitions:
            raise ModelTooLargeError("/domain", f"the CPTs up to {display(key)} hold {cpt_entries:.3g} entries "
                                                f"> limit {limits.max_transitions}")
        tab = _cpt(m, key, expr, bind, eval_parents, acts)
        groups: dict[bytes, list[int]] = {}
        for a in range(len(acts)):
            groups.setdefault(np.ascontiguousarray(tab[a]).tobytes(), []).append(a)
        main = max(groups.values(), key=len)
        cpt: dict[str, Any] = {"default": tab[main[0]]}
        for members in groups.values():
            if members is not main:
                for a in members:
                    cpt[names[a]] = tab[a]
        transitions[display(key)] = {
            "parents": [display(p) for p in cur] + [display(p) + "'" for p in nxt], "cpt": cpt}
    for dk in list(m.domains):
        if dk not in variables:
            del m.domains[dk]
    costs, modes = _cost_and_modes(d, m, variables)
    x0 = {}
    for vk in variables:
        v = m.defaults[vk]
        if v is None:  # an intermediate variable: its first value
            v = m.int_lo[vk] if m.ranges[vk[0]] == "int" else 0
        x0[display(vk)] = m.domains[vk][int(_index_of(m, vk, v))]
    disc, horizon = float(lifted.discount), lifted.horizon
    gamma = d.get("gamma", disc if disc < 1 else None)
    if gamma is None:
        _fail("/gamma", f"the instance has discount {disc} (horizon {horizon}); attnplan plans with a discount in "
                        "(0, 1): give \"gamma\"")
    name = d.get("name") or f"{lifted.domain_name}/{lifted.instance_name}"
    return {
        "kind": "factored",
        "name": name,
        "description": f"RDDL {m.label}: horizon {horizon}, discount {disc}, max-nondef-actions "
                       f"{lifted.max_allowed_actions}; planned with gamma {gamma}",
        "gamma": gamma,
        "variables": [{"name": display(k), "values": list(m.domains[k])} for k in variables],
        "actions": names,
        "transitions": transitions,
        "objectives": {"reward": {"terms": _reward_terms(m, names, acts, limits)}},
        "task": "reward",
        "x0": x0,
        "sensing_costs": costs,
        "modes": modes,
    }
