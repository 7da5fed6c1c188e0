"""Attentional MDPs ``M_k`` by state aggregation, and their optimal sub-policies ``pi_k`` (SPEC §3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..common.threads import blas_limited
from ..model.compiled import CompiledMDP
from ..model.transitions import Disaggregation, aggregation_matrix


@dataclass(frozen=True, eq=False)
class AttentionalMDP:
    """The abstract MDP of one attention mode.

    Attributes
    ----------
    mode
        Index of the mode in ``model.modes`` (``-1`` for the null mode).
    y_of_x
        ``f_k(x)`` as a flat index into ``Y_k`` for every flat state ``x``, shape ``(n_states,)``.
    agg
        ``Agg_k[y, x] = D_k(x | y)``, CSR ``(|Y_k|, |X|)``.
    P
        ``P_k[a] = Agg_k @ P[a] @ Proj_k``, one CSR ``(|Y_k|, |Y_k|)`` per action.
    r
        ``r_k[a, y] = sum_x D_k(x|y) r_task(x, a)``, shape ``(n_actions, |Y_k|)``.
    """

    mode: int
    name: str
    attended: tuple[int, ...]
    shape: tuple[int, ...]
    y_of_x: np.ndarray
    agg: sp.csr_matrix
    P: tuple[sp.csr_matrix, ...]
    r: np.ndarray
    gamma: float

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))


@blas_limited
def attentional_mdp(model: CompiledMDP, mode: int, weights: Disaggregation | None = None) -> AttentionalMDP:
    """Build ``M_k`` by aggregation (SPEC §3).

    Parameters
    ----------
    model
        The compiled factored MDP.
    mode
        Index into ``model.modes``, or ``-1`` for the null mode (every variable attended: ``M_k = M``).
    weights
        Disaggregation weights, normalised within each block ``f_k^{-1}(y)``: per flat state (``>= 0``), or one
        distribution per variable (their product).  ``None`` (default) is the uniform disaggregation of SPEC §3.
    """
    if mode == -1:
        attended, name = tuple(range(len(model.variables))), "null"
    else:
        attended, name = model.modes[mode].attended, model.modes[mode].name
    shape, y_of_x, agg = aggregation_matrix(model.shape, attended, weights)
    P = model.transitions.aggregate(attended, weights)
    r = np.stack([agg @ model.r_task[a] for a in range(model.n_actions)])
    return AttentionalMDP(mode=mode, name=name, attended=attended, shape=shape, y_of_x=y_of_x, agg=agg,
                          P=P, r=r, gamma=model.gamma)


@dataclass(frozen=True, eq=False)
class SubPolicy:
    """Optimal deterministic policy ``pi_k`` of ``M_k``, and its lifting to the real MDP."""

    abstraction: AttentionalMDP
    action_of_y: np.ndarray  # (|Y_k|,) action index per abstract state
    value_of_y: np.ndarray  # (|Y_k|,) optimal value of M_k
    bound: float  # guaranteed sup-norm error of value_of_y

    @property
    def action_of_x(self) -> np.ndarray:
        """``pi_k(f_k(x))`` for every flat state."""
        return self.action_of_y[self.abstraction.y_of_x]
