"""Independent references written from docs/SPEC.md alone: policy evaluation, ``M_k``, ``M_T`` and its occupancy LP.

Everything here is built from the compiled model's public fields (``P``, ``R``, ``mu0``, ``terminal``, ``gamma``,
``sensing_costs``, ``modes``) with dense numpy and scipy: sub-policies by exact policy iteration, option rewards by
forward matrix powers (the library uses a backward recursion and never forms ``P_k^t``), and the occupancy LP of
SPEC §5 solved by HiGHS (``scipy.optimize.linprog``; the library's LP uses cvxpy + Clarabel).  Meant for small
models (a few thousand states at most).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import linprog

from solver import CompiledMDP

TIE_REL = 1e-9  # SPEC §7
HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


# ---------------------------------------------------------------------------------------- evaluation
def evaluate_rows(mdp: Mapping[str, Any], rows: np.ndarray, rewards: Sequence[str], gamma: float
                  ) -> tuple[np.ndarray, float]:
    """Discounted value of the deterministic policy picking row ``rows[s]`` of MDP data in each state.

    Solves ``(I - gamma P_pi) X = r_pi`` (BiCGSTAB, sparse LU if it stalls) and certifies the answer:
    ``||X - X*||_inf <= ||(I - gamma P_pi) X - r_pi||_inf / (1 - gamma)``.  Returns ``(X (n, len(rewards)), bound)``.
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


def q_values(mdp: Mapping[str, Any], reward: np.ndarray, gamma: float, V: np.ndarray) -> np.ndarray:
    """``r(row) + gamma * sum_s' P(s'|row) V(s')`` for every row of MDP data."""
    return np.asarray(reward, dtype=float) + gamma * (mdp["P"] @ V)


def tie_greedy(Q: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """SPEC §7 choice per column of ``Q`` (choices x states): the first within ``1e-9 max(1, |best|)`` of the best;
    with ``keep``, a state keeps that choice while it is tied (so policy iteration stops)."""
    best = Q.max(axis=0)
    tied = Q >= best - TIE_REL * np.maximum(1.0, np.abs(best))
    choice = tied.argmax(axis=0)
    if keep is not None:
        choice = np.where(tied[keep, np.arange(Q.shape[1])], keep, choice)
    return choice


def policy_iteration(P: Sequence[np.ndarray], r: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Optimal value and SPEC §7 policy of a small flat MDP (dense ``P[a]``, ``r`` of shape (actions, states))."""
    A, n = r.shape
    P = [np.asarray(Pa, dtype=float) for Pa in P]
    choice = tie_greedy(r)
    for _ in range(1000):
        P_pi = np.stack([P[choice[s]][s] for s in range(n)])
        V = np.linalg.solve(np.eye(n) - gamma * P_pi, r[choice, np.arange(n)])
        Q = r + gamma * np.stack([Pa @ V for Pa in P])
        new = tie_greedy(Q, keep=choice)
        if np.array_equal(new, choice):
            break
        choice = new
    else:
        raise AssertionError("reference policy iteration did not stop")
    final = tie_greedy(Q)
    if not np.array_equal(final, choice):  # re-chosen without the "keep": evaluate that policy
        P_pi = np.stack([P[final[s]][s] for s in range(n)])
        V = np.linalg.solve(np.eye(n) - gamma * P_pi, r[final, np.arange(n)])
    return V, final


# ---------------------------------------------------------------------------------------------- M_k
@dataclass(frozen=True)
class Abstraction:
    """``M_k`` by SPEC §3, dense: ``y_of_x``, ``Agg[y, x] = D_k(x|y)``, ``P[a]`` (Y, Y), ``r`` (A, Y)."""

    y_of_x: np.ndarray
    agg: np.ndarray
    P: tuple[np.ndarray, ...]
    r: np.ndarray


def abstraction(model: CompiledMDP, attended: Sequence[int], weights: np.ndarray | None = None) -> Abstraction:
    """``M_k`` for the variables ``attended`` (uniform disaggregation, or ``weights`` per flat state)."""
    shape = model.shape
    S = model.n_states
    idx = np.unravel_index(np.arange(S), shape)
    sub_shape = tuple(shape[i] for i in attended)
    y_of_x = np.ravel_multi_index(tuple(idx[i] for i in attended), sub_shape)
    Y = int(np.prod(sub_shape))
    w = np.ones(S) if weights is None else np.asarray(weights, dtype=float)
    agg = np.zeros((Y, S))
    agg[y_of_x, np.arange(S)] = w
    agg /= agg.sum(axis=1, keepdims=True)
    proj = np.zeros((S, Y))
    proj[np.arange(S), y_of_x] = 1.0
    P = tuple(agg @ Pa.toarray() @ proj for Pa in model.joint())
    r = np.stack([agg @ model.R[model.task, a] for a in range(model.n_actions)])
    return Abstraction(y_of_x, agg, P, r)


def sub_policy_actions(model: CompiledMDP, attended: Sequence[int], weights: np.ndarray | None = None
                       ) -> np.ndarray:
    """``pi_k(f_k(x))`` for every flat state: the SPEC §7 optimal task policy of ``M_k``, lifted."""
    ab = abstraction(model, attended, weights)
    _, act = policy_iteration(ab.P, ab.r, model.gamma)
    return act[ab.y_of_x]


# ---------------------------------------------------------------------------------------------- M_T
@dataclass(frozen=True)
class SemiMDP:
    """``M_T`` written out (SPEC §4): per option ``(k, t)`` (``k`` major), ``D = gamma^t P_k^t`` and the rewards."""

    labels: tuple[tuple[str, int], ...]
    D: tuple[np.ndarray, ...]  # (S, S) each
    RG: np.ndarray  # (n_options, S)
    RI: np.ndarray
    RF: np.ndarray
    active: np.ndarray  # non-terminal states (decision states)
    mu0: np.ndarray
    gamma: float

    @property
    def RK(self) -> np.ndarray:
        return self.RF - self.RI


def semi_mdp(model: CompiledMDP, modes: Sequence[tuple[str, Sequence[int], np.ndarray]], T: int,
             convention: str = "decision-full") -> SemiMDP:
    """``M_T`` from the model and, per offered mode, ``(name, attended variables, action per flat state)``.

    Forward sums: ``R^G = sum_{j=1}^t gamma^{j-1} P_k^{j-1} r_pi``, ``h = sum_j gamma^{j-1} P_k^{j-1} 1[not Term]``,
    ``R^I = C_k (h - 1[not Term])`` (decision-full) or ``C_k h`` (paper-formula), ``R^F = c_all h``.
    """
    S, g = model.n_states, model.gamma
    nt = (~model.terminal).astype(float)
    costs = np.asarray(model.sensing_costs, dtype=float)
    labels, D, RG, RI, RF = [], [], [], [], []
    for name, attended, act in modes:
        saving = float(costs.sum() - costs[list(attended)].sum())
        joint = model.joint()
        Pk = np.stack([joint[act[s]][s].toarray().ravel() for s in range(S)])
        r_pi = model.R[model.task, act, np.arange(S)]
        M = np.eye(S)
        g_sum, h_sum = np.zeros(S), np.zeros(S)
        for t in range(1, T + 1):
            g_sum = g_sum + g ** (t - 1) * (M @ r_pi)
            h_sum = h_sum + g ** (t - 1) * (M @ nt)
            M = M @ Pk
            labels.append((name, t))
            D.append(g ** t * M)
            RG.append(g_sum.copy())
            RI.append(saving * (h_sum - nt if convention == "decision-full" else h_sum))
            RF.append(costs.sum() * h_sum)
    return SemiMDP(tuple(labels), tuple(D), np.array(RG), np.array(RI), np.array(RF), ~model.terminal,
                   np.asarray(model.mu0, dtype=float), g)


def semi_mdp_optimum(sm: SemiMDP, w: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``V*`` per state of the weighted reward ``w_G R^G + w_I R^I`` of ``M_T`` (and an optimal choice), by Howard
    policy iteration with dense solves; terminal states have value 0."""
    S = sm.mu0.size
    act = np.flatnonzero(sm.active)
    D = np.stack(sm.D)
    Rw = w[0] * sm.RG + w[1] * sm.RI
    choice = np.zeros(S, dtype=int)
    V = np.zeros(S)
    for _ in range(500):
        M = np.zeros((S, S))
        r = np.zeros(S)
        M[act] = D[choice[act], act]
        r[act] = Rw[choice[act], act]
        V = np.linalg.solve(np.eye(S) - M, r)
        Q = Rw + D @ V
        new = choice.copy()
        new[act] = tie_greedy(Q[:, act], keep=choice[act])
        if np.array_equal(new, choice):
            return V, choice
        choice = new
    raise AssertionError("reference policy iteration did not stop")


def evaluate_option_policy(sm: SemiMDP, choice: np.ndarray) -> np.ndarray:
    """Per-state ``(G, I, K)`` of a deterministic ``M_T`` policy (``choice[x]`` an option index, ignored on
    terminal states), by one dense linear solve."""
    S = sm.mu0.size
    act = np.flatnonzero(sm.active)
    M = np.zeros((S, S))
    R = np.zeros((S, 3))
    for x in act:
        o = int(choice[x])
        M[x] = sm.D[o][x]
        R[x] = (sm.RG[o, x], sm.RI[o, x], sm.RK[o, x])
    return np.linalg.solve(np.eye(S) - M, R)


@dataclass(frozen=True)
class LPAnswer:
    status: str  # "optimal" | "infeasible" | scipy's message
    value: float
    z: dict[str, float]  # G, I, K of the optimal occupancy measure


def occupancy_lp(sm: SemiMDP, objective: str | Mapping[str, float],
                 bounds: Sequence[tuple[str, str, float]] = ()) -> LPAnswer:
    """SPEC §5's occupancy LP of ``M_T`` with bounds as rows, solved by HiGHS.

    Variables ``rho[o, x] >= 0`` over options x decision states; flow
    ``sum_o rho[o, x'] - sum_{o, x} D_o[x, x'] rho[o, x] = mu0(x')``.  ``objective``: ``"G"``/``"I"`` (maximised),
    ``"K"`` (minimised), or weights ``{"G": a, "I": b, "K": c}`` of a linear functional to maximise.
    """
    act = np.flatnonzero(sm.active)
    n = act.size
    eye = np.eye(n)
    A_eq = sp.hstack([sp.csr_matrix(eye - D[np.ix_(act, act)].T) for D in sm.D], format="csr")
    coef = {"G": sm.RG[:, act].ravel(), "I": sm.RI[:, act].ravel(), "K": sm.RK[:, act].ravel()}
    if isinstance(objective, str):
        weights = {objective: -1.0 if objective == "K" else 1.0}
    else:
        weights = dict(objective)
    c = sum(w * coef[k] for k, w in weights.items())
    A_ub, b_ub = [], []
    for name, op, value in bounds:
        s = 1.0 if op == "<=" else -1.0
        A_ub.append(s * coef[name])
        b_ub.append(s * value)
    res = linprog(-c, A_ub=np.array(A_ub) if A_ub else None, b_ub=b_ub or None, A_eq=A_eq, b_eq=sm.mu0[act],
                  bounds=(0, None), method="highs", options=HIGHS)
    if res.status == 2:
        return LPAnswer("infeasible", float("nan"), {})
    assert res.status == 0, res.message
    z = {k: float(v @ res.x) for k, v in coef.items()}
    value = z[objective] if isinstance(objective, str) else float(c @ res.x)
    return LPAnswer("optimal", value, z)


def evaluate_randomized_policy(sm: SemiMDP, probs: np.ndarray) -> np.ndarray:
    """Per-state ``(G, I, K)`` of a stationary randomized ``M_T`` policy (``probs[x, o]``; rows of terminal or
    unreached states may be zero), by one dense linear solve."""
    S = sm.mu0.size
    M = np.zeros((S, S))
    R = np.zeros((S, 3))
    for x in np.flatnonzero(sm.active):
        for o in np.flatnonzero(probs[x] > 0):
            q = float(probs[x, o])
            M[x] += q * sm.D[o][x]
            R[x] += q * np.array([sm.RG[o, x], sm.RI[o, x], sm.RK[o, x]])
    return np.linalg.solve(np.eye(S) - M, R)
