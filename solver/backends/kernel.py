"""The DP kernel the queries build on, behind the registry: the one door from above to ``dp.py``'s numerics.

A query needs more of dynamic programming than a backend's ``solve_*``: exact evaluations and occupancies of a
given ``M_T`` policy, several weights' solves sharing one block (optionally over a sub-MDP of allowed options),
certified upper bounds from an upper start, the options within ties of optimal, and the SPEC §7 tie rule.  They are
named here, so that ``dp.py`` (a registered backend) can change its internals behind this list without a query
noticing, and ``tests/solver/test_architecture.py`` fails when a module outside ``solver/backends/`` imports
``dp.py`` or ``lp.py`` past the registry.  The constrained queries' occupancy LP is the LP backend's, reached
through the registry (``solver.backends``).

What each name means is documented where it is defined (``solver/backends/dp.py``).
"""

from __future__ import annotations

from .dp import (
    EVAL_TOL,
    FLAT_EVAL_RTOL,
    below_ceilings,
    evaluate_again,
    evaluate_chain,
    evaluate_columns,
    evaluate_options,
    evaluation_tol,
    flat_evaluation_rtol,
    greedy,
    occupancy_columns,
    occupancy_options,
    optimal_options,
    solve_options,
    solve_options_many,
    weighted_block,
)

__all__ = [
    # the SPEC §7 tie rule (best choice per column, ties to the first) -- shared by both backends
    "greedy",
    # flat MDPs: the exact value of a fixed policy's chain, to the accuracy a query needs (or again to the floor)
    "evaluate_chain",
    "FLAT_EVAL_RTOL",
    "flat_evaluation_rtol",
    "evaluate_again",
    # M_T: exact values and occupancies of given deterministic policies, each with its certified bound
    "EVAL_TOL",
    "evaluation_tol",
    "evaluate_columns",
    "evaluate_options",
    "occupancy_columns",
    "occupancy_options",
    # M_T: optimal policies of weight vectors (one block, optionally over allowed options)
    "weighted_block",
    "solve_options",
    "solve_options_many",
    # M_T: certified bounds from an upper start, and the options within ties of optimal (lexicographic steps)
    "below_ceilings",
    "optimal_options",
]
