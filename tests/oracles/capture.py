"""The capture world's joint transitions and rewards written from docs/SPEC.md §6 alone, state by state.

A Python loop over states, actions and outcomes that uses nothing of ``solver.model.gridworld`` but the ``CaptureSpec``
fields: no kernels, no DBN, no vectorisation.  Meant for small grids (a few thousand states), as the oracle the
compiled capture world (``build_capture``, ``CaptureSpec.to_factored``) is compared with.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import scipy.sparse as sp

from solver.model.compiled import AttentionMode, CompiledMDP
from solver.model.gridworld import CaptureSpec
from solver.model.transitions import JointTransitions

MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))  # N, E, S, W (SPEC §6 action order)


@dataclass(frozen=True, eq=False)
class BruteCapture:
    shape: tuple[int, ...]
    P: tuple[sp.csr_matrix, ...]  # one per action, over flat states (robot most significant)
    R: np.ndarray                 # (A, S) expected task reward, 0 on terminal states
    terminal: np.ndarray          # (S,) every agent captured
    mu0: np.ndarray               # (S,) the start state
    cells: tuple[str, ...]        # free cells "(r,c)", row-major


@cache
def brute_capture(cs: CaptureSpec) -> BruteCapture:
    walls = {tuple(w) for w in cs.walls}
    free = [(r, c) for r in range(cs.rows) for c in range(cs.cols) if (r, c) not in walls]
    number = {cell: i for i, cell in enumerate(free)}
    nf, n_ag = len(free), len(cs.agents)
    captured = nf
    shape = (nf,) + (nf + 1,) * n_ag
    n = int(np.prod(shape))
    penalty = {tuple(c) for c in cs.penalty_cells}

    def go(cell: tuple[int, int], d: tuple[int, int]) -> tuple[int, int]:
        nxt = (cell[0] + d[0], cell[1] + d[1])
        return nxt if nxt in number else cell  # off the grid or into a wall: stay

    def robot_outcomes(cell: tuple[int, int], d: tuple[int, int]) -> dict[tuple[int, int], float]:
        out: dict[tuple[int, int], float] = {}
        out[go(cell, d)] = out.get(go(cell, d), 0.0) + cs.p_intended
        for side in ((d[1], d[0]), (-d[1], -d[0])):  # across the direction of travel
            if cs.slip == "lateral":
                to = go(cell, side)
            else:  # the neighbours of the intended cell; blocked -> stay
                diag = (cell[0] + d[0] + side[0], cell[1] + d[1] + side[1])
                to = diag if diag in number else cell
            out[to] = out.get(to, 0.0) + (1.0 - cs.p_intended) / 2.0
        return out

    def agent_outcomes(v: int, robot_new: tuple[int, int]) -> dict[int, float]:
        if v == captured:
            return {captured: 1.0}
        out: dict[int, float] = {}
        for d in MOVES:
            cell = go(free[v], d)
            near = math.dist(cell, robot_new) <= cs.epsilon + 1e-9
            pc = cs.p_capture if near else 0.0
            if pc > 0:
                out[captured] = out.get(captured, 0.0) + 0.25 * pc
            if pc < 1:
                out[number[cell]] = out.get(number[cell], 0.0) + 0.25 * (1.0 - pc)
        return out

    rows: list[list[int]] = [[] for _ in MOVES]
    cols: list[list[int]] = [[] for _ in MOVES]
    vals: list[list[float]] = [[] for _ in MOVES]
    R = np.zeros((len(MOVES), n))
    terminal = np.zeros(n, dtype=bool)
    for s in range(n):
        x = np.unravel_index(s, shape)
        robot, agents = free[int(x[0])], [int(v) for v in x[1:]]
        if all(v == captured for v in agents):
            terminal[s] = True
            for a in range(len(MOVES)):
                rows[a].append(s)
                cols[a].append(s)
                vals[a].append(1.0)
            continue
        for a, d in enumerate(MOVES):
            nxt: dict[int, float] = {}
            reward = 0.0
            for r2, pr in robot_outcomes(robot, d).items():
                if pr == 0.0:
                    continue
                if r2 in penalty:
                    reward += pr * cs.penalty
                per_agent = [agent_outcomes(v, r2) for v in agents]
                for v, dist in zip(agents, per_agent):
                    if v != captured:
                        reward += pr * dist.get(captured, 0.0) * cs.capture_reward
                for combo in itertools.product(*(list(dist.items()) for dist in per_agent)):
                    p = pr * math.prod(q for _, q in combo)
                    j = int(np.ravel_multi_index((number[r2],) + tuple(v for v, _ in combo), shape))
                    nxt[j] = nxt.get(j, 0.0) + p
            R[a, s] = reward
            for j, p in nxt.items():
                rows[a].append(s)
                cols[a].append(j)
                vals[a].append(p)
    P = tuple(sp.csr_matrix((vals[a], (rows[a], cols[a])), shape=(n, n)) for a in range(len(MOVES)))
    mu0 = np.zeros(n)
    mu0[int(np.ravel_multi_index([number[tuple(c)] for c in (cs.robot, *cs.agents)], shape))] = 1.0
    return BruteCapture(shape, P, R, terminal, mu0, tuple(f"({r},{c})" for r, c in free))


def brute_model(cs: CaptureSpec) -> CompiledMDP:
    """The capture world as a compiled model on the brute-force joint and rewards (modes and costs: the spec's)."""
    ref = brute_capture(cs)
    n_ag = len(cs.agents)
    return CompiledMDP(
        variables=("robot",) + tuple(f"agent{i + 1}" for i in range(n_ag)),
        domains=(ref.cells,) + (ref.cells + ("captured",),) * n_ag, actions=("N", "E", "S", "W"),
        transitions=JointTransitions(ref.shape, ref.P), R=ref.R[None], objectives=("task",), mu0=ref.mu0,
        terminal=ref.terminal, gamma=cs.gamma, sensing_costs=np.array(cs.costs()),
        modes=tuple(AttentionMode(f"f{k + 1}", m) for k, m in enumerate(cs.mode_sets())), task=0,
        name="brute", kind="explicit").validate()
