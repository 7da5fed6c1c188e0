"""Helpers shared by the oracle tests: Storm queries, an independent policy evaluation, random models.

Import the helpers as ``from tests.oracles.conftest import random_factored_model`` (``tests`` is a package and
``tests/oracles`` a namespace portion of it); pytest loads this file as a conftest on its own as well.
Nothing here imports ``stormpy`` at import time, so ``random_factored_model`` works without Storm.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solver.compiled import AttentionMode, CompiledMDP
from solver.gridworld import PRESETS, CaptureSpec, build_capture
from solver.transitions import JointTransitions

STORM_PRECISION = "1/10000000000"  # Storm's min-max precision 1e-10 (README: error <= 4e-10 at this setting)

CAPTURE_3X3 = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)),
                          penalty_cells=((2, 0),), name="capture-3x3")


@cache
def capture_model(name: str, slip: str = "lateral", transitions: str = "auto") -> CompiledMDP:
    """``"paper-4x4"`` or ``"3x3"`` (the small capture model of these tests), with the given slip mode.

    ``transitions`` is passed to ``build_capture`` (``"factored"``: no joint matrices, so nothing to export).
    """
    spec = PRESETS["paper-4x4"] if name == "paper-4x4" else CAPTURE_3X3
    if slip != spec.slip:
        spec = replace(spec, slip=slip)
    return build_capture(spec, transitions=transitions)


# ------------------------------------------------------------------------------------------- Storm
def storm_env(precision: str = STORM_PRECISION) -> Any:
    import stormpy

    env = stormpy.Environment()
    env.solver().min_max().precision = stormpy.Rational(precision)
    return env


def storm_check(storm_model: Any, formula: str, precision: str = STORM_PRECISION) -> np.ndarray:
    """Storm's value of ``formula`` in every state of a ``stormpy`` model."""
    import stormpy

    prop = stormpy.parse_properties(formula)[0]
    res = stormpy.model_checking(storm_model, prop, environment=storm_env(precision))
    return np.asarray(res.get_value_vector(), dtype=float)


def storm_discounted(mdp: Mapping[str, Any], reward: str, gamma: float, maximize: bool = True) -> np.ndarray:
    """Optimal discounted value of one reward in every state: ``R{reward}max=? [ Cdiscount=gamma ]``."""
    from solver.export import to_stormpy

    d = "max" if maximize else "min"
    return storm_check(to_stormpy(mdp), f'R{{"{reward}"}}{d}=? [ Cdiscount={gamma!r} ]')


def q_values(mdp: Mapping[str, Any], reward: np.ndarray, gamma: float, V: np.ndarray) -> np.ndarray:
    """``r(row) + gamma * sum_s' P(s'|row) V(s')`` for every row of MDP data."""
    return np.asarray(reward, dtype=float) + gamma * (mdp["P"] @ V)


# ---------------------------------------------------------------------------- policy evaluation
def evaluate_rows(mdp: Mapping[str, Any], rows: np.ndarray, rewards: Sequence[str], gamma: float
                  ) -> tuple[np.ndarray, float]:
    """Discounted value of the deterministic policy picking ``rows[s]`` in each state, per named reward.

    Solves ``(I - gamma P_pi) X = r_pi`` with BiCGSTAB (sparse LU fills in badly on the countdown chains) and
    certifies the answer: ``||X - X*||_inf <= ||(I - gamma P_pi) X - r_pi||_inf / (1 - gamma)``.
    Returns ``(X (n, len(rewards)), bound)``.
    """
    n = int(mdp["n"])
    P_pi = sp.csr_matrix(mdp["P"])[rows]
    A = (sp.identity(n, format="csr") - gamma * P_pi).tocsr()
    R = np.column_stack([np.asarray(mdp["rewards"][k], dtype=float)[rows] for k in rewards])
    X = np.empty_like(R)
    for j in range(R.shape[1]):
        x, info = spla.bicgstab(A, R[:, j], rtol=1e-14, atol=0.0, maxiter=20_000)
        if info != 0:
            x = spla.splu(A.tocsc()).solve(R[:, j])
        X[:, j] = x
    bound = float(np.abs(A @ X - R).max(initial=0.0)) / (1.0 - gamma)
    return X, bound


# ------------------------------------------------------------------------------- random models
def random_factored_model(rng: np.random.Generator, *, zero_costs: bool = False,
                          n_objectives: int | None = None) -> CompiledMDP:
    """A random small factored ``CompiledMDP`` (validated).

    2-3 variables with domains of 2-3 values, 2-3 actions, 1-3 random successors per state-action, random
    rewards (mixed signs, some zero), a random terminal subset made absorbing with zero reward (possibly
    empty, never every state), random sensing costs (some 0; all 0 with ``zero_costs``), 1-2 random attention
    modes, ``gamma`` in [0.5, 0.95), ``mu0`` a point mass on a non-terminal state.  ``n_objectives``
    (default 1-2) objectives, the first being the task.
    """
    n_vars = int(rng.integers(2, 4))
    shape = tuple(int(d) for d in rng.integers(2, 4, size=n_vars))
    S = int(np.prod(shape))
    A = int(rng.integers(2, 4))
    n_obj = int(rng.integers(1, 3)) if n_objectives is None else n_objectives
    terminal = np.zeros(S, dtype=bool)
    if rng.random() < 0.6:
        terminal[rng.choice(S, size=int(rng.integers(1, max(2, S // 3))), replace=False)] = True
    succ = 3
    P = []
    for _ in range(A):
        cols = rng.integers(0, S, size=(S, succ))
        vals = rng.random((S, succ)) + 0.05
        vals[:, 1:] *= rng.random((S, succ - 1)) < 0.6  # 1-3 successors
        cols[terminal] = np.flatnonzero(terminal)[:, None]
        vals[terminal] = np.array([1.0] + [0.0] * (succ - 1))
        Pa = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(S), succ), cols.ravel())), shape=(S, S))
        Pa.sum_duplicates()
        Pa.eliminate_zeros()
        Pa = sp.csr_matrix(sp.diags(1.0 / np.asarray(Pa.sum(axis=1)).ravel()) @ Pa)
        Pa.sort_indices()
        P.append(Pa)
    R = rng.normal(0.0, 5.0, size=(n_obj, A, S)) * (rng.random((n_obj, A, S)) < 0.7)
    R[:, :, terminal] = 0.0
    costs = np.round(rng.uniform(0, 3, n_vars), 3) * (rng.random(n_vars) < 0.8)
    if zero_costs:
        costs[:] = 0.0
    modes = []
    for k in range(int(rng.integers(1, 3))):
        size = int(rng.integers(1, n_vars + 1))
        attended = tuple(sorted(int(i) for i in rng.choice(n_vars, size, replace=False)))
        modes.append(AttentionMode(f"f{k + 1}", attended))
    mu0 = np.zeros(S)
    mu0[int(rng.choice(np.flatnonzero(~terminal)))] = 1.0
    return CompiledMDP(
        variables=tuple(f"X{i}" for i in range(n_vars)),
        domains=tuple(tuple(str(v) for v in range(d)) for d in shape),
        actions=tuple(f"a{j}" for j in range(A)), transitions=JointTransitions(tuple(shape), tuple(P)), R=R,
        objectives=("task",) + tuple(f"obj{j}" for j in range(1, n_obj)), mu0=mu0, terminal=terminal,
        gamma=float(np.round(rng.uniform(0.5, 0.95), 3)), sensing_costs=costs, modes=tuple(modes),
        name="random").validate()
