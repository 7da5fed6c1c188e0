"""Sparse dynamic programming backend: policy iteration on flat MDPs, value iteration + policy iteration on ``M_T``.

Every answer carries a certified bound from the Bellman residual: for any ``V``,
``||V* - V||_inf <= ||T V - V||_inf / (1 - gamma)`` (``T`` contracts with modulus ``gamma`` in the sup norm;
options with ``t > 1`` contract faster, so ``gamma`` is a safe modulus for ``M_T`` too).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..checks import certify, value_scale
from ..options import OptionModel
from ..results import Status
from ..transitions import TransitionOperator
from .base import BackendSolution, Capabilities, Progress, check_progress

TIE_REL = 1e-9  # SPEC §7: ties within 1e-9 * max(1, |best|) go to the first choice
DIRECT_MAX_STATES = 60_000  # sparse LU fallback for policy evaluation up to this size
VI_FIRST_STATES = 5_000  # flat solves above this size start with value iteration (measured 3x faster at 4e4)
KRYLOV_MAX_ITER = 40  # BiCGSTAB iterations (2 products each) before the start falls back to the fixed point
KRYLOV_START = True  # M_T policy evaluations start from a BiCGSTAB solve (benchmarks/bench_interactive.py toggles it)


def greedy(Q: np.ndarray, prefer: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Best choice per column of ``Q`` (choices x states) with SPEC §7 tie-breaking.

    With ``prefer`` (a current policy), a state keeps its current choice when that one is within the tie
    tolerance of the best: this is what makes policy iteration terminate; the final policy is always re-chosen
    without ``prefer``.
    """
    best = Q.max(axis=0)
    ok = Q >= best - TIE_REL * np.maximum(1.0, np.abs(best))
    choice = ok.argmax(axis=0)
    if prefer is not None:
        keep = ok[prefer, np.arange(Q.shape[1])]
        choice = np.where(keep, prefer, choice)
    return choice, best


# ---------------------------------------------------------------------------------------------- flat MDPs
def evaluate_chain(P_pi: Any, r: np.ndarray, gamma: float, V0: np.ndarray | None = None,
                   rtol: float = 1e-14) -> np.ndarray:
    """Solve ``(I - gamma P_pi) V = r`` (``r`` may be ``(S,)`` or ``(S, c)``; ``P_pi`` a CSR matrix or operator).

    BiCGSTAB (measured 30x faster than sparse LU on paper-4x4, where LU fill-in dominates), polished by
    fixed-point steps; sparse LU as the fallback for small CSR chains when the Krylov solve does not converge.
    """
    S = P_pi.shape[0]
    if sp.issparse(P_pi):
        A: Any = (sp.identity(S, format="csr") - gamma * P_pi).tocsr()
    else:
        A = spla.LinearOperator((S, S), matvec=lambda x: x - gamma * (P_pi @ x), dtype=float)
    cols = r.reshape(S, -1)
    out = np.empty_like(cols, dtype=float)
    for j in range(cols.shape[1]):
        x0 = None if V0 is None else V0.reshape(S, -1)[:, min(j, V0.reshape(S, -1).shape[1] - 1)]
        x, info = spla.bicgstab(A, cols[:, j], x0=x0, rtol=rtol, atol=0.0, maxiter=20_000)
        if info != 0 and sp.issparse(A) and S <= DIRECT_MAX_STATES:
            x = spla.splu(A.tocsc()).solve(cols[:, j])
        for _ in range(2):
            x = cols[:, j] + gamma * (P_pi @ x)
        out[:, j] = x
    return out.reshape(r.shape)


def solve_flat(trans: TransitionOperator, R: np.ndarray, gamma: float, tol: float = 1e-9,
               terminal: np.ndarray | None = None, max_iter: int = 1000, progress: Progress | None = None
               ) -> BackendSolution:
    """Howard policy iteration on a flat MDP (``R`` shape ``(A, S)``), exact policy evaluation.

    Returns the optimal deterministic policy with SPEC §7 tie-breaking and its value, with the bound
    ``||T V - V|| / (1 - gamma)``.  States in ``terminal`` have value 0 whatever ``R`` says there (SPEC §1) and
    report action 0.
    """
    t0 = time.perf_counter()
    A, S = R.shape
    if terminal is not None and terminal.any():
        R = np.where(terminal[None, :], 0.0, R)  # absorbing and zero-reward: the backups then keep V = 0 there

    def q_of(V: np.ndarray) -> np.ndarray:
        return R + gamma * trans.apply_actions(V)

    def evaluate(choice: np.ndarray, V0: np.ndarray | None, rtol: float = 1e-14) -> np.ndarray:
        return evaluate_chain(trans.chain(choice), R[choice, np.arange(S)], gamma, V0, rtol=rtol)

    V = np.zeros(S)
    sweeps = 0
    if S > VI_FIRST_STATES:
        # Large models: value iteration first.  A backup costs about one chain product, a Krylov evaluation
        # dozens, so sweeping to 1e-7 and handing policy iteration a near-final policy was measured faster.
        while sweeps < 100_000:
            Vn = q_of(V).max(axis=0)
            diff = float(np.abs(Vn - V).max())
            V = Vn
            sweeps += 1
            if sweeps % 10 == 0:
                check_progress(progress, min(0.9, sweeps / 200), f"value iteration sweep {sweeps}")
            if gamma / (1 - gamma) * diff <= 1e-7 * max(1.0, float(np.abs(V).max())):
                break
    Q = q_of(V)
    choice, _ = greedy(Q)
    it = 0
    status = Status.MAX_ITERATIONS
    # Inexact policy iteration: cheap evaluations while the policy still changes, an exact one to confirm.
    loose = 1e-8
    for it in range(1, max_iter + 1):
        V = evaluate(choice, V, rtol=loose)
        Q = q_of(V)
        new, _ = greedy(Q, prefer=choice)
        if np.array_equal(new, choice) and loose > 1e-14:
            loose = 1e-14
            continue
        check_progress(progress, min(0.99, it / 20), f"policy iteration {it}")
        if np.array_equal(new, choice):
            status = Status.OPTIMAL
            break
        choice = new
    final, best = greedy(Q)
    if not np.array_equal(final, choice):
        choice = final
        V = evaluate(choice, V)
        best = q_of(V).max(axis=0)
    residual = float(np.abs(best - V).max()) if S else 0.0
    bound = residual / (1.0 - gamma)
    if terminal is not None:
        choice = np.where(terminal, 0, choice)
    status = certify(status, bound, tol, value_scale(V))
    return BackendSolution(status, V, choice, bound, it + sweeps, time.perf_counter() - t0,
                           {"bellman_residual": residual, "value_iteration_sweeps": float(sweeps)})


# ------------------------------------------------------------------------------------------------ M_T
def _krylov(apply: Any, b: np.ndarray, x0: np.ndarray | None, atol: float) -> np.ndarray:
    """Approximate solution of ``(I - D) x = b`` column by column by BiCGSTAB (``apply(x) = D x``), stopped when
    the residual's 2-norm is at most ``atol`` (callers pass what their certificate's norm needs).

    Only a starting point: the fixed-point steps that follow certify the answer (or keep iterating when the Krylov
    solve stalled; its last iterate is kept unless it is not finite).  Measured on paper-4x4 (``T = 4``): about 20
    products a column to 1e-12 where the fixed point needs 32 block steps.
    """
    S = b.shape[0]
    A = spla.LinearOperator((S, S), matvec=lambda v: v - apply(v), dtype=float)
    B = b.reshape(S, -1)
    X0 = None if x0 is None else x0.reshape(S, -1)
    out = np.empty_like(B, dtype=float)
    for j in range(B.shape[1]):
        start = None if X0 is None else X0[:, j]
        # capped near the fixed point's own step count: a stalled solve costs little
        x, info = spla.bicgstab(A, B[:, j], x0=start, rtol=0.0, atol=atol, maxiter=KRYLOV_MAX_ITER)
        out[:, j] = x if info >= 0 and np.isfinite(x).all() else (B[:, j] if start is None else start)
    return out.reshape(b.shape)


def evaluate_options(om: OptionModel, choice: np.ndarray, rewards: np.ndarray,
                     X0: np.ndarray | None = None, tol: float = 1e-11, max_iter: int = 5000,
                     krylov: bool | None = None) -> tuple[np.ndarray, float, int]:
    """Value of a deterministic ``M_T`` policy for each column of ``rewards`` (``(S,)`` or ``(S, c)``).

    A Krylov solve (``_krylov``, unless ``krylov=False``) then fixed-point iteration ``X <- rewards + D_pi X`` on
    the whole block (a sup-norm contraction with modulus ``gamma``), stopped when
    ``gamma/(1-gamma) ||X_{n+1} - X_n|| <= tol * max(1, ||X||)``: the certificate is the fixed point's whatever
    produced the start.  Returns ``(X, certified bound on ||X - X_pi||, iterations)``.
    """
    g = om.gamma
    X = rewards.copy() if X0 is None or np.shape(X0) != np.shape(rewards) else np.array(X0, dtype=float)
    if (KRYLOV_START if krylov is None else krylov) and X.size:
        # the certificate below needs gamma/(1-gamma) ||r||_inf <= tol * scale, and ||r||_inf <= ||r||_2
        scale = max(1.0, float(np.abs(X).max(initial=0.0)))
        X = _krylov(lambda v: om.apply_policy(choice, v), rewards, X, 0.5 * tol * scale * (1.0 - g) / g)
    bound = np.inf
    for it in range(1, max_iter + 1):
        Xn = rewards + om.apply_policy(choice, X)
        diff = float(np.abs(Xn - X).max()) if X.size else 0.0
        X = Xn
        bound = g / (1.0 - g) * diff
        if bound <= tol * max(1.0, float(np.abs(X).max(initial=0.0))):
            return X, bound, it
    return X, bound, max_iter


def occupancy_options(om: OptionModel, choice: np.ndarray, mu0: np.ndarray, tol: float = 1e-11,
                      max_iter: int = 5000, krylov: bool | None = None) -> tuple[np.ndarray, float, int]:
    """Discounted decision-epoch occupancy ``d = mu0 + D_pi^T d`` of a deterministic ``M_T`` policy.

    Any objective of the policy at ``mu0`` is then ``d . R_pi`` with the per-state option rewards ``R_pi``:
    one vector iteration gives ``G``, ``I`` and ``F`` at once.  ``D_pi^T`` contracts the l1 norm with modulus
    ``gamma``, so the returned bound is ``||d - d_pi||_1 <= gamma ||d_{n+1} - d_n||_1 / (1 - gamma)``.  As in
    ``evaluate_options``, a Krylov solve gives the start and the fixed-point steps certify it.
    """
    g = om.gamma
    d = mu0.astype(float).copy()
    if (KRYLOV_START if krylov is None else krylov) and d.size:
        # the certificate needs gamma/(1-gamma) ||r||_1 <= tol, and ||r||_1 <= sqrt(S) ||r||_2
        d = _krylov(lambda v: om.apply_policy_transpose(choice, v), mu0.astype(float), d,
                    0.5 * tol * (1.0 - g) / (g * np.sqrt(max(1, d.size))))
    bound = np.inf
    for it in range(1, max_iter + 1):
        dn = mu0 + om.apply_policy_transpose(choice, d)
        diff = float(np.abs(dn - d).sum())
        d = dn
        bound = g / (1.0 - g) * diff
        if bound <= tol:
            return d, bound, it
    return d, bound, max_iter


def solve_options(om: OptionModel, weights: Sequence[float], tol: float = 1e-9, V0: np.ndarray | None = None,
                  max_iter: int = 100_000, progress: Progress | None = None, allowed: np.ndarray | None = None
                  ) -> BackendSolution:
    """Optimal deterministic policy of ``M_T`` for the weighted reward ``w_G R^G + w_I R^I``.

    Value iteration over options (``m * T`` sparse products a sweep; ``P^t`` is never formed), warm-started
    from ``V0`` if given (for ``T' > T`` the old value is a valid lower start), then policy-iteration steps to
    fix the policy, then the SPEC §7 greedy policy and its exact evaluation.

    ``allowed`` (boolean ``(n_options, S)``, at least one option per decision state) restricts the options each
    state may take: the optimum is then over that sub-MDP (the lexicographic steps of ``optimal_options``).
    """
    t0 = time.perf_counter()
    g = om.gamma
    active = om.active
    S = om.model.n_states
    Rw = om.weighted_rewards(weights)  # (n_options, S), built once
    if allowed is not None:
        if allowed.shape != Rw.shape or not (allowed | ~active[None, :]).any(axis=0).all():
            raise ValueError("allowed must be (n_options, S) with an option for every decision state")
        Rw = np.where(allowed, Rw, -np.inf)  # a forbidden option is never the best one
    V = np.zeros(S) if V0 is None else np.where(active, V0, 0.0)
    scale = 1.0
    sweeps = 0
    status = Status.MAX_ITERATIONS
    # 1) value iteration to a moderate accuracy
    vi_tol = max(tol, 1e-7)
    while sweeps < max_iter:
        Q = om.q_values(V, Rw)
        Vn = np.where(active, Q.max(axis=0), 0.0)
        diff = float(np.abs(Vn - V).max())
        V = Vn
        sweeps += 1
        scale = max(1.0, float(np.abs(V).max()))
        if sweeps % 10 == 0:
            check_progress(progress, min(0.9, sweeps / 200), f"value iteration sweep {sweeps}")
        if g / (1 - g) * diff <= vi_tol * scale:
            status = Status.OPTIMAL
            break
    # 2) policy iteration from the greedy policy
    choice, _ = greedy(Q)
    choice = np.where(active, choice, -1)
    pi_steps = 0
    for pi_steps in range(1, 50):  # noqa: B007 (reported after the loop)
        rw = np.where(active, Rw[np.maximum(choice, 0), np.arange(S)], 0.0)
        V, _, n_eval = evaluate_options(om, choice, rw, X0=V, tol=tol * 1e-2)
        sweeps += n_eval
        Q = om.q_values(V, Rw)
        new, _ = greedy(Q, prefer=np.maximum(choice, 0))
        new = np.where(active, new, -1)
        if np.array_equal(new, choice):
            break
        choice = new
    final, _ = greedy(Q)
    final = np.where(active, final, -1)
    if not np.array_equal(final, choice):
        choice = final
        rw = np.where(active, Rw[np.maximum(choice, 0), np.arange(S)], 0.0)
        V, _, n_eval = evaluate_options(om, choice, rw, X0=V, tol=tol * 1e-2)
        sweeps += n_eval
        Q = om.q_values(V, Rw)
    best = np.where(active, Q.max(axis=0), 0.0)
    residual = float(np.abs(best - V).max())
    bound = residual / (1.0 - g)
    status = certify(status, bound, tol, value_scale(V))
    return BackendSolution(status, V, choice, bound, sweeps, time.perf_counter() - t0,
                      {"bellman_residual": residual, "policy_iterations": float(pi_steps)})


def optimal_options(om: OptionModel, weights: Sequence[float], V: np.ndarray, bound: float,
                    allowed: np.ndarray | None = None) -> np.ndarray:
    """The options within ties of optimal for ``weights`` in every decision state, given the optimal value ``V``
    (accurate to ``bound``): ``Q(o, x) >= V(x) - delta`` with ``delta = max(TIE_REL * max(1, |V|), 4 bound)``.

    A policy of ``M_T`` is optimal for ``weights`` at ``mu0`` exactly when it takes such options in the states it
    reaches, so optimising another reward over this sub-MDP is the lexicographic step (ties that are within
    ``delta`` but not exact cost at most ``delta / (1 - gamma)`` of the first reward).
    """
    Q = om.q_values(V, weights)
    if allowed is not None:
        Q = np.where(allowed, Q, -np.inf)
    delta = max(TIE_REL * max(1.0, float(np.abs(V).max(initial=0.0))), 4.0 * float(bound))
    ok: np.ndarray = Q >= Q.max(axis=0) - delta
    ok[:, ~om.active] = True
    return ok


class DPBackend:
    """Sparse dynamic programming (policy iteration on flat MDPs, value + policy iteration on ``M_T``)."""

    name = "dp"
    capabilities = Capabilities(constraints=False, warm_start=True, joint_matrices=False, auto_max_variables=None,
                                certificate="bellman-residual")

    def solve_flat(self, trans: TransitionOperator, R: np.ndarray, gamma: float, tol: float,
                   terminal: np.ndarray | None = None, progress: Progress | None = None) -> BackendSolution:
        return solve_flat(trans, R, gamma, tol=tol, terminal=terminal, progress=progress)

    def solve_options(self, om: OptionModel, weights: Sequence[float], tol: float, V0: np.ndarray | None = None,
                      progress: Progress | None = None) -> BackendSolution:
        return solve_options(om, weights, tol=tol, V0=V0, progress=progress)
