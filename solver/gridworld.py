"""The capture gridworld of SPEC §6 (the paper's experiment), generated without a Python loop over states.

The joint transition factorises given the robot's new cell ``r'``: the robot moves by a small per-action kernel,
and each agent's next value (a cell or ``captured``) depends only on its own value and ``r'``.  The generator
builds those small kernels, then expands them over all states in chunks, writing CSR rows directly (successors are
distinct by construction, so no duplicate merging or sorting of a COO list is needed).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from .compiled import AttentionMode, CompiledMDP
from .errors import InvalidModelError
from .transitions import DescribeState, Disaggregation, JointTransitions, RowSampler, TransitionOperator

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
        ``compile_spec(spec.to_factored())`` and ``build_capture(spec)`` give the same model (tested).
        """
        check_capture(self)
        kern = capture_kernels(self)
        free, index = kern.free, kern.index
        nf, n_ag = len(free), len(self.agents)
        cells = [cell_name(c) for c in free]
        agents = [f"agent{i + 1}" for i in range(n_ag)]
        K = kern.K  # [r', v, v'']
        agent_cpt = np.ascontiguousarray(K.transpose(1, 0, 2))  # axes: agent_i, robot', next agent_i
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
            "transitions": {"robot": {"parents": ["robot"], "cpt": {act: rob[a] for a, act in enumerate(MOVES)}},
                            **{ag: {"parents": [ag, "robot'"], "cpt": {"default": agent_cpt}} for ag in agents}},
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
    """The small per-cell kernels every capture-world operator is built from.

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

def _padded(kernel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a (..., n) kernel as padded outcome lists: (next index, probability), width = max row support."""
    nz = kernel > 0
    width = max(1, int(nz.sum(-1).max()))
    order = np.argsort(~nz, axis=-1, kind="stable")[..., :width]
    prob = np.take_along_axis(kernel, order, -1)
    return order.astype(np.int64), prob

def capture_P(kern: CaptureKernels, n_agents: int, action: int, selfloop_when_all_captured: float = 1.0,
              chunk_states: int = 1 << 18) -> sp.csr_matrix:
    """Joint CSR transition matrix of one action over ``(robot, agent_1..agent_n)`` built from the kernels.

    Rows whose agents are all captured become ``(1 - w) * move + w * self-loop`` with
    ``w = selfloop_when_all_captured``: ``w = 1`` is the real model's terminal self-loop; ``w = 1 / |U|`` is the
    uniform aggregation over ``|U|`` unattended combinations of which one is terminal (``M_k``, SPEC §3).
    """
    rn, rp = _padded(kern.rob)  # [a, r, j]
    kn, kp = _padded(kern.K)  # [r', v, m]
    nf = len(kern.free)
    shape = (nf,) + (nf + 1,) * n_agents
    n = int(np.prod(shape, dtype=np.int64))
    idx_dtype = np.int32 if n < 2**31 - 1 else np.int64
    J, M = rn.shape[-1], kn.shape[-1]
    strides = np.array([int(np.prod(shape[i + 1:], dtype=np.int64)) for i in range(len(shape))], dtype=np.int64)
    indptr = np.zeros(n + 1, dtype=np.int64)
    cols_parts: list[np.ndarray] = []
    vals_parts: list[np.ndarray] = []
    for lo in range(0, n, chunk_states):
        hi = min(n, lo + chunk_states)
        comp = np.stack(np.unravel_index(np.arange(lo, hi, dtype=np.int64), shape), axis=1)
        r2 = rn[action, comp[:, 0]]  # (c, J) robot's new cell
        prob = rp[action, comp[:, 0]]
        col = r2 * strides[0]
        for i in range(n_agents):
            v = comp[:, 1 + i]
            expand = (hi - lo, J) + (1,) * i + (M,)  # agent i's outcomes depend on r' (axis 1) only
            col = col[..., None] + kn[r2, v[:, None]].reshape(expand) * strides[1 + i]
            prob = prob[..., None] * kp[r2, v[:, None]].reshape(expand)
        col = col.reshape(hi - lo, -1)
        prob = prob.reshape(hi - lo, -1)
        keep = prob > 0
        indptr[lo + 1:hi + 1] = keep.sum(1)
        cols_parts.append(col[keep].astype(idx_dtype))
        vals_parts.append(prob[keep])
    np.cumsum(indptr, out=indptr)
    # indptr counts stored entries, which can pass 2**31 before the state count does.
    ptr_dtype = idx_dtype if indptr[-1] < 2**31 - 1 else np.int64
    P = sp.csr_matrix((np.concatenate(vals_parts), np.concatenate(cols_parts).astype(ptr_dtype),
                       indptr.astype(ptr_dtype)), shape=(n, n))
    w = float(selfloop_when_all_captured)
    if w > 0:
        allcap = np.ravel_multi_index([np.arange(nf)] + [np.full(nf, nf)] * n_agents, shape)
        scale = np.ones(n)
        scale[allcap] = 1.0 - w
        loops = sp.csr_matrix((np.full(nf, w), (allcap, allcap)), shape=(n, n))
        P = (sp.diags(scale) @ P + loops).tocsr()
        P.eliminate_zeros()
    P.sort_indices()
    return P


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


def build_capture(spec: CaptureSpec, transitions: str = "auto", chunk_states: int = 1 << 18) -> CompiledMDP:
    """Compile a capture gridworld (SPEC §6).

    Parameters
    ----------
    spec
        Grid, walls, penalty cells, start cells and dynamics.
    transitions
        ``"factored"`` (or ``"auto"``, the default): the product structure (``CaptureFactors``), which applies
        ``P`` without the joint matrices and builds them only when a step asks for them (the LP, exports);
        ``"joint"``: the joint CSR matrices (``JointTransitions``), built now.
    chunk_states
        States expanded per chunk; bounds the temporary memory of building the joint matrices.

    Returns
    -------
    CompiledMDP
        Variables ``robot, agent1..agentN``; actions ``N, E, S, W``; one objective ``task``;
        terminal = every agent captured.
    """
    check_capture(spec)
    if transitions not in ("auto", "joint", "factored"):
        raise InvalidModelError("/transitions", f"must be 'auto', 'joint' or 'factored', got {transitions!r}")
    kern = capture_kernels(spec)
    free, index = kern.free, kern.index
    nf, na, n_ag = len(free), len(free) + 1, len(spec.agents)
    shape = (nf,) + (na,) * n_ag
    n = int(np.prod(shape, dtype=np.int64))
    R, terminal = capture_rewards(kern, spec, chunk_states)
    factors = CaptureFactors(kern, n_ag, terminal, chunk_states)
    trans: TransitionOperator = factors
    if transitions == "joint":
        trans = JointTransitions(shape, factors.joint())
    mu0 = np.zeros(n)
    x0 = [index[(spec.robot[0], spec.robot[1])]] + [index[(c[0], c[1])] for c in spec.agents]
    mu0[int(np.ravel_multi_index(x0, shape))] = 1.0
    costs = np.array(spec.costs(), dtype=float)
    modes = tuple(AttentionMode(name=f"f{k + 1}", attended=m) for k, m in enumerate(spec.mode_sets()))
    cells = tuple(cell_name(c) for c in free)
    return CompiledMDP(
        variables=("robot",) + tuple(f"agent{i + 1}" for i in range(n_ag)),
        domains=(cells,) + (cells + (CAPTURED,),) * n_ag,
        actions=tuple(MOVES),
        transitions=trans, R=R[None], objectives=("task",), mu0=mu0, terminal=terminal, gamma=float(spec.gamma),
        sensing_costs=costs, modes=modes, task=0, name=spec.name, kind="capture",
    )


# ------------------------------------------------------------------------------- product-structure operator
@dataclass(frozen=True, eq=False)
class CaptureFactors:
    """The capture world's transitions as a product structure (a ``TransitionOperator``).

    ``P(x' | x, a) = rob[a][r, r'] * prod_i K[r'][v_i, v_i']`` for non-terminal ``x = (r, v_1..v_n)``;
    terminal states (every agent captured) are self-loops.  ``BK`` is ``blockdiag_r'(K[r'])`` over pairs
    ``(r', v)``, so applying ``K[r']`` along one agent axis of ``V[r', ...]`` is one sparse product: a product
    costs about ``(6 n_agents + 3 |A|) |X|`` flops against ``~3 * 5^n_agents`` stored entries a state for the joint
    CSR (measured 6x faster per product on 2e5 states).
    """

    kernels: CaptureKernels
    n_agents: int
    terminal: np.ndarray  # (S,) bool
    chunk_states: int = 1 << 18

    @property
    def n_cells(self) -> int:
        return len(self.kernels.free)

    @property
    def n_values(self) -> int:
        return self.n_cells + 1  # free cells + captured

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.n_cells,) + (self.n_values,) * self.n_agents

    @property
    def n_states(self) -> int:
        return self.n_cells * self.n_values ** self.n_agents

    @property
    def n_actions(self) -> int:
        return len(MOVES)

    @property
    def work_per_sweep(self) -> float:
        return float((6 * self.n_agents + 3 * self.n_actions) * self.n_states)

    @cached_property
    def rob(self) -> tuple[sp.csr_matrix, ...]:
        return tuple(sp.csr_matrix(self.kernels.rob[a]) for a in range(self.n_actions))

    @cached_property
    def BK(self) -> sp.csr_matrix:
        return sp.block_diag([sp.csr_matrix(self.kernels.K[r]) for r in range(self.n_cells)], format="csr")

    @cached_property
    def BKT(self) -> sp.csr_matrix:
        return self.BK.T.tocsr()

    def _agents(self, V: np.ndarray, BK: sp.csr_matrix) -> np.ndarray:
        """Apply ``BK`` along every agent axis of ``V`` shaped ``(S, c)``."""
        nf, nv, n = self.n_cells, self.n_values, self.n_agents
        c = V.shape[1]
        X = V.reshape((nf,) + (nv,) * n + (c,))
        for i in range(1, n + 1):
            Y = np.moveaxis(X, i, 1)  # (nf, nv_i, other agents..., c)
            shp = Y.shape
            Y = BK @ np.ascontiguousarray(Y).reshape(nf * nv, -1)
            X = np.moveaxis(Y.reshape(shp), 1, i)
        return np.ascontiguousarray(X).reshape(-1, c)

    def apply_actions(self, V: np.ndarray) -> np.ndarray:
        cols = V.reshape(self.n_states, -1)
        W = self._agents(cols, self.BK).reshape(self.n_cells, -1)
        out = np.stack([(Ra @ W).reshape(self.n_states, -1) for Ra in self.rob])
        out[:, self.terminal] = cols[self.terminal][None]
        return out.reshape((self.n_actions,) + V.shape)

    def chain(self, action_of_state: np.ndarray) -> CaptureChain:
        return CaptureChain(self, np.asarray(action_of_state, dtype=np.int64))

    @cached_property
    def _samplers(self) -> tuple[list[RowSampler], RowSampler]:
        return [RowSampler(r) for r in self.rob], RowSampler(self.BK)

    def sample(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Robot first (its kernel per action), then each agent given the robot's new cell (SPEC §6)."""
        rob, agent = self._samplers
        comps = np.unravel_index(states, self.shape)
        r = comps[0].astype(np.int64)
        r2 = np.empty_like(r)
        u = rng.random(states.size)
        for act, smp in enumerate(rob):
            sel = actions == act
            if sel.any():
                r2[sel] = smp.sample(r[sel], u[sel])
        new = [r2]
        nv = self.n_values
        for i in range(self.n_agents):
            v = comps[1 + i].astype(np.int64)
            new.append(agent.sample(r2 * nv + v, rng.random(states.size)) % nv)
        out = np.ravel_multi_index(tuple(new), self.shape).astype(np.int64)
        term = self.terminal[states]
        out[term] = states[term]
        return out

    def aggregate(self, attended: tuple[int, ...], weights: Disaggregation | None) -> tuple[sp.csr_matrix, ...]:
        """``Agg_k P Proj_k`` from the kernels when the mode attends the robot (uniform weights).

        Then unattended agents do not influence the attended variables' next values, so ``P_k`` is the capture
        dynamics of the attended agents alone — except on rows whose attended agents are all captured: of the
        ``|U|`` equally weighted unattended combinations exactly one is terminal (a self-loop), so those rows are
        ``(1 - 1/|U|) move + 1/|U| self-loop``.  Other modes and weights take the generic product on the joint
        matrices.  Tested equal to the sparse product.
        """
        if weights is not None or 0 not in attended:
            return JointTransitions(self.shape, self.joint()).aggregate(attended, weights)
        j = len(attended) - 1
        w = 1.0 / float(self.n_values) ** (self.n_agents - j)
        return tuple(capture_P(self.kernels, j, a, w, self.chunk_states) for a in range(self.n_actions))

    @cached_property
    def nnz(self) -> int:
        """Stored joint transitions, counted from the kernels (what ``joint()`` would hold)."""
        return kernel_transition_count(self.kernels, self.n_agents)

    @cached_property
    def _joint(self) -> tuple[sp.csr_matrix, ...]:
        return tuple(capture_P(self.kernels, self.n_agents, a, 1.0, self.chunk_states) for a in range(self.n_actions))

    def joint(self) -> tuple[sp.csr_matrix, ...]:
        return self._joint

    def validate(self, describe: DescribeState, actions: tuple[str, ...], terminal: np.ndarray) -> None:
        """Row-stochastic with terminal self-loops by construction (the kernels' rows sum to 1; tested)."""


class CaptureChain:
    """``P_pi`` of a deterministic policy on a capture world: ``P_pi = R_pi @ A``.

    ``A`` moves the agents given the robot's new cell (block-diagonal over ``r'``, applied by ``BK`` along each
    agent axis); ``R_pi`` (CSR, at most 3 entries a row) moves the robot by the action each state takes, keeping
    the agents' values.  Terminal rows need no special case: ``R_pi`` has a self-loop there and ``A`` is the
    identity on states whose agents are all captured (``captured`` is absorbing in ``K``).  Measured on the
    2e5-state model, this replaced per-action products with masked selection that cost 3x the products.
    """

    def __init__(self, factors: CaptureFactors, action: np.ndarray, transpose: bool = False,
                 robot_matrix: sp.csr_matrix | None = None) -> None:
        self.factors = factors
        self.action = action
        self.transpose = transpose
        self._R = robot_matrix if robot_matrix is not None else self._robot_matrix()

    @property
    def shape(self) -> tuple[int, int]:
        n = self.factors.n_states
        return (n, n)

    @property
    def T(self) -> CaptureChain:
        return CaptureChain(self.factors, self.action, not self.transpose, self._R)

    def _robot_matrix(self) -> sp.csr_matrix:
        f = self.factors
        S, nf = f.n_states, f.n_cells
        inner = S // nf
        x = np.arange(S, dtype=np.int64)
        r = x // inner
        width = max(int(np.diff(Ra.indptr).max()) for Ra in f.rob)
        # padded robot outcomes per (action, cell)
        nxt = np.zeros((f.n_actions, nf, width), dtype=np.int64)
        prob = np.zeros((f.n_actions, nf, width))
        for a, Ra in enumerate(f.rob):
            counts = np.diff(Ra.indptr)
            slot = np.arange(Ra.nnz) - np.repeat(Ra.indptr[:-1], counts)
            rows = np.repeat(np.arange(nf), counts)
            nxt[a, rows, slot] = Ra.indices
            prob[a, rows, slot] = Ra.data
        act = self.action
        cols = nxt[act, r] * inner + (x % inner)[:, None]
        vals = prob[act, r]
        term = f.terminal
        cols[term] = x[term, None]
        vals[term] = 0.0
        vals[term, 0] = 1.0
        M = sp.csr_matrix((vals.ravel(), cols.ravel(), np.arange(0, S * width + 1, width)), shape=(S, S))
        M.eliminate_zeros()
        return M

    @cached_property
    def _RT(self) -> sp.csr_matrix:
        return self._R.T.tocsr()

    def __matmul__(self, V: np.ndarray) -> np.ndarray:
        f = self.factors
        cols = np.asarray(V, dtype=float).reshape(f.n_states, -1)
        if cols.shape[1] > 1:  # column by column: measured 3x faster than one block through the axis moves
            return np.column_stack([self @ cols[:, j] for j in range(cols.shape[1])]).reshape(V.shape)
        if not self.transpose:
            out = self._R @ f._agents(cols, f.BK)
        else:
            out = f._agents(self._RT @ cols, f.BKT)
        return out.reshape(V.shape)


def capture_transition_count(cs: CaptureSpec) -> int:
    """Exact number of stored transitions of ``build_capture(cs)``'s joint matrices, without building them."""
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
