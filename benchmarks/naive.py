"""The naive semi-MDP method of the paper, as a baseline for benchmarks (never used by the runtime).

For every mode ``k`` it forms the explicit sparse powers ``P_k^t`` (CSR, ``P^t = P^{t-1} @ P_k``) for
``t = 1..T``, reads the option rewards off them, and runs value iteration on

    Q(x, (k, t)) = R^w(x, (k, t)) + gamma^t (P_k^t V)(x)

with the same stopping rule and SPEC conventions as ``solver.backends.dp`` (decision-full sensing by default).
Its memory is ``sum_{k,t} nnz(P_k^t)`` entries, which grows about like ``t^(2 * (n_agents + 1))`` on a grid until
the rows fill; ``sampled_power_nnz`` measures that growth on a sample of rows through the matrix-free chain
operator, without forming any power, so that cases that do not fit can be projected.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from solver.model.transitions import JointTransitions


@dataclass
class NaiveResult:
    """Outcome of the naive method on ``M_T``; ``V`` is the weighted value per flat state."""

    V: np.ndarray
    bound: float  # certified sup-norm error of V (value-iteration stopping bound)
    sweeps: int
    nnz: list[list[int]]  # nnz[k][t-1] = nnz(P_k^t)
    timings: dict[str, float] = field(default_factory=dict)
    spgemm_flops: float = 0.0  # sum over products of nnz(P^{t-1}) * (mean row nnz of P_k)


def chain_csr(model: Any, action_of_x: np.ndarray) -> sp.csr_matrix:
    """``P_k`` as CSR: row ``x`` is ``P(. | x, pi_k(f_k(x)))`` (needs the joint matrices)."""
    return JointTransitions(model.shape, model.joint()).chain(np.asarray(action_of_x, dtype=np.int64)).tocsr()


def option_powers(Pk: sp.csr_matrix, T: int) -> tuple[list[sp.csr_matrix], float, float]:
    """``[P_k^1, ..., P_k^T]`` by repeated sparse products; returns also (seconds, flops estimate)."""
    q = Pk.nnz / Pk.shape[0]
    powers = [Pk]
    flops = 0.0
    t0 = time.perf_counter()
    for _ in range(1, T):
        flops += powers[-1].nnz * q
        nxt = (powers[-1] @ Pk).tocsr()
        powers.append(nxt)
    return powers, time.perf_counter() - t0, flops


def option_rewards(powers: Sequence[sp.csr_matrix], r_k: np.ndarray, nt: np.ndarray, saving: float,
                   gamma: float, convention: str = "decision-full") -> tuple[np.ndarray, np.ndarray]:
    """``R^G``, ``R^I`` of the options ``(k, 1..T)`` from the explicit powers, shape ``(T, S)`` each.

    ``R^G_t = sum_{j=1}^{t} gamma^{j-1} P^{j-1} r_k``; ``R^I_t = C_k sum_{j=j0}^{t} gamma^{j-1} P^{j-1} 1[not Term]``
    with ``j0 = 2`` (decision-full) or ``1`` (paper-formula).
    """
    T, S = len(powers), r_k.size
    RG = np.empty((T, S))
    RI = np.empty((T, S))
    g_acc, h_acc = r_k.copy(), (nt.copy() if convention == "paper-formula" else np.zeros(S))
    RG[0], RI[0] = g_acc, saving * h_acc
    for t in range(1, T):
        g_acc = g_acc + gamma ** t * (powers[t - 1] @ r_k)
        h_acc = h_acc + gamma ** t * (powers[t - 1] @ nt)
        RG[t], RI[t] = g_acc, saving * h_acc
    return RG, RI


def solve_naive(model: Any, subpolicies: Sequence[Any], T: int, weights: Sequence[float] = (0.7, 0.3),
                tol: float = 1e-6, convention: str = "decision-full", max_sweeps: int = 100_000) -> NaiveResult:
    """The naive method end to end on ``M_T`` (sub-policies given; the model must have joint matrices).

    Value iteration from 0 stops when ``gamma / (1 - gamma) * ||V_{n+1} - V_n|| <= tol * max(1, ||V||)``,
    which certifies ``||V - Vhat|| <=`` that quantity (the same rule as the DP backend's value-iteration phase).
    """
    timings: dict[str, float] = {}
    g = float(model.gamma)
    S = model.n_states
    nt = (~model.terminal).astype(float)
    active = ~model.terminal
    t0 = time.perf_counter()
    all_powers: list[list[sp.csr_matrix]] = []
    RGs, RIs = [], []
    flops = 0.0
    t_pow = 0.0
    for sub in subpolicies:
        act = np.asarray(sub.action_of_x, dtype=np.int64)
        Pk = chain_csr(model, act)
        powers, dt, fl = option_powers(Pk, T)
        t_pow += dt
        flops += fl
        r_k = model.r_task[act, np.arange(S)] * nt
        mode = sub.abstraction.mode
        saving = 0.0 if mode == -1 else model.mode_saving(mode)
        RG, RI = option_rewards(powers, r_k, nt, saving, g, convention)
        all_powers.append(powers)
        RGs.append(RG)
        RIs.append(RI)
    timings["powers"] = t_pow
    timings["powers_and_rewards"] = time.perf_counter() - t0
    wG, wI = weights
    Rw = np.concatenate([wG * RG + wI * RI for RG, RI in zip(RGs, RIs)])  # (m T, S), k major, t minor
    del RGs, RIs
    t1 = time.perf_counter()
    disc = np.array([g ** t for t in range(1, T + 1)])
    V = np.zeros(S)
    sweeps = 0
    bound = np.inf
    Q = np.empty_like(Rw)
    while sweeps < max_sweeps:
        for k, powers in enumerate(all_powers):
            for t, Pt in enumerate(powers):
                Q[k * T + t] = Rw[k * T + t] + disc[t] * (Pt @ V)
        Vn = np.where(active, Q.max(axis=0), 0.0)
        diff = float(np.abs(Vn - V).max())
        V = Vn
        sweeps += 1
        bound = g / (1.0 - g) * diff
        if bound <= tol * max(1.0, float(np.abs(V).max())):
            break
    timings["value_iteration"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0
    nnz = [[int(P.nnz) for P in powers] for powers in all_powers]
    return NaiveResult(V=V, bound=bound, sweeps=sweeps, nnz=nnz, timings=timings, spgemm_flops=flops)


def sampled_power_nnz(chain: Any, n_states: int, T: int, n_rows: int = 64, seed: int = 0) -> np.ndarray:
    """Mean nnz per row of ``P^t``, ``t = 1..T``, over ``n_rows`` uniformly sampled rows (without forming ``P^t``).

    Row ``x`` of ``P^t`` is ``(P^T)^t e_x``: the transposed chain operator (a ``solver.model.dbn.DBNChain`` or a
    CSR matrix) is applied to a dense block of unit vectors.  All entries are sums of products of
    probabilities, so a structural zero stays exactly 0 and ``> 0`` counts the stored entries.  The sample mean
    times ``n_states`` estimates ``nnz(P^t)`` without bias.
    """
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(n_states, size=min(n_rows, n_states), replace=False))
    X = np.zeros((n_states, rows.size))
    X[rows, np.arange(rows.size)] = 1.0
    PT = chain.T
    out = np.empty(T)
    for t in range(T):
        X = PT @ X
        out[t] = float((X > 0).sum()) / rows.size
    return out
