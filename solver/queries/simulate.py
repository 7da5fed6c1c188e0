"""Monte-Carlo simulation of the hierarchical controller of ``M_T`` in the real MDP (SPEC §4).

At a decision epoch the controller observes the full state and picks an option ``(k, t)`` (deterministically, or
by sampling a randomized stationary policy); for the next ``t`` steps it runs ``pi_k`` on the attended variables
only: the action is ``pi_k(y)`` with ``y`` formed from the values of ``I_k`` alone.  Sensing is paid as in SPEC §4:
the decision step senses every variable (``decision-full``; under ``paper-formula`` it already saves ``C_k``),
each sustaining step senses ``I_k`` and saves ``C_k``; nothing is sensed or earned in terminal states.

Episodes run in one vectorised batch: the next states of all episodes are drawn at once from the CSR rows of the
joint matrices (per-row cumulative sums and one ``searchsorted``), or, for a capture world kept in factored form,
from its robot and agent kernels.  Returns are discounted and truncated at the horizon ``h`` where
``gamma^h max|r| / (1 - gamma) < 1e-4`` (the truncation bound is reported).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..attention.options import OptionModel
from ..backends.base import Progress, check_progress
from ..common.checks import check_int, normalise_weights
from ..common.errors import InvalidOptionError
from ..common.results import jsonable
from .evaluation import evaluate_policy, evaluate_randomized
from .multi import ConstrainedResult
from .policy import OptionPolicy, RandomizedOptionPolicy
from .weighted import AttentionResult

SimulatedPolicy = OptionPolicy | RandomizedOptionPolicy | AttentionResult | ConstrainedResult

TRUNCATION = 1e-4  # gamma^h max|r| / (1 - gamma) below this
Z95 = 1.959963984540054
MAX_EPISODES = 10_000_000


@dataclass(frozen=True)
class Estimate:
    """Monte-Carlo mean of one objective with its standard error and 95% interval."""

    mean: float
    std_err: float
    ci95: tuple[float, float]

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"mean": self.mean, "std_err": self.std_err, "ci95": list(self.ci95)})


@dataclass(frozen=True)
class TraceStep:
    """One step of the traced episode."""

    time: int
    mode: str
    t: int  # length of the running option
    step: int  # 1 = decision step of the option, 2..t = sustaining steps
    full_sensing: bool
    state: dict[str, str]
    action: str

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"time": self.time, "mode": self.mode, "t": self.t, "step": self.step,
                         "full_sensing": self.full_sensing, "state": self.state, "action": self.action})


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Estimates of ``G, I, K`` (and the weighted value) at ``mu0`` with 95% confidence intervals.

    ``computed`` holds the exactly evaluated values of the simulated policy when known (for comparison); the
    trace is the first episode (its states on the user's values), ending at the terminal state or the horizon.
    """

    T: int
    weights: tuple[float, float]
    episodes: int
    seed: int
    horizon: int
    truncation_bound: float
    estimates: dict[str, Estimate]
    computed: dict[str, float]
    trace: tuple[TraceStep, ...]
    trace_terminal: bool
    policy_kind: str
    convention: str
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"kind": "estimate", "T": self.T, "weights": list(self.weights), "episodes": self.episodes,
                         "seed": self.seed,
                         "horizon": self.horizon, "truncation_bound": self.truncation_bound,
                         "estimates": {k: v.to_dict() for k, v in self.estimates.items()},
                         "computed": self.computed, "trace": [s.to_dict() for s in self.trace],
                         "trace_terminal": self.trace_terminal, "policy_kind": self.policy_kind,
                         "convention": self.convention, "solve_time": self.solve_time, "info": self.info})


def horizon_for(om: OptionModel, threshold: float = TRUNCATION) -> int:
    """Smallest ``h`` with ``gamma^h max|r| / (1 - gamma) < threshold`` (``r`` = task reward or full sensing cost)."""
    g = om.gamma
    rmax = max(float(np.abs(om.model.r_task).max(initial=0.0)), om.model.full_cost, 1e-300)
    h = math.log(threshold * (1.0 - g) / rmax) / math.log(g)
    return max(1, int(math.floor(h)) + 1)


def _policy_of(om: OptionModel, policy: SimulatedPolicy
               ) -> tuple[np.ndarray | None, np.ndarray | None, str, dict[str, float]]:
    """(choice or None, probs or None, kind, exact values at mu0) of whatever policy object was given."""
    labels = tuple(om.option_labels())
    if isinstance(policy, ConstrainedResult):
        if policy.policy is None:
            raise InvalidOptionError("/policy", f"the constrained query has no policy (status "
                                                f"{policy.status.value})")
        policy = policy.policy
    if isinstance(policy, AttentionResult):
        policy = policy.policy
    if isinstance(policy, OptionPolicy):
        if tuple(policy.options) != labels:
            raise InvalidOptionError("/policy", f"the policy's options {len(policy.options)} do not match M_T's "
                                                f"({len(labels)}, T = {om.T})")
        choice = np.asarray(policy.choice, dtype=np.int64)
        GIK, _ = evaluate_policy(om, choice)
        return choice, None, "deterministic", {k: float(om.model.mu0 @ GIK[:, j]) for j, k in enumerate("GIK")}
    if isinstance(policy, RandomizedOptionPolicy):
        if tuple(policy.options) != labels:
            raise InvalidOptionError("/policy", f"the policy's options do not match M_T's (T = {om.T})")
        X, _ = evaluate_randomized(om, policy.probs)
        return None, np.asarray(policy.probs, dtype=float), "randomized", \
            {k: float(om.model.mu0 @ X[:, j]) for j, k in enumerate("GIK")}
    raise InvalidOptionError("/policy", f"cannot simulate a {type(policy).__name__}: give an OptionPolicy, a "
                                        f"RandomizedOptionPolicy, an AttentionResult or a ConstrainedResult")


def simulate(om: OptionModel, policy: SimulatedPolicy, weights: Sequence[float] = (0.7, 0.3), episodes: int = 1000,
             seed: int = 0, horizon: int | None = None, progress: Progress | None = None) -> SimulationResult:
    """Run the hierarchical controller of ``M_T`` for many episodes and estimate ``G, I, K``.

    Parameters
    ----------
    om
        The option model ``M_T`` the policy belongs to.
    policy
        An ``OptionPolicy``, an ``AttentionResult``, a ``RandomizedOptionPolicy`` or a ``ConstrainedResult`` (its
        stationary randomized policy).
    weights
        ``(w_G, w_I)`` of the reported weighted value.
    episodes
        Number of episodes (one vectorised batch).
    seed
        Seed of the ``numpy`` random generator (same seed, same answer).
    horizon
        Steps per episode; default: the smallest with ``gamma^h max|r| / (1 - gamma) < 1e-4``.
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.

    Returns
    -------
    SimulationResult
        Means, standard errors and 95% intervals of ``G, I, K, weighted``, the exact values of the policy, the
        truncation bound and the attention trace of the first episode.
    """
    t0 = time.perf_counter()
    w = normalise_weights(weights)
    episodes = check_int(episodes, "/episodes", 1, MAX_EPISODES)
    seed = check_int(seed, "/seed", 0)
    T = om.T
    model = om.model
    h = horizon_for(om) if horizon is None else check_int(horizon, "/horizon")
    choice, probs, kind, computed = _policy_of(om, policy)
    computed = dict(computed)
    computed["weighted"] = w[0] * computed["G"] + w[1] * computed["I"]
    g = om.gamma
    rmax = max(float(np.abs(model.r_task).max(initial=0.0)), model.full_cost)
    trunc = g ** h * rmax / (1.0 - g)
    sampler = model.transitions

    rng = np.random.default_rng(int(seed))
    E = int(episodes)
    S = model.n_states
    # The controller's view: per mode, the attended variables' value indices -> abstract state -> action.
    modes = [sub.abstraction for sub in om.subpolicies]
    acts = [np.asarray(sub.action_of_y, dtype=np.int64) for sub in om.subpolicies]
    saving = np.asarray(om.saving, dtype=float)
    full = model.full_cost
    dec_saves = om.convention == "paper-formula"
    terminal = model.terminal
    cum = None
    if probs is not None:
        cum = np.cumsum(np.where(om.active[:, None], probs, 0.0), axis=1)

    x = rng.choice(S, size=E, p=model.mu0).astype(np.int64)
    mode = np.zeros(E, dtype=np.int64)
    length = np.zeros(E, dtype=np.int64)  # t of the running option
    step = np.zeros(E, dtype=np.int64)  # steps of the option taken so far (0 = decision due)
    G = np.zeros(E)
    I = np.zeros(E)
    K = np.zeros(E)
    disc = 1.0
    trace: list[TraceStep] = []
    trace_terminal = False
    for tau in range(h):
        alive = ~terminal[x]
        if not alive.any():
            break
        due = alive & ((step == 0) | (step >= length))
        if due.any():
            xs = x[due]
            if cum is None:
                o = choice[xs]  # type: ignore[index]
            else:
                u = rng.random(xs.size)
                o = np.minimum((cum[xs] <= u[:, None] * cum[xs, -1:]).sum(axis=1), om.n_options - 1)
            if (o < 0).any():
                raise InvalidOptionError("/policy", "the policy has no option in a reached decision state")
            mode[due], length[due], step[due] = o // om.T, o % om.T + 1, 0
        a = np.zeros(E, dtype=np.int64)
        for k, ab in enumerate(modes):  # pi_k on the attended variables only
            sel = alive & (mode == k)
            if sel.any():
                comps = np.unravel_index(x[sel], model.shape)
                y = np.ravel_multi_index(tuple(comps[i] for i in ab.attended), ab.shape)
                a[sel] = acts[k][y]
        r = model.r_task[a, x]
        first = step == 0
        save = np.where(first & ~np.bool_(dec_saves), 0.0, saving[mode])
        G += np.where(alive, disc * r, 0.0)
        I += np.where(alive, disc * save, 0.0)
        K += np.where(alive, disc * (full - save), 0.0)
        if alive[0]:
            ab = modes[int(mode[0])]
            trace.append(TraceStep(tau, ab.name, int(length[0]), int(step[0]) + 1, bool(first[0]),
                                   model.state_values(int(x[0])), model.actions[int(a[0])]))
        nxt = x.copy()
        if alive.any():
            nxt[alive] = sampler.sample(x[alive], a[alive], rng)
        x = nxt
        step = np.where(alive, step + 1, step)
        disc *= g
        if tau % 16 == 0:
            check_progress(progress, min(0.99, (tau + 1) / h), f"simulating step {tau + 1}/{h}")
    trace_terminal = bool(terminal[x[0]])
    weighted = w[0] * G + w[1] * I
    est = {}
    for name, arr in (("G", G), ("I", I), ("K", K), ("weighted", weighted)):
        mean = float(arr.mean())
        se = float(arr.std(ddof=1) / math.sqrt(E)) if E > 1 else math.inf
        est[name] = Estimate(mean, se, (mean - Z95 * se, mean + Z95 * se))
    info = {"steps_simulated": int(tau + 1) if h else 0, "sampler": type(sampler).__name__}
    return SimulationResult(int(T), w, E, int(seed), h, trunc, est, computed, tuple(trace), trace_terminal, kind,
                            om.convention, time.perf_counter() - t0, info)


__all__ = ["Estimate", "SimulationResult", "TraceStep", "horizon_for", "simulate"]
