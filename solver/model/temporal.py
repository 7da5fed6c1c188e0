"""Temporally extended tasks (SPEC §8): a co-safe LTL formula or a DFA over propositions, and the product model.

Pipeline: **formula -> DFA** (``ltlf2dfa`` translates the formula to MONA's logic, Debian's ``mona`` builds the
automaton, this module reads MONA's output and minimises it) and **model x DFA -> a plain factored model** (the DFA
state is one more variable, ``task``, whose next value is ``delta(q, L(x'))``: an intra-slice arc from the
propositions' variables in the next slice).  Everything downstream -- the matrix-free DBN operator, attention
modes, sub-policies, ``M_T``, the queries and the exporters -- sees an ordinary ``CompiledMDP``.

Reading (SPEC §8): a formula is syntactically co-safe LTL (negation normal form over ``X``, ``F``, ``U``, ``&``,
``|``, propositions and negated propositions, after negations are pushed inwards by the LTL dualities); its DFA
accepts exactly the finite prefixes ``x_0 .. x_t`` whose every infinite extension satisfies it (the LTLf reading
of such a formula on the prefix), so the probability of ever reaching an accepting product state is the
probability that the state sequence satisfies the formula.  A formula outside the fragment is an
``InvalidModelError`` at ``/formula`` naming the operator.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..common.errors import InvalidModelError
from .automaton import DFA, Labels, TaskAutomaton
from .compiled import AttentionMode, CompiledMDP
from .dbn import DBN, DBNTransitions, Factor, dbn_transitions
from .transitions import JointTransitions, TransitionOperator

__all__ = ["DFA", "MONITORS", "TASK_VARIABLE", "Labels", "TaskAutomaton", "accepting_states", "dfa_from_dict",
           "formula_dfa", "minimise", "product_model", "task_automaton", "task_dfa"]

MONITORS = ("always", "variable")  # what the robot knows of the DFA state under attention (SPEC §8)
TASK_VARIABLE = "task"  # the product's DFA-state variable
ACCEPT, STEPS = "accept", "steps"  # the product's own objectives
PROP_NAME = re.compile(r"[a-z][a-z0-9_]*")  # ltlf2dfa's proposition names (upper case is its operators)
MAX_PROPS = 12  # letters are the 2^props valuations of the propositions
MONA_TIMEOUT = 30.0  # seconds for one formula (MONA is exponential in the worst case)

_OPERATOR_NAMES = {
    "LTLfAlways": "G (always)", "LTLfRelease": "R (release)", "LTLfWeakNext": "WX (weak next)",
    "LTLfLast": "last", "LTLfEnd": "end", "LTLfEventually": "F (eventually)", "LTLfUntil": "U (until)",
}


# ============================================================================ formulas
def _fail(where: str, reason: str) -> Any:
    raise InvalidModelError(where, reason)


def check_props(props: Sequence[str], where: str) -> None:
    if not props:
        _fail(where, "at least one proposition")
    if len(props) > MAX_PROPS:
        _fail(where, f"{len(props)} propositions > limit {MAX_PROPS} (the automaton reads 2^props letters)")
    for p in props:
        if not isinstance(p, str) or not PROP_NAME.fullmatch(p) or p in ("true", "false", "last", "end"):
            _fail(f"{where}/{p}", f"a proposition name is lower case letters, digits and _ starting with a letter "
                                  f"(not true/false/last/end), got {p!r}")


def cosafe_nnf(formula: str, props: Sequence[str], where: str = "/formula") -> Any:
    """Parse ``formula`` (ltlf2dfa's syntax) and return its negation normal form under the LTL dualities, checked
    to be syntactically co-safe; ``InvalidModelError`` at ``where`` naming the operator otherwise."""
    import ltlf2dfa.ltlf as L
    from ltlf2dfa.parser.ltlf import LTLfParser

    if not isinstance(formula, str) or not formula.strip():
        _fail(where, "must be a non-empty string (an LTL formula over the propositions)")
    try:
        tree = LTLfParser()(formula)
    except Exception as exc:  # lark's errors: the message names the position
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        _fail(where, f"cannot parse the formula: {first}")

    def bad(node: Any, negated: bool) -> Any:
        name = _OPERATOR_NAMES.get(type(node).__name__, type(node).__name__)
        how = " under a negation" if negated else ""
        dual = {"F (eventually)": " (its negation is G)", "U (until)": " (its negation is R)"}.get(name, "")
        _fail(where, f"operator {name}{how}{dual} is outside the syntactically co-safe fragment: after negations "
                     f"are pushed to the propositions only X, F, U, &, | (and ->, <-> where they unfold so) are "
                     f"allowed")

    def nnf(f: Any, neg: bool) -> Any:
        t = type(f).__name__
        if t == "LTLfAtomic":
            if f.s not in props:
                _fail(where, f"unknown proposition {f.s!r}; declared: {list(props)}")
            return L.LTLfNot(f) if neg else f
        if t == "LTLfTrue":
            return L.LTLfFalse() if neg else f
        if t == "LTLfFalse":
            return L.LTLfTrue() if neg else f
        if t == "LTLfNot":
            return nnf(f.f, not neg)
        if t in ("LTLfAnd", "LTLfOr"):
            parts = [nnf(g, neg) for g in f.formulas]
            return (L.LTLfOr if (t == "LTLfAnd") == neg else L.LTLfAnd)(parts)
        if t == "LTLfImplies":  # left-associative, as ltlf2dfa reads it
            acc = L.LTLfOr([L.LTLfNot(f.formulas[0]), f.formulas[1]])
            for g in f.formulas[2:]:
                acc = L.LTLfOr([L.LTLfNot(acc), g])
            return nnf(acc, neg)
        if t == "LTLfEquivalence":
            a, b = f.formulas[0], f.formulas[1]
            acc = L.LTLfOr([L.LTLfAnd([a, b]), L.LTLfAnd([L.LTLfNot(a), L.LTLfNot(b)])])
            for g in f.formulas[2:]:
                acc = L.LTLfOr([L.LTLfAnd([acc, g]), L.LTLfAnd([L.LTLfNot(acc), L.LTLfNot(g)])])
            return nnf(acc, neg)
        if t == "LTLfNext":  # X is self-dual in LTL: !X a = X !a
            return L.LTLfNext(nnf(f.f, neg))
        if t == "LTLfEventually":
            return bad(f, neg) if neg else L.LTLfEventually(nnf(f.f, False))
        if t == "LTLfAlways":
            return L.LTLfEventually(nnf(f.f, True)) if neg else bad(f, neg)
        if t == "LTLfUntil":
            if neg:
                return bad(f, neg)
            return L.LTLfUntil([nnf(g, False) for g in f.formulas])
        if t == "LTLfRelease":
            if not neg:
                return bad(f, neg)
            return L.LTLfUntil([nnf(g, True) for g in f.formulas])
        return bad(f, neg)

    return nnf(tree, False)


def formula_dfa(formula: str, props: Sequence[str], where: str = "/formula") -> DFA:
    """The minimal DFA of a syntactically co-safe formula's good prefixes (``ltlf2dfa`` + ``mona``)."""
    from ltlf2dfa.base import MonaProgram

    check_props(props, "/props")
    f = cosafe_nnf(formula, props, where)
    if shutil.which("mona") is None:
        _fail(where, "translating a formula needs the MONA tool (Debian package 'mona', installed by scripts/setup); "
                     "give the automaton as \"dfa\" instead")
    program = MonaProgram(f).mona_program()
    with tempfile.TemporaryDirectory(prefix="attnplan-mona-") as tmp:
        path = os.path.join(tmp, "formula.mona")
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(program)
        try:
            out = subprocess.run(["mona", "-q", "-u", "-w", path], capture_output=True, text=True,
                                 timeout=MONA_TIMEOUT, check=False)
        except subprocess.TimeoutExpired:
            _fail(where, f"MONA did not build the automaton within {MONA_TIMEOUT:g} s")
    dfa = _read_mona(out.stdout, props, where)
    small = minimise(dfa)
    acc = small.accepting
    if acc.any() and not acc[small.delta[acc]].all():  # a co-safe language is closed under extension
        raise AssertionError(f"the automaton of the co-safe formula {formula!r} leaves an accepting state")
    return small


def _read_mona(text: str, props: Sequence[str], where: str) -> DFA:
    """MONA's ``-w`` automaton: state 0 reads MONA's dummy first letter, its successor is the initial state."""
    m = re.search(r"DFA for formula with free variables:[ \t]*(.*)\n", text)
    acc = re.search(r"Accepting states:[ \t]*(.*)\n", text)
    if m is None or acc is None:
        _fail(where, f"MONA gave no automaton: {text.strip()[:200]!r}")
    assert m is not None and acc is not None
    names = [v.lower() for v in m.group(1).split()]
    bits = [list(props).index(v) for v in names]
    rows = re.findall(r"^State (\d+): ([01X]*) -> state (\d+)$", text, flags=re.MULTILINE)
    n = 1 + max(max(int(a), int(b)) for a, _, b in rows)
    letters = 1 << len(props)
    delta = np.full((n, letters), -1, dtype=np.int64)
    letter_bits = (np.arange(letters)[:, None] >> np.asarray(bits, dtype=np.int64)[None, :]) & 1
    for a, guard, b in rows:
        match = np.ones(letters, dtype=bool)
        for j, ch in enumerate(guard):
            if ch != "X":
                match &= letter_bits[:, j] == int(ch)
        delta[int(a), match] = int(b)
    if (delta < 0).any():
        raise AssertionError("MONA's automaton is not complete")
    accepting = np.zeros(n, dtype=bool)
    accepting[[int(s) for s in acc.group(1).split()]] = True
    # The product reads L(x_0) first, so the empty word never counts (MONA accepts it for e.g. "!a"): a fresh
    # non-accepting initial state with the successors of MONA's, which makes the minimal DFA's acceptance closed.
    delta = np.vstack([delta, delta[int(delta[0, 0])][None, :]])
    accepting = np.append(accepting, False)
    return DFA(tuple(props), tuple(f"m{i}" for i in range(n + 1)), n, accepting, delta)


def minimise(dfa: DFA) -> DFA:
    """The minimal complete DFA of the same language: unreachable states dropped, equivalent states merged (Moore's
    partition refinement), states renumbered breadth-first from the initial state and named ``q0, q1, ..``
    (the names of a given DFA are kept, the first of each merged class)."""
    order = [dfa.initial]
    seen = {dfa.initial}
    for q in order:  # breadth-first, letters in order
        for r in dfa.delta[q].tolist():
            if r not in seen:
                seen.add(r)
                order.append(r)
    reach = np.asarray(order)
    block = dfa.accepting[reach].astype(np.int64)
    pos = {int(q): i for i, q in enumerate(order)}
    succ = np.vectorize(pos.__getitem__)(dfa.delta[reach]) if len(order) else dfa.delta[reach]
    while True:
        sig = np.concatenate([block[:, None], block[succ]], axis=1)
        _, new = np.unique(sig, axis=0, return_inverse=True)
        new = new.reshape(-1)
        if len(np.unique(new)) == len(np.unique(block)):
            break
        block = new
    # renumber blocks breadth-first from the initial state's block
    rep: dict[int, int] = {}
    names: list[str] = []
    for i, q in enumerate(order):
        b = int(block[i])
        if b not in rep:
            rep[b] = len(rep)
            names.append(dfa.states[int(q)])
    first = {b: next(i for i in range(len(order)) if block[i] == b) for b in rep}
    nb = len(rep)
    delta = np.empty((nb, dfa.delta.shape[1]), dtype=np.int64)
    accepting = np.zeros(nb, dtype=bool)
    for b, j in rep.items():
        i = first[b]
        delta[j] = [rep[int(block[s])] for s in succ[i]]
        accepting[j] = bool(dfa.accepting[order[i]])
    generated = all(re.fullmatch(r"m\d+", s) for s in dfa.states)
    states = tuple(f"q{j}" for j in range(nb)) if generated else tuple(names)
    return DFA(dfa.props, states, 0, accepting, delta)


# ============================================================================ a DFA given directly
def _guard(text: Any, props: Sequence[str], where: str) -> np.ndarray:
    """The letters (bool over ``2^props``) satisfying a propositional guard in ltlf2dfa's syntax."""
    from ltlf2dfa.parser.pl import PLParser

    if not isinstance(text, str) or not text.strip():
        _fail(where, "a guard is a non-empty propositional formula over the propositions, e.g. \"a & !b\"")
    try:
        tree = PLParser()(text)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        _fail(where, f"cannot parse the guard: {first}")
    letters = np.arange(1 << len(props))

    def ev(f: Any) -> np.ndarray:
        t = type(f).__name__
        if t == "PLAtomic":
            if f.s not in props:
                _fail(where, f"unknown proposition {f.s!r}; declared: {list(props)}")
            return (letters >> list(props).index(f.s) & 1).astype(bool)
        if t == "PLTrue":
            return np.ones(letters.size, dtype=bool)
        if t == "PLFalse":
            return np.zeros(letters.size, dtype=bool)
        if t == "PLNot":
            return ~ev(f.f)
        vals = [ev(g) for g in f.formulas]
        if t == "PLAnd":
            return np.logical_and.reduce(vals)
        if t == "PLOr":
            return np.logical_or.reduce(vals)
        if t == "PLImplies":
            acc = vals[0]
            for v in vals[1:]:
                acc = ~acc | v
            return acc
        if t == "PLEquivalence":
            acc = vals[0]
            for v in vals[1:]:
                acc = acc == v
            return acc
        return _fail(where, f"unsupported connective {t}")

    return ev(tree)


def dfa_from_dict(d: Any, props: Sequence[str], where: str = "/dfa") -> DFA:
    """``{"states": [...], "initial": ..., "accepting": [...], "transitions": [{"from", "to", "guard"}, ...]}``:
    complete and deterministic (every state and letter matched by exactly one transition), then minimised."""
    check_props(props, "/props")
    if not isinstance(d, Mapping):
        _fail(where, "must be an object {\"states\", \"initial\", \"accepting\", \"transitions\"}")
    for k in d:
        if k not in ("states", "initial", "accepting", "transitions"):
            _fail(f"{where}/{k}", "unknown field; known: ['states', 'initial', 'accepting', 'transitions']")
    for k in ("states", "initial", "accepting", "transitions"):
        if k not in d:
            _fail(f"{where}/{k}", "missing required field")
    states = d["states"]
    if not isinstance(states, list) or not states or not all(isinstance(s, str) and s for s in states):
        _fail(f"{where}/states", "must be a non-empty array of state names")
    if len(set(states)) != len(states):
        _fail(f"{where}/states", "duplicate state names")
    index = {s: i for i, s in enumerate(states)}

    def state(v: Any, w: str) -> int:
        if not isinstance(v, str) or v not in index:
            _fail(w, f"unknown state {v!r}; known: {states}")
        return index[v]

    initial = state(d["initial"], f"{where}/initial")
    if not isinstance(d["accepting"], list):
        _fail(f"{where}/accepting", "must be an array of state names")
    accepting = np.zeros(len(states), dtype=bool)
    for j, s in enumerate(d["accepting"]):
        accepting[state(s, f"{where}/accepting/{j}")] = True
    if not isinstance(d["transitions"], list):
        _fail(f"{where}/transitions", "must be an array of {\"from\", \"to\", \"guard\"}")
    letters = 1 << len(props)
    delta = np.full((len(states), letters), -1, dtype=np.int64)
    owner = np.full((len(states), letters), -1, dtype=np.int64)
    for t, e in enumerate(d["transitions"]):
        w = f"{where}/transitions/{t}"
        if not isinstance(e, Mapping) or set(e) != {"from", "to", "guard"}:
            _fail(w, "a transition is an object with exactly the fields \"from\", \"to\", \"guard\"")
        q, r = state(e["from"], f"{w}/from"), state(e["to"], f"{w}/to")
        match = _guard(e["guard"], props, f"{w}/guard")
        clash = match & (owner[q] >= 0) & (delta[q] != r)
        if clash.any():
            other = int(owner[q][clash][0])
            _fail(f"{w}/guard", f"overlaps transition {other} from state {states[q]!r} to a different state on "
                                f"letter {_letter(int(np.flatnonzero(clash)[0]), props)} (a DFA is deterministic)")
        delta[q, match] = r
        owner[q, match & (owner[q] < 0)] = t
    missing = np.argwhere(delta < 0)
    if missing.size:
        q, letter = (int(x) for x in missing[0])
        _fail(f"{where}/transitions", f"no transition from state {states[q]!r} on letter {_letter(letter, props)} "
                                      f"(a DFA is complete: every state reads every letter)")
    return minimise(DFA(tuple(props), tuple(states), initial, accepting, delta))


def _letter(letter: int, props: Sequence[str]) -> str:
    return "{" + ", ".join(f"{p}={'true' if letter >> j & 1 else 'false'}" for j, p in enumerate(props)) + "}"


# ============================================================================ the product
def product_model(base: CompiledMDP, dfa: DFA, labels: Sequence[tuple[tuple[int, ...], np.ndarray]],
                  monitor: str = "always", monitor_cost: float = 0.0, max_joint_entries: int = 50_000_000,
                  name: str | None = None) -> CompiledMDP:
    """``base x dfa`` as a plain model with one more variable, ``task`` (the DFA state, least significant).

    Parameters
    ----------
    base
        The model the task is about.
    dfa
        A complete DFA over ``2^props`` (``formula_dfa`` / ``dfa_from_dict``).
    labels
        Per proposition, ``(variables, mask)``: the variables of ``base`` its truth depends on (model order) and a
        boolean array over their joint values (axes in that order).
    monitor
        ``"always"``: every attention mode also watches ``task`` (a task monitor); ``"variable"``: the modes are
        the base model's, ``task`` is sensed like any variable (at decision steps, and by the null mode).
    monitor_cost
        Sensing cost of ``task`` per step (0 by default).

    Returns
    -------
    CompiledMDP
        ``task'`` = ``delta(task, L(x'))`` (``L(x')`` read on the next state), ``mu0`` puts ``mu0(x)`` on
        ``(x, delta(q_init, L(x)))``.  Accepting (``accepting_states``): an accepting DFA state, or a terminal
        base state whose letter, read for ever, leads the DFA to acceptance (the base state repeats).  Terminal:
        the base model's terminal states, every accepting DFA state (task done), every rejecting trap, and every
        product state from which no policy reaches acceptance (probability 0, by backward reachability over
        every action).  Objectives ``accept`` (the task:
        the probability that the next state accepts), ``steps`` (1 per non-terminal step), then the base
        model's objectives (0 on the new terminal states).
    """
    if monitor not in MONITORS:
        _fail("/monitor", f"must be one of {list(MONITORS)}, got {monitor!r}")
    if TASK_VARIABLE in base.variables:
        _fail("/model/variables", f"the product adds a variable {TASK_VARIABLE!r}; the model already has one")
    for o in (ACCEPT, STEPS):
        if o in base.objectives:
            _fail("/model/objectives", f"the product adds an objective {o!r}; the model already has one")
    if not np.isfinite(monitor_cost) or monitor_cost < 0:
        _fail("/monitor_cost", f"must be a finite number >= 0, got {monitor_cost}")
    nq, n = dfa.n_states, base.n_states
    shape = base.shape + (nq,)
    letter = _full_letters(base.shape, labels)  # L(x) over the base's flat states
    q0 = dfa.delta[dfa.initial, letter]  # the DFA has read x_0
    acc_q, trap_q = dfa.accepting, dfa.trap()
    # A terminal base state repeats for ever, so the automaton goes on reading its letter: (x, q) with x terminal
    # is accepting iff delta(., L(x)) iterated from q meets an accepting state.
    later = _eventually(dfa)  # (nq, letters)
    accept = (acc_q[None, :] | (base.terminal[:, None] & later[:, letter].T)).reshape(-1)
    terminal = (base.terminal[:, None] | (acc_q | trap_q)[None, :]).reshape(-1)
    grid0 = np.zeros((n, nq))
    grid0[np.arange(n), q0] = base.mu0
    mu0 = grid0.reshape(-1)

    def operator(term: np.ndarray) -> TransitionOperator:
        dbn = getattr(base.transitions, "dbn", None)
        structure = getattr(base.transitions, "structure", None)
        dbn = dbn if isinstance(dbn, DBN) else structure if isinstance(structure, DBN) else None
        if dbn is not None:
            net = _product_dbn(dbn, dfa, labels)
            return dbn_transitions(net, term, max_joint_entries, op=DBNTransitions(net, term, max_joint_entries))
        return JointTransitions(shape, _product_joint(base, dfa, letter, term))

    trans = operator(terminal)
    # Product states from which acceptance is impossible under every policy: terminal too (backward reachability).
    acc = accept
    can = acc.copy()
    while True:
        step = (trans.apply_actions(can.astype(float)) > 0).any(axis=0) & ~terminal
        new = can | step
        if (new == can).all():
            break
        can = new
    hopeless = ~can & ~terminal
    if hopeless.any():
        terminal = terminal | hopeless
        trans = operator(terminal)
    live = ~terminal
    na = base.n_actions
    R_acc = trans.apply_actions(acc.astype(float)) * live[None, :]
    R_steps = np.broadcast_to(live.astype(float), (na, n * nq))
    R_base = np.repeat(base.R, nq, axis=2) * live[None, None, :]
    R = np.concatenate([R_acc[None], R_steps[None], R_base], axis=0)
    costs = np.concatenate([base.sensing_costs, [float(monitor_cost)]])
    qi = len(base.variables)
    modes = tuple(AttentionMode(m.name, m.attended + ((qi,) if monitor == "always" else ()))
                  for m in base.modes)
    # The accepting product states (terminal): what 'accept' rewards entering, and where mu0 may already be.
    automaton = TaskAutomaton(dfa, tuple((tuple(v), np.asarray(m, dtype=bool)) for v, m in labels), accept, qi)
    return CompiledMDP(
        variables=base.variables + (TASK_VARIABLE,), domains=base.domains + (dfa.states,), actions=base.actions,
        transitions=trans, R=R, objectives=(ACCEPT, STEPS) + base.objectives, mu0=mu0, terminal=terminal,
        gamma=base.gamma, sensing_costs=costs, modes=modes, task=0,
        name=name if name is not None else (base.name + " x task") if base.name else "task", kind="temporal",
        automaton=automaton,
    ).validate()


def task_automaton(model: CompiledMDP) -> TaskAutomaton:
    """The task of a temporal product (``CompiledMDP.automaton``), or an error at ``/kind`` for any other model."""
    if model.automaton is None:
        raise InvalidModelError("/kind", "not a temporal task: the model has no automaton (give a spec of kind "
                                         "\"temporal\")")
    return model.automaton


def accepting_states(model: CompiledMDP) -> np.ndarray:
    """The accepting states of a temporal product (boolean over its states; all of them terminal)."""
    return task_automaton(model).accepting


def task_dfa(model: CompiledMDP) -> DFA:
    """The automaton of a temporal product."""
    return task_automaton(model).dfa


def _eventually(dfa: DFA) -> np.ndarray:
    """``[q, l]``: reading letter ``l`` for ever from ``q`` meets an accepting state (``q`` itself included)."""
    nq, letters = dfa.delta.shape
    out = np.zeros((nq, letters), dtype=bool)
    for letter in range(letters):
        q = np.arange(nq)
        hit = dfa.accepting[q].copy()
        for _ in range(nq):
            q = dfa.delta[q, letter]
            hit |= dfa.accepting[q]
        out[:, letter] = hit
    return out


def _full_letters(shape: tuple[int, ...], labels: Sequence[tuple[tuple[int, ...], np.ndarray]]) -> np.ndarray:
    """``L(x)`` as a letter index for every flat state of ``shape``."""
    letter = np.zeros(shape, dtype=np.int64)
    for j, (vars_, mask) in enumerate(labels):
        full = [1] * len(shape)
        for i in vars_:
            full[i] = shape[i]
        order = np.argsort(vars_)
        m = np.transpose(mask, order).reshape(full) if vars_ else np.asarray(mask).reshape(full)
        letter += np.broadcast_to(m, shape).astype(np.int64) << j
    return letter.reshape(-1)


def _product_dbn(dbn: DBN, dfa: DFA, labels: Sequence[tuple[tuple[int, ...], np.ndarray]]) -> DBN:
    """The base network plus ``task``: parents ``task`` (current slice) and the propositions' variables (next)."""
    used = tuple(sorted({i for vars_, _ in labels for i in vars_}))
    sub = tuple(dbn.shape[i] for i in used)
    pos = {i: k for k, i in enumerate(used)}
    sub_labels = [(tuple(pos[i] for i in vars_), mask) for vars_, mask in labels]
    letter = _full_letters(sub, sub_labels).reshape(sub) if used else np.array(_full_letters((), sub_labels)[0])
    nq = dfa.n_states
    nxt = dfa.delta[:, letter]  # (nq, *sub): next DFA state
    table = np.eye(nq)[nxt]  # (nq, *sub, nq)
    qi = dbn.n_vars
    factor = Factor((qi,), used, (table,) * dbn.n_actions)
    return DBN(dbn.shape + (nq,), dbn.n_actions, dbn.factors + (factor,), dbn.names + (TASK_VARIABLE,))


def _product_joint(base: CompiledMDP, dfa: DFA, letter: np.ndarray, terminal: np.ndarray
                   ) -> tuple[sp.csr_matrix, ...]:
    """Joint matrices of the product: ``(x, q) -> (x', delta(q, L(x')))`` with ``P(x' | x, a)``."""
    nq, n = dfa.n_states, base.n_states
    N = n * nq
    term = np.flatnonzero(terminal)
    out = []
    for Pa in base.joint():
        Pa = Pa.tocoo()
        rows = (Pa.row[:, None] * nq + np.arange(nq)[None, :]).reshape(-1)
        cols = (Pa.col[:, None] * nq + dfa.delta[:, letter[Pa.col]].T).reshape(-1)
        vals = np.repeat(Pa.data, nq)
        keep = ~terminal[rows]
        M = sp.csr_matrix((np.concatenate([vals[keep], np.ones(term.size)]),
                           (np.concatenate([rows[keep], term]), np.concatenate([cols[keep], term]))), shape=(N, N))
        M.sum_duplicates()
        M.sort_indices()
        out.append(M)
    return tuple(out)
