"""Exact evaluation of ``M_T`` policies: per-state ``G, I, K`` and their values at ``mu0`` (SPEC §4).

The option rewards come as ``(R^G, R^I, R^F)``: task reward, sensor-deactivating reward and the cost of sensing
everything at every non-terminal step.  The information cost actually paid is ``K = F - I`` (full sensing minus
what the options switched off); ``gik`` is the one place that says so.
"""

from __future__ import annotations

import math

import numpy as np

from ..attention.options import OptionModel
from ..backends.kernel import EVAL_TOL, evaluate_options, occupancy_columns
from ..common.errors import InvalidOptionError

OBJECTIVES: tuple[str, ...] = ("G", "I", "K")
OCCUPANCY_TOL = 1e-12  # default l1 accuracy of an occupancy measure (a weighted solve asks for what its tol needs)
BLOCK_EVAL_MAX_STATES = 50_000  # evaluate G, I, F as one (S, 3) block up to here (faster on paper-4x4), by column above


def gik(X: np.ndarray) -> np.ndarray:
    """``(G, I, F)`` columns (last axis) -> ``(G, I, K)`` with ``K = F - I``."""
    out = np.array(X, dtype=float, copy=True)
    out[..., 2] = X[..., 2] - X[..., 1]
    return out


def gif(X: np.ndarray) -> np.ndarray:
    """The inverse of ``gik``: ``(G, I, K)`` -> ``(G, I, F)``."""
    out = np.array(X, dtype=float, copy=True)
    out[..., 2] = X[..., 2] + X[..., 1]
    return out


def gif_weights(c: np.ndarray | tuple[float, float, float]) -> tuple[float, float, float]:
    """Weights over ``(R^G, R^I, R^F)`` of the linear functional ``c . (G, I, K)`` (``K = F - I``)."""
    cG, cI, cK = (float(x) for x in c)
    return (cG, cI - cK, cK)


def evaluate_policy(om: OptionModel, choice: np.ndarray, X0: np.ndarray | None = None, tol: float = EVAL_TOL
                    ) -> tuple[np.ndarray, float]:
    """Per-state ``G, I, K`` of a deterministic ``M_T`` policy (``(S, 3)``) and the certified evaluation error.

    ``X0`` (per-state ``G, I, K`` of a neighbouring policy) starts the fixed point close to the answer.  Up to
    ``BLOCK_EVAL_MAX_STATES`` the three columns iterate as one block; above, one column at a time (each stops at
    its own iteration count; measured 6x faster at 2.2e5 states on the since retired capture-specific chains).
    """
    R = om.policy_rewards(choice)
    start = None if X0 is None else gif(X0)
    if om.model.n_states <= BLOCK_EVAL_MAX_STATES:
        X, bound, _ = evaluate_options(om, choice, R, X0=start, tol=tol)
        return gik(X), float(bound)
    X = np.empty_like(R)
    worst = 0.0
    for j in range(3):
        X[:, j], b, _ = evaluate_options(om, choice, np.ascontiguousarray(R[:, j]), tol=tol,
                                         X0=None if start is None else np.ascontiguousarray(start[:, j]))
        worst = max(worst, float(b))
    return gik(X), worst


def occupancy_objectives(om: OptionModel, choice: np.ndarray, tol: float = OCCUPANCY_TOL
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``(G, I, K)`` at ``mu0`` of deterministic ``M_T`` policies (one per column of ``choice``, ``(S, c)``), through
    their decision-epoch occupancies ``d`` (one vector per policy serves all three objectives: ``d . R_pi``).

    Returns ``Z`` (``(c, 3)``) and the error bound of each policy's ``G``, ``I`` and ``F`` at ``mu0``
    (``||d - d_pi||_1 max |R_pi|``, certified by ``occupancy_columns``; ``K = F - I`` carries twice it).
    """
    d, occ_bound, _ = occupancy_columns(om, choice, om.model.mu0, tol=tol)
    Z = np.empty((choice.shape[1], 3))
    err = np.empty(choice.shape[1])
    for i in range(choice.shape[1]):
        R = om.policy_rewards(choice[:, i])
        Z[i] = gik(np.array([d[:, i] @ R[:, c] for c in range(3)]))
        err[i] = float(occ_bound[i]) * float(np.abs(R).max(initial=0.0))
    return Z, err


def evaluate_randomized(om: OptionModel, probs: np.ndarray, tol: float = EVAL_TOL, max_iter: int = 5000
                        ) -> tuple[np.ndarray, float]:
    """Per-state ``G, I, K`` of a randomized stationary ``M_T`` policy, and the certified evaluation error.

    Fixed-point iteration ``X <- R_pi + D_pi X`` with ``D_pi X = sum_o pi(o|x) gamma^t P_k^t X`` (every option's
    continuation at once, ``m * T`` sparse products a sweep); sup-norm contraction with modulus ``gamma``.
    """
    S, n_opt = probs.shape
    if n_opt != om.n_options or S != om.model.n_states:
        raise InvalidOptionError("/policy", f"expected probabilities of shape {(om.model.n_states, om.n_options)}")
    pr = np.where(om.active[:, None], probs, 0.0)
    R = np.stack([(pr * A.reshape(n_opt, S).T).sum(axis=1) for A in (om.RG, om.RI, om.RF)], axis=1)
    g = om.gamma
    X = R.copy()
    bound = math.inf
    for _ in range(max_iter):
        C = om.continuations(X).reshape(n_opt, S, 3)
        Xn = R + np.einsum("so,osc->sc", pr, C)
        diff = float(np.abs(Xn - X).max()) if X.size else 0.0
        X = Xn
        bound = g / (1.0 - g) * diff
        if bound <= tol * max(1.0, float(np.abs(X).max(initial=0.0))):
            break
    return gik(X), bound


__all__ = ["BLOCK_EVAL_MAX_STATES", "EVAL_TOL", "OBJECTIVES", "OCCUPANCY_TOL", "evaluate_policy", "evaluate_randomized",
           "gif", "gif_weights", "gik", "occupancy_objectives"]
