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
  are several), ``"by-variable"`` (one mode per variable), ``"none"`` or a list of ``{"name", "attended":
  [variables]}``;
- Storm runs in a child process (``solver.model.importers.storm``): a program it cannot take, even one that would crash
  it, is an ``InvalidModelError`` at ``/program``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any, NoReturn

from ...common.errors import InvalidModelError
from ..limits import Limits
from .storm import run_storm

__all__ = ["prism_to_spec"]

_SOURCE_FIELDS = ("kind", "program", "constants", "gamma", "sensing_costs", "modes", "name")


def _fail(where: str, reason: str) -> NoReturn:
    raise InvalidModelError(where, reason)


def _source_constants(d: Mapping[str, Any]) -> dict[str, Any]:
    """The source's constants, each a boolean or a finite number (their types against the program's are checked
    with Storm)."""
    consts = d.get("constants", {})
    if not isinstance(consts, Mapping):
        _fail("/constants", "must be an object {name: value}")
    for k, v in consts.items():
        if not isinstance(v, bool | int | float) or (isinstance(v, float) and not math.isfinite(v)):
            _fail(f"/constants/{k}", f"must be a boolean or a finite number, got {v!r}")
    return dict(consts)


def prism_to_spec(d: Mapping[str, Any], limits: Any = None) -> dict[str, Any]:
    """The ordinary ``"explicit"`` spec of a ``{"kind": "prism", ...}`` source (see the module docstring).

    Storm runs in a child process (``solver.model.importers.storm.run_storm``): a program Storm cannot take is an
    ``InvalidModelError`` at ``/program``, never the end of this process.  ``limits``
    (``solver.model.limits.Limits``, its defaults when None): the declared domains' product and count are checked
    against them before Storm builds the program (``ModelTooLargeError`` at ``/program``)."""
    if limits is None:
        limits = Limits()
    for k in d:
        if k not in _SOURCE_FIELDS:
            _fail(f"/{k}", f"unknown field; a prism source has {list(_SOURCE_FIELDS)}")
    if "gamma" not in d:
        _fail("/gamma", "required: PRISM programs have no discount and attnplan plans with one in (0, 1)")
    text = d.get("program")
    if not isinstance(text, str) or not text.strip():
        _fail("/program", "required: the PRISM program text")
    consts = _source_constants(d)
    spec_modes = d.get("modes", "by-module")
    if not (spec_modes in _MODE_RULES or isinstance(spec_modes, list)):
        _fail("/modes", f"must be one of {list(_MODE_RULES)} or an array of modes, got {spec_modes!r}")
    sc = d.get("sensing_costs", {})
    if not isinstance(sc, Mapping):
        _fail("/sensing_costs", "must be an object {variable: cost}")
    built = run_storm(text, consts, limits)
    variables: list[tuple[str, list[str], str | None]] = [tuple(v) for v in built["variables"]]
    vnames = [v[0] for v in variables]
    states = built["states"]
    reach = {tuple(x) for x in states}
    terminal = [list(x) for x in itertools.product(*[v[1] for v in variables]) if x not in reach]
    costs = {n: 1.0 for n in vnames}
    for k, c in sc.items():
        if k not in costs:
            _fail(f"/sensing_costs/{k}", f"not a variable of the program; variables: {vnames}")
        costs[k] = c  # the number itself is checked by compile_spec (at /sensing_costs/<k>)
    modes: list[dict[str, Any]]
    if isinstance(spec_modes, list):
        modes = list(spec_modes)  # checked by compile_spec at /modes/...
    else:
        modes = _MODE_RULES[spec_modes](variables)
    return {
        "kind": "explicit",
        "name": d.get("name", ""),
        "description": f"PRISM {built['model_type']}: {len(states)} reachable states of "
                       f"{len(states) + len(terminal)}",
        "gamma": d["gamma"],
        "variables": [{"name": n, "values": vals} for n, vals, _ in variables],
        "actions": built["actions"],
        "transitions": built["transitions"],
        "objectives": built["objectives"],
        "terminal": terminal,
        "x0": built["x0"],
        "sensing_costs": costs,
        "modes": modes,
    }


def _by_module(variables: list[tuple[str, list[str], str | None]]) -> list[dict[str, Any]]:
    """One mode per module that declares variables, when there are several (one module would attend
    everything: no choice of attention)."""
    mods = list(dict.fromkeys(v[2] for v in variables if v[2] is not None))
    modes = [{"name": mo, "attended": [v[0] for v in variables if v[2] == mo]} for mo in mods]
    return modes if len(modes) > 1 else []


def _by_variable(variables: list[tuple[str, list[str], str | None]]) -> list[dict[str, Any]]:
    """One mode per variable, attending that variable alone (when there are several)."""
    return [{"name": v[0], "attended": [v[0]]} for v in variables] if len(variables) > 1 else []


_MODE_RULES = {"by-module": _by_module, "by-variable": _by_variable, "none": lambda variables: []}
