"""``Planner``: a thin, caching facade over the pipeline (model -> ``M_k`` -> sub-policies -> ``M_T`` -> queries).

Every algorithm is a function of what it needs (``solve_weighted(om, ...)``, ``constrained(om, ...)``,
``pareto(om, ...)``, ``sustaining_bound(om, ...)``, ``simulate(om, policy, ...)``, in the spirit of POMDPs.jl's
``solve(solver, m)``); the planner only builds each step once and remembers answers.  It is for front ends only:
the package's ``__init__``, the CLI, the paper reproduction and batches of (spec, query) items import it, never a
step of the pipeline (``tests/solver/test_architecture.py``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from cachetools import LRUCache

from .attention.abstraction import SubPolicy, attentional_mdp
from .attention.options import CONVENTIONS, OptionModel, option_model
from .backends import get_backend
from .backends.base import Progress, check_progress
from .common.checks import check_int, check_tol, normalise_weights
from .common.errors import InvalidOptionError
from .model.compiled import CompiledMDP
from .model.transitions import Disaggregation, JointTransitions
from .queries.constrained import ConstrainedResult, constrained
from .queries.grid import WeightGridResult, weight_grid
from .queries.pareto import ParetoResult, pareto
from .queries.policy import OptionPolicy, RandomizedOptionPolicy
from .queries.simulate import SimulationResult, simulate
from .queries.sustain import SustainResult, sustaining_bound
from .queries.temporal import (
    TaskBudget,
    TaskFront,
    TaskResult,
    TaskSimulation,
    TaskSustain,
    simulate_task,
    task_budget,
    task_m0,
    task_pareto,
    task_sustain,
    task_weighted,
    undiscounted_options,
)
from .queries.weighted import (
    AttentionResult,
    FlatResult,
    extrapolated_start,
    m0_start,
    option_backend,
    solve_flat_model,
    solve_weighted_many,
    sublinear_start,
)
from .run.executor import Executor

RESULT_CACHE_SIZE = 128  # weighted results kept per planner (a result holds a few per-state vectors)
START_CACHE_SIZE = 256  # solved weights whose values are kept as starts (one per-state vector each), LRU
OBJECTIVES_CACHE_BYTES = 16 << 20  # policies whose G, I, K at mu0 are kept (each with its choice: 2 bytes a state)
SUBPOLICY_TOL = 1e-11  # relative accuracy of the sub-policies' values (their ties follow SPEC §7)


# What an attention query on a model without modes says (the full-observation baseline M_0 is still answered).
NO_MODES = ("the model declares no attention mode, so only M_0 (full observation) can be solved; attention queries "
            "need modes: add \"modes\": [{\"name\": ..., \"attended\": [variables]}] to the spec, or import with "
            "\"modes\": \"by-variable\" (PRISM) or \"by-object\" (RDDL)")


class Planner:
    """Attention-based planning on one model (build once, query many).

    Parameters
    ----------
    model
        A validated ``CompiledMDP``.  Without attention modes only the full-observation baseline (``m0``) is
        answered; attention queries raise ``InvalidOptionError`` at ``/modes`` with a hint how to declare modes
        (unless ``include_null`` offers the null mode).
    convention
        Sensing convention of SPEC §4: ``"decision-full"`` (default) or ``"paper-formula"``.
    include_null
        Also offer the null mode (all variables attended) as options.
    disaggregation
        ``None`` (uniform, the default) or disaggregation weights for every ``M_k`` (SPEC §3): per flat state, or
        one distribution per variable.
    """

    def __init__(self, model: CompiledMDP, convention: str = "decision-full", include_null: bool = False,
                 disaggregation: Disaggregation | None = None) -> None:
        if convention not in CONVENTIONS:
            raise InvalidOptionError("/convention", f"unknown sensing convention {convention!r}; "
                                                    f"choose one of {list(CONVENTIONS)}")
        self.model = model
        self.convention = convention
        self.include_null = bool(include_null)
        self.disaggregation = disaggregation
        self._subpolicies: tuple[SubPolicy, ...] | None = None
        self._options: OptionModel | None = None
        self._task_options: OptionModel | None = None  # M_T with gamma = 1 of a temporal product (SPEC §9)
        self._m0: dict[tuple[str, float], FlatResult] = {}
        # weights -> (T, Vhat), the starts of later solves
        self._last_value: LRUCache[tuple[float, float], tuple[int, np.ndarray]] = LRUCache(START_CACHE_SIZE)
        self._results: LRUCache[tuple[int, tuple[float, float], str, float, bool], AttentionResult] = \
            LRUCache(RESULT_CACHE_SIZE)
        # weighted.policy_key -> (choice, Z, error), at most OBJECTIVES_CACHE_BYTES of choices
        self._objectives: LRUCache[Any, Any] = LRUCache(max(1, OBJECTIVES_CACHE_BYTES // (2 * max(1, model.n_states))))
        self.cache_hits = 0
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ pipeline steps
    def subpolicies(self, progress: Progress | None = None) -> tuple[SubPolicy, ...]:
        """``pi_k`` for every offered mode (optimal task policies of ``M_k``, SPEC §3 and §7)."""
        if self._subpolicies is None:
            t0 = time.perf_counter()
            modes = list(range(len(self.model.modes))) + ([-1] if self.include_null else [])
            if not modes:
                raise InvalidOptionError("/modes", NO_MODES)
            subs = []
            for i, k in enumerate(modes):
                check_progress(progress, i / len(modes), f"sub-policy of mode {k}")
                ab = attentional_mdp(self.model, k, self.disaggregation)
                sol = get_backend("dp").solve_flat(JointTransitions(ab.shape, ab.P), ab.r, ab.gamma, tol=SUBPOLICY_TOL)
                subs.append(SubPolicy(ab, sol.choice, sol.V, sol.bound))
            self._subpolicies = tuple(subs)
            self.timings["subpolicies"] = time.perf_counter() - t0
        return self._subpolicies

    def option_model(self, T: int, progress: Progress | None = None) -> OptionModel:
        """``M_T`` (cached; a larger ``T`` extends the cached model, a smaller one is a truncation of it)."""
        T = check_int(T, "/T")
        if self._options is None or self._options.T < T:
            subs = self.subpolicies(progress)
            t0 = time.perf_counter()
            self._options = option_model(self.model, subs, T, self.convention) if self._options is None \
                else self._options.with_T(T)
            self.timings["option_model"] = time.perf_counter() - t0
        return self._options.with_T(T)

    def m0(self, backend: str = "dp", tol: float = 1e-9) -> FlatResult:
        """Full-observation baseline ``M_0``: the optimal task policy of the model itself (cached)."""
        key = (backend, check_tol(tol))
        if key not in self._m0:
            self._m0[key] = solve_flat_model(self.model, backend=backend, tol=key[1])
        return self._m0[key]

    # ------------------------------------------------------------------ weighted (SPEC §4)
    def solve(self, T: int, weights: Sequence[float] = (0.7, 0.3), backend: str = "auto", tol: float = 1e-8,
              warm_start: bool = True, progress: Progress | None = None) -> AttentionResult:
        """Weighted attention-shift solve (SPEC §4); see ``solver.queries.weighted.solve_weighted``.

        Parameters
        ----------
        T
            Sustaining bound (options ``(k, t)``, ``t = 1..T``).
        weights
            ``(w_G, w_I)``, normalised to sum to 1.
        backend
            ``"auto"``, ``"dp"`` or ``"lp"``.
        tol
            Relative accuracy asked for the weighted value (the result's ``bound`` says what was certified).
        warm_start
            Start value iteration from the last ``Vhat`` solved with the same weights for a smaller ``T`` (a valid
            lower start since ``Vhat_T`` is non-decreasing in ``T``), else from the nearest solved weights at
            this ``T``; used by backends with the ``warm_start`` capability.
        """
        return self.solve_many(T, [weights], backend=backend, tol=tol, warm_start=warm_start, progress=progress)[0]

    def solve_many(self, T: int, weights: Sequence[Sequence[float]], backend: str = "auto", tol: float = 1e-8,
                   warm_start: bool = True, progress: Progress | None = None) -> tuple[AttentionResult, ...]:
        """``solve`` for several weight vectors at once (answer ``i`` for ``weights[i]``, each exactly what
        ``solve`` returns): cached answers are reused, the others are solved together on the one ``M_T``
        (``solver.queries.weighted.solve_weighted_many``)."""
        t_start = time.perf_counter()
        tol = check_tol(tol)
        ws = [normalise_weights(w) for w in weights]
        om = self.option_model(T, progress)
        name = option_backend(om, backend)
        keys = [(om.T, w, name, tol, bool(warm_start)) for w in ws]  # a cold solve is asked for its sweep count too
        missing = list(dict.fromkeys(k for k in keys if k not in self._results))
        self.cache_hits += len(keys) - sum(1 for k in keys if k in missing)
        found = {k: self._results[k] for k in keys if k not in missing}  # each read counts as a use (LRU)
        solved: Sequence[AttentionResult] = ()
        if missing:
            takes_start = warm_start and get_backend(name).capabilities.warm_start
            m0 = self.m0()
            starts = [self._warm_start(om, k[1], m0) if takes_start else None for k in missing]
            solved = solve_weighted_many(om, [k[1] for k in missing], backend=name, tol=tol, V0=starts,
                                         m0=m0.objectives if m0.status.ok else None, progress=progress,
                                         objectives=self._objectives)
        for k, res in zip(missing, solved, strict=True):
            if res.status.ok:
                self._last_value[k[1]] = (om.T, res.weighted_values.copy())  # bounded: a new weight a request
            found[k] = self._results[k] = replace(res, timings={**self.timings, **res.timings,
                                                               "total": time.perf_counter() - t_start})
        # results are deterministic and frozen: a repeated query is answered from memory
        return tuple(found[k] for k in keys)

    def _warm_start(self, om: OptionModel, w: tuple[float, float], m0: FlatResult) -> np.ndarray | None:
        """A start for value iteration on ``om`` (``M_T``): ``Vhat`` of the same weights at a ``T' <= T`` (a lower
        bound, SPEC §4), else from the solved weights at the same ``T`` nearest to ``w``:
        ``weighted.sublinear_start`` of the nearest on either side (an upper start), or with solved weights on one
        side only ``weighted.extrapolated_start`` of the two nearest there (a lower start; a lone one is scaled by
        ``sublinear_start``), else ``weighted.m0_start`` from ``M_0``'s values (an upper start; measured worse than
        ``Vhat_{T-1}`` where both exist: SysAdmin 1, ``T = 2..4``, 26-27 sweeps against 8-19).  Any start converges
        and the bound is checked after the solve, so a start only changes the sweep count."""
        T = om.T
        last = self._last_value.get(w)
        if last is not None and last[0] <= T:
            return last[1]
        same_T = [(np.array(v), vals) for v, (t, vals) in self._last_value.items() if t == T]
        below = sorted((p for p in same_T if p[0][0] < w[0]), key=lambda p: float(p[0][0]))
        above = sorted((p for p in same_T if p[0][0] > w[0]), key=lambda p: float(p[0][0]))
        near = [below[-1], above[0]] if below and above else below[-2:] or above[:2]
        if near:
            start = extrapolated_start if len(near) == 2 and not (below and above) else sublinear_start
            found = start([v for v, _ in near], [vals for _, vals in near], np.array(w))
            if found is not None:
                return found
        return m0_start(om, w, m0.V) if m0.status.ok else None

    # ------------------------------------------------------------------ multi-objective (SPEC §5)
    def constrained(self, T: int, maximize: str = "G", bounds: Sequence[Any] = (), method: str = "auto",
                    tol: float = 1e-6, progress: Progress | None = None) -> ConstrainedResult:
        """Best ``maximize`` objective of ``M_T`` subject to bounds like ``("K", "<=", 20.0)``; see
        ``solver.queries.constrained.constrained``."""
        return constrained(self.option_model(T, progress), maximize=maximize, bounds=bounds, method=method, tol=tol,
                           progress=progress)

    def pareto(self, T: int, objectives: Sequence[str] = ("G", "I"), tol: float = 1e-6, method: str = "auto",
               progress: Progress | None = None, executor: Executor | None = None) -> ParetoResult:
        """Every vertex of the Pareto boundary of the achievable objective set of ``M_T``; see
        ``solver.queries.pareto.pareto`` (``executor``: where each round's weighted solves run, e.g. a
        ``solver.run.executor.RayExecutor``; the front is the same on every executor)."""
        return pareto(self.option_model(T, progress), objectives=objectives, tol=tol, method=method,
                      progress=progress, executor=executor)

    def weight_grid(self, T: int, w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
                    progress: Progress | None = None) -> WeightGridResult:
        """The paper's weight sweep: one weighted solve per ``w_G`` (points, not the front)."""
        return weight_grid(self.option_model(T, progress), w_G=w_G, progress=progress)

    def sustaining_bound(self, T_max: int = 20, tol: float = 1e-6, weights: Sequence[float] = (0.7, 0.3),
                         progress: Progress | None = None) -> SustainResult:
        """Increase ``T`` with warm starts until ``Vhat_{T+1} - Vhat_T <= tol`` element-wise; see
        ``solver.queries.sustain.sustaining_bound``."""
        return sustaining_bound(self.option_model(1, progress), T_max=T_max, tol=tol, weights=weights,
                                progress=progress)

    def simulate(self, T: int, weights: Sequence[float] = (0.7, 0.3), episodes: int = 1000, seed: int = 0,
                 policy: OptionPolicy | RandomizedOptionPolicy | AttentionResult | ConstrainedResult | None = None,
                 horizon: int | None = None, progress: Progress | None = None) -> SimulationResult:
        """Monte-Carlo run of the hierarchical controller (the weighted optimum when ``policy`` is None); see
        ``solver.queries.simulate.simulate``."""
        om = self.option_model(T, progress)
        if policy is None:
            policy = self.solve(om.T, weights=weights, backend="dp")
        return simulate(om, policy, weights=weights, episodes=episodes, seed=seed, horizon=horizon, progress=progress)

    # ------------------------------------------------------------------ temporal tasks (SPEC §9)
    def task_options(self, T: int, progress: Progress | None = None) -> OptionModel:
        """``M_T`` with gamma = 1 of a temporal product (``solver.queries.temporal.undiscounted_options``, on the
        planner's sub-policies and convention), cached as ``option_model`` is (extended or truncated)."""
        T = check_int(T, "/T")
        if self._task_options is None or self._task_options.T < T:
            subs = self.subpolicies(progress)
            self._task_options = undiscounted_options(self.model, subs, T, self.convention) \
                if self._task_options is None else self._task_options.with_T(T)
        return self._task_options.with_T(T)

    def task_m0(self, objective: str = "probability", tol: float = 1e-6,
                progress: Progress | None = None) -> TaskResult:
        """Full observation: the largest ``P(satisfy)`` or the smallest expected steps; see
        ``solver.queries.temporal.task_m0``."""
        return task_m0(self.model, objective, tol=tol, progress=progress)

    def task_weighted(self, T: int, weights: Sequence[float] = (0.9, 0.1), tol: float = 1e-6,
                      progress: Progress | None = None) -> TaskResult:
        """The largest ``w_P P(satisfy) - w_K K`` over ``M_T``; see ``solver.queries.temporal.task_weighted``."""
        return task_weighted(self.model, self.task_options(T, progress), weights, tol=tol, progress=progress)

    def task_pareto(self, T: int, tol: float = 1e-6, progress: Progress | None = None) -> TaskFront:
        """The Pareto front of ``(P(satisfy), K)``; see ``solver.queries.temporal.task_pareto``."""
        return task_pareto(self.model, self.task_options(T, progress), tol=tol, progress=progress)

    def task_budget(self, T: int, budget: float, tol: float = 1e-6, progress: Progress | None = None) -> TaskBudget:
        """The largest ``P(satisfy)`` with ``K <= budget``; see ``solver.queries.temporal.task_budget``."""
        return task_budget(self.model, self.task_options(T, progress), budget, tol=tol, progress=progress)

    def task_sustain(self, weights: Sequence[float] = (0.9, 0.1), T_max: int = 20, increment: float = 1e-6,
                     progress: Progress | None = None) -> TaskSustain:
        """The smallest ``T`` after which longer options stop paying; see
        ``solver.queries.temporal.task_sustain``."""
        return task_sustain(self.model, self.task_options(1, progress), weights, T_max=T_max, increment=increment,
                            progress=progress)

    def simulate_task(self, T: int, weights: Sequence[float] = (0.9, 0.1), episodes: int = 1000, seed: int = 0,
                      tol: float = 1e-6, horizon: int = 10_000, progress: Progress | None = None
                      ) -> tuple[TaskResult, TaskSimulation]:
        """Monte-Carlo episodes of the weighted optimum of ``M_T`` (returned beside the estimates); see
        ``solver.queries.temporal.simulate_task``."""
        om = self.task_options(T, progress)
        res = task_weighted(self.model, om, weights, tol=tol, progress=progress)
        if not isinstance(res.policy, OptionPolicy) or not res.status.ok:
            raise InvalidOptionError("/weights", f"the weighted solve ended {res.status.value}: no policy to simulate")
        return res, simulate_task(self.model, om, res.policy, episodes=episodes, seed=seed, horizon=horizon,
                                  progress=progress)


__all__ = ["AttentionResult", "FlatResult", "Planner"]
