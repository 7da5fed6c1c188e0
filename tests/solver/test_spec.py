"""Tests of solver.model.spec: the model format, its compiler to CompiledMDP, validation, canonical id, export."""

from __future__ import annotations

import copy
import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver.model.dbn as dbn_mod
from solver.common.errors import InvalidModelError, InvalidOptionError, ModelTooLargeError
from solver.model.compiled import CompiledMDP
from solver.model.gridworld import PRESETS, CaptureSpec, build_capture, capture_transition_count
from solver.model.spec import Limits, canonical_spec, compile_spec, model_to_spec, spec_id

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def load(name: str) -> dict[str, Any]:
    with open(EXAMPLES / name) as f:
        return json.load(f)


@pytest.fixture()
def explicit() -> dict[str, Any]:
    return load("light-door-explicit.json")


@pytest.fixture()
def factored() -> dict[str, Any]:
    return load("light-door-factored.json")


def assert_same_model(a: CompiledMDP, b: CompiledMDP) -> None:
    assert a.variables == b.variables and a.domains == b.domains and a.actions == b.actions
    assert len(a.joint()) == len(b.joint())
    for Pa, Pb in zip(a.joint(), b.joint(), strict=True):
        np.testing.assert_array_equal(Pa.toarray(), Pb.toarray())
    np.testing.assert_array_equal(a.R, b.R)
    assert a.objectives == b.objectives and a.task == b.task
    np.testing.assert_array_equal(a.mu0, b.mu0)
    np.testing.assert_array_equal(a.terminal, b.terminal)
    np.testing.assert_array_equal(a.sensing_costs, b.sensing_costs)
    assert a.modes == b.modes and a.gamma == b.gamma


# ================================================================== the hand-computed example (both forms)
# Variables light in {off, on}, door in {closed, open}; flat index = 2 * light + door (X_0 most significant):
#   s0 = (off, closed), s1 = (off, open), s2 = (on, closed),
#   s3 = (on, open) = terminal (any_of: light = on and door = open).
# DBN: P(light' | light, a) and P(door' | light, door) (same for both actions, the "default" table):
#   light' | wait:   off -> off 1;            on -> off 1/4, on 3/4
#   light' | toggle: off -> off 1/4, on 3/4;  on -> off 1
#   door' | (light, door): (off, closed) -> closed 1; (off, open) -> 1/2, 1/2; (on, closed) -> 1/2, 1/2
# Joint = product, e.g. P(s | s2, wait) = light' (1/4, 3/4) x door' (1/2, 1/2) = [1/8, 1/8, 3/8, 3/8]:
P_WAIT = np.array([
    [1.0, 0.0, 0.0, 0.0],          # s0: light stays off, door stays closed
    [0.5, 0.5, 0.0, 0.0],          # s1: light off; door 1/2 closed, 1/2 open
    [0.125, 0.125, 0.375, 0.375],  # s2: (1/4, 3/4) x (1/2, 1/2)
    [0.0, 0.0, 0.0, 1.0],          # s3: terminal, absorbing
])
P_TOGGLE = np.array([
    [0.25, 0.0, 0.75, 0.0],        # s0: light (1/4 off, 3/4 on) x door closed
    [0.125, 0.125, 0.375, 0.375],  # s1: (1/4, 3/4) x (1/2, 1/2)
    [0.5, 0.5, 0.0, 0.0],          # s2: light -> off; door 1/2, 1/2
    [0.0, 0.0, 0.0, 1.0],          # s3: terminal
])
# task = table(light, door) [[0, 1], [2, 0]]  +  (toggle only) table(light) [-1, 0]:
#   wait: [0, 1, 2, 0]; toggle: [0 - 1, 1 - 1, 2 + 0, 0] = [-1, 0, 2, 0].
# energy = -1 in s2 for both actions.
R_EXPECTED = np.array([
    [[0.0, 1.0, 2.0, 0.0], [-1.0, 0.0, 2.0, 0.0]],   # task
    [[0.0, 0.0, -1.0, 0.0], [0.0, 0.0, -1.0, 0.0]],  # energy
])


@pytest.mark.parametrize("name", ["light-door-explicit.json", "light-door-factored.json"])
def test_example_matches_hand_computation(name: str) -> None:
    m = compile_spec(load(name))
    assert m.variables == ("light", "door")
    assert m.domains == (("off", "on"), ("closed", "open"))
    assert m.actions == ("wait", "toggle")
    np.testing.assert_array_equal(m.joint()[0].toarray(), P_WAIT)
    np.testing.assert_array_equal(m.joint()[1].toarray(), P_TOGGLE)
    np.testing.assert_array_equal(m.R, R_EXPECTED)
    assert m.objectives == ("task", "energy") and m.task == 0
    np.testing.assert_array_equal(m.mu0, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(m.terminal, [False, False, False, True])
    np.testing.assert_array_equal(m.sensing_costs, [1.0, 2.0])
    assert [(k.name, k.attended) for k in m.modes] == [("door-only", (1,)), ("light-only", (0,))]
    assert m.gamma == 0.9 and m.name == "light-door"
    for Pa in m.joint():
        assert Pa.has_sorted_indices


def test_explicit_and_factored_forms_compile_to_the_same_model(explicit: dict[str, Any],
                                                                factored: dict[str, Any]) -> None:
    assert_same_model(compile_spec(explicit), compile_spec(factored))


def test_python_containers_and_numpy_tables(factored: dict[str, Any]) -> None:
    spec = copy.deepcopy(factored)
    spec["transitions"]["door"]["cpt"]["default"] = np.array(spec["transitions"]["door"]["cpt"]["default"])
    spec["variables"] = tuple(spec["variables"])
    spec["objectives"]["task"]["terms"][0]["table"] = np.array([[0, 1], [2, 0]], dtype=np.int64)
    spec["gamma"] = np.float64(0.9)
    assert_same_model(compile_spec(spec), compile_spec(factored))


def test_int_value_names_are_names_not_indices() -> None:
    spec = {
        "kind": "explicit", "gamma": 0.5,
        "variables": [{"name": "level", "values": [2, 1, 0]}],  # stored as "2", "1", "0"
        "actions": ["go"],
        "transitions": [{"state": {"level": 2}, "action": "go", "next": [{"state": ["1"], "p": 1}]},
                        {"state": [1], "action": "go", "next": [{"state": {"level": "0"}, "p": 1.0}]}],
        "terminal": [[0]], "objectives": {"reward": [{"state": [1], "r": 1}]},
        "x0": {"level": 2}, "sensing_costs": [0],
    }
    m = compile_spec(spec)
    assert m.domains == (("2", "1", "0"),)
    np.testing.assert_array_equal(m.joint()[0].toarray(), [[0, 1, 0], [0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(m.R[0, 0], [0, 1, 0])
    np.testing.assert_array_equal(m.mu0, [1, 0, 0])


def test_terminal_any_of_equals_explicit_list(factored: dict[str, Any]) -> None:
    spec = copy.deepcopy(factored)
    spec["terminal"] = {"any_of": [{"light": "on"}, {"door": "open"}]}
    spec["objectives"] = {"task": [{"state": ["off", "closed"], "r": 1.0}]}
    as_list = copy.deepcopy(spec)
    as_list["terminal"] = [["on", "closed"], ["off", "open"], ["on", "open"]]
    a, b = compile_spec(spec), compile_spec(as_list)
    np.testing.assert_array_equal(a.terminal, [False, True, True, True])
    assert_same_model(a, b)


def test_cpt_rows_within_tolerance_are_normalised(factored: dict[str, Any]) -> None:
    spec = copy.deepcopy(factored)
    spec["transitions"]["light"]["cpt"]["wait"] = [[1.0 + 9e-10, 0.0], [0.25, 0.75 + 9e-10]]
    spec["transitions"]["door"]["cpt"]["default"][0][1] = [0.5 + 9e-10, 0.5]
    m = compile_spec(spec)  # the joint row would sum to 1 + 1.8e-9 without normalisation
    sums = np.asarray(m.joint()[0].sum(axis=1)).ravel()
    assert np.abs(sums - 1.0).max() < 1e-15


# ================================================================== random DBNs against brute force
def random_dbn(seed: int) -> tuple[dict[str, Any], list[dict[str, np.ndarray]], list[list[int]]]:
    rng = np.random.default_rng(seed)
    dims = [2, 3, 2]
    names = ["a", "b", "c"]
    actions = ["u", "v"]
    parents: list[list[int]] = []
    tables: list[dict[str, np.ndarray]] = []
    trans: dict[str, Any] = {}
    for i, d in enumerate(dims):
        ps = [int(p) for p in rng.permutation(3)[: rng.integers(0, 4)]]  # random subset, random order
        parents.append(ps)
        shape = tuple(dims[p] for p in ps) + (d,)
        tabs: dict[str, np.ndarray] = {}
        for a in actions:
            t = rng.random(shape) * (rng.random(shape) < 0.7)  # some zeros
            t[..., 0] += 1e-3                                     # no all-zero row
            tabs[a] = t / t.sum(axis=-1, keepdims=True)
        tables.append(tabs)
        cpt: dict[str, Any] = {"u": tabs["u"].tolist()}
        if seed % 2:
            cpt["default"] = tabs["v"].tolist()  # "v" falls back to the default table
        else:
            cpt["v"] = tabs["v"].tolist()
        trans[names[i]] = {"parents": [names[p] for p in ps], "cpt": cpt}
    rew = rng.normal(size=(2, 2))
    rew[1, :] = 0.0  # terminal = {a: 1}: zero reward there
    spec = {
        "kind": "factored", "gamma": 0.95,
        "variables": [{"name": nm, "values": [str(k) for k in range(d)]}
                      for nm, d in zip(names, dims, strict=True)],
        "actions": actions, "transitions": trans,
        "terminal": {"any_of": [{"a": "1"}]},
        "objectives": {"r": {"terms": [{"vars": ["c", "a"], "table": rew.T.tolist()},
                                       {"vars": [], "action": "v", "table": 0.0}]}},
        "x0": ["0", "0", "0"], "sensing_costs": [1, 2, 3],
        "modes": [{"name": "ac", "attended": ["c", "a"]}],
    }
    return spec, tables, parents


@pytest.mark.parametrize("seed", range(6))
def test_factored_joint_matches_brute_force(seed: int) -> None:
    spec, tables, parents = random_dbn(seed)
    m = compile_spec(spec)
    dims = m.shape
    states = list(itertools.product(*(range(d) for d in dims)))
    for ai, a in enumerate(m.actions):
        P = np.zeros((m.n_states, m.n_states))
        for s, x in enumerate(states):
            if x[0] == 1:  # terminal
                P[s, s] = 1.0
                continue
            for s2, y in enumerate(states):
                P[s, s2] = math.prod(tables[i][a][tuple(x[p] for p in parents[i]) + (y[i],)]
                                     for i in range(len(dims)))
        np.testing.assert_allclose(m.joint()[ai].toarray(), P, rtol=0, atol=1e-14)
    assert m.modes[0].attended == (0, 2)
    # Through the explicit form and JSON text: the same model again.
    again = compile_spec(json.loads(json.dumps(model_to_spec(m))))
    assert_same_model(m, again)


def test_factored_build_is_independent_of_chunking(monkeypatch: pytest.MonkeyPatch) -> None:
    spec, _, _ = random_dbn(3)
    whole = compile_spec(spec)
    monkeypatch.setattr(dbn_mod, "_CHUNK_ENTRIES", 7)
    assert_same_model(whole, compile_spec(spec))


# ================================================================== capture and the round trip
def test_round_trip_paper_4x4() -> None:
    model = build_capture(PRESETS["paper-4x4"])
    spec = model_to_spec(model)
    assert spec["kind"] == "explicit"
    back = compile_spec(spec)
    assert back.n_states == 3150
    for Pa, Pb in zip(model.joint(), back.joint(), strict=True):
        assert Pa.shape == Pb.shape and (Pa != Pb).nnz == 0
    np.testing.assert_array_equal(back.R, model.R)
    np.testing.assert_array_equal(back.mu0, model.mu0)
    np.testing.assert_array_equal(back.terminal, model.terminal)
    np.testing.assert_array_equal(back.sensing_costs, model.sensing_costs)
    assert back.modes == model.modes and back.gamma == model.gamma
    assert back.variables == model.variables and back.domains == model.domains


def test_capture_kind_dispatches_to_the_generator() -> None:
    d = PRESETS["paper-4x4"].to_dict()
    m = compile_spec(json.loads(json.dumps(d)))
    assert_same_model(m, build_capture(PRESETS["paper-4x4"]))


@pytest.mark.parametrize("cs", [PRESETS["paper-4x4"], CaptureSpec(),
                                CaptureSpec(rows=3, cols=5, walls=((1, 1),), agents=((0, 4), (2, 0)),
                                            slip="diagonal", p_intended=1.0, epsilon=1.0, p_capture=0.5)])
def test_capture_transition_count_is_exact(cs: CaptureSpec) -> None:
    built = sum(Pa.nnz for Pa in build_capture(cs, transitions="joint").joint())
    assert capture_transition_count(cs) == built
    # the matrix-free DBN operator counts the same without building the joint
    assert build_capture(cs, transitions="factored").transitions.nnz == built


# ================================================================== canonical form and id
def reverse_keys(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: reverse_keys(v[k]) for k in reversed(list(v))}
    if isinstance(v, list):
        return [reverse_keys(x) for x in v]
    return v


def test_spec_id_is_stable_under_key_order(explicit: dict[str, Any], factored: dict[str, Any]) -> None:
    for s in (explicit, factored):
        rev = reverse_keys(s)
        rev["task"] = s["task"]  # both examples name the task: reversing objectives must not change it
        assert spec_id(rev) == spec_id(s)
        assert len(spec_id(s)) == 64 and int(spec_id(s), 16) >= 0
    assert spec_id(explicit) != spec_id(factored)


def test_spec_id_fills_defaults(factored: dict[str, Any]) -> None:
    bare = copy.deepcopy(factored)
    del bare["task"], bare["name"]
    full = copy.deepcopy(bare)
    full.update(task="task", name="")
    assert spec_id(bare) == spec_id(full)
    nomodes = copy.deepcopy(bare)
    del nomodes["modes"]
    assert spec_id(nomodes) == spec_id({**nomodes, "modes": []})
    # Without "task", the objective order decides the task: the id must see it.
    swapped = copy.deepcopy(bare)
    swapped["objectives"] = dict(reversed(list(bare["objectives"].items())))
    assert spec_id(swapped) != spec_id(bare)


def test_spec_id_normalises_numbers_and_containers(factored: dict[str, Any]) -> None:
    spec = copy.deepcopy(factored)
    spec["gamma"] = np.float64(0.9)
    spec["transitions"]["light"]["cpt"]["wait"] = np.array(factored["transitions"]["light"]["cpt"]["wait"])
    spec["variables"] = tuple(spec["variables"])
    assert spec_id(spec) == spec_id(factored)
    changed = copy.deepcopy(factored)
    changed["gamma"] = 0.9000000000000001
    assert spec_id(changed) != spec_id(factored)
    assert canonical_spec({"kind": "explicit", "x": -0.0})["x"] == 0.0


def test_capture_spec_id_with_defaults_written_out() -> None:
    written = CaptureSpec().to_dict()  # tuples and null costs/modes
    resolved = json.loads(json.dumps(written))
    resolved.update(sensing_costs=[5, 5], modes=[[1, 0]], p_intended=0.7)
    ids = {spec_id({"kind": "capture"}), spec_id(written), spec_id(resolved), spec_id(reverse_keys(resolved))}
    assert len(ids) == 1
    walls = PRESETS["paper-4x4"].to_dict()
    shuffled = {**walls, "walls": [[1, 3], [1, 1], [1, 3]]}
    assert spec_id(walls) == spec_id(shuffled)
    assert spec_id({"kind": "capture", "gamma": 0.9}) != spec_id({"kind": "capture"})


def test_canonical_spec_rejects_non_json() -> None:
    with pytest.raises(InvalidModelError) as e:
        spec_id({"kind": "explicit", "gamma": float("nan")})
    assert e.value.field == "/gamma"
    with pytest.raises(InvalidModelError) as e:
        canonical_spec({"kind": "explicit", "objectives": {"a": [{"r": object()}]}})
    assert e.value.field == "/objectives/a/0/r"
    with pytest.raises(InvalidModelError) as e:
        canonical_spec({"kind": "nope"})
    assert e.value.field == "/kind"


# ================================================================== validation errors, field by field
DELETE = object()


def apply(spec: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """Set (or delete, or append with ``/-``) values at JSON pointers in a deep copy of ``spec``."""
    out = copy.deepcopy(spec)
    for ptr, value in changes.items():
        parts = [p.replace("~1", "/").replace("~0", "~") for p in ptr.split("/")[1:]]
        node: Any = out
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        last = parts[-1]
        if isinstance(node, list):
            if last == "-":
                node.append(value)
            elif value is DELETE:
                del node[int(last)]
            else:
                node[int(last)] = value
        elif value is DELETE:
            del node[last]
        else:
            node[last] = value
    return out


E_ROW0 = {"state": ["off", "closed"], "action": "wait", "next": [{"state": ["off", "closed"], "p": 1.0}]}
NAN, INF = float("nan"), float("inf")

ERROR_CASES: list[tuple[str, str, dict[str, Any], str]] = [
    # (id, base, changes, expected field)
    # -- negative / out-of-range probabilities
    ("neg-p", "E", {"/transitions/0/next/0/p": -0.1}, "/transitions/0/next/0/p"),
    ("p-above-1", "E", {"/transitions/1/next/0/p": 1.5}, "/transitions/1/next/0/p"),
    ("neg-cpt", "F", {"/transitions/light/cpt/wait/1/0": -0.25}, "/transitions/light/cpt/wait/1/0"),
    ("neg-mu0", "E", {"/mu0/0/p": -1}, "/mu0/0/p"),
    # -- rows not summing to 1
    ("row-sum", "E", {"/transitions/1/next/0/p": 0.4}, "/transitions/1/next"),
    ("cpt-row-sum", "F", {"/transitions/door/cpt/default/1/0": [0.5, 0.6]},
     "/transitions/door/cpt/default/1/0"),
    ("cpt-row-sum-1d", "F", {"/transitions/light/cpt/wait/0": [0.5, 0.25]}, "/transitions/light/cpt/wait/0"),
    ("mu0-sum", "E", {"/mu0/0/p": 0.5}, "/mu0"),
    # -- unknown variable or value
    ("unknown-var-in-state", "E", {"/transitions/0/state": {"lamp": "off", "door": "closed"}},
     "/transitions/0/state/lamp"),
    ("unknown-value-list", "E", {"/transitions/0/next/0/state": ["off", "ajar"]},
     "/transitions/0/next/0/state/1"),
    ("unknown-value-dict", "E", {"/transitions/1/state": {"light": "dim", "door": "open"}},
     "/transitions/1/state/light"),
    ("missing-var-in-state", "E", {"/transitions/0/state": {"light": "off"}}, "/transitions/0/state"),
    ("short-state", "E", {"/transitions/0/next/0/state": ["off"]}, "/transitions/0/next/0/state"),
    ("state-wrong-type", "E", {"/transitions/0/state": "off,closed"}, "/transitions/0/state"),
    ("unknown-parent", "F", {"/transitions/door/parents/1": "lamp"}, "/transitions/door/parents/1"),
    ("unknown-cpt-var", "F", {"/transitions/lamp": {"parents": [], "cpt": {"default": [1.0]}}},
     "/transitions/lamp"),
    ("unknown-x0-value", "F", {"/x0/door": "ajar"}, "/x0/door"),
    ("unknown-terminal-var", "F", {"/terminal": {"any_of": [{"lamp": "on"}]}}, "/terminal/any_of/0/lamp"),
    ("empty-conjunct", "F", {"/terminal": {"any_of": [{}]}}, "/terminal/any_of/0"),
    ("unknown-term-var", "F", {"/objectives/task/terms/0/vars/1": "lamp"}, "/objectives/task/terms/0/vars/1"),
    ("unknown-cost-var", "F", {"/sensing_costs/lamp": 3}, "/sensing_costs/lamp"),
    # -- NaN / inf / null / strings / booleans where numbers are expected
    ("nan-gamma", "E", {"/gamma": NAN}, "/gamma"),
    ("inf-p", "E", {"/transitions/0/next/0/p": INF}, "/transitions/0/next/0/p"),
    ("null-p", "E", {"/transitions/0/next/0/p": None}, "/transitions/0/next/0/p"),
    ("string-p", "E", {"/transitions/0/next/0/p": "1.0"}, "/transitions/0/next/0/p"),
    ("bool-p", "E", {"/transitions/0/next/0/p": True}, "/transitions/0/next/0/p"),
    ("huge-int-p", "E", {"/transitions/0/next/0/p": 10**400}, "/transitions/0/next/0/p"),
    ("nan-cpt", "F", {"/transitions/light/cpt/wait/0/1": NAN}, "/transitions/light/cpt/wait/0/1"),
    ("null-cpt", "F", {"/transitions/light/cpt/wait/0/1": None}, "/transitions/light/cpt/wait/0/1"),
    ("bool-cpt", "F", {"/transitions/light/cpt/wait/1/1": True, "/transitions/light/cpt/wait/1/0": 0},
     "/transitions/light/cpt/wait/1/1"),
    ("bool-term", "F", {"/objectives/task/terms/1/table/1": False}, "/objectives/task/terms/1/table/1"),
    ("string-cpt", "F", {"/transitions/light/cpt/wait/0/1": "0"}, "/transitions/light/cpt/wait/0/1"),
    ("inf-term", "F", {"/objectives/task/terms/0/table/1/0": INF}, "/objectives/task/terms/0/table/1/0"),
    ("null-term", "F", {"/objectives/task/terms/0/table/0/1": None}, "/objectives/task/terms/0/table/0/1"),
    ("nan-r", "E", {"/objectives/energy/0/r": NAN}, "/objectives/energy/0/r"),
    ("null-r", "E", {"/objectives/energy/0/r": None}, "/objectives/energy/0/r"),
    ("string-cost", "E", {"/sensing_costs/1": "2"}, "/sensing_costs/1"),
    ("null-cost", "F", {"/sensing_costs/door": None}, "/sensing_costs/door"),
    ("string-mu0", "E", {"/mu0/0/p": "1"}, "/mu0/0/p"),
    # -- gamma outside (0, 1)
    ("gamma-1", "E", {"/gamma": 1.0}, "/gamma"),
    ("gamma-0", "E", {"/gamma": 0}, "/gamma"),
    ("gamma-neg", "F", {"/gamma": -0.5}, "/gamma"),
    ("gamma-big", "F", {"/gamma": 1.5}, "/gamma"),
    # -- attention modes
    ("mode-unknown-var", "F", {"/modes/0/attended/0": "lamp"}, "/modes/0/attended/0"),
    ("mode-dup-var", "F", {"/modes/0/attended": ["door", "door"]}, "/modes/0/attended/1"),
    ("mode-empty", "F", {"/modes/0/attended": []}, "/modes/0/attended"),
    ("mode-dup-name", "F", {"/modes/1/name": "door-only"}, "/modes/1/name"),
    ("mode-extra-field", "F", {"/modes/0/weight": 1}, "/modes/0/weight"),
    ("mode-not-object", "F", {"/modes/1": ["light"]}, "/modes/1"),
    # -- missing required fields
    ("no-gamma", "E", {"/gamma": DELETE}, "/gamma"),
    ("no-variables", "E", {"/variables": DELETE}, "/variables"),
    ("no-kind", "E", {"/kind": DELETE}, "/kind"),
    ("no-next", "E", {"/transitions/0/next": DELETE}, "/transitions/0/next"),
    ("no-mu0", "E", {"/mu0": DELETE}, "/mu0"),
    ("no-costs", "E", {"/sensing_costs": DELETE}, "/sensing_costs"),
    ("no-values", "E", {"/variables/0/values": DELETE}, "/variables/0/values"),
    ("no-r", "E", {"/objectives/energy/0/r": DELETE}, "/objectives/energy/0/r"),
    ("missing-row", "E", {"/transitions/5": DELETE}, "/transitions"),
    ("no-parents", "F", {"/transitions/light/parents": DELETE}, "/transitions/light/parents"),
    ("no-cpt-for-var", "F", {"/transitions/door": DELETE}, "/transitions"),
    ("no-table-no-default", "F", {"/transitions/light/cpt/toggle": DELETE}, "/transitions/light/cpt"),
    ("empty-next", "E", {"/transitions/0/next": []}, "/transitions/0/next"),
    ("no-objectives", "E", {"/objectives": {}}, "/objectives"),
    # -- wrong types
    ("variables-object", "E", {"/variables": {"light": ["off", "on"]}}, "/variables"),
    ("values-string", "E", {"/variables/0/values": "off,on"}, "/variables/0/values"),
    ("value-float", "E", {"/variables/0/values/0": 1.5}, "/variables/0/values/0"),
    ("value-null", "E", {"/variables/0/values/0": None}, "/variables/0/values/0"),
    ("gamma-string", "E", {"/gamma": "0.9"}, "/gamma"),
    ("action-int", "E", {"/transitions/0/action": 0}, "/transitions/0/action"),
    ("explicit-transitions-object", "E", {"/transitions": {}}, "/transitions"),
    ("factored-transitions-list", "F", {"/transitions": []}, "/transitions"),
    ("objectives-list", "E", {"/objectives": []}, "/objectives"),
    ("objective-number", "E", {"/objectives/task": 3}, "/objectives/task"),
    ("name-number", "E", {"/name": 5}, "/name"),
    ("terminal-string", "E", {"/terminal": "none"}, "/terminal"),
    ("row-not-object", "E", {"/transitions/2": ["off", "closed"]}, "/transitions/2"),
    ("action-name-int", "E", {"/actions/0": 1}, "/actions/0"),
    # -- duplicates
    ("dup-var", "E", {"/variables/1/name": "light"}, "/variables/1/name"),
    ("dup-action", "E", {"/actions/1": "wait"}, "/actions/1"),
    ("dup-value", "E", {"/variables/0/values/1": "off"}, "/variables/0/values/1"),
    ("dup-int-value", "E", {"/variables/0/values": [0, "0"]}, "/variables/0/values/1"),
    ("dup-next", "E", {"/transitions/1/next/1/state": ["off", "closed"]}, "/transitions/1/next/1/state"),
    ("dup-row", "E", {"/transitions/-": E_ROW0}, "/transitions/6"),
    ("dup-reward", "E", {"/objectives/energy/-": {"state": ["on", "closed"], "action": "wait", "r": 2}},
     "/objectives/energy/1"),
    ("dup-mu0", "E", {"/mu0": [{"state": ["off", "closed"], "p": 0.5},
                               {"state": ["off", "closed"], "p": 0.5}]},
     "/mu0/1/state"),
    ("dup-parent", "F", {"/transitions/door/parents": ["light", "light"]}, "/transitions/door/parents/1"),
    ("dup-term-var", "F", {"/objectives/task/terms/0/vars": ["light", "light"]},
     "/objectives/task/terms/0/vars/1"),
    # -- table shape mismatch
    ("cpt-short", "F", {"/transitions/light/cpt/wait": [[1.0, 0.0]]}, "/transitions/light/cpt/wait"),
    ("cpt-too-shallow", "F", {"/transitions/door/cpt/default": [[1.0, 0.0], [0.5, 0.5]]},
     "/transitions/door/cpt/default"),
    ("cpt-ragged", "F", {"/transitions/light/cpt/toggle": [[0.25, 0.75], [1.0]]},
     "/transitions/light/cpt/toggle"),
    ("cpt-too-deep", "F", {"/transitions/light/cpt/toggle": [[[0.25], [0.75]], [[1.0], [0.0]]]},
     "/transitions/light/cpt/toggle"),
    ("term-flat", "F", {"/objectives/task/terms/0/table": [0, 1, 2, 0]}, "/objectives/task/terms/0/table"),
    ("term-wrong-shape", "F", {"/objectives/task/terms/1/table": [[-1], [0]]},
     "/objectives/task/terms/1/table"),
    ("term-scalar-expected", "F",
     {"/objectives/task/terms/1/vars": [], "/objectives/task/terms/1/table": [1]},
     "/objectives/task/terms/1/table"),
    # -- terminal states: no rows, no reward
    ("row-on-terminal", "E", {"/transitions/0/state": ["on", "open"]}, "/transitions/0/state"),
    ("reward-on-terminal", "E", {"/objectives/energy/0/state": ["on", "open"]}, "/objectives/energy/0/r"),
    ("term-reward-on-terminal", "F", {"/objectives/task/terms/0/table": [[0, 1], [2, 5]]},
     "/objectives/task/terms/0/table"),
    # -- unknown fields, kinds, references
    ("unknown-top-field", "E", {"/foo": 1}, "/foo"),
    ("limits-in-spec", "E", {"/limits": {"max_states": 10}}, "/limits"),
    ("unknown-row-field", "E", {"/transitions/0/prob": 1}, "/transitions/0/prob"),
    ("unknown-next-field", "E", {"/transitions/0/next/0/q": 1}, "/transitions/0/next/0/q"),
    ("unknown-cpt-action", "F", {"/transitions/light/cpt/jump": [[1, 0], [0, 1]]},
     "/transitions/light/cpt/jump"),
    ("unknown-objective-field", "F", {"/objectives/task": {"term": []}}, "/objectives/task/term"),
    ("unknown-kind", "E", {"/kind": "pomdp"}, "/kind"),
    ("mu0-and-x0", "E", {"/x0": ["off", "closed"]}, "/x0"),
    ("unknown-task", "E", {"/task": "cost"}, "/task"),
    ("unknown-action", "E", {"/transitions/0/action": "jump"}, "/transitions/0/action"),
    ("unknown-term-action", "F", {"/objectives/task/terms/1/action": "jump"},
     "/objectives/task/terms/1/action"),
    # -- sensing costs
    ("neg-cost", "E", {"/sensing_costs/0": -1}, "/sensing_costs/0"),
    ("missing-cost", "F", {"/sensing_costs": {"light": 1}}, "/sensing_costs"),
    ("short-costs", "E", {"/sensing_costs": [1]}, "/sensing_costs"),
    ("costs-number", "E", {"/sensing_costs": 1}, "/sensing_costs"),
    # -- capture kind (errors from solver.model.spec.capture_spec_from_dict)
    ("capture-rows-string", "C", {"/rows": "4"}, "/rows"),
    ("capture-gamma", "C", {"/gamma": 1.0}, "/gamma"),
    ("capture-unknown-field", "C", {"/variables": []}, "/variables"),
    ("capture-agent-on-wall", "C", {"/agents/0": [1, 1]}, "/agents/0"),
]


@pytest.mark.parametrize(("base", "changes", "field"), [c[1:] for c in ERROR_CASES],
                         ids=[c[0] for c in ERROR_CASES])
def test_invalid_spec_names_the_field(base: str, changes: dict[str, Any], field: str,
                                      explicit: dict[str, Any], factored: dict[str, Any]) -> None:
    start = {"E": explicit, "F": factored, "C": json.loads(json.dumps(PRESETS["paper-4x4"].to_dict()))}[base]
    bad = apply(start, changes)
    with pytest.raises(InvalidModelError) as e:
        compile_spec(bad)
    assert e.value.field == field, e.value
    assert not isinstance(e.value, ModelTooLargeError)
    assert e.value.reason  # a human-readable reason


def test_not_an_object() -> None:
    bad: Any
    for bad in ([], "model", None, 3):
        with pytest.raises(InvalidModelError) as e:
            compile_spec(bad)
        assert e.value.field == ""


def test_pointer_escapes_names(explicit: dict[str, Any]) -> None:
    spec = copy.deepcopy(explicit)
    spec["objectives"] = {"a/b~c": [{"state": ["off", "closed"], "r": None}]}
    del spec["task"]
    with pytest.raises(InvalidModelError) as e:
        compile_spec(spec)
    assert e.value.field == "/objectives/a~1b~0c/0/r"


# ================================================================== size limits
LIMIT_CASES: list[tuple[str, str, Limits, str]] = [
    ("states", "E", Limits(max_states=3), "/variables"),
    ("variables", "F", Limits(max_variables=1), "/variables"),
    ("actions", "E", Limits(max_actions=1), "/actions"),
    ("rows", "F", Limits(max_transitions=7), "/actions"),  # 4 states x 2 actions need >= 8 entries
    ("explicit-transitions", "E", Limits(max_transitions=12), "/transitions"),  # 15 listed
    ("factored-work", "F", Limits(max_work_per_sweep=10), "/transitions"),  # a few hundred flops a sweep
    ("objectives", "E", Limits(max_objectives=1), "/objectives"),
    ("modes", "F", Limits(max_modes=1), "/modes"),
    ("capture-states", "C", Limits(max_states=3000), "/agents"),
    ("capture-transitions", "C", Limits(max_transitions=300_000), "/agents"),
    ("capture-variables", "C", Limits(max_variables=2), "/agents"),
    ("capture-modes", "C", Limits(max_modes=1), "/modes"),
]


@pytest.mark.parametrize(("base", "limits", "field"), [c[1:] for c in LIMIT_CASES],
                         ids=[c[0] for c in LIMIT_CASES])
def test_limits(base: str, limits: Limits, field: str,
                explicit: dict[str, Any], factored: dict[str, Any]) -> None:
    spec = {"E": explicit, "F": factored, "C": PRESETS["paper-4x4"].to_dict()}[base]
    with pytest.raises(ModelTooLargeError) as e:
        compile_spec(spec, limits=limits)
    assert e.value.field == field, e.value
    compile_spec(spec)  # within the default limits


def test_factored_joint_limit_applies_when_the_joint_is_built(factored: dict[str, Any]) -> None:
    """Above ``max_transitions`` a factored model keeps its matrix-free operator; its joint is held to the limit."""
    m = compile_spec(factored, limits=Limits(max_transitions=12))  # the joint has 8 + 9 entries
    assert type(m.transitions).__name__ == "DBNTransitions" and m.nnz == 17
    with pytest.raises(ModelTooLargeError) as e:
        m.joint()
    assert e.value.field == "/transitions"
    assert sum(Pa.nnz for Pa in compile_spec(factored, limits=Limits(max_transitions=17)).joint()) == 17


def test_limits_exact_boundary(factored: dict[str, Any]) -> None:
    compile_spec(factored, limits=Limits(max_states=4, max_transitions=17, max_modes=2, max_objectives=2))


def test_huge_state_space_rejected_before_allocation() -> None:
    spec = {"kind": "factored", "gamma": 0.9,
            "variables": [{"name": f"x{i}", "values": list(range(100))} for i in range(30)],
            "actions": ["a"], "transitions": {}, "objectives": {"r": []}, "x0": [0] * 30,
            "sensing_costs": [0] * 30}
    with pytest.raises(ModelTooLargeError) as e:
        compile_spec(spec)
    assert e.value.field == "/variables" and "limit" in e.value.reason


def test_limits_are_validated() -> None:
    with pytest.raises(InvalidOptionError) as e:
        Limits(max_states=0)
    assert e.value.field == "/limits/max_states"
    with pytest.raises(InvalidOptionError):
        compile_spec({"kind": "capture"}, limits={"max_states": 10})  # type: ignore[arg-type]


def test_doc_examples_compile_and_match_the_files() -> None:
    doc = (EXAMPLES.parent / "docs" / "model-format.md").read_text()
    fenced = [b.split("```")[0] for b in doc.split("```json\n")[1:]]
    blocks = [json.loads(b) for b in fenced if b.startswith("{\n")]
    models = [b for b in blocks if "kind" in b]
    assert len(models) == 3
    bell, fact, expl = models
    assert fact == load("light-door-factored.json") and expl == load("light-door-explicit.json")
    assert_same_model(compile_spec(fact), compile_spec(expl))
    from tests.known_models import bell_light_spec

    file = load("bell-light-factored.json")
    assert {k: v for k, v in file.items() if k != "description"} == bell == bell_light_spec()[0]


JUNK: list[Any] = [None, "x", "", [], {}, 1e308, -1, 0, 2, True, float("nan"), [[1]], {"a": 1}, [None],
                   10**400, "on", ["on", "open"], 0.5]


def _paths(v: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [path] if path else []
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in items:
        out += _paths(x, path + (k,))
    return out


@pytest.mark.parametrize("seed", range(3))
def test_junk_anywhere_raises_invalid_model_error_only(seed: int, explicit: dict[str, Any],
                                                       factored: dict[str, Any]) -> None:
    """JSON may put null, strings, arrays... anywhere: the answer is InvalidModelError, never a TypeError."""
    rng = np.random.default_rng(seed)
    capture = {"kind": "capture", "rows": 3, "cols": 3, "agents": [[2, 2]], "walls": [[1, 1]]}
    for _ in range(150):
        spec = copy.deepcopy([explicit, factored, capture][int(rng.integers(3))])
        paths = _paths(spec)
        path = paths[int(rng.integers(len(paths)))]
        node: Any = spec
        for k in path[:-1]:
            node = node[k]
        if rng.random() < 0.2:
            del node[path[-1]]
        else:
            node[path[-1]] = copy.deepcopy(JUNK[int(rng.integers(len(JUNK)))])
        for f in (compile_spec, spec_id):
            try:
                f(spec)
            except InvalidModelError as e:
                assert e.field == "" or e.field.startswith("/")


# ================================================================== factored: intra-slice arcs and function tables
def intra_slice_spec(seed: int) -> tuple[dict[str, Any], list[list[tuple[int, bool]]], list[dict[str, np.ndarray]]]:
    """A random factored spec whose parents mix both slices, in random order (written ``"X1'"`` for the next)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    dims = [int(d) for d in rng.integers(2, 4, size=n)]
    names = [f"X{i}" for i in range(n)]
    trans: dict[str, Any] = {}
    parents: list[list[tuple[int, bool]]] = []
    tables: list[dict[str, np.ndarray]] = []
    for i in range(n):  # next-slice parents only from lower indices: acyclic
        ps = [(j, False) for j in range(n) if rng.random() < 0.5] + [(j, True) for j in range(i) if rng.random() < 0.6]
        ps = [ps[k] for k in rng.permutation(len(ps))]
        parents.append(ps)
        shape = tuple(dims[p] for p, _ in ps) + (dims[i],)
        tabs = {}
        for a in ("u", "v"):
            t = rng.random(shape) * (rng.random(shape) < 0.7)
            t[..., 0] += 0.05
            tabs[a] = t / t.sum(axis=-1, keepdims=True)
        tables.append(tabs)
        trans[names[i]] = {"parents": [names[p] + ("'" if nx else "") for p, nx in ps],
                           "cpt": {a: tabs[a].tolist() for a in tabs}}
    spec = {"kind": "factored", "gamma": 0.9,
            "variables": [{"name": names[i], "values": [str(v) for v in range(dims[i])]} for i in range(n)],
            "actions": ["u", "v"], "transitions": trans,
            "objectives": {"task": {"terms": [{"vars": [names[0]], "table": list(range(dims[0]))}]}},
            "x0": ["0"] * n, "sensing_costs": [1] * n}
    return spec, parents, tables


@pytest.mark.parametrize("seed", range(8))
def test_intra_slice_joint_matches_brute_force(seed: int) -> None:
    spec, parents, tables = intra_slice_spec(seed)
    m = compile_spec(spec)
    dims = m.shape
    states = list(itertools.product(*[range(d) for d in dims]))
    for a, name in enumerate(("u", "v")):
        P = np.zeros((len(states), len(states)))
        for s, x in enumerate(states):
            for s2, y in enumerate(states):
                P[s, s2] = math.prod(tables[i][name][tuple(y[p] if nx else x[p] for p, nx in parents[i]) + (y[i],)]
                                     for i in range(len(dims)))
        np.testing.assert_allclose(m.joint()[a].toarray(), P, atol=1e-12)
        V = np.arange(m.n_states, dtype=float)
        np.testing.assert_allclose(m.transitions.apply_actions(V)[a], P @ V, atol=1e-12)


def test_function_table_equals_one_hot_cpt(factored: dict[str, Any]) -> None:
    spec = copy.deepcopy(factored)
    spec["transitions"]["light"] = {"parents": ["light"], "function": {"wait": ["off", "on"],
                                                                        "toggle": ["on", "off"]}}
    cpt = copy.deepcopy(factored)
    cpt["transitions"]["light"]["cpt"] = {"wait": [[1, 0], [0, 1]], "toggle": [[0, 1], [1, 0]]}
    assert_same_model(compile_spec(spec), compile_spec(cpt))
    # no parents: a single value name
    spec["transitions"]["light"] = {"parents": [], "function": {"default": "on"}}
    cpt["transitions"]["light"] = {"parents": [], "cpt": {"default": [0, 1]}}
    assert_same_model(compile_spec(spec), compile_spec(cpt))


def test_next_slice_parent_axis_order(factored: dict[str, Any]) -> None:
    """A next-slice parent written before a current one: table axes follow the order written."""
    spec = copy.deepcopy(factored)
    spec["transitions"]["door"] = {"parents": ["light'", "door"], "cpt": {"default": [[[1, 0], [0.5, 0.5]],
                                                                                    [[0.2, 0.8], [0, 1]]]}}
    m = compile_spec(spec)
    # from (off, closed) under wait: light' = off (1.0), so door' ~ [1, 0]; under toggle light' = on w.p. 0.75
    np.testing.assert_allclose(m.joint()[0].toarray()[0], [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(m.joint()[1].toarray()[0], [0.25, 0, 0.75 * 0.2, 0.75 * 0.8], atol=1e-15)


@pytest.mark.parametrize("edit, field, words", [
    ({"light": {"parents": ["door'"], "cpt": {"default": [[1, 0], [0, 1]]}},
      "door": {"parents": ["light'"], "cpt": {"default": [[1, 0], [0, 1]]}}},
     "/transitions/light/parents", "light' <- door' <- light'"),
    ({"light": {"parents": ["light'"], "cpt": {"default": [[1, 0], [0, 1]]}}},
     "/transitions/light/parents/0", "parent of itself"),
    ({"light": {"parents": ["lamp'"], "cpt": {"default": [[1, 0], [0, 1]]}}},
     "/transitions/light/parents/0", "unknown parent"),
    ({"light": {"parents": ["door'", "door'"], "cpt": {"default": [[[1, 0], [0, 1]]] * 2}}},
     "/transitions/light/parents/1", "twice"),
    ({"light": {"parents": ["light"], "cpt": {"default": [[1, 0], [0, 1]]}, "function": {"default": ["on", "off"]}}},
     "/transitions/light", "exactly one"),
    ({"light": {"parents": ["light"]}}, "/transitions/light", "missing required field"),
    ({"light": {"parents": ["light"], "function": {"default": ["on", "dim"]}}},
     "/transitions/light/function/default/1", "unknown value 'dim'"),
    ({"light": {"parents": ["light"], "function": {"default": ["on"]}}},
     "/transitions/light/function/default", "shape mismatch"),
    ({"light": {"parents": ["light"], "function": {"default": [["on"], ["off"]]}}},
     "/transitions/light/function/default", "shape mismatch"),
    ({"light": {"parents": ["light"], "function": {"jump": ["on", "off"], "default": ["on", "off"]}}},
     "/transitions/light/function/jump", "unknown action"),
    ({"light": {"parents": ["light"], "function": {"wait": ["on", "off"]}}},
     "/transitions/light/function", "no table for action 'toggle'"),
    ({"light": {"parents": ["light"], "function": ["on", "off"]}},
     "/transitions/light/function", "an object"),
    ({"light": {"parents": ["light"], "function": {"default": [True, "off"]}}},
     "/transitions/light/function/default/0", "a value is a string or an integer"),
])
def test_intra_slice_errors(factored: dict[str, Any], edit: dict[str, Any], field: str, words: str) -> None:
    spec = copy.deepcopy(factored)
    spec["transitions"].update(edit)
    with pytest.raises(InvalidModelError) as e:
        compile_spec(spec)
    assert e.value.field == field, e.value
    assert words in e.value.reason, e.value
