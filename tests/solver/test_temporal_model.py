"""Temporal tasks, model side (SPEC §8): formula -> DFA (ltlf2dfa + MONA) against the definition of the co-safe
reading evaluated by hand on every short word, minimisation, the errors, and the product model."""

from __future__ import annotations

import itertools
import shutil

import numpy as np
import pytest

from solver.common.errors import InvalidModelError
from solver.model.spec import compile_spec
from solver.model.temporal import DFA, cosafe_nnf, dfa_from_dict, formula_dfa, minimise

pytestmark = pytest.mark.skipif(shutil.which("mona") is None, reason="MONA (Debian 'mona') is not installed")

PROPS = ("a", "b", "c")


# ---------------------------------------------------------------- an independent evaluator of the reading
def _holds(f: tuple, w: list[dict[str, bool]], i: int) -> bool:
    """LTLf satisfaction of formula ``f`` (nested tuples) at position ``i`` of the finite word ``w``."""
    op = f[0]
    if op == "p":
        return i < len(w) and w[i][f[1]]
    if op == "np":
        return i < len(w) and not w[i][f[1]]
    if op == "and":
        return _holds(f[1], w, i) and _holds(f[2], w, i)
    if op == "or":
        return _holds(f[1], w, i) or _holds(f[2], w, i)
    if op == "X":
        return i + 1 < len(w) and _holds(f[1], w, i + 1)
    if op == "F":
        return any(_holds(f[1], w, j) for j in range(i, len(w)))
    if op == "U":
        return any(_holds(f[2], w, j) and all(_holds(f[1], w, k) for k in range(i, j)) for j in range(i, len(w)))
    raise AssertionError(op)


# formula text, the same formula in negation normal form by hand
CASES = [
    ("F(a & F b) & (!c U b)", ("and", ("F", ("and", ("p", "a"), ("F", ("p", "b")))), ("U", ("np", "c"), ("p", "b")))),
    ("X a", ("X", ("p", "a"))),
    ("!(G !a) | X X b", ("or", ("F", ("p", "a")), ("X", ("X", ("p", "b"))))),
    ("(!c & !b) U (a & (!c U b))",
     ("U", ("and", ("np", "c"), ("np", "b")), ("and", ("p", "a"), ("U", ("np", "c"), ("p", "b"))))),
    ("!(a R !b)", ("U", ("np", "a"), ("p", "b"))),
    ("!X !a", ("X", ("p", "a"))),
    ("a -> F c", ("or", ("np", "a"), ("F", ("p", "c")))),
]


def _run(dfa: DFA, word: list[dict[str, bool]]) -> list[bool]:
    """Acceptance after each prefix (the DFA reads x_0 first)."""
    q, out = dfa.initial, []
    for letter in word:
        code = sum(1 << j for j, p in enumerate(dfa.props) if letter[p])
        q = int(dfa.delta[q, code])
        out.append(bool(dfa.accepting[q]))
    return out


@pytest.mark.parametrize("text, tree", CASES)
def test_dfa_accepts_exactly_the_good_prefixes(text: str, tree: tuple) -> None:
    dfa = formula_dfa(text, PROPS)
    letters = [dict(zip(PROPS, bits, strict=True)) for bits in itertools.product([False, True], repeat=3)]
    for n in range(1, 5):
        for word in itertools.product(letters, repeat=n):
            w = list(word)
            got = _run(dfa, w)
            want = [_holds(tree, w[:t + 1], 0) for t in range(n)]
            assert got == want, (text, w)
    # co-safe: acceptance is never lost (accepting states are closed under every letter)
    assert dfa.accepting[dfa.delta[dfa.accepting]].all()


def test_mona_automaton_is_already_minimal() -> None:
    """Moore's refinement merges nothing in MONA's automata (MONA minimises): the state counts by hand."""
    assert formula_dfa("X a", PROPS).n_states == 4  # start, after one letter, accept, reject
    assert formula_dfa("F a", PROPS).n_states == 2
    assert formula_dfa("a U b", PROPS).n_states == 3


def test_minimise_merges_equivalent_states() -> None:
    # "F a" written with three waiting states that are all equivalent, and an unreachable one
    t = [{"from": s, "to": "acc", "guard": "a"} for s in ("w0", "w1", "w2")]
    t += [{"from": "w0", "to": "w1", "guard": "!a"}, {"from": "w1", "to": "w2", "guard": "!a"},
          {"from": "w2", "to": "w0", "guard": "!a"}, {"from": "acc", "to": "acc", "guard": "true"},
          {"from": "lost", "to": "lost", "guard": "true"}]
    d = dfa_from_dict({"states": ["w0", "w1", "w2", "acc", "lost"], "initial": "w0", "accepting": ["acc"],
                       "transitions": t}, ("a",))
    assert d.n_states == 2 and d.states == ("w0", "acc")
    assert d.delta.tolist() == [[0, 1], [1, 1]]
    # and breaking it breaks this test: without the merge there would be 4 reachable states
    raw = DFA(("a",), ("w0", "w1", "w2", "acc"), 0, np.array([0, 0, 0, 1], bool),
              np.array([[1, 3], [2, 3], [0, 3], [3, 3]]))
    assert minimise(raw).n_states == 2


@pytest.mark.parametrize("text, name", [("G a", "G (always)"), ("!F a", "F (eventually) under a negation"),
                                        ("a R b", "R (release)"), ("WX a", "WX (weak next)"),
                                        ("!(a U b)", "U (until) under a negation"), ("F a & last", "last")])
def test_outside_the_fragment_names_the_operator(text: str, name: str) -> None:
    with pytest.raises(InvalidModelError) as e:
        formula_dfa(text, PROPS)
    assert e.value.field == "/formula" and f"operator {name}" in e.value.reason


def test_formula_errors() -> None:
    with pytest.raises(InvalidModelError, match="unknown proposition 'd'"):
        cosafe_nnf("F d", PROPS)
    with pytest.raises(InvalidModelError, match="cannot parse"):
        cosafe_nnf("F (a", PROPS)
    with pytest.raises(InvalidModelError) as e:
        formula_dfa("F a", ("A",))
    assert e.value.field == "/props/A"


def test_dfa_given_directly_must_be_complete_and_deterministic() -> None:
    base = {"states": ["s", "t"], "initial": "s", "accepting": ["t"]}
    with pytest.raises(InvalidModelError) as e:
        dfa_from_dict({**base, "transitions": [{"from": "s", "to": "t", "guard": "a"},
                                               {"from": "t", "to": "t", "guard": "true"}]}, ("a",))
    assert e.value.field == "/dfa/transitions" and "no transition from state 's' on letter {a=false}" in e.value.reason
    with pytest.raises(InvalidModelError) as e:
        dfa_from_dict({**base, "transitions": [{"from": "s", "to": "t", "guard": "a"},
                                               {"from": "s", "to": "s", "guard": "true"},
                                               {"from": "t", "to": "t", "guard": "true"}]}, ("a",))
    assert e.value.field == "/dfa/transitions/1/guard" and "overlaps transition 0" in e.value.reason
    with pytest.raises(InvalidModelError) as e:
        dfa_from_dict({**base, "transitions": [{"from": "s", "to": "u", "guard": "a"}]}, ("a",))
    assert e.value.field == "/dfa/transitions/0/to"


# ---------------------------------------------------------------- the product
def _chain_spec() -> dict:
    """A 3-cell corridor: from cell i, action 'go' moves right w.p. 0.5 (else stays), 'stay' stays; 'bad' is
    cell 2 only through the lamp variable, which toggles at random (a second variable for the factored form)."""
    return {
        "kind": "factored", "gamma": 0.9,
        "variables": [{"name": "cell", "values": ["0", "1", "2"]}, {"name": "lamp", "values": ["off", "on"]}],
        "actions": ["go", "stay"],
        "transitions": {
            "cell": {"parents": ["cell"], "cpt": {"go": [[0.5, 0.5, 0], [0, 0.5, 0.5], [0, 0, 1]],
                                                  "stay": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}},
            "lamp": {"parents": ["lamp"], "cpt": {"default": [[0.75, 0.25], [0.25, 0.75]]}},
        },
        "objectives": {"r": {"terms": [{"vars": ["cell"], "table": [0, 0, 1]}]}},
        "sensing_costs": {"cell": 1, "lamp": 2}, "x0": {"cell": "0", "lamp": "off"},
        "modes": [{"name": "m", "attended": ["cell"]}],
    }


def _task(monitor: str = "always") -> dict:
    return {"kind": "temporal", "model": _chain_spec(), "monitor": monitor,
            "props": {"goal": {"any_of": [{"cell": "2"}]}, "lit": {"any_of": [{"lamp": "on"}]}},
            "formula": "!lit U goal"}


def test_product_by_hand() -> None:
    m = compile_spec(_task())
    assert m.variables == ("cell", "lamp", "task") and m.objectives == ("accept", "steps", "r")
    # the DFA of "!lit U goal": q0 waiting, then accept or reject (q1/q2 in breadth-first order)
    q_names = m.domains[2]
    assert len(q_names) == 3
    s0 = m.state_index({"cell": "0", "lamp": "off", "task": "q0"})
    assert m.mu0[s0] == 1.0
    P = [p.toarray() for p in m.joint()]
    go = m.actions.index("go")
    # from (0, off, q0) under go: cell 0/1 w.p. 1/2 each, lamp on w.p. 1/4 -> the DFA rejects (lit before goal)
    row = P[go][s0]
    acc, rej = (m.state_index({"cell": "0", "lamp": "off", "task": q}) for q in ("q1", "q2"))
    accepting = [q for q in q_names if m.terminal[m.state_index({"cell": "0", "lamp": "off", "task": q})]]
    assert set(accepting) == {"q1", "q2"}  # the accept state and the reject trap are both terminal
    for cell, pc in (("0", 0.5), ("1", 0.5)):
        assert row[m.state_index({"cell": cell, "lamp": "off", "task": "q0"})] == pytest.approx(pc * 0.75)
    lit = sum(row[m.state_index({"cell": c, "lamp": "on", "task": q})] for c in "01" for q in q_names)
    assert lit == pytest.approx(0.25)
    assert sum(row[m.state_index({"cell": c, "lamp": "on", "task": "q0"})] for c in "01") == 0  # rejected
    # from (1, off, q0) under go: cell 2 w.p. 1/2 -> accepted whatever the lamp (U needs !lit only before goal)
    s1 = m.state_index({"cell": "1", "lamp": "off", "task": "q0"})
    assert m.R[0, go, s1] == pytest.approx(0.5)  # the 'accept' objective: P(next state accepts)
    assert m.R[1, go, s1] == 1.0 and m.R[1, go, acc] == 0.0 and m.R[0, go, rej] == 0.0
    assert m.modes[0].attended == (0, 2) and m.sensing_costs.tolist() == [1, 2, 0]


def test_the_automaton_has_a_declared_place() -> None:
    """The task travels in ``CompiledMDP.automaton`` (a declared field: a copy made by ``dataclasses.replace``,
    e.g. the gamma = 1 model of M_T, keeps it), its letters read the propositions' variables, and ``validate``
    refuses an automaton that does not fit the model."""
    from dataclasses import replace

    from solver.model.temporal import accepting_states, task_automaton

    m = compile_spec(_task())
    a = task_automaton(m)
    assert a.variable == 2 and a.dfa.props == ("goal", "lit") and a.read_vars() == (0, 1)
    assert np.array_equal(accepting_states(replace(m, gamma=1.0)), a.accepting)
    # by hand: cell 2 is "goal" (bit 0), lamp on is "lit" (bit 1); without the lamp the letter is unknown
    assert a.letter({0: 2, 1: 0}) == 1 and a.letter({0: 0, 1: 1}) == 2 and a.letter({0: 2, 1: 1}) == 3
    assert a.letter({0: 1}) is None
    q = a.dfa.delta[a.dfa.initial, a.letter({0: 0, 1: 0})]  # the initial state x0 = (0, off): still waiting
    assert m.mu0[m.state_index({"cell": "0", "lamp": "off", "task": a.dfa.states[q]})] == 1.0
    with pytest.raises(InvalidModelError) as e:
        replace(m, automaton=replace(a, accepting=a.accepting[:-1])).validate()
    assert e.value.field == "/automaton"
    with pytest.raises(InvalidModelError) as e:
        task_automaton(compile_spec(_chain_spec()))
    assert e.value.field == "/kind"


def test_monitor_as_a_variable() -> None:
    m = compile_spec({**_task("variable"), "monitor_cost": 0.5})
    assert m.modes[0].attended == (0,) and m.sensing_costs.tolist() == [1, 2, 0.5]


def test_dbn_and_joint_products_agree() -> None:
    """The capture world is a DBN: its product is a DBN with one more factor; the same base expanded to joint
    matrices (explicit spec) takes the joint path.  Both give the same matrices."""
    from solver.model.spec import model_to_spec

    capture = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "penalty_cells": [[0, 2]],
               "robot": [0, 0], "agents": [[2, 2], [2, 0]]}
    props = {"one": {"any_of": [{"agent1": "captured"}]}, "two": {"any_of": [{"agent2": "captured"}]},
             "bad": {"any_of": [{"robot": "(0,2)"}]}}
    formula = "(!bad & !two) U (one & (!bad U two))"
    a = compile_spec({"kind": "temporal", "model": capture, "props": props, "formula": formula})
    b = compile_spec({"kind": "temporal", "model": model_to_spec(compile_spec(capture)), "props": props,
                      "formula": formula})
    assert (a.terminal == b.terminal).all() and np.allclose(a.mu0, b.mu0) and np.allclose(a.R, b.R)
    for pa, pb in zip(a.joint(), b.joint(), strict=True):
        assert abs(pa - pb).max() < 1e-12


def test_temporal_spec_errors() -> None:
    with pytest.raises(InvalidModelError) as e:
        compile_spec({**_task(), "dfa": {}})
    assert e.value.field == "/formula"
    with pytest.raises(InvalidModelError) as e:
        compile_spec({**_task(), "props": {"goal": {"any_of": [{"cel": "2"}]}}})
    assert e.value.field == "/props/goal/any_of/0/cel"
    with pytest.raises(InvalidModelError) as e:
        compile_spec({**_task(), "model": {**_chain_spec(), "gamma": 2}})
    assert e.value.field == "/model/gamma"
    with pytest.raises(InvalidModelError) as e:
        compile_spec({**_task(), "monitor": "sometimes"})
    assert e.value.field == "/monitor"
    with pytest.raises(InvalidModelError) as e:
        compile_spec({**_task(), "formula": "G goal"})
    assert e.value.field == "/formula" and "G (always)" in e.value.reason


def test_dfa_given_directly_gives_the_formulas_product() -> None:
    """The automaton of "!lit U goal" written by hand (with a redundant copy of the waiting state): the same
    minimal DFA, so the same product, as the formula's."""
    hand = {"states": ["wait", "wait2", "yes", "no"], "initial": "wait", "accepting": ["yes"], "transitions": [
        {"from": "wait", "to": "yes", "guard": "goal"}, {"from": "wait", "to": "no", "guard": "!goal & lit"},
        {"from": "wait", "to": "wait2", "guard": "!goal & !lit"},
        {"from": "wait2", "to": "yes", "guard": "goal"}, {"from": "wait2", "to": "no", "guard": "!goal & lit"},
        {"from": "wait2", "to": "wait", "guard": "!goal & !lit"},
        {"from": "yes", "to": "yes", "guard": "true"}, {"from": "no", "to": "no", "guard": "true"}]}
    spec = _task()
    a = compile_spec(spec)
    b = compile_spec({k: v for k, v in spec.items() if k != "formula"} | {"dfa": hand})
    assert b.domains[-1] == ("wait", "yes", "no") and len(a.domains[-1]) == 3
    assert (a.terminal == b.terminal).all() and np.allclose(a.R, b.R) and np.allclose(a.mu0, b.mu0)
    for pa, pb in zip(a.joint(), b.joint(), strict=True):
        assert abs(pa - pb).max() == 0
