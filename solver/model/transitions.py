"""The transition structure of a compiled model: one protocol, and its joint-matrix implementation.

Everything downstream of the compiled form — dynamic programming, the option chains of ``M_T``, the attentional
MDPs ``M_k``, exact evaluation, the simulator, the LP and the exporters — reaches the transitions only through
``TransitionOperator``.  A model keeps whichever implementation suits its structure: ``JointTransitions`` (one CSR
matrix per action, for explicit models and small factored ones) or the matrix-free operator of a two-slice DBN
(``solver.model.dbn.DBNTransitions``; the capture world is compiled as one,
``solver.model.gridworld.capture_dbn``).  No generic step knows which.

Index convention: a state is the tuple ``(x_0, ..., x_{n-1})`` of value indices; its flat index is
``numpy.ravel_multi_index(x, shape)`` (``X_0`` most significant).  Terminal states are part of the operator: their
rows are self-loops for every action.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from ..common.errors import InvalidModelError

PROB_TOL = 1e-9  # a row of a transition matrix must sum to 1 within this

# Disaggregation weights of SPEC §3: per-state weights (shape (S,)) or one distribution per variable (their product).
Disaggregation = np.ndarray | tuple[np.ndarray, ...]


class ChainOperator(Protocol):
    """``P_pi`` of a deterministic policy: ``P_pi @ V`` for ``V`` shaped ``(S,)`` or ``(S, c)``, and ``.T``."""

    @property
    def shape(self) -> tuple[int, int]: ...

    def __matmul__(self, V: np.ndarray) -> np.ndarray: ...

    @property
    def T(self) -> ChainOperator: ...


class TransitionOperator(Protocol):
    """What every step of the pipeline needs from ``P``."""

    @property
    def shape(self) -> tuple[int, ...]:
        """Domain sizes ``(d_0, ..., d_{n-1})``."""
        ...

    @property
    def n_states(self) -> int: ...

    @property
    def n_actions(self) -> int: ...

    @property
    def work_per_sweep(self) -> float:
        """Estimated flops of ``apply_actions`` on one vector (what backend choice and size limits read)."""
        ...

    def apply_actions(self, V: np.ndarray) -> np.ndarray:
        """``P_a @ V`` for every action, shape ``(A,) + V.shape``: a new array, which the caller may overwrite."""
        ...

    def chain(self, action_of_state: np.ndarray) -> ChainOperator:
        """``P_pi`` of the deterministic policy ``action_of_state``."""
        ...

    def sample(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One successor per ``(state, action)`` pair (int64 flat indices)."""
        ...

    def aggregate(self, attended: tuple[int, ...], weights: Disaggregation | None) -> tuple[sp.csr_matrix, ...]:
        """``P_k[a] = Agg_k P_a Proj_k`` over ``Y_k`` per action (SPEC §3; ``None`` = uniform)."""
        ...

    def joint(self) -> tuple[sp.csr_matrix, ...]:
        """The joint CSR matrices, one per action (built on first use; may raise ``ModelTooLargeError``)."""
        ...

    @property
    def nnz(self) -> int:
        """Non-zero entries of the joint matrices (counted without building them where the structure allows)."""
        ...

    def validate(self, describe: DescribeState, actions: tuple[str, ...], terminal: np.ndarray) -> None:
        """Check row-stochasticity and terminal self-loops; ``InvalidModelError`` naming the action and state."""
        ...


class DescribeState(Protocol):
    def __call__(self, s: int) -> dict[str, str]: ...


# ---------------------------------------------------------------------------------------------- aggregation
def abstract_index(shape: tuple[int, ...], attended: tuple[int, ...]) -> tuple[tuple[int, ...], np.ndarray]:
    """``Y_k``'s shape and ``f_k(x)`` as a flat index into ``Y_k`` for every flat state ``x``."""
    n = int(np.prod(shape, dtype=np.int64))
    yshape = tuple(shape[i] for i in attended)
    full = np.unravel_index(np.arange(n, dtype=np.int64), shape)
    y_of_x = np.ravel_multi_index([full[i] for i in attended], yshape).astype(np.int64)
    return yshape, y_of_x


def state_weights(shape: tuple[int, ...], weights: Disaggregation | None) -> np.ndarray:
    """Per-state disaggregation weights (all ones for the uniform default), checked."""
    n = int(np.prod(shape, dtype=np.int64))
    if weights is None:
        return np.ones(n)
    if isinstance(weights, tuple):
        if len(weights) != len(shape):
            raise InvalidModelError("/disaggregation", f"one distribution per variable ({len(shape)}), "
                                                       f"got {len(weights)}")
        w = np.ones(1)
        for i, (wi, d) in enumerate(zip(weights, shape)):
            wi = np.asarray(wi, dtype=float)
            if wi.shape != (d,) or not np.all(np.isfinite(wi)) or (wi < 0).any():
                raise InvalidModelError(f"/disaggregation/{i}", f"must be {d} finite numbers >= 0")
            w = np.multiply.outer(w, wi).ravel()
        return w
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or (w < 0).any():
        raise InvalidModelError("/disaggregation", f"weights must be {n} finite numbers >= 0")
    return w


def aggregation_matrix(shape: tuple[int, ...], attended: tuple[int, ...], weights: Disaggregation | None
                       ) -> tuple[tuple[int, ...], np.ndarray, sp.csr_matrix]:
    """``(Y_k shape, f_k(x), Agg_k)`` with ``Agg_k[y, x] = D_k(x | y)`` (CSR ``(|Y_k|, |X|)``)."""
    yshape, y_of_x = abstract_index(shape, attended)
    n, ny = y_of_x.size, int(np.prod(yshape, dtype=np.int64))
    w = state_weights(shape, weights)
    block = np.bincount(y_of_x, weights=w, minlength=ny)
    if (block <= 0).any():
        y = int(np.flatnonzero(block <= 0)[0])
        raise InvalidModelError("/disaggregation", f"all weights are zero in the block of abstract state {y}")
    agg = sp.csr_matrix((w / block[y_of_x], (y_of_x, np.arange(n))), shape=(ny, n))
    return yshape, y_of_x, agg


# ------------------------------------------------------------------------------------------------ sampling
class RowSampler:
    """Draws one successor per ``(row, uniform)`` pair from a row-stochastic CSR matrix, vectorised."""

    def __init__(self, M: sp.spmatrix) -> None:
        M = sp.csr_matrix(M)
        M.sort_indices()
        self.indptr = M.indptr.astype(np.int64)
        self.indices = M.indices
        rows = np.repeat(np.arange(M.shape[0], dtype=np.int64), np.diff(self.indptr))
        cum = np.cumsum(M.data)
        start = np.concatenate([[0.0], cum])[self.indptr[:-1]]  # cumulative mass before each row
        within = cum - np.repeat(start, np.diff(self.indptr))
        last = self.indptr[1:] - 1
        nonempty = np.diff(self.indptr) > 0
        # key = row + cumulative probability within the row: one global monotone array, one searchsorted;
        # the last successor of a row absorbs rounding, so u < 1 always lands in the row
        self.key = rows + np.minimum(within, 1.0)
        self.key[last[nonempty]] = rows[last[nonempty]] + 1.0

    def sample(self, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
        pos = np.searchsorted(self.key, rows + u, side="right")
        pos = np.clip(pos, self.indptr[rows], self.indptr[rows + 1] - 1)
        return np.asarray(self.indices[pos], dtype=np.int64)


# ----------------------------------------------------------------------------------------- joint matrices
@dataclass(frozen=True, eq=False)
class JointTransitions:
    """Joint CSR matrices, one per action: ``P[a][s, s'] = P(s' | s, a)`` over flat state indices.

    ``structure`` is the factored model the matrices were expanded from, if any (anything with
    ``parent_closed(attended)``, e.g. a ``solver.model.dbn.DBN``): model summaries read parent-closed modes from it.
    """

    shape: tuple[int, ...]
    P: tuple[sp.csr_matrix, ...]
    structure: Any = None

    def parent_closed(self, attended: Sequence[int]) -> bool | None:
        """Whether a mode is parent-closed in ``structure`` (``None`` without one)."""
        return None if self.structure is None else bool(self.structure.parent_closed(attended))

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def n_actions(self) -> int:
        return len(self.P)

    @property
    def nnz(self) -> int:
        return int(sum(p.nnz for p in self.P))

    @property
    def work_per_sweep(self) -> float:
        return 2.0 * self.nnz

    @cached_property
    def stacked(self) -> sp.csr_matrix:
        """All actions stacked: row ``a * S + s`` is ``P(. | s, a)``."""
        return sp.vstack(self.P, format="csr")

    def apply_actions(self, V: np.ndarray) -> np.ndarray:
        return (self.stacked @ V).reshape((self.n_actions, self.n_states) + V.shape[1:])

    def chain(self, action_of_state: np.ndarray) -> sp.csr_matrix:
        n = self.n_states
        return self.stacked[np.asarray(action_of_state, dtype=np.int64) * n + np.arange(n)]

    @cached_property
    def _sampler(self) -> RowSampler:
        return RowSampler(self.stacked)

    def sample(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self._sampler.sample(actions * self.n_states + states, rng.random(states.size))

    def aggregate(self, attended: tuple[int, ...], weights: Disaggregation | None) -> tuple[sp.csr_matrix, ...]:
        _, y_of_x, agg = aggregation_matrix(self.shape, attended, weights)
        n, ny = y_of_x.size, agg.shape[0]
        proj = sp.csr_matrix((np.ones(n), (np.arange(n), y_of_x)), shape=(n, ny))
        return tuple((agg @ (Pa @ proj)).tocsr() for Pa in self.P)

    def joint(self) -> tuple[sp.csr_matrix, ...]:
        return self.P

    def validate(self, describe: DescribeState, actions: tuple[str, ...], terminal: np.ndarray) -> None:
        n = self.n_states
        for a, Pa in enumerate(self.P):
            where = f"/transitions/{actions[a]}"
            if Pa.shape != (n, n):
                raise InvalidModelError(where, f"shape {Pa.shape}, expected {(n, n)}")
            if not np.all(np.isfinite(Pa.data)):
                raise InvalidModelError(where, "probabilities must be finite (NaN/inf found)")
            if Pa.data.size and Pa.data.min() < 0:
                s = int(np.searchsorted(Pa.indptr, int(np.argmin(Pa.data)), side="right") - 1)
                raise InvalidModelError(where, f"negative probability in state {describe(s)}")
            sums = np.asarray(Pa.sum(axis=1)).ravel()
            bad = np.flatnonzero(np.abs(sums - 1.0) > PROB_TOL)
            if bad.size:
                s = int(bad[0])
                raise InvalidModelError(
                    where, f"row of state {describe(s)} sums to {sums[s]:.12g}, not 1 (tolerance {PROB_TOL})")
            if terminal.any():
                t = np.flatnonzero(terminal)
                diag = np.asarray(Pa[t][np.arange(t.size), t]).ravel()
                if np.any(np.abs(diag - 1.0) > PROB_TOL):
                    raise InvalidModelError("/terminal", f"terminal states must be absorbing under action "
                                                         f"{actions[a]!r}")


__all__ = ["ChainOperator", "Disaggregation", "JointTransitions", "RowSampler", "TransitionOperator",
           "abstract_index", "aggregation_matrix", "state_weights"]
