"""Storm (through stormpy) as an independent oracle: building a ``SparseMdp`` from MDP data, and queries.

MDP data is the plain dictionary of ``solver.export`` (``n``, ``row_state``, ``P`` CSR over rows = choices grouped
by state, ``rewards`` per row, ``s0``).  The builder here is the tests' own (it does not go through
``solver.export.to_stormpy``, which a test compares with it), and so is the sink trick used for Storm's
multi-objective engine, which accepts only undiscounted total rewards ``[ C ]``.

Nothing here imports ``stormpy`` at import time; call ``require_stormpy()`` (it skips the calling test when the
bindings cannot be imported — the only allowed reason to skip) before using the rest.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

MINMAX_PRECISION = 1e-10  # Storm's value-iteration precision for single-objective checks (error <= ~4e-10)


def require_stormpy() -> Any:
    """The ``stormpy`` module, or skip the calling test because it cannot be imported."""
    return pytest.importorskip("stormpy", reason="stormpy (a dev dependency) is not installed")


def environment(minmax: float = MINMAX_PRECISION, multi: float | None = None) -> Any:
    """A Storm environment with the min-max solver precision and, optionally, the (absolute) multi-objective one.

    Multi-objective queries run in Storm's *sound* environment: in the default one, value iteration inside the
    weight-vector checker was seen not to terminate on a two-bound query of the 3x3 model at ``T = 2``.
    """
    stormpy = require_stormpy()
    if multi is None:
        env = stormpy.Environment()
    else:
        from stormpy import environments

        env = environments.sound()
    env.solver().min_max().precision = stormpy.Rational(repr(float(minmax)))
    if multi is not None:
        env.modelchecker().multi().precision = stormpy.Rational(repr(float(multi)))
    return env


def sink_trick(mdp: Mapping[str, Any], gamma: float) -> dict[str, Any]:
    """Discounting as an absorbing sink: every row keeps ``gamma`` of its mass and sends ``1 - gamma`` to a new
    zero-reward state ``n``, so an undiscounted total reward of the result equals the discounted one of ``mdp``."""
    n = int(mdp["n"])
    P = sp.csr_matrix(mdp["P"], dtype=float)
    rows = P.shape[0]
    to_sink = sp.csr_matrix((np.full(rows, 1.0 - gamma), (np.arange(rows), np.full(rows, n))), shape=(rows, n + 1))
    body = sp.hstack([gamma * P, sp.csr_matrix((rows, 1))], format="csr") + to_sink
    sink_row = sp.csr_matrix(([1.0], ([0], [n])), shape=(1, n + 1))
    return {"n": n + 1, "P": sp.vstack([body, sink_row], format="csr"),
            "row_state": np.append(np.asarray(mdp["row_state"], dtype=np.int64), n),
            "rewards": {k: np.append(np.asarray(v, dtype=float), 0.0) for k, v in mdp["rewards"].items()},
            "s0": int(mdp["s0"])}


def build(mdp: Mapping[str, Any], gamma: float | None = None, labels: Mapping[str, np.ndarray] | None = None
          ) -> Any:
    """A ``stormpy`` ``SparseMdp[float]`` of MDP data, with the sink trick when ``gamma`` is given.

    One reward model (state-action rewards) per entry of ``mdp["rewards"]``, the label ``init`` on ``s0``, and
    each of ``labels`` (a boolean mask over the states) under its name.
    """
    require_stormpy()
    from stormpy import datastructures as ds
    from stormpy import models

    data = dict(mdp) if gamma is None else sink_trick(mdp, gamma)
    n = int(data["n"])
    P = sp.csr_matrix(data["P"], dtype=float)
    P.sort_indices()
    row_state = np.asarray(data["row_state"], dtype=np.int64)
    if row_state.size != P.shape[0] or np.any(np.diff(row_state) < 0):
        raise ValueError("rows must be grouped by state in ascending order")
    coo = P.tocoo()  # row-major with sorted columns: the order the bulk builder expects
    # force_dimensions: keep n columns even when the last states are never entered
    builder = ds.SparseMatrixBuilder[float](rows=P.shape[0], columns=n, entries=P.nnz, force_dimensions=True,
                                             has_custom_row_grouping=True, row_groups=n)
    builder.add_next_values(coo.row.tolist(), coo.col.tolist(), coo.data.tolist(),
                            np.searchsorted(row_state, np.arange(n)).tolist())
    labeling = models.StateLabeling(n)
    labeling.add_label("init")
    labeling.add_label_to_state("init", int(data["s0"]))
    for name, mask in (labels or {}).items():
        labeling.add_label(name)
        for st in np.flatnonzero(np.asarray(mask, dtype=bool)).tolist():
            labeling.add_label_to_state(name, st)
    rewards = {name: models.SparseRewardModel[float](optional_state_action_reward_vector=np.asarray(r, float).tolist())
               for name, r in data["rewards"].items()}
    comps = models.SparseModelComponents[float](transition_matrix=builder.build(), state_labeling=labeling,
                                                reward_models=rewards)
    return models.SparseMdp[float](comps)


def check(model: Any, formula: str, env: Any | None = None) -> Any:
    """Model-check one property string on a built model; returns Storm's result object."""
    stormpy = require_stormpy()
    prop = stormpy.parse_properties(formula)[0]
    return stormpy.model_checking(model, prop, environment=env if env is not None else environment())


def values(model: Any, formula: str, minmax: float = MINMAX_PRECISION) -> np.ndarray:
    """Storm's value of a quantitative ``formula`` in every state."""
    return np.asarray(check(model, formula, environment(minmax)).get_value_vector(), dtype=float)


def discounted(mdp: Mapping[str, Any], reward: str, gamma: float, maximize: bool = True,
               minmax: float = MINMAX_PRECISION) -> np.ndarray:
    """Optimal discounted value of one reward in every state (``R{"r"}max=? [ Cdiscount=gamma ]``, any sign)."""
    d = "max" if maximize else "min"
    return values(build(mdp), f'R{{"{reward}"}}{d}=? [ Cdiscount={gamma!r} ]', minmax)


class MultiObjective:
    """Storm's multi-objective engine on discounted objectives of MDP data, through the sink trick.

    ``directions`` maps each reward name to ``"max"`` or ``"min"``.  Storm needs non-negative rewards there, so
    each reward is shifted by a constant ``c >= 0`` (every policy's value moves by ``c / (1 - gamma)``); answers are
    returned in the unshifted units.
    """

    def __init__(self, mdp: Mapping[str, Any], gamma: float, directions: Mapping[str, str]) -> None:
        self.gamma = float(gamma)
        self.directions = dict(directions)
        self.offset: dict[str, float] = {}
        shifted = {}
        for name in self.directions:
            r = np.asarray(mdp["rewards"][name], dtype=float)
            c = max(0.0, -float(r.min(initial=0.0)))
            shifted[name] = r + c
            self.offset[name] = c / (1.0 - self.gamma)
        self.s0 = int(mdp["s0"])
        self.model = build({**mdp, "rewards": shifted}, gamma=self.gamma)

    def _reward(self, name: str, op: str, bound: float | None = None) -> str:
        if bound is None:
            return f'R{{"{name}"}}{op}=? [ C ]'
        return f'R{{"{name}"}}{op}{float(bound + self.offset[name])!r} [ C ]'

    def constrained(self, objective: str, bounds: Sequence[tuple[str, str, float]], precision: float = 1e-8,
                    minmax: float = 1e-12) -> float | None:
        """Optimum of ``objective`` subject to ``(name, "<=" | ">=", value)`` bounds, or ``None`` if infeasible.

        Storm's absolute multi-objective ``precision`` bounds the error (measured about half of it).
        """
        parts = [self._reward(objective, self.directions[objective])]
        parts += [self._reward(name, op, value) for name, op, value in bounds]
        res = check(self.model, "multi(" + ", ".join(parts) + ")", environment(minmax, precision))
        if not res.is_quantitative():
            return None  # a qualitative "false": no scheduler meets the bounds
        return float(res.get_value(self.s0)) - self.offset[objective]

    def pareto(self, objectives: Sequence[str], precision: float, minmax: float = 1e-10
               ) -> tuple[np.ndarray, list[tuple[np.ndarray, float]]]:
        """Storm's Pareto under-approximation (achievable points) and over-approximation (half-spaces
        ``normal . z <= offset`` containing the achievable set), in the objectives' own units."""
        f = "multi(" + ", ".join(self._reward(o, self.directions[o]) for o in objectives) + ")"
        res = check(self.model, f, environment(minmax, precision))
        shift = np.array([self.offset[o] for o in objectives])
        points = np.array(res.get_under_approximation().vertices, dtype=float) - shift
        halfspaces = []
        for h in res.get_over_approximation().halfspaces:
            normal = np.array(h.normal_vector, dtype=float)
            halfspaces.append((normal, float(h.offset) - float(normal @ shift)))
        return points, halfspaces
