"""The joint-free ``M_k`` (``solver.attention.factored``) against today's ``attentional_mdp`` on the compiled joint.

Oracle: ``solver.attention.abstraction.attentional_mdp`` forms ``Agg_k P_a Proj_k`` from the compiled model's
operator and state-sized ``Agg_k`` (SPEC §3, itself tested against brute force in test_abstraction); the joint-free
path reads only the CPTs, reward terms and terminal table.  The same spec feeds both (``compile_spec`` and
``factored_model``), on random DBNs with intra-slice arcs, terminal sets, parent-closed and other modes, uniform and
product disaggregations, and on paper-4x4 and SysAdmin 1.  The sub-policies are compared action by action
(SPEC §7's tie rule picks the same action when the values agree to 1e-12).
"""

from __future__ import annotations

import numpy as np
import pytest

from solver.attention.abstraction import attentional_mdp
from solver.attention.factored import factored_attentional_mdp
from solver.backends import get_backend
from solver.common.errors import InvalidModelError
from solver.model.presets import preset_spec
from solver.model.spec import compile_spec, factored_model
from solver.model.transitions import JointTransitions
from solver.queries.online import SUBPOLICY_TOL, factored_subpolicies
from tests.random_models import random_factored_spec


def _both(spec: dict):
    return compile_spec(spec), factored_model(spec)


def _assert_same(cm, fm, weights=None, joint_weights=None):
    for k in range(len(fm.modes)):
        a = factored_attentional_mdp(fm, k, weights)
        b = attentional_mdp(cm, k, joint_weights if joint_weights is not None else weights)
        assert a.shape == b.shape
        for Pa, Pb in zip(a.P, b.P, strict=True):
            assert abs(Pa - Pb).max() <= 1e-12, (k, a.parent_closed)
        np.testing.assert_allclose(a.r, b.r, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(40))
def test_random_dbns_match_the_joint_abstraction(seed):
    cm, fm = _both(random_factored_spec(seed))
    _assert_same(cm, fm)


def test_the_random_family_has_both_kinds_of_mode_and_terminal_sets():
    """The comparison above is not vacuous: both construction paths and terminal blocks occur."""
    closed = other = term = 0
    for seed in range(40):
        cm, fm = _both(random_factored_spec(seed))
        term += bool(cm.terminal.any())
        for k in range(len(fm.modes)):
            if fm.dbn.parent_closed(fm.modes[k].attended):
                closed += 1
            else:
                other += 1
    assert closed >= 5 and other >= 20 and term >= 15


@pytest.mark.parametrize("seed", range(10))
def test_product_disaggregation_matches(seed):
    cm, fm = _both(random_factored_spec(seed))
    rng = np.random.default_rng(100 + seed)
    w = tuple(rng.random(d) + 0.1 for d in fm.shape)
    _assert_same(cm, fm, weights=w)


def test_per_state_weights_are_refused_by_name():
    cm, fm = _both(random_factored_spec(1))
    with pytest.raises(InvalidModelError) as ei:
        factored_attentional_mdp(fm, 0, np.ones(cm.n_states))
    assert ei.value.field == "/disaggregation"


def _subpolicy_actions(cm, k):
    ab = attentional_mdp(cm, k)
    sol = get_backend("dp").solve_flat(JointTransitions(ab.shape, ab.P), ab.r, ab.gamma, tol=SUBPOLICY_TOL)
    return np.asarray(sol.choice), np.asarray(sol.V)


@pytest.mark.parametrize("seed", range(15))
def test_subpolicies_match(seed):
    cm, fm = _both(random_factored_spec(seed))
    for k, sub in enumerate(factored_subpolicies(fm)):
        choice, V = _subpolicy_actions(cm, k)
        np.testing.assert_allclose(sub.value_of_y, V, rtol=0, atol=1e-9 * max(1.0, np.abs(V).max()))
        np.testing.assert_array_equal(sub.action_of_y, choice)


def test_paper_4x4_matches():
    spec = preset_spec("paper-4x4")
    cm, fm = compile_spec(spec), factored_model(spec)
    _assert_same(cm, fm)
    for k, sub in enumerate(factored_subpolicies(fm)):
        choice, _ = _subpolicy_actions(cm, k)
        np.testing.assert_array_equal(sub.action_of_y, choice)


def test_sysadmin_1_matches():
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    spec = {"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "1", "gamma": 0.9}
    cm, fm = compile_spec(spec), factored_model(spec)
    assert any(not fm.dbn.parent_closed(m.attended) for m in fm.modes)
    _assert_same(cm, fm)
    for k, sub in enumerate(factored_subpolicies(fm)):
        choice, _ = _subpolicy_actions(cm, k)
        np.testing.assert_array_equal(sub.action_of_y, choice)


def test_sysadmin_10_builds_without_the_joint():
    """2^50 states: the joint cannot be listed; every M_k has two states and is built from the CPTs."""
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    fm = factored_model({"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "10", "gamma": 0.9})
    assert fm.n_states == 2 ** 50
    subs = factored_subpolicies(fm)
    assert len(subs) == 50 and all(s.abstraction.n_states == 2 for s in subs)
    for s in subs:
        for Pa in s.abstraction.P:
            np.testing.assert_allclose(np.asarray(Pa.sum(axis=1)).ravel(), 1.0, atol=1e-12)
