"""Every query parameter once: its default, its range and what it means, per query.

The library's signatures and argument checks, the service's request models (``service/schemas.py`` builds its
fields from this table) and the CLI's options (``solver/cli.py`` takes its defaults from it) all follow this one
table; ``tests/solver/test_params.py`` holds each layer against it (defaults, and the bounds each enforces).

A tolerance has one meaning per query, said in its ``meaning``: relative (``0 < tol < 1``, certified against
``max(1, |value|)``) everywhere except the sustaining bound, whose ``tol`` is the absolute increment of the
weighted value at which ``T`` stops paying.

``service_ge`` / ``service_le``: the service's own bounds on top of the library's (a request is bounded work: a
relative tolerance below ``TOL_MIN`` cannot be certified in double precision, so a solve would only run into its
time limit; ``T`` and the episode count are capped).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

TOL_MIN = 1e-12  # the service's floor of every tolerance


@dataclass(frozen=True)
class Param:
    """One query parameter: default (``None``: required in the library), meaning, the library's bounds, the
    service's extra bounds, and the choices of a string parameter."""

    default: Any
    meaning: str
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    service_ge: float | None = None
    service_le: float | None = None
    choices: tuple[str, ...] | None = None

    def bounds(self, service: bool = False) -> dict[str, float]:
        """The bounds as keyword arguments (pydantic's ``Field`` names); ``service``: with the service's own."""
        out = {k: v for k, v in (("ge", self.ge), ("gt", self.gt), ("le", self.le), ("lt", self.lt)) if v is not None}
        if service and self.service_ge is not None:
            out.pop("gt", None)
            out["ge"] = max(out.get("ge", self.service_ge), self.service_ge)
        if service and self.service_le is not None:
            out["le"] = min(out.get("le", self.service_le), self.service_le)
        return out


def _T() -> Param:
    return Param(4, "Sustaining bound: options (k, t) with t = 1..T.", ge=1, service_le=1000)


WEIGHTS = Param((0.7, 0.3), "(w_G, w_I), each >= 0 and not both 0, normalised to sum to 1.")
BACKEND = Param("auto", "Backend of the weighted solve: 'auto' (the registry's rule), 'dp' or 'lp'.",
                choices=("auto", "dp", "lp"))


def _rel_tol(default: float, what: str) -> Param:
    return Param(default, f"Relative accuracy asked for {what}, in (0, 1): certified against max(1, |value|).",
                 gt=0, lt=1, service_ge=TOL_MIN)


QUERY_PARAMS: dict[str, dict[str, Param]] = {
    "solve": {
        "T": _T(), "weights": WEIGHTS, "backend": BACKEND,
        "tol": _rel_tol(1e-8, "the weighted value"),
    },
    "constrained": {
        "T": _T(),
        "maximize": Param("G", "The objective to optimise (G and I maximised, K minimised).", choices=("G", "I", "K")),
        "method": Param("auto", "'lp' (the occupancy LP of M_T), 'colgen' (column generation over deterministic "
                        "policies) or 'auto' (the registry's rule).", choices=("auto", "lp", "colgen")),
        "tol": _rel_tol(1e-6, "the optimum (the certified gap)"),
    },
    "pareto": {
        "T": _T(),
        "objectives": Param(("G", "I"), "Two or three of G, I, K (G and I maximised, K minimised)."),
        "method": Param("auto", "'dichotomic' (two objectives), 'ols' (optimistic linear support) or 'auto'.",
                        choices=("auto", "dichotomic", "ols")),
        "tol": _rel_tol(1e-6, "the front (its certified largest weighted distance to the true front)"),
    },
    "sustaining_bound": {
        "T_max": Param(20, "Largest T tried.", ge=1, service_le=1000),
        "tol": Param(1e-6, "Absolute tolerance on the increment of the weighted value: T is found when "
                     "Vhat_{T+1} - Vhat_T <= tol at every state.", gt=0, service_ge=TOL_MIN),
        "weights": WEIGHTS,
    },
    "simulate": {
        "T": _T(), "weights": WEIGHTS,
        "episodes": Param(1000, "Monte-Carlo episodes.", ge=1, service_le=10_000_000),
        "seed": Param(0, "Seed of the random generator (a query is deterministic).", ge=0, service_le=2**32 - 1),
    },
    # the online planner (solver.queries.online.OnlinePlanner, `attnplan online`): options chosen at each full
    # observation by rollouts through the DBN, for models too large to enumerate
    "online": {
        "T": _T(), "weights": WEIGHTS,
        "convention": Param("decision-full", "Sensing convention of SPEC §4.",
                            choices=("decision-full", "paper-formula")),
        "simulations": Param(4096, "Particles per decision, summed over the candidate options (the budget; one "
                             "round always runs).", ge=1, service_le=10_000_000),
        "time_limit": Param(None, "Seconds per decision, checked between rounds (None: the simulations alone).",
                            gt=0, service_le=60),
        "depth": Param(None, "Steps from a decision to the rollouts' leaf (None: the smallest D with gamma^D <= "
                       "0.01; at least T).", ge=1, service_le=10_000),
        "batch": Param(32, "Particles per candidate option per round.", ge=1, service_le=100_000),
        "race": Param(3.0, "A candidate leaves the race when its mean is below the best's by more than race "
                      "standard errors of their paired difference (0: no racing).", ge=0),
        "levels": Param(0, "Levels of sparse sampling over options above the rollouts (0: rollouts alone).",
                        ge=0, service_le=3),
        "width": Param(4, "Samples per candidate option at each sparse-sampling level.", ge=1, service_le=1000),
        "seed": Param(0, "Seed of the planner's draws (with the decision's key, a decision is deterministic).",
                      ge=0, service_le=2**32 - 1),
        "episodes": Param(100, "Monte-Carlo episodes of the online controller.", ge=1, service_le=100_000),
        "chunk": Param(8, "Episodes per task when the episodes run on an executor (a range of episodes gives the "
                       "same returns wherever it runs: the answer does not depend on it).", ge=1, service_le=100_000),
        "full_observation": Param(False, "Plan over primitive actions at every step with every variable sensed "
                                  "at no cost (the baseline that prices attention)."),
    },
    # temporal tasks (SPEC §9): undiscounted objectives of a temporal product, on M_0 or M_T
    "task": {
        "query": Param("m0", "'m0' (full observation: objective 'probability' or 'time'), 'weighted' (M_T: the "
                       "largest w_P P(satisfy) - w_K K), 'pareto' (the front of (P(satisfy), K)), 'budget' (the "
                       "largest P(satisfy) with K <= budget), 'sustain' (the smallest T after which longer options "
                       "stop paying) or 'simulate' (Monte-Carlo episodes of the "
                       "weighted policy).", choices=("m0", "weighted", "pareto", "budget", "sustain", "simulate")),
        "objective": Param("probability", "Of the M_0 query: 'probability' (the largest P(satisfy)) or 'time' "
                           "(the smallest expected number of steps until the task ends).",
                           choices=("probability", "time")),
        "T": _T(),
        "weights": Param((0.9, 0.1), "(w_P, w_K), each >= 0 and not both 0, normalised to sum to 1."),
        "budget": Param(None, "Largest information cost K allowed (the budget query), >= 0.", ge=0),
        "T_max": Param(20, "Largest T tried (the sustain query).", ge=1, service_le=1000),
        "increment": Param(1e-6, "Of the sustain query: the absolute increment of the weighted optimum at mu0 "
                           "(certified: the upper bound at T + 1 minus the value at T) at which T stops paying.",
                           gt=0),
        "tol": _rel_tol(1e-6, "the optimum (interval iteration's certified gap), or the front"),
        "episodes": Param(1000, "Monte-Carlo episodes.", ge=1, service_le=10_000_000),
        "seed": Param(0, "Seed of the random generator (a query is deterministic).", ge=0, service_le=2**32 - 1),
        "horizon": Param(10_000, "Of the simulate query: steps simulated at most per episode; an episode still "
                         "running then counts as unfinished (and not satisfied).", ge=1, service_le=1_000_000),
    },
    # the CLI's `attnplan solve`: the paper's table, a weighted solve for each of several T
    "sweep": {
        "T": Param((1, 2, 3, 4), "The T values of the table (N, A..B or a list).", ge=1),
        "weights": WEIGHTS,
        "backend": Param("dp", "Backend of each weighted solve (the paper's tables are DP).",
                         choices=("auto", "dp", "lp")),
        "tol": _rel_tol(1e-8, "each weighted value"),
    },
}


def param(query: str, name: str) -> Param:
    """The table's entry of ``name`` in ``query``."""
    return QUERY_PARAMS[query][name]


__all__ = ["QUERY_PARAMS", "TOL_MIN", "Param", "param"]
