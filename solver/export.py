"""Interop export: models as plain MDP data, as Storm/PRISM explicit files, and as ``stormpy`` models.

MDP data (a plain numpy/scipy format, rows = choices grouped by state; a ``dict``)::

    n          number of states
    row_state  (n_rows,) state owning each row (choice); rows are grouped by state, ascending
    P          CSR (n_rows, n), row-stochastic, column indices sorted
    rewards    {name: (n_rows,)} state-action rewards (expected reward of taking the row's choice)
    s0         initial state (the most likely one when ``mu0`` is not a point mass)
    gamma      discount factor (kept with the data; the files and Storm take it in the property)
    mu0        (n,) initial distribution            -- optional keys from here on
    terminal   (n,) bool, absorbing zero-reward states (labelled ``terminal`` in the files)

``countdown_mdp`` adds the index maps of its augmented states (see there).  Nothing here imports ``stormpy``
at module import: only ``to_stormpy`` needs it (STYLE.md: the oracle stays out of the runtime).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from .common.errors import InvalidOptionError
from .model.compiled import CompiledMDP

if TYPE_CHECKING:  # only for annotations: keeps the import graph one-way
    from .attention.abstraction import AttentionalMDP
    from .attention.options import OptionModel

DIALECTS = ("storm", "prism")
_FLOAT = "%.17g"  # round-trips every double exactly


# ------------------------------------------------------------------------------------------ MDP data
def actions_mdp(P: Sequence[sp.spmatrix], rewards: Mapping[str, np.ndarray], gamma: float, s0: int = 0,
                mu0: np.ndarray | None = None, terminal: np.ndarray | None = None) -> dict[str, Any]:
    """MDP data of an action-indexed model: row ``s * |A| + a`` is action ``a`` in state ``s``.

    Parameters
    ----------
    P
        One ``(S, S)`` matrix per action, ``P[a][s, s'] = P(s' | s, a)``.
    rewards
        ``{name: R}`` with ``R[a, s] = r(s, a)``, shape ``(|A|, S)``.
    gamma, s0, mu0, terminal
        Copied into the data (``mu0`` defaults to the point mass at ``s0``).
    """
    A = len(P)
    S = P[0].shape[0]
    stacked = sp.vstack([sp.csr_matrix(Pa) for Pa in P], format="csr")  # row a * S + s
    order = (np.arange(A)[None, :] * S + np.arange(S)[:, None]).ravel()  # (s, a) -> a * S + s
    Prows = stacked[order].tocsr()
    Prows.sort_indices()
    rew = {name: np.asarray(R, dtype=float).T.ravel().copy() for name, R in rewards.items()}
    if mu0 is None:
        mu0 = np.zeros(S)
        mu0[s0] = 1.0
    data: dict[str, Any] = {"n": S, "row_state": np.repeat(np.arange(S), A), "P": Prows, "rewards": rew,
                            "s0": int(s0), "gamma": float(gamma), "mu0": np.asarray(mu0, dtype=float)}
    if terminal is not None:
        data["terminal"] = np.asarray(terminal, dtype=bool)
    return data


def flat_mdp(model: CompiledMDP) -> dict[str, Any]:
    """``M_0``: the compiled MDP itself as MDP data, one reward per model objective.

    The task objective is also given under the name ``"G"`` (unless an objective already has that name), so
    the same property ``R{"G"}`` reads the task value of ``M_0`` and of the countdown ``M_T``.
    """
    rewards = {name: model.R[j] for j, name in enumerate(model.objectives)}
    rewards.setdefault("G", model.R[model.task])
    return actions_mdp(model.joint(), rewards, model.gamma, s0=int(np.argmax(model.mu0)), mu0=model.mu0,
                       terminal=model.terminal)


def abstract_mdp(ab: AttentionalMDP, s0: int = 0) -> dict[str, Any]:
    """``M_k`` (an ``AttentionalMDP``) as MDP data over its abstract states, task reward named ``"G"``."""
    return actions_mdp(ab.P, {"G": ab.r}, ab.gamma, s0=s0)


def countdown_mdp(om: OptionModel) -> dict[str, Any]:
    """``M_T`` written as an ordinary discounted MDP over augmented states (an independent construction).

    States, in index order:

    - decision states ``(x, decide)`` for every non-terminal ``x`` (in flat order), one choice per option
      ``(k, t)``, ``k`` major and ``t`` minor (so a decision state's row ``first_row + o`` is option ``o``);
    - sustaining states ``(x, k, l)`` (``l = 1..T-1`` steps left), one choice each, indexed
      ``n_decide + (k * (T - 1) + l - 1) * n_decide + d(x)``;
    - one absorbing zero-reward state (last index) standing for every terminal ``x``.

    Every choice of ``(x, ...)`` with mode ``k`` takes ``a = pi_k(f_k(x))`` and earns ``r_task(x, a)``; the
    option ``(k, t)`` moves to ``(x', k, t - 1)`` (``(x', decide)`` when ``t = 1``), a sustaining state
    ``(x, k, l)`` to ``(x', k, l - 1)`` (``(x', decide)`` when ``l = 1``).  Rewards: ``"G"`` task; ``"I"`` the
    saving ``C_k`` on sustaining steps (and on the decision step under ``paper-formula``); ``"F"`` the full
    sensing cost on every step, so the information cost paid is ``K = F - I``.  One step of this MDP is one
    step of ``M``, so ``Cdiscount=gamma`` gives ``M_T``'s values.

    Built from the compiled model (``P``, ``R``, ``terminal``, sensing costs) and the sub-policies' actions
    only -- not from ``om.chains`` / ``om.RG`` / ``om.RI`` -- so tests can check ``M_T`` against it.

    Extra keys: ``decision_state`` ``(S,)`` augmented index of ``(x, decide)`` (the absorbing state for
    terminal ``x``), ``first_row`` ``(n,)`` first row of each augmented state, ``n_options``, ``n_decide``,
    ``T``, ``convention``, ``saving`` ``(m,)``.
    """
    model = om.model
    S, T = model.n_states, int(om.T)
    m = len(om.subpolicies)
    n_opt = m * T
    active = np.flatnonzero(~model.terminal)
    nA = active.size
    d_of_x = np.full(S, -1, dtype=np.int64)
    d_of_x[active] = np.arange(nA)
    n_sus = nA * m * (T - 1)
    term = nA + n_sus
    n = term + 1
    is_term = model.terminal

    def target_map(base: int) -> sp.csr_matrix:
        """``(S, n)`` 0/1 map: ``x' -> base + d(x')``, terminal ``x'`` -> the absorbing state."""
        col = np.where(is_term, term, base + d_of_x)
        return sp.csr_matrix((np.ones(S), (np.arange(S), col)), shape=(S, n))

    def sustain_base(k: int, l: int) -> int:
        return nA + (k * (T - 1) + l - 1) * nA

    stacked = sp.vstack(model.joint(), format="csr")  # row a * S + x
    costs = np.asarray(model.sensing_costs, dtype=float)
    saving = np.empty(m)
    task_of_mode = np.empty((m, nA))
    blocks: list[list[sp.csr_matrix]] = []  # blocks[k][t-1]: rows of (x, k, t) over active x
    dec_map = target_map(0)
    for k, sub in enumerate(om.subpolicies):
        act = np.asarray(sub.action_of_x, dtype=np.int64)
        attended = list(sub.abstraction.attended)
        saving[k] = 0.0 if sub.abstraction.mode == -1 else costs.sum() - costs[attended].sum()
        chain = stacked[act[active] * S + active]  # (nA, S): P(. | x, pi_k(f_k(x)))
        task_of_mode[k] = model.R[model.task][act[active], active]
        blocks.append([(chain @ (dec_map if t == 1 else target_map(sustain_base(k, t - 1)))).tocsr()
                       for t in range(1, T + 1)])

    # Decision rows: stack in (k, t, d) order, then permute to (d, k, t).
    dec_stack = sp.vstack([blocks[k][t] for k in range(m) for t in range(T)], format="csr")
    perm = (np.arange(n_opt)[None, :] * nA + np.arange(nA)[:, None]).ravel()
    parts = [dec_stack[perm]]
    if T > 1:  # sustaining (x, k, l) moves exactly like the option (k, l) from x
        parts.append(sp.vstack([blocks[k][l - 1] for k in range(m) for l in range(1, T)], format="csr"))
    parts.append(sp.csr_matrix(([1.0], ([0], [term])), shape=(1, n)))
    P = sp.vstack(parts, format="csr")
    P.sort_indices()

    row_state = np.concatenate([np.repeat(np.arange(nA), n_opt), nA + np.arange(n_sus), [term]])
    row_state = row_state.astype(np.int64)
    full = float(costs.sum())
    dec_save = saving if om.convention == "paper-formula" else np.zeros(m)
    G = np.concatenate([np.repeat(task_of_mode.T, T, axis=1).ravel(),                 # (d, k, t)
                        np.repeat(task_of_mode, T - 1, axis=0).ravel(), [0.0]])       # (k, l, d)
    I = np.concatenate([np.tile(np.repeat(dec_save, T), nA), np.repeat(saving, (T - 1) * nA), [0.0]])
    F = np.concatenate([np.full(nA * n_opt + n_sus, full), [0.0]])

    first_row = np.concatenate([np.arange(nA) * n_opt, nA * n_opt + np.arange(n_sus + 1)]).astype(np.int64)
    decision_state = np.where(is_term, term, d_of_x)
    mu0 = np.bincount(decision_state, weights=model.mu0, minlength=n)
    terminal = np.zeros(n, dtype=bool)
    terminal[term] = True
    return {"n": n, "row_state": row_state, "P": P, "rewards": {"G": G, "I": I, "F": F},
            "s0": int(decision_state[int(np.argmax(model.mu0))]), "gamma": float(model.gamma), "mu0": mu0,
            "terminal": terminal, "decision_state": decision_state, "first_row": first_row,
            "n_options": n_opt, "n_decide": nA, "T": T, "convention": om.convention, "saving": saving}


def countdown_policy_rows(cd: Mapping[str, Any], choice: np.ndarray) -> np.ndarray:
    """The row chosen in every augmented state of ``countdown_mdp`` by an ``M_T`` policy.

    ``choice[x]`` is the option index at flat state ``x`` (ignored on terminal ``x``); sustaining and
    absorbing states have a single row.  ``P[rows]`` is then the policy's Markov chain over augmented states.
    """
    rows = np.asarray(cd["first_row"], dtype=np.int64).copy()
    ds = np.asarray(cd["decision_state"])
    nA = int(cd["n_decide"])
    dec = ds < nA
    c = np.asarray(choice, dtype=np.int64)[dec]
    if c.size and (c.min() < 0 or c.max() >= cd["n_options"]):
        raise InvalidOptionError("/choice", f"option indices must be in 0..{cd['n_options'] - 1} off Term")
    rows[ds[dec]] += c
    return rows


def as_mdp_data(obj: Any) -> dict[str, Any]:
    """MDP data of a ``CompiledMDP`` (``M_0``), an ``OptionModel`` (the countdown ``M_T``), an
    ``AttentionalMDP`` (``M_k``) or MDP data itself (returned as is)."""
    from .attention.abstraction import AttentionalMDP
    from .attention.options import OptionModel

    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, CompiledMDP):
        return flat_mdp(obj)
    if isinstance(obj, OptionModel):
        return countdown_mdp(obj)
    if isinstance(obj, AttentionalMDP):
        return abstract_mdp(obj)
    raise InvalidOptionError("/model", f"cannot export a {type(obj).__name__}")


def with_sink(mdp: Mapping[str, Any], gamma: float) -> dict[str, Any]:
    """The sink trick: scale every transition by ``gamma`` and send ``1 - gamma`` to a new absorbing
    zero-reward state (index ``n``, labelled ``sink``); the undiscounted total reward then equals the
    discounted one."""
    n = int(mdp["n"])
    P = sp.csr_matrix(mdp["P"])
    n_rows = P.shape[0]
    out = _sink_data(mdp, gamma)
    Q = sp.vstack([sp.hstack([gamma * P, sp.csr_matrix(np.full((n_rows, 1), 1.0 - gamma))]),
                   sp.csr_matrix(([1.0], ([0], [n])), shape=(1, n + 1))], format="csr")
    Q.sort_indices()
    out["P"] = Q
    return out


def _sink_data(mdp: Mapping[str, Any], gamma: float) -> dict[str, Any]:
    """Everything of the sink trick but ``P``: the sink state ``n``, its row (the last), its zero rewards, its
    label; ``n_rows`` grows by the sink's row where the data carry it (a streamed export)."""
    if not 0.0 < gamma < 1.0:
        raise InvalidOptionError("/gamma", f"must be in (0, 1), got {gamma}")
    n = int(mdp["n"])
    out = dict(mdp)
    out.update(n=n + 1, row_state=np.append(np.asarray(mdp["row_state"]), n),
               rewards={k: np.append(np.asarray(v, dtype=float), 0.0) for k, v in mdp["rewards"].items()},
               mu0=np.append(_mu0(mdp), 0.0), sink=n)
    if "n_rows" in mdp:
        out["n_rows"] = int(mdp["n_rows"]) + 1
    if "terminal" in mdp:
        out["terminal"] = np.append(np.asarray(mdp["terminal"], dtype=bool), False)
    return out


def _mu0(mdp: Mapping[str, Any]) -> np.ndarray:
    if "mu0" in mdp:
        return np.asarray(mdp["mu0"], dtype=float)
    mu0 = np.zeros(int(mdp["n"]))
    mu0[int(mdp["s0"])] = 1.0
    return mu0


def _labels(mdp: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """State labels of the files and the stormpy model: ``init`` (support of mu0), ``terminal``, ``sink``."""
    n = int(mdp["n"])
    labels = {"init": _mu0(mdp) > 0}
    if "terminal" in mdp:
        labels["terminal"] = np.asarray(mdp["terminal"], dtype=bool)
    if "sink" in mdp:
        sink = np.zeros(n, dtype=bool)
        sink[int(mdp["sink"])] = True
        labels["sink"] = sink
    return labels


# ------------------------------------------------------------------------------------------- files
def to_prism_explicit(model_or_mdp: Any, directory: str | Path, name: str, gamma: float | None = None,
                      dialect: str = "storm") -> dict[str, Any]:
    """Write explicit-format files of an MDP: ``<name>.tra``, ``<name>.lab``, ``<name>.<objective>.transrew``.

    Parameters
    ----------
    model_or_mdp
        A ``CompiledMDP`` (``M_0``), an ``OptionModel`` (``M_T`` as its countdown MDP), an ``AttentionalMDP``
        (``M_k``) or MDP data.
    directory, name
        Where the files go, and their stem.
    gamma
        ``None`` (default): the MDP as is (check ``R{"G"}max=? [ Cdiscount=gamma ]``).  A discount: the sink
        trick of ``with_sink`` is applied first, for queries without ``Cdiscount`` (multi-objective,
        ``[ C ]``).
    dialect
        ``"storm"`` (default): what Storm's explicit parser (``stormpy.build_model_from_explicit``) reads --
        the ``.tra`` starts with the model hint ``mdp`` (Storm reads the first line as that hint and rejects a
        numeric ``states choices transitions`` header), labels in ``#DECLARATION ... #END`` form, reward lines
        without a header.  ``"prism"``: PRISM's layout -- a ``states choices transitions`` header in ``.tra``
        and in each reward file (named ``.trew``), ``.lab`` as ``0="init" 1="terminal"`` then ``s: i j``.
        (The PRISM layout follows PRISM's manual; no PRISM is run here to check it.)

    Rewards are state-action rewards; both tools take them as transition rewards ``s c s' r(s, c)`` on every
    successor ``s'`` (``sum_s' P(s'|s,c) r(s,c) = r(s,c)``), one file per objective because Storm loads one
    reward model per file.  No ``.srew`` is written: Storm's state rewards are per state only.  Storm's
    parser rejects negative rewards, so in the ``storm`` dialect an objective with a negative reward is
    written shifted by ``shift = -min r`` on every row (the sink's excepted): each discounted value read back
    is then the true one plus ``shift / (1 - gamma)``, and the optimal policies are unchanged.

    Returns
    -------
    dict
        ``{"tra": path, "lab": path, "transrew": {objective: path}, "shift": {objective: shift}}``.
    """
    if dialect not in DIALECTS:
        raise InvalidOptionError("/dialect", f"unknown dialect {dialect!r}; choose one of {list(DIALECTS)}")
    mdp = as_mdp_data(model_or_mdp)
    if gamma is not None:
        mdp = with_sink(mdp, gamma)
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = int(mdp["n"])
    P = sp.csr_matrix(mdp["P"])
    P.sort_indices()
    row_state = np.asarray(mdp["row_state"], dtype=np.int64)
    first = np.searchsorted(row_state, np.arange(n))
    coo = P.tocoo()  # row-major, columns sorted within a row: the order both parsers want
    src = row_state[coo.row]
    choice = coo.row - first[src]
    n_rows = P.shape[0]

    tra = out_dir / f"{name}.tra"
    header = "mdp" if dialect == "storm" else f"{n} {n_rows} {P.nnz}"
    _write_rows(tra, header, src, choice, coo.col, coo.data)

    lab = out_dir / f"{name}.lab"
    _write_labels(lab, _labels(mdp), dialect)

    ext = "transrew" if dialect == "storm" else "trew"
    rew_paths: dict[str, Path] = {}
    shifts: dict[str, float] = {}
    sink_rows = row_state == int(mdp["sink"]) if "sink" in mdp else np.zeros(n_rows, dtype=bool)
    for obj, r in mdp["rewards"].items():
        r = np.asarray(r, dtype=float)
        shift = max(0.0, -float(r.min(initial=0.0))) if dialect == "storm" else 0.0
        shifts[obj] = shift
        vals = np.where(sink_rows, 0.0, r + shift)[coo.row]
        keep = vals != 0
        if not keep.any():  # Storm rejects a reward file without entries: write one explicit zero
            keep = np.zeros(vals.size, dtype=bool)
            keep[:1] = True
        path = out_dir / f"{name}.{obj}.{ext}"
        rheader = None if dialect == "storm" else f"{n} {n_rows} {int(keep.sum())}"
        _write_rows(path, rheader, src[keep], choice[keep], coo.col[keep], vals[keep])
        rew_paths[obj] = path
    return {"tra": tra, "lab": lab, "transrew": rew_paths, "shift": shifts}


def _write_rows(path: Path, header: str | None, src: np.ndarray, choice: np.ndarray, dst: np.ndarray,
                val: np.ndarray) -> None:
    table = np.empty(src.size, dtype=[("s", np.int64), ("c", np.int64), ("t", np.int64), ("v", float)])
    table["s"], table["c"], table["t"], table["v"] = src, choice, dst, val
    with open(path, "w") as fh:
        if header is not None:
            fh.write(header + "\n")
        np.savetxt(fh, table, fmt=("%d", "%d", "%d", _FLOAT))


def _write_labels(path: Path, labels: Mapping[str, np.ndarray], dialect: str) -> None:
    names = list(labels)
    L = np.stack([labels[k] for k in names])  # (labels, n)
    states = np.flatnonzero(L.any(axis=0))
    with open(path, "w") as fh:
        if dialect == "storm":
            fh.write("#DECLARATION\n" + " ".join(names) + "\n#END\n")
            fh.writelines(f"{s} {' '.join(names[j] for j in np.flatnonzero(L[:, s]))}\n" for s in states)
        else:
            fh.write(" ".join(f'{j}="{k}"' for j, k in enumerate(names)) + "\n")
            fh.writelines(f"{s}: {' '.join(str(j) for j in np.flatnonzero(L[:, s]))}\n" for s in states)


# ------------------------------------------------------------------------------------------ stormpy
STREAM_ENTRIES = 1 << 20  # entries per action in one streamed block of a matrix-free model's rows


def _entry_blocks(obj: Any, gamma: float | None) -> tuple[dict[str, Any], Iterator[tuple[np.ndarray, ...]]]:
    """MDP data of ``obj`` without its ``P`` (``n_rows`` instead), and ``P``'s entries as blocks
    ``(row, column, value)``, rows ascending and columns ascending within a row, with the sink trick of
    ``with_sink`` when ``gamma`` is given.

    One rule for every model: a ``CompiledMDP`` whose operator is matrix-free (``DBNTransitions``: its joint
    matrices were too large to keep, or not worth it) is streamed from the DBN a block of states at a time
    (``DBNTransitions.row_blocks``: never more than one block's entries in memory), every action of a state in
    turn (row ``s * |A| + a``, as ``flat_mdp`` numbers them); anything else is its MDP data in one block."""
    from .model.dbn import DBNTransitions

    if isinstance(obj, CompiledMDP) and isinstance(obj.transitions, DBNTransitions):
        A, n = obj.n_actions, obj.n_states
        rewards = {name: obj.R[j] for j, name in enumerate(obj.objectives)}
        rewards.setdefault("G", obj.R[obj.task])
        meta: dict[str, Any] = {
            "n": n, "n_rows": n * A, "row_state": np.repeat(np.arange(n), A),
            "rewards": {k: np.asarray(R, dtype=float).T.ravel().copy() for k, R in rewards.items()},
            "s0": int(np.argmax(obj.mu0)), "gamma": float(obj.gamma), "mu0": np.asarray(obj.mu0, dtype=float),
            "terminal": np.asarray(obj.terminal, dtype=bool)}
        ops = obj.transitions

        def blocks() -> Iterator[tuple[np.ndarray, ...]]:
            for _lo, _hi, per_action in ops.row_blocks(STREAM_ENTRIES):
                rows = np.concatenate([st * A + a for a, (st, _, _) in enumerate(per_action)])
                cols = np.concatenate([c for _, c, _ in per_action])
                vals = np.concatenate([v for _, _, v in per_action])
                order = np.argsort(rows, kind="stable")  # each action's entries keep their column order
                yield rows[order], cols[order], vals[order]
    else:
        mdp = as_mdp_data(obj)
        P = sp.csr_matrix(mdp["P"])
        P.sort_indices()
        meta = {k: v for k, v in mdp.items() if k != "P"}
        meta["n_rows"] = P.shape[0]

        def blocks() -> Iterator[tuple[np.ndarray, ...]]:
            coo = P.tocoo()
            yield coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data

    if gamma is None:
        return meta, blocks()
    n, n_rows = int(meta["n"]), int(meta["n_rows"])
    sunk = _sink_data(meta, gamma)

    def sink_blocks() -> Iterator[tuple[np.ndarray, ...]]:
        for rows, cols, vals in blocks():  # every row keeps gamma of its mass and sends 1 - gamma to the sink
            own = np.unique(rows)
            r = np.concatenate([rows, own])
            order = np.argsort(r, kind="stable")  # the sink's column n comes last in each row
            yield (r[order], np.concatenate([cols, np.full(own.size, n)])[order],
                   np.concatenate([gamma * vals, np.full(own.size, 1.0 - gamma)])[order])
        yield np.array([n_rows]), np.array([n]), np.array([1.0])

    return sunk, sink_blocks()


def to_stormpy(mdp_or_model: Any, gamma: float | None = None, labels: Mapping[str, np.ndarray] | None = None
               ) -> Any:
    """An in-memory ``stormpy`` ``SparseMdp[float]`` of MDP data (or of anything ``as_mdp_data`` takes).

    ``gamma=None``: the MDP as is (use ``Cdiscount``); a discount: the sink trick (``with_sink``), for the
    undiscounted ``[ C ]`` queries of Storm's multi-objective engine.  Labels ``init``, ``terminal``, ``sink``
    as in the files, and each of ``labels`` (a boolean mask over the model's states) under its name (e.g.
    ``accept``, a temporal product's accepting states); one state-action reward model per objective.  A
    matrix-free ``CompiledMDP`` is streamed into Storm's matrix builder a block of states at a time
    (``_entry_blocks``), so a product too large for ``joint()`` is exported without its joint matrices (Storm's
    own matrix, 16 bytes an entry, is then the memory it takes).  Needs ``stormpy`` (imported here only).
    """
    import stormpy  # noqa: F401  (registers the bindings)
    from stormpy import datastructures as ds
    from stormpy import models

    mdp, blocks = _entry_blocks(mdp_or_model, gamma)
    n = int(mdp["n"])
    row_state = np.asarray(mdp["row_state"], dtype=np.int64)
    group_starts = np.searchsorted(row_state, np.arange(n))
    builder = ds.SparseMatrixBuilder[float](rows=int(mdp["n_rows"]), columns=n, entries=0, force_dimensions=True,
                                             has_custom_row_grouping=True, row_groups=n)
    for rows, cols, vals in blocks:
        # the row groups that start among this block's rows (a block holds whole states)
        starts = group_starts[np.searchsorted(group_starts, rows[0]):np.searchsorted(group_starts, rows[-1], "right")]
        builder.add_next_values(rows.tolist(), cols.tolist(), vals.tolist(), starts.tolist())
    matrix = builder.build()
    labeling = models.StateLabeling(n)
    extra = {name: np.append(np.asarray(mask, dtype=bool), False) if "sink" in mdp else np.asarray(mask, dtype=bool)
             for name, mask in (labels or {}).items()}
    for label, mask in {**_labels(mdp), **extra}.items():
        if mask.shape != (n,):
            raise InvalidOptionError(f"/labels/{label}", f"a mask over the {n - ('sink' in mdp)} states")
        labeling.add_label(label)
        for s in np.flatnonzero(mask):
            labeling.add_label_to_state(label, int(s))
    reward_models = {name: models.SparseRewardModel[float](
        optional_state_action_reward_vector=np.asarray(r, dtype=float).tolist())
        for name, r in mdp["rewards"].items()}
    comps = models.SparseModelComponents[float](transition_matrix=matrix, state_labeling=labeling,
                                                reward_models=reward_models)
    return models.SparseMdp[float](comps)


__all__ = ["DIALECTS", "abstract_mdp", "actions_mdp", "as_mdp_data", "countdown_mdp", "countdown_policy_rows",
           "flat_mdp", "to_prism_explicit", "to_stormpy", "with_sink"]
