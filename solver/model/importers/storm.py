"""Storm's side of the PRISM import, run in a child process of its own (``python -m solver.model.importers.storm``).

``extract(program, constants, limits)`` parses the program with stormpy, checks it before anything state-sized is
built (undefined constants, bounds that evaluate to integers once the constants are substituted, the declared
domains against the limits), then builds it and lists what the ``explicit`` spec needs: the variables, the
reachable states, one choice per action and state, the rewards.  Storm is C++: a call on an expression it does
not expect can end the process (``evaluate_as_int`` on a bound that still holds a constant is a SIGSEGV), and a
large build can exhaust memory.  So ``run_storm`` runs ``extract`` in a child process and turns its death into an
``InvalidModelError`` at ``/program``; the caller's process never calls into Storm.

The child reads one pickled request on stdin and writes one pickled answer (``{"ok": ...}`` or ``{"error":
...}``) on the stdout it was started with; anything Storm itself prints goes to stderr.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

from ...common.errors import InvalidModelError, ModelTooLargeError
from ..limits import Limits
from .sizing import check_domains

__all__ = ["extract", "run_storm"]


def _fail(where: str, reason: str) -> NoReturn:
    raise InvalidModelError(where, reason)


def _parse(text: str, consts: Mapping[str, Any]) -> Any:
    """The program with its constants instantiated and substituted (nothing state-sized is built yet)."""
    import stormpy

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "model.prism")
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text)
        try:
            prog = stormpy.parse_prism_program(path)
        except Exception as exc:
            _fail("/program", f"Storm could not parse the program: {_one_line(exc).replace(f' in {path},', ' at')}")
    names = {c.name for c in prog.constants}
    for k in consts:
        if k not in names:
            _fail(f"/constants/{k}", f"not a constant of the program; constants: {sorted(names)}")
    for k, v in consts.items():
        c = prog.get_constant(k)
        if c.defined:
            _fail(f"/constants/{k}", "the program defines this constant itself")
        t = c.type
        ok = isinstance(v, bool) if t.is_boolean else (not isinstance(v, bool) and (
            isinstance(v, int) if t.is_integer else isinstance(v, int | float)))
        if not ok:
            _fail(f"/constants/{k}", f"{k} is a {t} constant of the program, got {v!r}")
    undefined = sorted(c.name for c in prog.constants if not c.defined and c.name not in consts)
    if undefined:
        _fail("/constants", f"the program leaves {undefined} undefined: give them in \"constants\" "
                            f"(e.g. {{{', '.join(f'{json.dumps(n)}: ...' for n in undefined)}}})")
    if consts:
        try:
            prog, _ = stormpy.instantiate_constants(prog, dict(consts))
        except Exception as exc:
            _fail("/constants", f"Storm could not instantiate the constants: {_one_line(exc)}")
    try:
        # every bound, guard and update then holds literals and variables only: a bound evaluates safely
        return prog.substitute_constants().substitute_formulas()
    except Exception as exc:
        _fail("/program", f"Storm could not substitute the constants: {_one_line(exc)}")


def _bound(expr: Any, var: str, which: str) -> int:
    """A bound of an integer variable as an int, or the source's mistake, named (checked before evaluating:
    Storm's ``evaluate_as_int`` on an expression that is not an integer literal term ends the process)."""
    if expr.contains_variables() or not expr.has_integer_type():
        _fail("/program", f"the {which} bound of variable {var} ({expr}) is not an integer constant expression")
    return int(expr.evaluate_as_int())


def _declared(prog: Any) -> list[tuple[str, str | None, int, int, bool]]:
    """(name, module, lo, hi, is_bool) of each variable, globals first, then each module's, as declared."""
    out: list[tuple[str, str | None, int, int, bool]] = []

    def add(v: Any, module: str | None, is_bool: bool) -> None:
        if is_bool:
            out.append((v.name, module, 0, 1, True))
            return
        lo = _bound(v.lower_bound_expression, v.name, "lower")
        hi = _bound(v.upper_bound_expression, v.name, "upper")
        if hi < lo:
            _fail("/program", f"variable {v.name} has the empty range [{lo}..{hi}]")
        out.append((v.name, module, lo, hi, False))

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
        _fail("/program", f"Storm could not build the model: {_one_line(exc)}")


def extract(text: str, consts: Mapping[str, Any], limits: Limits) -> dict[str, Any]:
    """What the ``explicit`` spec of a PRISM program needs, read from Storm (call it in a child process:
    ``run_storm``).

    The program is checked before Storm builds anything: constants, integer bounds, and the product of the
    declared domains against ``limits`` (``ModelTooLargeError`` at ``/program``).

    Returns
    -------
    dict
        ``model_type`` (``"mdp"``/``"dtmc"``), ``variables`` ``[(name, values, module)]``, ``states`` (the reachable
        ones, as value names), ``actions``, ``transitions`` and ``objectives`` (entries of the explicit spec, in
        the program's order of reward structures), ``x0``.
    """
    try:
        import stormpy  # noqa: F401
    except ImportError:
        _fail("/kind", "PRISM models need stormpy (pip install 'attnplan[prism]')")
    prog = _parse(text, consts)
    mtype = str(prog.model_type).rsplit(".", 1)[-1]
    if mtype not in ("MDP", "DTMC"):
        _fail("/program", f"a {mtype} program: only mdp and dtmc are supported")
    declared = _declared(prog)
    # The cost is decided before any work: the product of the declared domains (the explicit spec lists every
    # product state, the unreachable ones as terminal) against the limits, before Storm explores anything.
    check_domains("/program", [v[0] for v in declared], [v[3] - v[2] + 1 for v in declared], limits)
    variables = [(name, ["false", "true"] if is_bool else [str(x) for x in range(lo, hi + 1)], module)
                 for name, module, lo, hi, is_bool in declared]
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
                                  f"{a!r}: attnplan needs one choice per action and state (give the commands "
                                  "distinct labels)")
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
    if len(model.initial_states) != 1:
        _fail("/program", "exactly one initial state is needed")
    return {"model_type": mtype.lower(), "variables": variables, "states": states, "actions": actions,
            "transitions": transitions, "objectives": objectives, "x0": states[int(model.initial_states[0])]}


def _one_line(exc: BaseException) -> str:
    """Storm's messages span lines (a location, then the reason): one line for an error message."""
    return " ".join(str(exc).split())


def run_storm(text: str, consts: Mapping[str, Any], limits: Limits) -> dict[str, Any]:
    """``extract`` in a child process: its answer, its error re-raised here, or its death as an
    ``InvalidModelError`` at ``/program`` (a signal, or an exit without an answer)."""
    request = pickle.dumps({"program": text, "constants": dict(consts), "limits": limits})
    package = sys.modules[__name__.partition(".")[0]]
    root = str(Path(str(package.__file__)).resolve().parents[1])  # the directory that holds this ``solver``
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.run([sys.executable, "-m", __name__], input=request, capture_output=True, env=env,
                          check=False)
    if proc.returncode != 0 or not proc.stdout:
        tail = " ".join(proc.stderr.decode("utf-8", "replace").strip().splitlines()[-1:])
        if proc.returncode < 0:
            name = signal.Signals(-proc.returncode).name
            _fail("/program", f"Storm crashed ({name}) while reading the program; it is not an mdp or dtmc "
                              "attnplan can import" + (f" ({tail})" if tail else ""))
        _fail("/program", f"Storm stopped (exit status {proc.returncode}) while reading the program"
                          + (f": {tail}" if tail else ""))
    answer = pickle.loads(proc.stdout)  # noqa: S301 - our own child's answer
    if "error" in answer:
        kind, field, reason = answer["error"]
        raise (ModelTooLargeError if kind == "too-large" else InvalidModelError)(field, reason)
    return dict(answer["ok"])


def _child() -> None:
    """The child's main: the answer goes to the stdout it was started with; Storm's own output to stderr."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    req = pickle.loads(sys.stdin.buffer.read())  # noqa: S301 - our parent's request
    try:
        answer: dict[str, Any] = {"ok": extract(req["program"], req["constants"], req["limits"])}
    except ModelTooLargeError as exc:
        answer = {"error": ("too-large", exc.field, exc.reason)}
    except InvalidModelError as exc:
        answer = {"error": ("invalid", exc.field, exc.reason)}
    except MemoryError:
        answer = {"error": ("too-large", "/program", "Storm ran out of memory building the program")}
    except Exception as exc:  # anything else stormpy raises on a program it cannot take
        answer = {"error": ("invalid", "/program", f"Storm could not read the program: {type(exc).__name__}: "
                                                   f"{_one_line(exc)}")}
    out.write(pickle.dumps(answer))
    out.close()


if __name__ == "__main__":
    _child()
