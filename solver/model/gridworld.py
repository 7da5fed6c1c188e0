"""The capture gridworld of SPEC §6 (the paper's experiment), compiled as an ordinary two-slice DBN.

The joint transition factorises given the robot's new cell ``r'``: the robot moves by a small per-action kernel,
and each agent's next value (a cell or ``captured``) depends only on its own value and ``r'`` (an intra-slice
arc).  ``capture_kernels`` builds those small kernels, ``capture_dbn`` writes them as the CPTs of a
``solver.model.dbn.DBN`` (the one place they are written; ``CaptureSpec.to_factored`` reads them from there), and
``build_capture`` serves the model through the operator every DBN gets (``solver.model.dbn.dbn_transitions``: the
matrix-free contractions, or the joint CSR matrices when those are cheaper).  No operator here is specific to
the capture world.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..common.errors import InvalidModelError
from .compiled import AttentionMode, CompiledMDP
from .dbn import DBN, JOINT_MAX_ENTRIES, DBNTransitions, Factor, dbn_transitions
from .transitions import JointTransitions, TransitionOperator

DEFAULT_SENSING_COST = 5.0  # per variable and step, when a capture spec names none (SPEC §6)
MOVES: dict[str, tuple[int, int]] = {"N": (-1, 0), "E": (0, 1), "S": (1, 0), "W": (0, -1)}
CAPTURED = "captured"
Cell = tuple[int, int]

@dataclass(frozen=True)
class CaptureSpec:
    """Parameters of a capture gridworld (SPEC §6).  Cells are ``(row, col)`` with row 0 at the top."""

    rows: int = 4
    cols: int = 4
    walls: tuple[Cell, ...] = ()
    penalty_cells: tuple[Cell, ...] = ()
    robot: Cell = (0, 0)
    agents: tuple[Cell, ...] = ((3, 3),)
    p_intended: float = 0.7
    slip: str = "lateral"  # "lateral" | "diagonal"
    epsilon: float = 0.0
    p_capture: float = 1.0
    capture_reward: float = 100.0
    penalty: float = -20.0
    gamma: float = 0.85
    sensing_costs: tuple[float, ...] | None = None  # per variable (robot, agents...); default 5 each
    modes: tuple[tuple[int, ...], ...] | None = None  # attended variable indices; default {0, i} per agent
    name: str = "capture"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kind"] = "capture"
        return d

    # The defaults of the two optional fields, resolved in this one place.
    def costs(self) -> tuple[float, ...]:
        """Sensing cost per variable (robot, agents...): ``sensing_costs``, else 5 each."""
        return tuple(float(c) for c in self.sensing_costs) if self.sensing_costs is not None \
            else (DEFAULT_SENSING_COST,) * (1 + len(self.agents))

    def mode_sets(self) -> tuple[tuple[int, ...], ...]:
        """Attended variable indices per mode, sorted: ``modes``, else ``{robot, agent_i}`` for every agent."""
        sets = self.modes if self.modes is not None else tuple((0, i) for i in range(1, len(self.agents) + 1))
        return tuple(tuple(sorted(m)) for m in sets)

    def to_factored(self) -> dict[str, Any]:
        """The same world as an ordinary factored spec (``docs/model-format.md``): a DBN with intra-slice arcs.

        ``robot`` moves by its per-action kernel; ``agent_i`` depends on its own cell and on ``robot'`` (the
        robot's *new* cell: an agent is captured when it ends near the robot after both moved, SPEC §6).  The
        task reward is the same expectation as ``capture_rewards``: one term per agent over ``(robot, agent_i)``
        and one penalty term over every variable (zero where every agent is captured, i.e. on terminal states).
        The CPTs are ``capture_dbn``'s, so ``compile_spec(spec.to_factored())`` and ``build_capture(spec)`` give
        the same model (tested, and both against a brute-force joint written from SPEC §6 in the tests).
        """
        check_capture(self)
        kern = capture_kernels(self)
        dbn = capture_dbn(self, kern)
        free, index = kern.free, kern.index
        nf, n_ag = len(free), len(self.agents)
        cells = [cell_name(c) for c in free]
        agents = list(dbn.names[1:])
        rob = kern.rob
        pen = rob @ kern.penalty  # [a, r]
        capt = np.zeros((len(MOVES), nf, nf + 1))
        capt[:, :, :nf] = rob @ kern.capture_prob
        live = np.ones((nf + 1,) * n_ag)
        live[(nf,) * n_ag] = 0.0  # every agent captured: terminal, no reward
        terms: list[dict[str, Any]] = []
        for a, act in enumerate(MOVES):
            for ag in agents:
                terms.append({"vars": ["robot", ag], "action": act, "table": self.capture_reward * capt[a]})
            if np.any(pen[a] != 0):
                terms.append({"vars": ["robot"] + agents, "action": act,
                              "table": pen[a].reshape((nf,) + (1,) * n_ag) * live[None]})
        names = ["robot"] + agents
        return {
            "kind": "factored", "name": self.name, "gamma": float(self.gamma),
            "variables": [{"name": "robot", "values": cells}]
            + [{"name": ag, "values": cells + [CAPTURED]} for ag in agents],
            "actions": list(MOVES),
            "transitions": {  # the CPTs of capture_dbn, parents in its axis order (current, then next slice)
                name: {"parents": [dbn.names[p] for p in f.cur_parents] + [f"{dbn.names[p]}'" for p in f.next_parents],
                       "cpt": {"default": f.tables[0]} if not f.action_dependent
                       else {act: f.tables[a] for a, act in enumerate(MOVES)}}
                for name, f in zip(dbn.names, dbn.factors, strict=True)},
            "terminal": {"any_of": [{ag: CAPTURED for ag in agents}]},
            "objectives": {"task": {"terms": terms}},
            "x0": [cells[index[(int(c[0]), int(c[1]))]] for c in (self.robot, *self.agents)],
            "sensing_costs": list(self.costs()),
            "modes": [{"name": f"f{k + 1}", "attended": [names[i] for i in m]} for k, m in enumerate(self.mode_sets())],
        }

PRESETS: dict[str, CaptureSpec] = {
    # From the authors' public experiment code (SPEC §6).
    "paper-4x4": CaptureSpec(rows=4, cols=4, walls=((1, 1), (1, 3)), penalty_cells=((2, 3),), robot=(1, 0),
                             agents=((3, 2), (0, 3)), p_intended=0.7, slip="lateral", gamma=0.85,
                             sensing_costs=(5.0, 5.0, 5.0), modes=((0, 1), (0, 2)), name="paper-4x4"),
}

# Defaults the CLI and the service use for the preset's query (SPEC §6).
PRESET_QUERIES: dict[str, dict[str, Any]] = {
    "paper-4x4": {"T": [1, 2, 3, 4], "weights": [0.7, 0.3]},
}

def cell_name(cell: Cell) -> str:
    return f"({cell[0]},{cell[1]})"

def check_capture(spec: CaptureSpec) -> None:
    """Semantic checks of a capture spec (cells on the grid and free, probabilities, indices), naming the field."""
    def bad(f: str, why: str) -> InvalidModelError:
        return InvalidModelError(f"/{f}", why)

    if spec.rows < 1 or spec.cols < 1:
        raise bad("rows", "grid needs at least one row and one column")
    inside = lambda c: 0 <= c[0] < spec.rows and 0 <= c[1] < spec.cols  # noqa: E731
    for name in ("walls", "penalty_cells"):
        for i, c in enumerate(getattr(spec, name)):
            if len(c) != 2 or not inside(c):
                raise bad(f"{name}/{i}", f"cell {c} is off the {spec.rows}x{spec.cols} grid")
    walls = set(map(tuple, spec.walls))
    for name, cells in (("robot", [spec.robot]), ("agents", list(spec.agents))):
        for i, c in enumerate(cells):
            where = name if name == "robot" else f"{name}/{i}"
            if len(c) != 2 or not inside(c):
                raise bad(where, f"cell {c} is off the grid")
            if tuple(c) in walls:
                raise bad(where, f"cell {c} is a wall")
    if not spec.agents:
        raise bad("agents", "at least one agent")
    for f in ("p_intended", "p_capture"):
        v = getattr(spec, f)
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise bad(f, f"must be a probability, got {v}")
    if spec.slip not in ("lateral", "diagonal"):
        raise bad("slip", f"must be 'lateral' or 'diagonal', got {spec.slip!r}")
    if not (math.isfinite(spec.epsilon) and spec.epsilon >= 0):
        raise bad("epsilon", "must be a finite distance >= 0")
    if not (0.0 < spec.gamma < 1.0):
        raise bad("gamma", f"must be in (0, 1), got {spec.gamma}")
    for f in ("capture_reward", "penalty"):
        if not math.isfinite(getattr(spec, f)):
            raise bad(f, "must be finite")
    n_vars = 1 + len(spec.agents)
    if spec.sensing_costs is not None:
        if len(spec.sensing_costs) != n_vars:
            raise bad("sensing_costs", f"one cost per variable ({n_vars}), got {len(spec.sensing_costs)}")
        if any(not math.isfinite(c) or c < 0 for c in spec.sensing_costs):
            raise bad("sensing_costs", "costs must be finite and >= 0")
    if spec.modes is not None:
        for k, m in enumerate(spec.modes):
            if not m or any(not 0 <= i < n_vars for i in m) or len(set(m)) != len(m):
                raise bad(f"modes/{k}", f"attended variables must be distinct indices in 0..{n_vars - 1}")

@dataclass(frozen=True, eq=False)
class CaptureKernels:
    """The small per-cell kernels the capture world's CPTs (``capture_dbn``) and rewards are built from.

    ``rob[a, r, r']`` robot outcomes per action; ``K[r', v, v']`` an agent's next value given the robot's new
    cell (``v = n_cells`` is ``captured``, absorbing); ``capture_prob[r', v]`` the probability that an agent at
    ``v`` is captured on a step that ends with the robot at ``r'``; ``penalty[r']`` the penalty of a robot cell.
    """

    free: tuple[Cell, ...]
    index: dict[Cell, int]
    rob: np.ndarray
    K: np.ndarray
    capture_prob: np.ndarray
    penalty: np.ndarray


def capture_kernels(spec: CaptureSpec) -> CaptureKernels:
    """Small per-cell kernels: robot outcomes per action, agent outcomes given the robot's new cell."""
    walls = set(map(tuple, spec.walls))
    free = [(r, c) for r in range(spec.rows) for c in range(spec.cols) if (r, c) not in walls]
    index = {c: i for i, c in enumerate(free)}
    nf = len(free)

    def step(i: int, d: tuple[int, int]) -> int:
        r, c = free[i]
        nxt = (r + d[0], c + d[1])
        return index.get(nxt, i)  # a wall or off-grid leaves the mover in place

    # Robot kernel per action: dense nf x nf (nf is at most a few hundred).
    rob = np.zeros((len(MOVES), nf, nf))
    q = (1.0 - spec.p_intended) / 2.0
    for a, (dr, dc) in enumerate(MOVES.values()):
        perps = [(dc, dr), (-dc, -dr)]  # the two directions perpendicular to d
        for i in range(nf):
            rob[a, i, step(i, (dr, dc))] += spec.p_intended
            for pr, pc in perps:
                if spec.slip == "lateral":
                    j = step(i, (pr, pc))
                else:  # diagonal: the neighbour of the intended cell, blocked -> stay
                    r, c = free[i]
                    j = index.get((r + dr + pr, c + dc + pc), i)
                rob[a, i, j] += q
    # Agent random walk: each direction 1/4, blocked stays.
    walk = np.zeros((nf, nf))
    for i in range(nf):
        for d in MOVES.values():
            walk[i, step(i, d)] += 0.25
    coords = np.array(free, dtype=float)
    dist = np.sqrt(((coords[:, None, :] - coords[None, :, :]) ** 2).sum(-1))
    close = (dist <= spec.epsilon + 1e-12).astype(float)  # close[r', a']
    pcap = spec.p_capture * close
    # Agent kernel given robot's new cell r': K[r', a, a''] over a, a'' in 0..nf (nf = captured).
    na = nf + 1
    K = np.zeros((nf, na, na))
    K[:, :nf, :nf] = walk[None, :, :] * (1.0 - pcap)[:, None, :]
    K[:, :nf, nf] = (walk[None, :, :] * pcap[:, None, :]).sum(-1)
    K[:, nf, nf] = 1.0
    capture_prob = K[:, :nf, nf]  # [r', a]: P(agent at a is captured on this step | robot ends at r')
    penalty = np.zeros(nf)
    for cell in spec.penalty_cells:
        key = (int(cell[0]), int(cell[1]))
        if key in index:
            penalty[index[key]] = spec.penalty
    return CaptureKernels(tuple(free), index, rob, K, capture_prob, penalty)

def capture_rewards(kern: CaptureKernels, spec: CaptureSpec, chunk_states: int = 1 << 18
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Expected task reward ``R[a, x]`` (0 on terminal states) and the terminal mask, vectorised."""
    nf, n_ag = len(kern.free), len(spec.agents)
    shape = (nf,) + (nf + 1,) * n_ag
    n = int(np.prod(shape, dtype=np.int64))
    rob = kern.rob  # (A, r, r')
    pen = rob @ kern.penalty  # (A, r): expected penalty of the robot's new cell
    # capt[a, r, v]: P(agent at v captured on this step | robot at r takes a); 0 for v = captured.
    capt = np.zeros((rob.shape[0], nf, nf + 1))
    capt[:, :, :nf] = rob @ kern.capture_prob
    R = np.zeros((len(MOVES), n))
    terminal = np.zeros(n, dtype=bool)
    for lo in range(0, n, chunk_states):
        hi = min(n, lo + chunk_states)
        comp = np.unravel_index(np.arange(lo, hi, dtype=np.int64), shape)
        term = np.all([c == nf for c in comp[1:]], axis=0)
        terminal[lo:hi] = term
        for a in range(len(MOVES)):
            rew = pen[a, comp[0]].copy()
            for i in range(n_ag):
                rew += spec.capture_reward * capt[a, comp[0], comp[1 + i]]
            R[a, lo:hi] = np.where(term, 0.0, rew)
    return R, terminal


def capture_dbn(spec: CaptureSpec, kern: CaptureKernels | None = None) -> DBN:
    """The capture world's two-slice DBN (SPEC §6): the one place its CPTs are written.

    ``robot`` (current parent ``robot``) moves by ``rob[a]``, per action; ``agent_i`` (current parent ``agent_i``,
    next-slice parent ``robot'``) by ``K[r'][v, v']``, the same table for every action (one shared array, so the
    operator knows it does not depend on the action).  ``captured`` is absorbing in ``K``.
    """
    kern = capture_kernels(spec) if kern is None else kern
    nf, n_ag = len(kern.free), len(spec.agents)
    robot = Factor((0,), (), tuple(kern.rob[a] for a in range(len(MOVES))))
    agent_cpt = np.ascontiguousarray(kern.K.transpose(1, 0, 2))  # axes: agent_i, robot', next agent_i
    agents = tuple(Factor((1 + i,), (0,), (agent_cpt,) * len(MOVES)) for i in range(n_ag))
    return DBN((nf,) + (nf + 1,) * n_ag, len(MOVES), (robot, *agents),
               ("robot",) + tuple(f"agent{i + 1}" for i in range(n_ag)))


TRANSITIONS = ("auto", "factored", "joint")


def build_capture(spec: CaptureSpec, transitions: str = "auto", chunk_states: int = 1 << 18,
                  max_joint_entries: int = JOINT_MAX_ENTRIES) -> CompiledMDP:
    """Compile a capture gridworld (SPEC §6) as the DBN ``capture_dbn(spec)``.

    Parameters
    ----------
    spec
        Grid, walls, penalty cells, start cells and dynamics.
    transitions
        ``"auto"`` (the default): the operator every compiled DBN gets, ``solver.model.dbn.dbn_transitions`` (joint CSR
        matrices when a product with them is estimated cheaper, e.g. small grids; otherwise the matrix-free
        ``DBNTransitions``); ``"factored"``: the matrix-free ``DBNTransitions`` whatever the size (it builds the
        joint matrices only when a step asks for them: the LP, exports); ``"joint"``: the joint CSR matrices
        (``JointTransitions``), built now.  Anything else is an ``InvalidModelError`` at ``/transitions``.
    chunk_states
        States per chunk of the vectorised reward computation (bounds its temporary memory).
    max_joint_entries
        Most joint entries the operator may ever build (``ModelTooLargeError`` beyond; the compiler passes
        ``Limits.max_transitions``).

    Returns
    -------
    CompiledMDP
        Variables ``robot, agent1..agentN``; actions ``N, E, S, W``; one objective ``task``;
        terminal = every agent captured.
    """
    check_capture(spec)
    if transitions not in TRANSITIONS:
        raise InvalidModelError("/transitions", f"must be 'auto', 'factored' or 'joint', got {transitions!r}")
    kern = capture_kernels(spec)
    dbn = capture_dbn(spec, kern)
    shape, n, n_ag = dbn.shape, dbn.n_states, len(spec.agents)
    R, terminal = capture_rewards(kern, spec, chunk_states)
    trans: TransitionOperator
    if transitions == "auto":
        trans = dbn_transitions(dbn, terminal, max_joint_entries)
    else:
        op = DBNTransitions(dbn, terminal, max_joint_entries=max_joint_entries)
        trans = JointTransitions(shape, op.joint(), structure=dbn) if transitions == "joint" else op
    mu0 = np.zeros(n)
    index = kern.index
    x0 = [index[(spec.robot[0], spec.robot[1])]] + [index[(c[0], c[1])] for c in spec.agents]
    mu0[int(np.ravel_multi_index(x0, shape))] = 1.0
    costs = np.array(spec.costs(), dtype=float)
    modes = tuple(AttentionMode(name=f"f{k + 1}", attended=m) for k, m in enumerate(spec.mode_sets()))
    cells = tuple(cell_name(c) for c in kern.free)
    return CompiledMDP(
        variables=dbn.names, domains=(cells,) + (cells + (CAPTURED,),) * n_ag, actions=tuple(MOVES),
        transitions=trans, R=R[None], objectives=("task",), mu0=mu0, terminal=terminal, gamma=float(spec.gamma),
        sensing_costs=costs, modes=modes, task=0, name=spec.name, kind="capture",
    )


def capture_transition_count(cs: CaptureSpec) -> int:
    """Exact number of stored transitions of ``build_capture(cs)``'s joint matrices, without building them or
    allocating anything state-sized (the compiler's limit check; equals ``DBNTransitions.nnz``, tested)."""
    return kernel_transition_count(capture_kernels(cs), len(cs.agents))


def kernel_transition_count(kern: CaptureKernels, n_agents: int) -> int:
    """Stored joint transitions of a capture world, from its small per-cell kernels only.

    Successors of ``(r, v_1..v_m)`` under action ``a``: for each robot outcome ``r'``, the product over agents
    of the support of agent ``i``'s kernel given ``r'``; summed over all states this factorises per ``r'``.
    Terminal states (every agent captured) keep only their self-loop.
    """
    rob_support = kern.rob > 0                       # [a, r, r']
    agent_support = (kern.K > 0).sum(axis=(1, 2))    # [r']: sum over v of |support K[r', v]|
    per_r2 = [int(x) ** n_agents for x in agent_support]  # Python ints: no overflow
    total = 0
    for a in range(len(MOVES)):
        reached = rob_support[a].sum(axis=0)            # [r']: robot cells r with r' among their outcomes
        total += sum(int(reached[j]) * per_r2[j] for j in range(len(per_r2)))
        total -= int((rob_support[a].sum(axis=1) - 1).sum())  # terminal rows: |outcomes| counted, 1 stored
    return total


def capture_state_count(spec: CaptureSpec) -> int:
    nf = spec.rows * spec.cols - len(set(map(tuple, spec.walls)))
    return nf * (nf + 1) ** len(spec.agents)
