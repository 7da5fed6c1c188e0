"""Undiscounted objectives (gamma = 1) with certified bounds: interval iteration (SPEC §9).

The temporal product (SPEC §8) asks for totals until termination: the probability of satisfying the task (the
``accept`` reward summed without discount), the expected number of steps, the information cost paid.  A
*choice system* (``Choices``) is what the iteration needs of a decision problem: per choice (an action of
``M_0``, an option ``(k, t)`` of ``M_T`` built with gamma = 1) the continuation ``P_c V`` and a policy's chain
``P_pi V`` (and its transpose).  ``flat_choices`` serves ``M_0`` from the model's transition operator,
``option_choices`` serves ``M_T`` from an ``OptionModel`` whose model has gamma 1 (nothing in
``solver.attention.options`` assumes gamma < 1; only the discounted backends' certificates do).

``solve`` maximises ``sum_j w_j`` (total of reward ``j``) with reward weights of either sign, by interval
iteration: a lower iterate ``L <- max(L, B L)`` from ``L0 <= V*`` and an upper one ``U <- min(U, B U)`` from
``U0 >= V*``; the Bellman operator ``B`` is monotone and ``V*`` is its fixed point, so every iterate brackets
``V*`` whatever the end components.  Starts: the probability part is at most its weight (a probability), the cost
part at least ``-w * (cost bound of a proper policy)``.  Convergence of the upper iterate needs the end components
of zero reward to be removed: on ``M_0`` with joint matrices they are collapsed (the maximal end components of
the states' zero-reward actions become one state each, with a choice to stay for ever at value 0, as Storm's and
PRISM's interval iteration do); on ``M_T`` they are not (its choices' supports are never formed), and a gap that
does not close is reported, not hidden.  With a positive cost weight and positive costs every end component
loses value, and states from which no policy terminates with probability 1 have value ``-inf``: choices that may
lead there are excluded (a proper policy never takes them).

The returned policy is extracted from the lower iterate (near-optimal choices, preferring those that move
towards termination, an attractor), evaluated on its own chain by interval iteration (each objective bracketed),
and the status is ``optimal`` only when the upper bound on the optimum minus the policy's certified lower value
is within ``tol * max(1, |value|)`` at ``mu0`` (``solver.common.checks.certify``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..attention.options import OptionModel
from ..common.checks import certify
from ..common.results import Status
from ..model.compiled import CompiledMDP
from .base import Progress, check_progress

__all__ = ["Choices", "Evaluation", "UndiscountedSolution", "evaluate", "flat_choices", "option_choices", "solve"]

MAX_SWEEPS = 100_000  # interval-iteration sweeps before giving up (the status then says max_iterations)
PROGRESS_SWEEPS = 256  # sweeps between two progress reports (a report may cancel the solve)
OVI_EVERY = 256  # sweeps between two guesses of an upper bound (optimistic value iteration, no cost weighing)
OVI_VERIFY = 8  # Bellman sweeps from a guess to find it inductive
OVI_SHARE = 0.25  # a guess lies this share of the tolerance (times the scale) above the lower iterate
TERMINATION_SWEEPS = 1 << 14  # most steps looked ahead for a policy's termination bound


@dataclass(frozen=True, eq=False)
class Choices:
    """A total-reward decision problem over the states of a model with terminal states (value 0 there).

    Attributes
    ----------
    n_choices
        Choices per state (the same set at every live state; some may be excluded per state by ``allowed``).
    continuation
        ``V -> P_c V`` for every choice, shape ``(n_choices, S)`` (``V`` may be a block ``(S, c)``).
    apply_policy, push
        ``(choice, V) -> P_pi V`` and ``(choice, y) -> P_pi^T y`` for a deterministic policy (``-1`` on terminal
        states, whose rows then count as 0).
    rewards
        Named per-choice reward arrays ``(n_choices, S)`` (0 on terminal states).
    joint
        The joint CSR matrices of a flat system (``M_0``), when available: then end components are collapsed.
    """

    model: CompiledMDP
    n_choices: int
    labels: tuple[str, ...]
    continuation: Callable[[np.ndarray], np.ndarray]
    apply_policy: Callable[[np.ndarray, np.ndarray], np.ndarray]
    push: Callable[[np.ndarray, np.ndarray], np.ndarray]
    rewards: Mapping[str, np.ndarray]
    joint: tuple[sp.csr_matrix, ...] | None = None

    @property
    def live(self) -> np.ndarray:
        return ~self.model.terminal

    @property
    def n_states(self) -> int:
        return self.model.n_states


def flat_choices(model: CompiledMDP, joint: bool = True) -> Choices:
    """``M_0`` of a temporal product: choices = actions; rewards ``P`` (acceptance), ``steps`` (1 a step)."""
    live = ~model.terminal
    trans = model.transitions

    def cont(V: np.ndarray) -> np.ndarray:
        out: np.ndarray = trans.apply_actions(V)
        return out

    cache: dict[bytes, object] = {}  # the last policy's chain (an evaluation applies it thousands of times)

    def chain_of(choice: np.ndarray) -> Any:
        key = np.asarray(choice, dtype=np.int64).tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = model.chain(np.where(choice >= 0, choice, 0))
        return cache[key]

    def apply_policy(choice: np.ndarray, V: np.ndarray) -> np.ndarray:
        out = chain_of(choice) @ V
        return np.where(live if V.ndim == 1 else live[:, None], out, 0.0)

    def push(choice: np.ndarray, y: np.ndarray) -> np.ndarray:
        y = np.where(live, y, 0.0)
        out: np.ndarray = chain_of(choice).T @ y
        return out

    steps = np.broadcast_to(live.astype(float), (model.n_actions, model.n_states))
    rewards = {"P": model.R[model.objectives.index("accept")], "steps": np.array(steps)}
    J = None
    if joint:
        try:
            J = model.joint()
        except Exception:  # a model too large for joint matrices: no collapse of end components
            J = None
    return Choices(model, model.n_actions, tuple(model.actions), cont, apply_policy, push, rewards, J)


def option_choices(om: OptionModel) -> Choices:
    """``M_T`` built with gamma = 1 (``om.gamma == 1``): choices = options; rewards ``P`` (acceptance during the
    option), ``K`` (information cost paid, ``R^F - R^I``), ``F`` and ``I``."""
    if om.gamma != 1.0:
        raise ValueError("option_choices needs an option model built with gamma = 1")
    n_o, S = om.n_options, om.model.n_states

    def cont(V: np.ndarray) -> np.ndarray:
        out = om.continuations(V)
        return out.reshape((n_o,) + V.shape)

    RG = om.RG.reshape(n_o, S)
    RI = om.RI.reshape(n_o, S)
    RF = om.RF.reshape(n_o, S)
    labels = tuple(f"{k}:{t}" for k, t in om.option_labels())
    return Choices(om.model, n_o, labels, cont, om.apply_policy, om.apply_policy_transpose,
                   {"P": RG, "K": RF - RI, "F": RF, "I": RI})


# ============================================================================ results
@dataclass(frozen=True, eq=False)
class Evaluation:
    """A policy's objectives at ``mu0``, each certified in ``[lo, hi]``, and per state (the lower iterate)."""

    lo: dict[str, float]
    hi: dict[str, float]
    per_state: dict[str, np.ndarray]
    sweeps: int

    @property
    def value(self) -> dict[str, float]:
        return {k: 0.5 * (self.lo[k] + self.hi[k]) for k in self.lo}


@dataclass(frozen=True, eq=False)
class UndiscountedSolution:
    """The optimum of a weighted total-reward objective: bounds on it, a policy and that policy's evaluation."""

    status: Status
    weights: dict[str, float]
    lower: float  # certified lower bound on the optimum at mu0 (the policy's weighted value, its lower end)
    upper: float  # certified upper bound on the optimum at mu0
    choice: np.ndarray  # per state, -1 on terminal states
    evaluation: Evaluation
    V_lower: np.ndarray
    V_upper: np.ndarray
    sweeps: int
    collapsed_end_components: int
    solve_time: float
    info: dict[str, float] = field(default_factory=dict)

    @property
    def value_error(self) -> float:
        return self.upper - self.lower


# ============================================================================ graph helpers
def _can_reach(ch: Choices, choice: np.ndarray, target: np.ndarray) -> np.ndarray:
    """States from which the policy's chain reaches ``target`` with positive probability."""
    can = target.copy()
    for _ in range(ch.n_states + 1):
        new = can | (ch.apply_policy(choice, can.astype(float)) > 0)
        if (new == can).all():
            return can
        can = new
    return can


def _reachable(ch: Choices, choice: np.ndarray, mu0: np.ndarray) -> np.ndarray:
    """States the policy's chain visits with positive probability from ``mu0``."""
    seen = mu0 > 0
    for _ in range(ch.n_states + 1):
        new = seen | (ch.push(choice, seen.astype(float)) > 0)
        if (new == seen).all():
            return seen
        seen = new
    return seen


def _proper_states(ch: Choices) -> tuple[np.ndarray, np.ndarray]:
    """States from which some policy terminates with probability 1 (Prob1E of the terminal set), and per
    (choice, state) whether the choice keeps the process among them (its support within them or terminal)."""
    live = ch.live
    keep = np.ones(ch.n_states, dtype=bool)
    while True:
        allowed = ~(ch.continuation((~keep).astype(float)) > 0) & live[None, :]
        # least fixed point: can reach terminal using allowed choices
        reach = ~live.copy()
        while True:
            step = ((ch.continuation(reach.astype(float)) > 0) & allowed).any(axis=0)
            new = reach | (step & keep)
            if (new == reach).all():
                break
            reach = new
        new_keep = reach
        if (new_keep == keep).all():
            return keep, allowed
        keep = new_keep


def _termination_bound(ch: Choices, choice: np.ndarray, region: np.ndarray, absorbing: np.ndarray) -> float:
    """An upper bound on the expected number of decisions until the policy's chain enters ``absorbing`` (which
    holds the terminal states) from any state of ``region`` (closed under the policy): ``N / p`` where every
    state of the region is absorbed within ``N`` decisions with probability at least ``p`` (``inf`` when no such
    ``N`` is found within ``TERMINATION_SWEEPS``)."""
    live = ch.live & ~absorbing
    z = (~live).astype(float)
    term = z.copy()
    N, target = 0, 1
    while N < TERMINATION_SWEEPS:
        while N < target:
            z = term + np.where(live, ch.apply_policy(choice, z), 0.0)
            N += 1
        p = float(z[region & live].min(initial=1.0))
        if p >= 0.5:
            return N / p
        target *= 2
    p = float(z[region & live].min(initial=1.0))
    return N / p if p > 0 else float("inf")


# ============================================================================ evaluation of a policy
def policy_rewards(ch: Choices, choice: np.ndarray) -> dict[str, np.ndarray]:
    act = choice >= 0
    xs = np.flatnonzero(act)
    out = {}
    for k, R in ch.rewards.items():
        r = np.zeros(ch.n_states)
        r[xs] = R[choice[xs], xs]
        out[k] = r
    return out


def evaluate(ch: Choices, choice: np.ndarray, tol: float = 1e-9, max_sweeps: int = MAX_SWEEPS,
             progress: Progress | None = None) -> Evaluation:
    """Every reward's total under a deterministic policy at ``mu0``, certified: interval iteration on its chain
    from 0 (below: every reward is >= 0) and from an upper start (a probability is at most 1; a cost at most its
    largest step times the termination bound), both restricted to the states that can reach the reward."""
    mu0 = ch.model.mu0
    live = ch.live
    rs = policy_rewards(ch, choice)
    region = _reachable(ch, choice, mu0)
    names = list(rs)
    lo, hi, per = {}, {}, {}
    sweeps = 0
    for k in names:
        r = rs[k]
        if (r < 0).any():
            raise ValueError(f"evaluate needs rewards >= 0, {k} has negative entries")
        can = _can_reach(ch, choice, (r > 0) & live) & live
        if not (can & region).any():
            lo[k] = hi[k] = 0.0
            per[k] = np.zeros(ch.n_states)
            continue
        if k == "P":
            ub = 1.0
        else:
            ub = float(r[region].max(initial=0.0)) * _termination_bound(ch, choice, region, ~can)
        if not np.isfinite(ub):
            lo[k], hi[k] = float(mu0 @ np.zeros(ch.n_states)), float("inf")
            L = np.zeros(ch.n_states)
            for _ in range(1000):
                L = np.where(live, r + ch.apply_policy(choice, L), 0.0)
            lo[k], per[k] = float(mu0 @ L), L
            continue
        L = np.zeros(ch.n_states)
        U = np.where(can, ub, 0.0)
        for it in range(max_sweeps):  # noqa: B007 (the count is read after the loop)
            if it % PROGRESS_SWEEPS == PROGRESS_SWEEPS - 1:
                check_progress(progress, 0.9, f"evaluating the policy's {k}: sweep {it + 1}")
            B = ch.apply_policy(choice, np.stack([L, U], axis=1))
            L = np.where(live, r + B[:, 0], 0.0)
            U = np.where(can, np.minimum(U, r + B[:, 1]), 0.0)
            gap = float(mu0 @ (U - L))
            if gap <= tol * max(1.0, float(mu0 @ L)):
                break
        sweeps += it + 1
        lo[k], hi[k], per[k] = float(mu0 @ L), float(mu0 @ U), L
    return Evaluation(lo, hi, per, sweeps)


# ============================================================================ end components (M_0)
def _end_components(P: Sequence[sp.csr_matrix], live: np.ndarray, zero: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximal end components of the live states with their zero-reward actions that stay among live states.

    Returns ``(label, inside)``: ``label[s]`` the component of ``s`` (``-1`` outside every component) and
    ``inside[a, s]`` whether action ``a`` at ``s`` stays inside ``s``'s component (an internal action)."""
    A = len(P)
    ok = zero & live[None, :]
    cand = live.copy()
    while True:
        for a in range(A):
            ok[a] &= (P[a] @ (~cand).astype(float)) <= 0
        ok &= cand[None, :]
        cand = ok.any(axis=0)
        rows = [sp.diags(ok[a].astype(float)) @ P[a] for a in range(A)]
        G = sum(rows[1:], rows[0]).tocsr()
        G = sp.diags(cand.astype(float)) @ G @ sp.diags(cand.astype(float))
        _, lab = connected_components(G, directed=True, connection="strong")
        changed = False
        for a in range(A):
            M = P[a].tocoo()
            leave = M.row[(lab[M.row] != lab[M.col]) & ok[a][M.row]]
            if leave.size:
                ok[a][np.unique(leave)] = False
                changed = True
        new_cand = ok.any(axis=0) & cand
        if not changed and (new_cand == cand).all():
            break
        cand = new_cand
    label = np.where(cand, lab, -1)
    return label, ok & cand[None, :]


@dataclass(frozen=True, eq=False)
class _Quotient:
    node: np.ndarray  # live state -> node (-1 terminal)
    n_nodes: int
    owner: np.ndarray  # per quotient choice: its node (sorted)
    C: sp.csr_matrix  # (n_qchoices, n_nodes) transition rows (mass to terminal dropped)
    state: np.ndarray  # per quotient choice: original state (-1 for "stay")
    action: np.ndarray  # per quotient choice: original action (-1 for "stay")
    members: dict[int, np.ndarray]  # node -> states of a collapsed component
    inside: np.ndarray  # (A, S) internal actions


def _quotient(P: Sequence[sp.csr_matrix], live: np.ndarray, label: np.ndarray, inside: np.ndarray) -> _Quotient:
    S, A = live.size, len(P)
    node = np.full(S, -1, dtype=np.int64)
    comps = np.unique(label[label >= 0])
    single = live & (label < 0)
    node[single] = np.arange(int(single.sum()))
    base = int(single.sum())
    members = {}
    for j, c in enumerate(comps):
        idx = np.flatnonzero(label == c)
        node[idx] = base + j
        members[base + j] = idx
    n_nodes = base + len(comps)
    proj = sp.csr_matrix((np.ones(int(live.sum())), (np.flatnonzero(live), node[live])), shape=(S, n_nodes))
    rows, owners, states, actions = [], [], [], []
    for a in range(A):
        ext = live & ~inside[a]
        xs = np.flatnonzero(ext)
        rows.append(P[a][xs] @ proj)
        owners.append(node[xs])
        states.append(xs)
        actions.append(np.full(xs.size, a))
    stay = np.arange(base, n_nodes)
    rows.append(sp.csr_matrix((stay.size, n_nodes)))
    owners.append(stay)
    states.append(np.full(stay.size, -1))
    actions.append(np.full(stay.size, -1))
    C = sp.vstack(rows).tocsr()
    owner = np.concatenate(owners)
    state, action = np.concatenate(states), np.concatenate(actions)
    order = np.lexsort((np.where(action < 0, A, action), owner))  # by node, then action order, "stay" last
    return _Quotient(node, n_nodes, owner[order], C[order], state[order], action[order], members, inside)


def _collapsed_solve(ch: Choices, Rw: np.ndarray, L0: float, U0: float, tol_abs: float, max_sweeps: int,
                     progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Interval iteration on the quotient by the zero-reward end components; the policy lifted back."""
    assert ch.joint is not None
    P, live = ch.joint, ch.live
    label, inside = _end_components(P, live, Rw == 0)
    q = _quotient(P, live, label, inside)
    r = np.where(q.state >= 0, Rw[np.maximum(q.action, 0), np.maximum(q.state, 0)], 0.0)
    starts = np.flatnonzero(np.r_[True, q.owner[1:] != q.owner[:-1]])
    Lq = np.full(q.n_nodes, L0)
    Uq = np.full(q.n_nodes, U0)
    it = 0
    for it in range(max_sweeps):  # noqa: B007 (the count is read after the loop)
        if it % PROGRESS_SWEEPS == PROGRESS_SWEEPS - 1:
            check_progress(progress, 0.5, f"interval iteration: sweep {it + 1}")
        B = q.C @ np.stack([Lq, Uq], axis=1) + r[:, None]
        best = np.maximum.reduceat(B, starts, axis=0)
        Lq = np.maximum(Lq, best[:, 0])
        Uq = np.minimum(Uq, best[:, 1])
        if float((Uq - Lq).max(initial=0.0)) <= tol_abs:
            break
    Qc = q.C @ Lq + r
    best = np.maximum.reduceat(Qc, starts)
    scale = max(1.0, float(np.abs(Lq).max(initial=0.0)))
    pick = np.full(q.n_nodes, -1, dtype=np.int64)
    near = Qc >= best[q.owner] - 1e-12 * scale
    for c in np.flatnonzero(near)[::-1]:  # the first near-optimal choice of each node wins
        pick[q.owner[c]] = c
    choice = np.full(ch.n_states, -1, dtype=np.int64)
    for nd in range(q.n_nodes):
        c = pick[nd]
        if nd not in q.members:
            choice[q.state[c]] = q.action[c]
            continue
        mem = q.members[nd]
        if q.state[c] < 0:  # stay for ever: any internal action
            for s in mem:
                choice[s] = int(np.flatnonzero(inside[:, s])[0])
            continue
        s_exit = int(q.state[c])
        choice[s_exit] = int(q.action[c])
        done = np.zeros(ch.n_states, dtype=bool)
        done[s_exit] = True
        while not done[mem].all():  # attractor to the exit state through internal actions
            progressed = False
            for a in range(len(P)):
                hit = (P[a] @ done.astype(float)) > 0
                new = np.flatnonzero(hit & inside[a] & ~done & (label == label[s_exit]))
                if new.size:
                    choice[new] = a
                    done[new] = True
                    progressed = True
            if not progressed:
                raise AssertionError("an end component without a path to its exit")
    V_lo = np.where(live, Lq[np.maximum(q.node, 0)], 0.0)
    V_hi = np.where(live, Uq[np.maximum(q.node, 0)], 0.0)
    return V_lo, V_hi, choice, it + 1, len(q.members)


# ============================================================================ the optimum
def solve(ch: Choices, weights: Mapping[str, float], tol: float = 1e-8, max_sweeps: int = MAX_SWEEPS,
          progress: Progress | None = None) -> UndiscountedSolution:
    """Maximise ``sum_j weights[j] * total_j`` at every state (``P`` with a weight >= 0 is a probability; every
    other reward is a cost, counted with a weight <= 0 to be minimised).

    Returns an ``UndiscountedSolution``: ``status`` ``optimal`` when ``upper - lower <= tol * max(1, |value|)``
    at ``mu0``, ``optimal_inaccurate`` when the gap did not close (end components that could not be collapsed,
    or the sweep cap), ``unbounded`` when no policy terminates with probability 1 from ``mu0`` while a cost
    weighs (the value is ``-inf``).  ``progress(fraction, message)`` is called every ``PROGRESS_SWEEPS`` sweeps;
    returning ``False`` cancels (``CancelledError``).
    """
    t0 = time.perf_counter()
    live, mu0, S = ch.live, ch.model.mu0, ch.n_states
    for k, w in weights.items():
        if k not in ch.rewards:
            raise ValueError(f"unknown reward {k!r}; known: {list(ch.rewards)}")
        if (k == "P" and w < 0) or (k != "P" and w > 0):
            raise ValueError(f"weight of {k!r} must be {'>=' if k == 'P' else '<='} 0, got {w}")
    wP = float(weights.get("P", 0.0))
    costs = {k: -float(w) for k, w in weights.items() if k != "P" and w != 0}
    Rw = np.zeros((ch.n_choices, S))
    for k, w in weights.items():
        if w != 0:
            Rw += w * ch.rewards[k]
    Rw *= live[None, :]
    allowed = np.broadcast_to(live[None, :], Rw.shape)
    U0, L0 = wP, 0.0
    info: dict[str, float] = {}
    collapsed = 0
    if costs:  # a cost weighs: only policies terminating with probability 1 have a finite value
        keep, allowed = _proper_states(ch)
        info["improper_states"] = float((live & ~keep).sum())
        if float(mu0 @ (live & ~keep)) > 0:
            nan = np.full(S, np.nan)
            ev = Evaluation({}, {}, {}, 0)
            return UndiscountedSolution(Status.UNBOUNDED, dict(weights), -np.inf, -np.inf,
                                        np.full(S, -1), ev, nan, nan, 0, 0, time.perf_counter() - t0, info)
        pi0 = _attractor(ch, np.where(allowed, 0.0, -np.inf), allowed, 0.0)
        cmax = max(float(np.abs(ch.rewards[k][allowed]).max(initial=0.0)) for k in costs)
        bound = _termination_bound(ch, pi0, keep & live, ~live)
        L0 = -sum(costs.values()) * cmax * bound
        if not np.isfinite(L0):
            raise AssertionError("a proper policy without a finite termination bound")
    scale0 = max(1.0, abs(U0), abs(L0))
    tol_abs = 1e-3 * tol * scale0
    Rm = np.where(allowed, Rw, -np.inf)
    if not costs and ch.joint is not None:
        V_lo, V_hi, choice, sweeps, collapsed = _collapsed_solve(ch, Rw, L0, U0, tol_abs, max_sweeps, progress)
    else:
        L = np.where(live, L0, 0.0)
        U = np.where(live, U0, 0.0)
        sweeps = 0
        region: np.ndarray = np.asarray(allowed.any(axis=0))
        eps = OVI_SHARE * tol * scale0  # the width of a guessed upper bound (optimistic value iteration)
        for sweeps in range(1, max_sweeps + 1):  # noqa: B007 (the count is read after the loop)
            if sweeps % PROGRESS_SWEEPS == 0:
                check_progress(progress, 0.5, f"interval iteration: sweep {sweeps}")
            B = ch.continuation(np.stack([L, U], axis=1)) + Rm[..., None]
            best = B.max(axis=0)
            L = np.where(region, np.maximum(L, best[:, 0]), 0.0)
            U = np.where(region, np.minimum(U, best[:, 1]), 0.0)
            if float((U - L).max(initial=0.0)) <= tol_abs:
                break
            if not costs and (sweeps % OVI_EVERY == 0 or sweeps == max_sweeps) \
                    and float(mu0 @ (U - L)) > eps:
                guess = _inductive_upper(ch, Rm, region, L, U, eps)
                if guess is not None:  # a certified upper bound within eps of L: the bracket is closed enough
                    U = guess
                    info["optimistic_upper_bounds"] = info.get("optimistic_upper_bounds", 0.0) + 1.0
                    break
        V_lo, V_hi = L, U
        choice = _attractor(ch, Rm + ch.continuation(L), allowed, 1e-12 * max(1.0, float(np.abs(L).max())))
    ev = evaluate(ch, choice, tol=1e-3 * tol, max_sweeps=max_sweeps, progress=progress)
    lower = wP * ev.lo.get("P", 0.0) - sum(w * ev.hi.get(k, 0.0) for k, w in costs.items())
    upper = float(mu0 @ V_hi)
    upper = max(upper, lower)
    value = lower
    bound = upper - lower
    status = Status.OPTIMAL if sweeps < max_sweeps else Status.MAX_ITERATIONS
    status = certify(status, bound, tol, max(1.0, abs(value)))
    info.update({"value_error": bound})
    return UndiscountedSolution(status, dict(weights), lower, upper, choice, ev, V_lo, V_hi, sweeps, collapsed,
                                time.perf_counter() - t0, info)


def _inductive_upper(ch: Choices, Rm: np.ndarray, region: np.ndarray, L: np.ndarray, U: np.ndarray, eps: float,
                     verify: int = OVI_VERIFY) -> np.ndarray | None:
    """Optimistic value iteration's step (Hartmanns & Kaminski, CAV 2020): a guess ``G = min(U, L + eps)`` and up
    to ``verify`` Bellman sweeps from it; the first ``G`` with ``B G <= G`` everywhere is returned, else None.

    Sound for a probability to maximise (no cost weighs): ``B`` is monotone on the lattice ``[0, w_P]^S`` and the
    optimum is its *least* fixed point (value iteration from 0 converges to it), which is the infimum of every
    ``G`` with ``B G <= G`` (Knaster-Tarski), so such a ``G`` bounds the optimum from above whatever the end
    components, which keep the upper iterate from falling (a choice that stays in one repeats ``G`` itself).
    (Computed in floating point, as every Bellman check here is.)"""
    G = np.where(region, np.minimum(U, L + eps), 0.0)
    for _ in range(verify):
        BG = np.where(region, (ch.continuation(G) + Rm).max(axis=0), 0.0)
        if bool((BG <= G).all()):
            return G
        G = np.where(region, np.minimum(U, BG), 0.0)
    return None


def _attractor(ch: Choices, Q: np.ndarray, allowed: np.ndarray, eps: float) -> np.ndarray:
    """A deterministic policy among the near-optimal allowed choices (``Q >= max Q - eps``), preferring at each
    state a choice that reaches a state already settled (terminal first, then breadth-first), so the policy moves
    towards termination wherever a near-optimal choice does; ties by choice order."""
    live = ch.live
    Qm = np.where(allowed, Q, -np.inf)
    best = Qm.max(axis=0)
    near = allowed & (Qm >= best[None, :] - eps)
    choice = np.full(ch.n_states, -1, dtype=np.int64)
    done = ~live.copy()
    for _ in range(ch.n_states + 1):
        hit = (ch.continuation(done.astype(float)) > 0) & near & ~done[None, :]
        new = hit.any(axis=0)
        if not new.any():
            break
        xs = np.flatnonzero(new)
        choice[xs] = hit[:, xs].argmax(axis=0)
        done |= new
    rest = live & (choice < 0)
    if rest.any():
        xs = np.flatnonzero(rest)
        choice[xs] = near[:, xs].argmax(axis=0)
    return choice
