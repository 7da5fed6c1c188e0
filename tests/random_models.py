"""Random small factored models for property tests (hypothesis draws the seed)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from solver import AttentionMode, CompiledMDP
from solver.transitions import JointTransitions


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
