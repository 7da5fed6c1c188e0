"""Interop export (solver/export.py) against dense references, without Storm.

``tests/oracles/test_storm.py`` reads the exported models into Storm and model-checks them; this mirror checks each
public function here by itself: the MDP data layouts by hand (row ``s * |A| + a``, the rewards, ``mu0``), the
countdown ``M_T`` against ``tests/oracles/reference.semi_mdp`` (a policy's values at the decision states by one dense
solve of the countdown chain, the optimum by dense value iteration of the countdown MDP), the sink trick by
undiscounted dense solves, and the files by reading them back with a parser written here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from solver.attention.abstraction import attentional_mdp
from solver.common.errors import InvalidOptionError
from solver.export import (
    abstract_mdp,
    actions_mdp,
    as_mdp_data,
    countdown_mdp,
    countdown_policy_rows,
    flat_mdp,
    to_prism_explicit,
    with_sink,
)
from tests.oracles import reference
from tests.random_models import random_factored_model, random_options

SEEDS = range(6)


def _chain_values(mdp: dict[str, Any], rows: np.ndarray, reward: np.ndarray, gamma: float) -> np.ndarray:
    """Discounted value of the policy taking ``rows[s]`` in each state, by one dense solve."""
    P = sp.csr_matrix(mdp["P"])[rows].toarray()
    return np.linalg.solve(np.eye(int(mdp["n"])) - gamma * P, np.asarray(reward, dtype=float)[rows])


@pytest.mark.parametrize("seed", SEEDS)
def test_flat_and_abstract_data_layouts(seed: int) -> None:
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng, n_objectives=2)
    data = flat_mdp(model)
    S, A = model.n_states, model.n_actions
    assert data["n"] == S and data["gamma"] == model.gamma and data["s0"] == int(np.argmax(model.mu0))
    np.testing.assert_array_equal(data["row_state"], np.repeat(np.arange(S), A))
    joint = [Pa.toarray() for Pa in model.joint()]
    for s in range(S):
        for a in range(A):
            np.testing.assert_array_equal(data["P"][s * A + a].toarray().ravel(), joint[a][s])
            for j, name in enumerate(model.objectives):
                assert data["rewards"][name][s * A + a] == model.R[j, a, s]
    np.testing.assert_array_equal(data["rewards"]["G"], data["rewards"][model.objectives[model.task]])
    np.testing.assert_array_equal(data["mu0"], model.mu0)
    np.testing.assert_array_equal(data["terminal"], model.terminal)
    assert as_mdp_data(model)["n"] == S and as_mdp_data(data) == data
    ab = attentional_mdp(model, 0)
    abd = abstract_mdp(ab, s0=1)
    assert abd["n"] == ab.n_states and abd["s0"] == 1 and abd["mu0"][1] == 1.0
    np.testing.assert_array_equal(abd["rewards"]["G"], ab.r.T.ravel())
    with pytest.raises(InvalidOptionError, match="/model"):
        as_mdp_data(42)
    tiny = actions_mdp([sp.identity(2, format="csr"), sp.csr_matrix([[0.0, 1.0], [1.0, 0.0]])],
                       {"r": np.array([[1.0, 2.0], [3.0, 4.0]])}, 0.5)
    np.testing.assert_array_equal(tiny["P"].toarray(), [[1, 0], [0, 1], [0, 1], [1, 0]])  # (s, a) rows
    np.testing.assert_array_equal(tiny["rewards"]["r"], [1.0, 3.0, 2.0, 4.0])
    np.testing.assert_array_equal(tiny["mu0"], [1.0, 0.0])


@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
@pytest.mark.parametrize("seed", SEEDS)
def test_countdown_mdp_is_m_t(seed: int, convention: str) -> None:
    model, om, sm, rng = random_options(seed, 3, convention)
    cd = countdown_mdp(om)
    g = model.gamma
    ds = cd["decision_state"]
    act = np.flatnonzero(~model.terminal)
    assert cd["n_options"] == om.n_options and cd["n_decide"] == act.size and cd["T"] == 3
    np.testing.assert_array_equal(ds[act], np.arange(act.size))
    assert (ds[model.terminal] == cd["n"] - 1).all() and cd["terminal"][-1]
    # a random M_T policy: the countdown chain under its rows gives the reference's G, I, K at every decision state
    choice = np.where(om.active, rng.integers(om.n_options, size=model.n_states), -1)
    rows = countdown_policy_rows(cd, choice)
    want = reference.evaluate_option_policy(sm, choice)
    G = _chain_values(cd, rows, cd["rewards"]["G"], g)
    I = _chain_values(cd, rows, cd["rewards"]["I"], g)
    F = _chain_values(cd, rows, cd["rewards"]["F"], g)
    scale = max(1.0, float(np.abs(want).max()))
    np.testing.assert_allclose(G[ds[act]], want[act, 0], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(I[ds[act]], want[act, 1], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(F[ds[act]] - I[ds[act]], want[act, 2], rtol=0, atol=1e-9 * scale)
    # the countdown's optimum (dense value iteration over its rows) is M_T's at the decision states
    w = (0.6, 0.4)
    V_star, _ = reference.semi_mdp_optimum(sm, w)
    r = w[0] * cd["rewards"]["G"] + w[1] * cd["rewards"]["I"]
    P = sp.csr_matrix(cd["P"])
    V = np.zeros(cd["n"])
    for _ in range(20_000):
        Vn = np.full(cd["n"], -np.inf)
        np.maximum.at(Vn, cd["row_state"], r + g * (P @ V))
        if np.abs(Vn - V).max() <= 1e-13 * max(1.0, float(np.abs(Vn).max())):
            V = Vn
            break
        V = Vn
    np.testing.assert_allclose(V[ds[act]], V_star[act], rtol=0, atol=1e-9 * scale)
    with pytest.raises(InvalidOptionError, match="/choice"):
        countdown_policy_rows(cd, np.where(om.active, om.n_options, -1))


@pytest.mark.parametrize("seed", SEEDS)
def test_the_sink_trick_keeps_every_discounted_value(seed: int) -> None:
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng)
    data = flat_mdp(model)
    g = model.gamma
    sunk = with_sink(data, g)
    n = data["n"]
    assert sunk["n"] == n + 1 and sunk["sink"] == n and sunk["row_state"][-1] == n and sunk["mu0"][-1] == 0.0
    rows = np.arange(n) * model.n_actions + rng.integers(model.n_actions, size=n)
    want = _chain_values(data, rows, data["rewards"]["G"], g)
    P = sunk["P"].toarray()[np.append(rows, sunk["P"].shape[0] - 1)]
    r = sunk["rewards"]["G"][np.append(rows, sunk["P"].shape[0] - 1)]
    # undiscounted total reward, the sink absorbing: (I - P) V = r with V(sink) = 0
    A = np.eye(n + 1) - P
    A[n] = 0.0
    A[n, n] = 1.0
    V = np.linalg.solve(A, r)
    np.testing.assert_allclose(V[:n], want, rtol=0, atol=1e-9 * max(1.0, float(np.abs(want).max())))
    for bad in (0.0, 1.0):
        with pytest.raises(InvalidOptionError, match="/gamma"):
            with_sink(data, bad)


def _read_rows(path: Path, header: bool) -> tuple[str | None, np.ndarray]:
    lines = path.read_text().splitlines()
    head = lines[0] if header else None
    body = lines[1:] if header else lines
    return head, np.array([[float(x) for x in ln.split()] for ln in body])


@pytest.mark.parametrize("dialect", ["storm", "prism"])
def test_explicit_files_read_back_to_the_data(tmp_path: Path, dialect: str) -> None:
    rng = np.random.default_rng(3)
    model = random_factored_model(rng, n_objectives=2)
    data = flat_mdp(model)
    paths = to_prism_explicit(model, tmp_path, "m0", dialect=dialect)
    head, tra = _read_rows(paths["tra"], header=True)
    P = sp.csr_matrix(data["P"])
    A = model.n_actions
    assert head == ("mdp" if dialect == "storm" else f"{data['n']} {P.shape[0]} {P.nnz}")
    back = np.zeros(P.shape)
    for s, c, t, v in tra:
        back[int(s) * A + int(c), int(t)] = v
    np.testing.assert_array_equal(back, P.toarray())  # %.17g: every double exactly
    for name, r in data["rewards"].items():
        _, rew = _read_rows(paths["transrew"][name], header=dialect == "prism")
        shift = paths["shift"][name]
        assert shift == (max(0.0, -float(r.min())) if dialect == "storm" else 0.0)
        got = {(int(s), int(c)): v - shift for s, c, _, v in rew}  # the same value on every successor
        for row in range(P.shape[0]):
            s, c = divmod(row, A)
            assert got.get((s, c), -shift) == pytest.approx(r[row], abs=1e-12), (name, s, c)
    lab = paths["lab"].read_text()
    init = int(np.argmax(model.mu0))
    assert (f"{init} init" in lab) if dialect == "storm" else (f"{init}: 0" in lab)
    with pytest.raises(InvalidOptionError, match="/dialect"):
        to_prism_explicit(model, tmp_path, "x", dialect="json")
