"""Random small factored models for property tests (hypothesis draws the seed)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from solver import AttentionMode, CompiledMDP
from solver.attention.abstraction import SubPolicy, attentional_mdp
from solver.attention.options import OptionModel, option_model
from solver.model.dbn import DBN, Factor
from solver.model.transitions import JointTransitions
from tests.oracles.reference import SemiMDP, semi_mdp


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


def random_options(seed: int, T: int, convention: str, null: bool = True
                   ) -> tuple[CompiledMDP, OptionModel, SemiMDP, np.random.Generator]:
    """A random factored model (``random_factored_model`` of the seed), random sub-policies of its modes (and of
    the null mode), the library's ``M_T`` of them and the reference's (``tests.oracles.reference.semi_mdp``), and
    the generator for more draws."""
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng)
    subs, modes = [], []
    for k in list(range(len(model.modes))) + ([-1] if null else []):
        ab = attentional_mdp(model, k)
        act_y = rng.integers(model.n_actions, size=ab.n_states)
        sub = SubPolicy(ab, act_y, np.zeros(ab.n_states), 0.0)
        subs.append(sub)
        modes.append((ab.name, ab.attended, sub.action_of_x))
    return model, option_model(model, subs, T, convention), semi_mdp(model, modes, T, convention), rng


# ---------------------------------------------------------------------------- structured random DBNs
STRUCTURES = ("ring", "grid", "dag")
SHARING = ("independent", "mixed", "ippc")


@dataclass(frozen=True, eq=False)
class RandomDBN:
    """A random two-slice DBN written as plain arrays (what the brute-force references read), and its ``DBN``.

    ``tables[i][a]`` has axes ``(cur[i]..., nxt[i]..., own next value)`` (the order ``Factor`` uses); actions
    that share a table may share the array object.  ``functions[i]`` is ``None`` or, for a deterministic variable,
    one integer next-value table per action (over the same parent axes), built into the ``DBN`` with
    ``Factor.from_function`` when ``use_from_function`` is set.  ``terminal`` is a mask over the flat states
    (``X_0`` most significant), ``description`` a one-line summary for failure messages.
    """

    shape: tuple[int, ...]
    n_actions: int
    cur: tuple[tuple[int, ...], ...]
    nxt: tuple[tuple[int, ...], ...]
    tables: tuple[tuple[np.ndarray, ...], ...]
    functions: tuple[tuple[np.ndarray, ...] | None, ...]
    terminal: np.ndarray
    use_from_function: bool
    description: str

    @property
    def n_vars(self) -> int:
        return len(self.shape)

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def dbn(self) -> DBN:
        factors = []
        for i in range(self.n_vars):
            fn = self.functions[i]
            if fn is not None and self.use_from_function:
                factors.append(Factor.from_function(self.cur[i], self.nxt[i], fn, self.shape[i]))
            else:
                factors.append(Factor(self.cur[i], self.nxt[i], self.tables[i]))
        return DBN(self.shape, self.n_actions, tuple(factors))


def _grid_parents(n: int, rng: np.random.Generator) -> list[list[int]]:
    """Each cell of a rows x cols torus (rows * cols = n) depends on itself and its von Neumann or Moore
    neighbours (deduplicated: on a 2-wide torus both neighbours along an axis are the same cell)."""
    splits = [(r, n // r) for r in range(1, n + 1) if n % r == 0]
    rows, cols = splits[int(rng.integers(len(splits)))]
    moore = bool(rng.random() < 0.5)
    steps = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if moore or abs(dr) + abs(dc) <= 1]
    out = []
    for r in range(rows):
        for c in range(cols):
            ps = dict.fromkeys(((r + dr) % rows) * cols + (c + dc) % cols for dr, dc in steps)
            out.append(list(ps))
    return out


def _random_table(rng: np.random.Generator, tshape: tuple[int, ...], kind: str) -> np.ndarray:
    d = tshape[-1]
    if kind == "dense":
        t = rng.random(tshape) + 0.05
    else:  # sparse: about half the entries zero, at least one non-zero per row
        t = rng.random(tshape) * (rng.random(tshape) < 0.5)
        keep = rng.integers(0, d, size=tshape[:-1])
        np.put_along_axis(t, keep[..., None], 0.1 + rng.random(tshape[:-1] + (1,)), axis=-1)
    return t / t.sum(axis=-1, keepdims=True)


def structured_dbn(rng: np.random.Generator, *, structure: str, shape: tuple[int, ...], n_actions: int,
                   sharing: str = "mixed", intra: bool = False, orphan: bool = False, rootless: bool = False,
                   p_deterministic: float = 0.25, p_sparse: float = 0.35, terminal: str = "none",
                   shuffle_parents: bool = True) -> RandomDBN:
    """A random DBN of a given shape.

    structure
        ``"ring"`` (``X_i`` depends on ``X_i`` and ``X_{i+1 mod n}``), ``"grid"`` (a torus neighbourhood,
        ``_grid_parents``) or ``"dag"`` (0-3 random current-slice parents and 0-2 intra-slice arcs along a random
        permutation).
    sharing
        ``"independent"``: every action draws its own tables; ``"mixed"``: per variable, one array object shared
        by every action, equal copies, or one table per action; ``"ippc"``: every table shared (objects or equal
        copies) except for one or two target variables that action ``a >= 1`` sets deterministically (as
        SysAdmin's ``reboot(c)`` or Game of Life's ``set(cell)``); action 0 is the no-op.
    intra
        Also add intra-slice arcs (``X_j'`` parent of ``X_i'`` for ``j`` before ``i`` in a random order).
    orphan, rootless
        Make one variable that no factor reads (either slice, its own included), and one with no parents at all.
    terminal
        ``"none"``, ``"random"`` (about 20% of the states) or ``"var"`` (every state with ``X_0`` at its last value).
    """
    n = len(shape)
    if structure == "ring":
        cur = [[i, (i + 1) % n] if n > 1 else [i] for i in range(n)]
    elif structure == "grid":
        cur = _grid_parents(n, rng)
    elif structure == "dag":
        cur = [[int(p) for p in rng.permutation(n)[: int(rng.integers(0, min(n, 3) + 1))]] for _ in range(n)]
    else:
        raise ValueError(structure)
    nxt: list[list[int]] = [[] for _ in range(n)]
    if intra or structure == "dag":
        perm = [int(v) for v in rng.permutation(n)]
        for r, i in enumerate(perm):
            earlier = perm[:r]
            k = int(rng.integers(0, min(len(earlier), 2) + 1))
            nxt[i] = [int(p) for p in rng.permutation(earlier)[:k]] if earlier else []
    notes = []
    if orphan:
        j = int(rng.integers(n))
        cur = [[p for p in ps if p != j] for ps in cur]
        nxt = [[p for p in ps if p != j] for ps in nxt]
        notes.append(f"orphan X{j}")
    if rootless:
        j = int(rng.integers(n))
        cur[j], nxt[j] = [], []
        notes.append(f"rootless X{j}")
    if shuffle_parents:
        cur = [[int(p) for p in rng.permutation(ps)] if ps else [] for ps in cur]
    A = n_actions
    targets: list[int] = []
    if sharing == "ippc" and A > 1:
        targets = [int(t) for t in rng.permutation(n)[: int(rng.integers(1, min(2, n) + 1))]]
        target_of_action = [None] + [targets[(a - 1) % len(targets)] for a in range(1, A)]
        notes.append(f"set-actions on {targets}")
    tables: list[tuple[np.ndarray, ...]] = []
    functions: list[tuple[np.ndarray, ...] | None] = []
    kinds = []
    for i in range(n):
        pshape = tuple(shape[p] for p in cur[i] + nxt[i])
        tshape = pshape + (shape[i],)
        u = rng.random()
        kind = "det" if u < p_deterministic else "sparse" if u < p_deterministic + p_sparse else "dense"
        kinds.append(kind)
        if sharing == "independent" or (sharing == "mixed" and rng.random() < 1 / 3):
            share = "per-action"
        elif sharing == "mixed" and rng.random() < 0.5:
            share = "copies"
        elif sharing == "ippc":
            share = "object" if rng.random() < 0.5 else "copies"
        else:
            share = "object"
        n_draw = A if share == "per-action" else 1
        if kind == "det":
            fns = [rng.integers(0, shape[i], size=pshape) for _ in range(n_draw)]
            tabs = [np.eye(shape[i])[f] for f in fns]
        else:
            fns = None
            tabs = [_random_table(rng, tshape, kind) for _ in range(n_draw)]
        if share == "object":
            tabs, fns = tabs * A, (fns * A if fns is not None else None)
        elif share == "copies":
            tabs = [tabs[0]] + [tabs[0].copy() for _ in range(A - 1)]
            fns = [fns[0]] + [fns[0].copy() for _ in range(A - 1)] if fns is not None else None
        if i in targets:  # action a sets X_i to value (a mod d) whatever the parents; other actions keep the default
            base_t, base_f = tabs[0], (fns[0] if fns is not None else None)
            tabs, fl = [], []
            for a in range(A):
                if target_of_action[a] == i:
                    f = np.full(pshape, a % shape[i], dtype=np.int64)
                    tabs.append(np.eye(shape[i])[f])
                    fl.append(f)
                else:
                    tabs.append(base_t)
                    fl.append(base_f if base_f is not None else np.zeros(pshape, dtype=np.int64))
            fns = fl if base_f is not None else None
        tables.append(tuple(tabs))
        functions.append(tuple(fns) if fns is not None else None)
    S = int(np.prod(shape, dtype=np.int64))
    if terminal == "random":
        term = rng.random(S) < 0.2
    elif terminal == "var":
        term = (np.unravel_index(np.arange(S), shape)[0] == shape[0] - 1) if shape[0] > 1 else np.zeros(S, bool)
    else:
        term = np.zeros(S, dtype=bool)
    desc = (f"{structure} shape={shape} A={A} sharing={sharing} intra={intra} cur={cur} nxt={nxt} "
            f"kinds={kinds} terminal={terminal}({int(term.sum())})" + (f" {' '.join(notes)}" if notes else ""))
    return RandomDBN(tuple(shape), A, tuple(tuple(c) for c in cur), tuple(tuple(c) for c in nxt), tuple(tables),
                     tuple(functions), term, bool(rng.random() < 0.5), desc)


# ---------------------------------------------------------------------------- random factored specs
def random_factored_spec(seed: int) -> dict:
    """A random factored spec: 3-5 variables of 2-3 values, 2-3 actions, random current and next-slice parents
    (acyclic: a next-slice parent has a smaller index), action-dependent CPTs, reward terms over 0-2 variables,
    a terminal set (``any_of`` of one or two partial assignments, some seeds none) and 2-3 random modes."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 6))
    dims = [int(d) for d in rng.integers(2, 4, size=n)]
    names = [f"v{i}" for i in range(n)]
    acts = [f"a{j}" for j in range(int(rng.integers(2, 4)))]
    trans = {}
    for i in range(n):
        cur = sorted(int(p) for p in rng.choice(n, size=int(rng.integers(0, 3)), replace=False))
        nxt = sorted(int(p) for p in rng.choice(i, size=min(i, int(rng.integers(0, 2))), replace=False)) if i else []
        shape = tuple(dims[p] for p in cur) + tuple(dims[p] for p in nxt) + (dims[i],)
        cpt = {}
        for a in acts[: int(rng.integers(1, len(acts) + 1))]:
            t = rng.random(shape) ** 3 * (rng.random(shape) < 0.7) + 1e-3 * (rng.random(shape) < 0.2)
            t[..., 0] += 1e-9
            cpt[a] = t / t.sum(axis=-1, keepdims=True)
        cpt["default"] = cpt.pop(acts[0])
        trans[names[i]] = {"parents": [names[p] for p in cur] + [names[p] + "'" for p in nxt], "cpt": cpt}
    terminal = None
    if rng.random() < 0.7:
        conj = []
        for _ in range(int(rng.integers(1, 3))):
            vs = rng.choice(n, size=int(rng.integers(1, 3)), replace=False)
            conj.append({names[v]: str(int(rng.integers(dims[v]))) for v in vs})
        terminal = {"any_of": conj}
    x0 = [str(int(rng.integers(d))) for d in dims]
    tvars = sorted({names.index(v) for c in (terminal or {"any_of": []})["any_of"] for v in c})
    terms = []
    for _ in range(int(rng.integers(1, 5))):
        vs = [int(v) for v in rng.choice(n, size=int(rng.integers(0, 3)), replace=False)]
        vs += [v for v in tvars if v not in vs]  # every reward is 0 on terminal states (SPEC §1): zeroed below
        table = rng.normal(0, 3, size=tuple(dims[v] for v in vs))
        for c in (terminal or {"any_of": []})["any_of"]:
            table[tuple(int(c[names[v]]) if names[v] in c else slice(None) for v in vs)] = 0.0
        term = {"vars": [names[v] for v in vs], "table": table}
        if rng.random() < 0.5:
            term["action"] = acts[int(rng.integers(len(acts)))]
        terms.append(term)
    modes = []
    for k in range(int(rng.integers(2, 4))):
        att = sorted(int(v) for v in rng.choice(n, size=int(rng.integers(1, n)), replace=False))
        modes.append({"name": f"m{k}", "attended": [names[v] for v in att]})
    spec = {"kind": "factored", "gamma": float(rng.uniform(0.6, 0.95)),
            "variables": [{"name": nm, "values": [str(v) for v in range(d)]} for nm, d in zip(names, dims)],
            "actions": acts, "transitions": trans, "objectives": {"task": {"terms": terms}}, "x0": x0,
            "sensing_costs": [float(c) for c in rng.uniform(0, 2, size=n)], "modes": modes}
    if terminal is not None:
        spec["terminal"] = terminal
    return spec
