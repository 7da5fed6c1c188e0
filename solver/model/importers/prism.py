"""PRISM in: a PRISM program built by ``stormpy`` (with state valuations and choice labels) -> an ``"explicit"`` spec.

The source object (``docs/model-format.md``, "PRISM")::

    {"kind": "prism", "program": "<PRISM text>", "constants": {"p": 0.8}, "gamma": 0.9,
     "sensing_costs": {"x": 2}, "modes": "by-module", "name": "..."}

- module variables (bool, bounded int) are the variables, in declaration order (globals first);
- command labels are the actions (unlabelled commands: ``tau``; a DTMC has the one action ``step``); a label not
  enabled in a state behaves there as the state's first enabled choice (duplicating a choice changes neither the
  maximal nor the minimal value), two choices with one label in one state are rejected;
- reward structures are the objectives (state and state-action rewards; the first is the task); transition
  rewards are rejected;
- product states the program cannot reach are terminal (absorbing, zero reward), so values at reachable states
  are Storm's; ``gamma`` is required (PRISM has no discount);
- sensing costs 1 per variable unless named; ``modes``: ``"by-module"`` (default, one mode per module when there
  are several), ``"none"`` or a list of ``{"name", "attended": [variables]}``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NoReturn

from ...common.errors import InvalidModelError
from ..limits import Limits
from .sizing import check_domains

__all__ = ["prism_to_spec"]

_SOURCE_FIELDS = ("kind", "program", "constants", "gamma", "sensing_costs", "modes", "name")


def _fail(where: str, reason: str) -> NoReturn:
    raise InvalidModelError(where, reason)


def _parse(d: Mapping[str, Any]) -> Any:
    """The program with its constants instantiated (nothing state-sized is built yet)."""
    try:
        import stormpy
    except ImportError:
        _fail("/kind", "PRISM models need stormpy (pip install 'attnplan[prism]')")
    text = d.get("program")
    if not isinstance(text, str) or not text.strip():
        _fail("/program", "required: the PRISM program text")
    consts = d.get("constants", {})
    if not isinstance(consts, Mapping):
        _fail("/constants", "must be an object {name: value}")
    for k, v in consts.items():
        if not isinstance(v, bool | int | float) or (isinstance(v, float) and not math.isfinite(v)):
            _fail(f"/constants/{k}", f"must be a boolean or a finite number, got {v!r}")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "model.prism")
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text)
        try:
            prog = stormpy.parse_prism_program(path)
        except Exception as exc:
            _fail("/program", f"Storm could not parse the program: {exc}")
    names = {c.name for c in prog.constants}
    for k in consts:
        if k not in names:
            _fail(f"/constants/{k}", f"not a constant of the program; constants: {sorted(names)}")
    if consts:
        try:
            prog, _ = stormpy.instantiate_constants(prog, dict(consts))
        except Exception as exc:
            _fail("/constants", f"Storm could not instantiate the constants: {exc}")
    return prog


@dataclass(frozen=True)
class _Declared:
    """A program variable as declared: bool, or a bounded int ``lo..hi`` (its size known without listing it)."""

    name: str
    module: str | None
    lo: int
    hi: int
    is_bool: bool

    @property
    def size(self) -> int:
        return self.hi - self.lo + 1

    def values(self) -> list[str]:
        return ["false", "true"] if self.is_bool else [str(x) for x in range(self.lo, self.hi + 1)]


def _declared(prog: Any) -> list[_Declared]:
    """The variables, globals first, then each module's, as declared; their bounds evaluated (an undefined
    constant in a bound is the source's mistake, named)."""
    out: list[_Declared] = []

    def add(v: Any, module: str | None, is_bool: bool) -> None:
        if is_bool:
            out.append(_Declared(v.name, module, 0, 1, True))
            return
        try:
            lo, hi = v.lower_bound_expression.evaluate_as_int(), v.upper_bound_expression.evaluate_as_int()
        except Exception as exc:
            _fail("/constants", f"the bounds of variable {v.name} cannot be evaluated (an undefined constant?): "
                                f"{exc}")
        if hi < lo:
            _fail("/program", f"variable {v.name} has the empty range [{lo}..{hi}]")
        out.append(_Declared(v.name, module, lo, hi, False))

    for v in prog.global_boolean_variables:
        add(v, None, True)
    for v in prog.global_integer_variables:
        add(v, None, False)
    for mod in prog.modules:
        for v in mod.boolean_variables:
            add(v, mod.name, True)
        for v in mod.integer_variables:
            add(v, mod.name, False)
    return out


def _build(prog: Any) -> Any:
    """Storm's model of the program (reachable states, with valuations and choice labels)."""
    import stormpy

    try:
        opts = stormpy.BuilderOptions(build_full=True)
        opts.set_build_state_valuations()
        opts.set_build_choice_labels()
        return stormpy.build_model(prog, options=opts)
    except Exception as exc:
        _fail("/constants" if "constant" in str(exc).lower() else "/program", f"Storm could not build the model: {exc}")


def prism_to_spec(d: Mapping[str, Any], limits: Any = None) -> dict[str, Any]:
    """The ordinary ``"explicit"`` spec of a ``{"kind": "prism", ...}`` source (see the module docstring).

    ``limits`` (``solver.model.limits.Limits``, its defaults when None): the declared domains' product and count are
    checked against them before Storm builds the program (``ModelTooLargeError`` at ``/program``)."""
    if limits is None:
        limits = Limits()
    for k in d:
        if k not in _SOURCE_FIELDS:
            _fail(f"/{k}", f"unknown field; a prism source has {list(_SOURCE_FIELDS)}")
    if "gamma" not in d:
        _fail("/gamma", "required: PRISM programs have no discount and attnplan plans with one in (0, 1)")
    prog = _parse(d)
    mtype = str(prog.model_type).rsplit(".", 1)[-1]
    if mtype not in ("MDP", "DTMC"):
        _fail("/program", f"a {mtype} program: only mdp and dtmc are supported")
    declared = _declared(prog)
    # The cost is decided before any work: the product of the declared domains (the explicit spec lists every
    # product state, the unreachable ones as terminal) against the limits, before Storm explores anything.
    check_domains("/program", [v.name for v in declared], [v.size for v in declared], limits)
    variables = [(v.name, v.values(), v.module) for v in declared]
    model = _build(prog)
    vnames = [v[0] for v in variables]

    S = model.nr_states
    sv = model.state_valuations
    states: list[list[str]] = []
    for s in range(S):
        val = json.loads(str(sv.to_json(s)))
        states.append([str(val[n]).lower() if isinstance(val[n], bool) else str(val[n]) for n in vnames])
    tm = model.transition_matrix
    labeled = model.has_choice_labeling()
    choices: list[dict[str, int]] = []
    actions: list[str] = []
    for s in range(S):
        by: dict[str, int] = {}
        for c in range(tm.get_row_group_start(s), tm.get_row_group_end(s)):
            labs = sorted(model.choice_labeling.get_labels_of_choice(c)) if labeled else []
            a = "step" if mtype == "DTMC" else ("+".join(labs) or "tau")
            if a in by:
                _fail("/program", f"state {dict(zip(vnames, states[s], strict=True))} has two choices labelled "
                                  f"{a!r}: attnplan needs one choice per action and state")
            by[a] = c
            if a not in actions:
                actions.append(a)
        choices.append(by)
    built = dict(model.reward_models)
    order = [r.name for r in prog.reward_models]  # the program's order: its first structure is the task
    rewards = {n: built[n] for n in sorted(built, key=lambda n: order.index(n) if n in order else len(order))}
    if not rewards:
        _fail("/program", "no reward structure: at least one (rewards ... endrewards) is needed for the objectives")
    objectives: dict[str, list[dict[str, Any]]] = {}
    for rname, rm in rewards.items():
        if rm.has_transition_rewards:
            _fail("/program", f"reward structure {rname!r} has transition rewards (unsupported)")
        sr = list(rm.state_rewards) if rm.has_state_rewards else None
        sar = list(rm.state_action_rewards) if rm.has_state_action_rewards else None
        entries = []
        for s in range(S):
            first = next(iter(choices[s].values()))
            for a in actions:
                c = choices[s].get(a, first)
                r = (sr[s] if sr else 0.0) + (sar[c] if sar else 0.0)
                if r != 0:
                    entries.append({"state": states[s], "action": a, "r": float(r)})
        objectives[rname or "reward"] = entries
    transitions = []
    for s in range(S):
        first = next(iter(choices[s].values()))
        for a in actions:
            row = tm.get_row(choices[s].get(a, first))
            transitions.append({"state": states[s], "action": a,
                                "next": [{"state": states[e.column], "p": float(e.value)} for e in row]})
    reach = {tuple(x) for x in states}
    terminal = [list(x) for x in itertools.product(*[v[1] for v in variables]) if x not in reach]
    if len(model.initial_states) != 1:
        _fail("/program", "exactly one initial state is needed")
    costs = {n: 1.0 for n in vnames}
    sc = d.get("sensing_costs", {})
    if not isinstance(sc, Mapping):
        _fail("/sensing_costs", "must be an object {variable: cost}")
    for k, c in sc.items():
        if k not in costs:
            _fail(f"/sensing_costs/{k}", f"not a variable of the program; variables: {vnames}")
        costs[k] = c  # the number itself is checked by compile_spec (at /sensing_costs/<k>)
    spec_modes = d.get("modes", "by-module")
    modes: list[dict[str, Any]]
    if spec_modes == "none":
        modes = []
    elif spec_modes == "by-module":
        mods = list(dict.fromkeys(v[2] for v in variables if v[2] is not None))
        modes = [{"name": mo, "attended": [v[0] for v in variables if v[2] == mo]} for mo in mods] \
            if len(mods) > 1 else []
        modes = [mo for mo in modes if mo["attended"]]
    elif isinstance(spec_modes, list):
        modes = list(spec_modes)  # checked by compile_spec at /modes/...
    else:
        _fail("/modes", f"must be \"by-module\", \"none\" or an array of modes, got {spec_modes!r}")
    return {
        "kind": "explicit",
        "name": d.get("name", ""),
        "description": f"PRISM {mtype.lower()}: {S} reachable states of {len(states) + len(terminal)}",
        "gamma": d["gamma"],
        "variables": [{"name": n, "values": vals} for n, vals, _ in variables],
        "actions": actions,
        "transitions": transitions,
        "objectives": objectives,
        "terminal": terminal,
        "x0": states[int(model.initial_states[0])],
        "sensing_costs": costs,
        "modes": modes,
    }
