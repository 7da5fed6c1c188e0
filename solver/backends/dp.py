"""Sparse dynamic programming backend: a short value iteration, then inexact policy iteration (a policy that still
changes is evaluated to a share of its Bellman gap, a stable one exactly), on flat MDPs and on ``M_T``.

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

from ..attention.options import OptionModel
from ..common.checks import certify, value_scale
from ..common.results import Status
from ..common.threads import blas_limited
from ..model.transitions import TransitionOperator
from .base import BackendSolution, Capabilities, Progress, check_progress

TIE_REL = 1e-9  # SPEC §7: ties within 1e-9 * max(1, |best|) go to the first choice
DIRECT_MAX_STATES = 60_000  # sparse LU fallback for policy evaluation up to this size
VI_FIRST_STATES = 5_000  # flat solves above this size start with value iteration (a sweep is cheaper than a solve)
VI_TOL = 1e-2  # value iteration stops here and hands over to (inexact) policy iteration (relative)
FORCING = 0.1  # inexact policy iteration: a policy that still changes is evaluated to this share of its Bellman gap
PI_MAX_STEPS = 49  # policy-iteration steps on M_T (each an evaluation and an improvement)
EVAL_SHARE = 1e-2  # a returned policy's exact evaluation: this share of the query's tolerance ... (evaluation_tol)
EVAL_FLOOR = 1e-14  # ... never finer than this (relative), where double precision ends
EVAL_TOL = 1e-11  # relative accuracy of an evaluation asked for without a query's tolerance (evaluation.py)
FLAT_EVAL_RTOL = 1e-14  # flat MDPs: the floor of the 2-norm relative residual of a returned policy's evaluation
KRYLOV_MAX_ITER = 40  # BiCGSTAB iterations (2 products each) before the start falls back to the fixed point
CEILING_SWEEPS = 8  # Bellman sweeps spent proving a weight's optimum below its ceiling (below_ceilings)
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
@blas_limited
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


@blas_limited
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
        Q = trans.apply_actions(V)  # R + gamma P V, in place (the same numbers; no (A, S) temporaries)
        Q *= gamma
        Q += R
        return Q

    def evaluate(choice: np.ndarray, V0: np.ndarray | None, rtol: float = 1e-14) -> np.ndarray:
        return evaluate_chain(trans.chain(choice), R[choice, np.arange(S)], gamma, V0, rtol=rtol)

    V = np.zeros(S)
    sweeps = 0
    gap = 1.0  # the last Bellman gap, relative to the value's scale
    if S > VI_FIRST_STATES:
        # Large models: value iteration first, to VI_TOL; an evaluation costs dozens of backups, so policy
        # iteration starts from a near-final policy.
        while sweeps < 100_000:
            Vn = q_of(V).max(axis=0)
            diff = float(np.abs(Vn - V).max())
            V = Vn
            sweeps += 1
            if sweeps % 10 == 0:
                check_progress(progress, min(0.9, sweeps / 200), f"value iteration sweep {sweeps}")
            scale = max(1.0, float(np.abs(V).max()))
            gap = diff / scale
            if gamma / (1 - gamma) * diff <= VI_TOL * scale:
                break
    Q = q_of(V)
    choice, _ = greedy(Q)
    it = 0
    status = Status.MAX_ITERATIONS
    # Inexact policy iteration: a policy that still changes is evaluated to a share (FORCING) of its Bellman gap,
    # a stable one as exactly as the query needs (``exact``) to confirm it.
    exact = flat_evaluation_rtol(tol, gamma)
    loose = max(exact, FORCING * gap)
    for it in range(1, max_iter + 1):
        V = evaluate(choice, V, rtol=loose)
        Q = q_of(V)
        new, best = greedy(Q, prefer=choice)
        same = np.array_equal(new, choice)
        if same and loose <= exact:
            status = Status.OPTIMAL
            break
        check_progress(progress, min(0.99, it / 20), f"policy iteration {it}")
        gap = float(np.abs(best - V).max()) / max(1.0, float(np.abs(V).max())) if S else 0.0
        loose = exact if same else max(exact, FORCING * gap)
        choice = new
    final, best = greedy(Q)
    if not np.array_equal(final, choice):
        choice = final
        V = evaluate(choice, V, rtol=exact)
        best = q_of(V).max(axis=0)
    residual = float(np.abs(best - V).max()) if S else 0.0
    if evaluate_again(exact, residual, gamma, tol, V):
        V = evaluate(choice, V, rtol=FLAT_EVAL_RTOL)
        best = q_of(V).max(axis=0)
        residual = float(np.abs(best - V).max()) if S else 0.0
    bound = residual / (1.0 - gamma)
    if terminal is not None:
        choice = np.where(terminal, 0, choice)
    status = certify(status, bound, tol, value_scale(V))
    return BackendSolution(status, V, choice, bound, it + sweeps, time.perf_counter() - t0,
                           {"bellman_residual": residual, "value_iteration_sweeps": float(sweeps)})


def flat_evaluation_rtol(tol: float, gamma: float) -> float:
    """The relative residual (2-norm, ``evaluate_chain``'s ``rtol``) to which a flat MDP's returned policy is
    evaluated for a query asked at ``tol``: ``evaluation_tol``'s accuracy, never below ``FLAT_EVAL_RTOL``.  The
    answer is certified afterwards by its Bellman residual; where that misses ``tol``, the caller evaluates the
    policy again at ``FLAT_EVAL_RTOL``."""
    return max(FLAT_EVAL_RTOL, evaluation_tol(tol, gamma))


def evaluate_again(rtol: float, residual: float, gamma: float, tol: float, V: np.ndarray) -> bool:
    """Whether a flat policy evaluated to ``rtol`` must be evaluated again at ``FLAT_EVAL_RTOL``: its Bellman
    ``residual`` does not certify ``tol`` (a 2-norm test does not bound the sup-norm error by itself)."""
    return rtol > FLAT_EVAL_RTOL and residual / (1.0 - gamma) > tol * value_scale(V)


# ------------------------------------------------------------------------------------------------ M_T
def evaluation_tol(tol: float, gamma: float) -> float:
    """Relative accuracy of the exact evaluation of a policy returned for a query asked at ``tol``.

    The reported bound is ``(residual + evaluation error) / (1 - gamma)`` and the residual of an evaluated
    optimal policy is at most about twice its evaluation error, so an error of ``EVAL_SHARE (1 - gamma) tol``
    spends at most ``3 EVAL_SHARE`` of the tolerance on the evaluation.
    """
    return max(EVAL_FLOOR, EVAL_SHARE * (1.0 - gamma) * tol)


def _dots(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Column-wise inner products of two ``(S, c)`` blocks, each computed as for that column alone (a contiguous
    copy and one ``dot``), so that a column's Krylov iterates do not depend on the block it is in."""
    if A.shape[1] == 1:
        return np.array([np.dot(A[:, 0], B[:, 0])])
    return np.array([np.dot(np.ascontiguousarray(A[:, j]), np.ascontiguousarray(B[:, j])) for j in range(A.shape[1])])


def _krylov(apply: Any, b: np.ndarray, x0: np.ndarray | None, atol: np.ndarray | float,
            norm: Any = None) -> np.ndarray:
    """Approximate solution of ``(I - D) X = B`` by BiCGSTAB on every column at once (``apply(X, cols)`` is ``D``
    on the columns ``cols`` of the block), each column with its own recurrence, stopped when its residual's norm
    (``norm(R)`` per column: the norm of the caller's certificate, ``_linf`` or ``_l1``; the 2-norm if ``None``)
    is at most its ``atol`` or after ``KRYLOV_MAX_ITER`` iterations.

    Only a starting point: the fixed-point steps that follow certify the answer (or keep iterating when the Krylov
    solve stalled; a column keeps its last finite iterate).  One product of the block serves every column: the
    columns of a many-weights solve share each sparse product.  Measured on paper-4x4 (``T = 4``): about 20
    products to 1e-12 where the fixed point needs 32 block steps.
    """
    S = b.shape[0]
    B = b.reshape(S, -1).astype(float)
    c = B.shape[1]
    X = B.copy() if x0 is None else np.array(x0, dtype=float).reshape(S, c)
    tol = np.broadcast_to(np.asarray(atol, dtype=float), (c,))
    R = B - X + apply(X, np.arange(c))
    Rh = R.copy()
    rho = np.ones(c)
    alpha = np.ones(c)
    omega = np.ones(c)
    Vv = np.zeros_like(B)
    P = np.zeros_like(B)
    size = (lambda A: np.sqrt(_dots(A, A))) if norm is None else norm
    live = np.flatnonzero(size(R) > tol)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(KRYLOV_MAX_ITER):
            if not live.size:
                break
            r, rh = _take(R, live), _take(Rh, live)
            rho_new = _dots(rh, r)
            beta = (rho_new / rho[live]) * (alpha[live] / omega[live])
            p = r + beta * (_take(P, live) - omega[live] * _take(Vv, live))
            v = p - apply(p, live)
            al = rho_new / _dots(rh, v)
            h = _take(X, live) + al * p
            sres = r - al * v
            t = sres - apply(sres, live)
            om_ = _dots(t, sres) / _dots(t, t)
            xn = h + om_ * sres
            rn = sres - om_ * t
            ok = np.isfinite(xn).all(axis=0) & np.isfinite(om_) & np.isfinite(al) & (om_ != 0)
            # a broken-down column keeps its last finite iterate and leaves the Krylov phase
            X[:, live[ok]] = xn[:, ok]
            R[:, live] = rn
            P[:, live] = p
            Vv[:, live] = v
            rho[live], alpha[live], omega[live] = rho_new, al, om_
            res = size(rn)
            live = live[ok & (res > tol[live])]
    return X.reshape(b.shape)


def _l1(A: np.ndarray) -> np.ndarray:
    """Column-wise l1 norms of an ``(S, c)`` block, each summed as for that column alone (see ``_dots``)."""
    return np.array([np.abs(np.ascontiguousarray(A[:, j])).sum() for j in range(A.shape[1])])


def _linf(A: np.ndarray) -> np.ndarray:
    """Column-wise sup norms of an ``(S, c)`` block (exact, so the same in any block)."""
    return np.abs(A).max(axis=0, initial=0.0)


def _take(A: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``A[:, cols]``, without a copy when ``cols`` is every column in order (the common one-column case)."""
    return A if cols.size == A.shape[1] else A[:, cols]


def _columns(choice: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The policies of the columns ``cols`` (a shared policy ``(S,)`` serves every column)."""
    return choice if choice.ndim == 1 else _take(choice, cols)


@blas_limited
def evaluate_columns(om: OptionModel, choice: np.ndarray, rewards: np.ndarray, X0: np.ndarray | None = None,
                     tol: float | np.ndarray = 1e-11, max_iter: int = 5000, krylov: bool | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values of deterministic ``M_T`` policies, one column of ``rewards`` (``(S, c)``) each: ``choice`` is one
    policy ``(S,)`` for every column or one per column ``(S, c)``.

    A Krylov start (``_krylov``, unless ``krylov=False``), then fixed-point iteration ``X <- rewards + D_pi X``
    (a sup-norm contraction with modulus ``gamma``), each column stopped by itself when
    ``gamma/(1-gamma) ||X_{n+1} - X_n|| <= tol * max(1, ||X||)``: the certificate is the fixed point's whatever
    produced the start (``tol`` one for every column or one per column).  Returns ``(X, certified bound on
    ||X - X_pi|| per column, iterations per column)``.
    """
    g = om.gamma
    R = rewards.reshape(rewards.shape[0], -1)
    S, c = R.shape
    tol = np.broadcast_to(np.asarray(tol, dtype=float), (c,))
    X = R.copy() if X0 is None or np.shape(X0) != np.shape(rewards) else np.array(X0, dtype=float).reshape(S, c)
    bound = np.full(c, np.inf)
    its = np.full(c, max_iter)
    if not X.size:
        return X.reshape(rewards.shape), np.zeros(c), np.zeros(c, dtype=int)

    def apply(V: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return om.apply_policy(_columns(choice, cols), V)

    if KRYLOV_START if krylov is None else krylov:
        # the certificate below needs gamma/(1-gamma) ||r||_inf <= tol * scale (one fixed-point step moves X by r)
        scale = np.maximum(1.0, np.abs(X).max(axis=0))
        X = _krylov(apply, R, X, 0.5 * tol * scale * (1.0 - g) / g, norm=_linf)
    live = np.arange(c)
    for it in range(1, max_iter + 1):
        Xl = _take(X, live)
        Xn = _take(R, live) + apply(Xl, live)
        b = g / (1.0 - g) * np.abs(Xn - Xl).max(axis=0)
        X[:, live] = Xn
        bound[live] = b
        done = b <= tol[live] * np.maximum(1.0, np.abs(Xn).max(axis=0))
        its[live[done]] = it
        live = live[~done]
        if not live.size:
            break
    return X.reshape(rewards.shape), bound, its


def evaluate_options(om: OptionModel, choice: np.ndarray, rewards: np.ndarray,
                     X0: np.ndarray | None = None, tol: float = 1e-11, max_iter: int = 5000,
                     krylov: bool | None = None) -> tuple[np.ndarray, float, int]:
    """Value of a deterministic ``M_T`` policy for each column of ``rewards`` (``(S,)`` or ``(S, c)``):
    ``evaluate_columns`` with the largest bound and iteration count of its columns."""
    X, bound, its = evaluate_columns(om, choice, rewards, X0=X0, tol=tol, max_iter=max_iter, krylov=krylov)
    return X, float(bound.max(initial=0.0)), int(its.max(initial=0))


@blas_limited
def occupancy_columns(om: OptionModel, choice: np.ndarray, mu0: np.ndarray, tol: float = 1e-11,
                      max_iter: int = 5000, krylov: bool | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discounted decision-epoch occupancies ``d = mu0 + D_pi^T d`` of deterministic ``M_T`` policies: ``choice``
    ``(S,)`` gives ``(S,)``, one policy per column ``(S, c)`` gives ``(S, c)``.

    Any objective of a policy at ``mu0`` is then ``d . R_pi`` with the per-state option rewards ``R_pi``: one
    vector gives ``G``, ``I`` and ``F`` at once.  ``D_pi^T`` contracts the l1 norm with modulus ``gamma``, so
    the returned bound (per column) is ``||d - d_pi||_1 <= gamma ||d_{n+1} - d_n||_1 / (1 - gamma)``.  As in
    ``evaluate_columns``, a Krylov solve gives the start and the fixed-point steps certify each column.
    """
    g = om.gamma
    S = mu0.shape[0]
    c = 1 if choice.ndim == 1 else choice.shape[1]
    M = np.repeat(mu0.astype(float)[:, None], c, axis=1)
    D = M.copy()
    bound = np.full(c, np.inf)
    its = np.full(c, max_iter)

    def apply(V: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return om.apply_policy_transpose(_columns(choice, cols), V)

    if (KRYLOV_START if krylov is None else krylov) and S:
        # the certificate needs gamma/(1-gamma) ||r||_1 <= tol (one fixed-point step moves D by r)
        D = _krylov(apply, M, D, 0.5 * tol * (1.0 - g) / g, norm=_l1)
    live = np.arange(c)
    for it in range(1, max_iter + 1):
        Dl = _take(D, live)
        Dn = _take(M, live) + apply(Dl, live)
        b = g / (1.0 - g) * _l1(Dn - Dl)
        D[:, live] = Dn
        bound[live] = b
        done = b <= tol
        its[live[done]] = it
        live = live[~done]
        if not live.size:
            break
    return (D[:, 0] if choice.ndim == 1 else D), bound, its


def occupancy_options(om: OptionModel, choice: np.ndarray, mu0: np.ndarray, tol: float = 1e-11,
                      max_iter: int = 5000, krylov: bool | None = None) -> tuple[np.ndarray, float, int]:
    """The occupancy of one deterministic ``M_T`` policy (``occupancy_columns``), its bound and iterations."""
    d, bound, its = occupancy_columns(om, choice, mu0, tol=tol, max_iter=max_iter, krylov=krylov)
    return d, float(bound.max(initial=0.0)), int(its.max(initial=0))


def _residuals(Q: np.ndarray, V: np.ndarray, act: np.ndarray) -> np.ndarray:
    """Each column's Bellman residual ``max_x |max_o Q(o, x) - V(x)|`` over the decision states (``act``, ``(S, 1)``;
    0 elsewhere), from option values ``Q`` (``(n_options, S, c)``) and values ``V`` (``(S, c)``)."""
    return np.abs(np.where(act, Q.max(axis=0), 0.0) - V).max(axis=0, initial=0.0)


def weighted_block(om: OptionModel, weights: Sequence[Sequence[float]]) -> np.ndarray:
    """The weighted option rewards of several weight vectors, ``(n_options, S, c)``."""
    return np.stack([om.weighted_rewards(w) for w in weights], axis=-1)


def _option_values(om: OptionModel, Rw: np.ndarray, V: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Option values ``Rw + gamma^t P_k^t V`` of the columns ``cols`` of a block (``V`` holds those columns)."""
    Q = om.continuations(V).reshape((om.n_options,) + V.shape)
    Q += Rw if cols.size == Rw.shape[-1] else Rw[:, :, cols]  # (in place: the same numbers)
    return Q


def solve_options(om: OptionModel, weights: Sequence[float], tol: float = 1e-9, V0: np.ndarray | None = None,
                  max_iter: int = 100_000, progress: Progress | None = None, allowed: np.ndarray | None = None
                  ) -> BackendSolution:
    """Optimal deterministic policy of ``M_T`` for the weighted reward ``w_G R^G + w_I R^I``
    (``solve_options_many`` of one weight vector)."""
    return solve_options_many(om, [weights], tol=tol, V0=None if V0 is None else [V0], max_iter=max_iter,
                              progress=progress, allowed=allowed)[0]


@blas_limited
def solve_options_many(om: OptionModel, weights: Sequence[Sequence[float]], tol: float = 1e-9,
                       V0: Sequence[np.ndarray | None] | None = None, max_iter: int = 100_000,
                       progress: Progress | None = None, allowed: np.ndarray | None = None
                       ) -> list[BackendSolution]:
    """Optimal deterministic policies of ``M_T``, one per weight vector (``w_G, w_I`` or ``w_G, w_I, w_F``).

    Value iteration over options (``m * T`` sparse products a sweep; ``P^t`` is never formed), warm-started
    from ``V0`` if given (for ``T' > T`` the old value is a valid lower start), then policy-iteration steps to
    fix the policy, then the SPEC §7 greedy policy and its exact evaluation.  The weight vectors are the columns
    of one block: every sparse product serves all of them, and each column stops by itself (its answer does not
    depend on which others it was solved with).

    ``allowed`` (boolean ``(n_options, S)``, at least one option per decision state) restricts the options each
    state may take: the optimum is then over that sub-MDP (the lexicographic steps of ``optimal_options``).
    """
    t0 = time.perf_counter()
    g = om.gamma
    active = om.active
    S = om.model.n_states
    n = len(weights)
    Rw = weighted_block(om, weights)  # built once
    if allowed is not None:
        if allowed.shape != Rw.shape[:2] or not (allowed | ~active[None, :]).any(axis=0).all():
            raise ValueError("allowed must be (n_options, S) with an option for every decision state")
        Rw = np.where(allowed[:, :, None], Rw, -np.inf)  # a forbidden option is never the best one
    starts = [None] * n if V0 is None else list(V0)
    V = np.zeros((S, n))
    for j, v0 in enumerate(starts):
        if v0 is not None:
            V[:, j] = np.where(active, v0, 0.0)
    act = active[:, None]

    def q_of(Vb: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return _option_values(om, Rw, Vb, cols)

    def greedy_cols(Q: np.ndarray, prefer: np.ndarray | None = None) -> np.ndarray:
        nq, s, c = Q.shape
        ch, _ = greedy(Q.reshape(nq, s * c), None if prefer is None else prefer.reshape(-1))
        return np.where(act, ch.reshape(s, c), -1)

    sweeps = np.zeros(n, dtype=int)
    ev_bound = np.full(n, np.inf)  # certified error of V as the value of the current policy (after an evaluation)
    ev_tol = evaluation_tol(tol, g)  # as exact as the report needs, so the final evaluation serves it too
    vi_ok = np.zeros(n, dtype=bool)
    gap = np.ones(n)  # each column's last Bellman gap, relative to its scale
    # 1) value iteration to a moderate accuracy, each column until its own test holds
    vi_tol = max(tol, VI_TOL)
    live = np.arange(n)
    total = 0
    Q = np.empty((om.n_options, S, n))
    while live.size and total < max_iter:
        Ql = q_of(_take(V, live), live)
        Q[:, :, live] = Ql  # the greedy policy below is read off the last sweep's option values
        Vn = np.where(act, Ql.max(axis=0), 0.0)
        diff = np.abs(Vn - V[:, live]).max(axis=0)
        V[:, live] = Vn
        sweeps[live] += 1
        total += 1
        if total % 10 == 0:
            check_progress(progress, min(0.9, total / 200), f"value iteration sweep {total}")
        scale = np.maximum(1.0, np.abs(Vn).max(axis=0))
        gap[live] = diff / scale
        done = g / (1 - g) * diff <= vi_tol * scale
        vi_ok[live[done]] = True
        live = live[~done]
    # 2) inexact policy iteration from the greedy policies, each column until its policy is stable under an
    # evaluation at ev_tol: while the policy still changes it is evaluated only to a share (FORCING) of its
    # Bellman gap, enough for the next improvement step
    cols = np.arange(n)
    if total == 0:
        Q = q_of(V, cols)
        gap[:] = _residuals(Q, V, act) / np.maximum(1.0, np.abs(V).max(axis=0, initial=0.0))
    choice = greedy_cols(Q)
    pi_steps = np.zeros(n, dtype=int)
    loose = np.maximum(ev_tol, FORCING * gap)
    live = cols
    for _ in range(PI_MAX_STEPS):
        if not live.size:
            break
        ch = choice[:, live]
        rw = np.where(act, np.take_along_axis(Rw[:, :, live], np.maximum(ch, 0)[None], axis=0)[0], 0.0)
        Vl, ev_bound[live], n_eval = evaluate_columns(om, ch, rw, X0=V[:, live], tol=loose[live])
        V[:, live] = Vl
        sweeps[live] += n_eval
        pi_steps[live] += 1
        Ql = q_of(Vl, live)
        Q[:, :, live] = Ql
        new = greedy_cols(Ql, prefer=np.maximum(ch, 0))
        same = (new == ch).all(axis=0)
        exact = loose[live] <= ev_tol
        g_l = _residuals(Ql, Vl, act) / np.maximum(1.0, np.abs(Vl).max(axis=0, initial=0.0))
        loose[live] = np.where(same, ev_tol, np.maximum(ev_tol, FORCING * g_l))  # stable: evaluate it exactly
        choice[:, live] = new
        live = live[~(same & exact)]
    # 3) the SPEC §7 greedy policy (ties to the first option); re-evaluated where it differs
    final = greedy_cols(Q)
    moved = np.flatnonzero((final != choice).any(axis=0))
    if moved.size:
        choice[:, moved] = final[:, moved]
        ch = choice[:, moved]
        rw = np.where(act, np.take_along_axis(Rw[:, :, moved], np.maximum(ch, 0)[None], axis=0)[0], 0.0)
        Vm, ev_bound[moved], n_eval = evaluate_columns(om, ch, rw, X0=V[:, moved], tol=ev_tol)
        V[:, moved] = Vm
        sweeps[moved] += n_eval
        Q[:, :, moved] = q_of(Vm, moved)
    residual = _residuals(Q, V, act)
    elapsed = time.perf_counter() - t0
    out = []
    for j in range(n):
        bound = float(residual[j]) / (1.0 - g)
        status = certify(Status.OPTIMAL if vi_ok[j] else Status.MAX_ITERATIONS, bound, tol, value_scale(V[:, j]))
        out.append(BackendSolution(status, V[:, j].copy(), choice[:, j].copy(), bound, int(sweeps[j]), elapsed,
                                   {"bellman_residual": float(residual[j]), "evaluation_error": float(ev_bound[j]),
                                    "policy_iterations": float(pi_steps[j])}))
    return out


@blas_limited
def below_ceilings(om: OptionModel, weights: Sequence[Sequence[float]], U: np.ndarray, ceilings: np.ndarray,
                   max_sweeps: int = CEILING_SWEEPS) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Whether each weight's optimum at ``mu0`` is at most its ceiling, from an upper start ``U[:, j] >= V*``.

    The Bellman operator ``B`` is monotone and ``V* = B V*``, so ``B^k U >= V*`` for every ``k``: each sweep gives a
    certified upper bound ``mu0 . B^k U`` of the optimum (plus a rounding allowance of ``1e-12 max |V|`` a sweep),
    and a column stops as soon as its bound is at most its ceiling, without a policy or an evaluation.  At most
    ``max_sweeps`` sweeps (of the columns left); returns ``(B^k U, bound, met, k)`` per column: the swept values are
    still upper starts, so value iteration can go on from them for the columns that did not meet their ceiling.
    """
    mu0 = om.model.mu0
    act = om.active[:, None]
    V = np.array(U, dtype=float)
    n = V.shape[1]
    Rw = weighted_block(om, weights)
    slack = np.zeros(n)
    count = np.zeros(n, dtype=int)
    ub = _dots(np.broadcast_to(mu0[:, None], V.shape), V)  # per column as alone (see _dots)
    met = ub <= ceilings
    live = np.flatnonzero(~met)
    for _ in range(max_sweeps):
        if not live.size:
            break
        Vn = np.where(act, om.best_values(_take(V, live), Rw if live.size == n else Rw[:, :, live]), 0.0)
        V[:, live] = Vn
        count[live] += 1
        slack[live] += 1e-12 * np.maximum(1.0, np.abs(Vn).max(axis=0))
        ub[live] = _dots(np.broadcast_to(mu0[:, None], Vn.shape), Vn) + slack[live]
        ok = ub[live] <= ceilings[live]
        met[live[ok]] = True
        live = live[~ok]
    return V, ub, met, count


@blas_limited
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

    def solve_options_many(self, om: OptionModel, weights: Sequence[Sequence[float]], tol: float,
                           V0: Sequence[np.ndarray | None] | None = None, progress: Progress | None = None
                           ) -> list[BackendSolution]:
        return solve_options_many(om, weights, tol=tol, V0=V0, progress=progress)
