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
from ..model.factored import FactoredMDP
from .constrained import ConstrainedResult
from .evaluation import evaluate_policy, evaluate_randomized
from .policy import OptionChooser, OptionPolicy, OptionView, RandomizedOptionPolicy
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


def episode_horizon(gamma: float, rmax: float, threshold: float = TRUNCATION) -> int:
    """Smallest ``h`` with ``gamma^h rmax / (1 - gamma) < threshold`` (the one truncation rule)."""
    h = math.log(threshold * (1.0 - gamma) / max(rmax, 1e-300)) / math.log(gamma)
    return max(1, int(math.floor(h)) + 1)


def horizon_for(om: OptionModel | FactoredMDP, threshold: float = TRUNCATION) -> int:
    """Smallest ``h`` with ``gamma^h max|r| / (1 - gamma) < threshold`` (``r`` = task reward or full sensing cost;
    for a factored model the reward terms' bound)."""
    return episode_horizon(om.gamma, _rmax(om), threshold)


def _rmax(model: OptionModel | FactoredMDP) -> float:
    if isinstance(model, FactoredMDP):
        return max(model.reward_bound, model.full_cost)
    return max(float(np.abs(model.model.r_task).max(initial=0.0)), model.model.full_cost)


def _policy_of(model: OptionModel | FactoredMDP, policy: Any
               ) -> tuple[OptionView, OptionChooser, str, dict[str, float]]:
    """(what the options run, what chooses them, kind, exact values at mu0 when known) of a policy object."""
    if isinstance(model, FactoredMDP):
        return (*online_view(model, policy), "online", {})
    om = model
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
        GIK, _ = evaluate_policy(om, np.asarray(policy.choice, dtype=np.int64))
        return OptionView.of_option_model(om), policy, "deterministic", \
            {k: float(om.model.mu0 @ GIK[:, j]) for j, k in enumerate("GIK")}
    if isinstance(policy, RandomizedOptionPolicy):
        if tuple(policy.options) != labels:
            raise InvalidOptionError("/policy", f"the policy's options do not match M_T's (T = {om.T})")
        X, _ = evaluate_randomized(om, policy.probs)
        return OptionView.of_option_model(om), policy, "randomized", \
            {k: float(om.model.mu0 @ X[:, j]) for j, k in enumerate("GIK")}
    if hasattr(policy, "option_view"):
        raise InvalidOptionError("/policy", "an online planner runs in its own factored model: give that "
                                            "FactoredMDP (planner.model), not an option model")
    raise InvalidOptionError("/policy", f"cannot simulate a {type(policy).__name__}: give an OptionPolicy, a "
                                        f"RandomizedOptionPolicy, an AttentionResult, a ConstrainedResult or (with "
                                        f"its FactoredMDP) an online planner")


def online_view(fm: FactoredMDP, policy: Any) -> tuple[OptionView, OptionChooser]:
    """The view and chooser of an online planner of ``fm`` (an ``OptionChooser`` with ``option_view()`` and
    ``model``: ``solver.queries.online.OnlinePlanner``), checked to plan in that very model."""
    if not (isinstance(policy, OptionChooser) and hasattr(policy, "option_view")):
        raise InvalidOptionError("/policy", f"a factored model is run by an online planner "
                                            f"(solver.queries.online.OnlinePlanner), not a {type(policy).__name__}")
    if getattr(policy, "model", None) is not fm:
        raise InvalidOptionError("/policy", "the online planner plans in another model: give its own "
                                            "(planner.model)")
    return policy.option_view(), policy


class _FlatWorld:
    """Episodes in the compiled MDP: flat state indices, one generator for every draw (one vectorised batch:
    the initial states, then per step the decisions' uniforms and the successors from the CSR rows)."""

    progress_every = 16

    def __init__(self, om: OptionModel, seed: int, first: int) -> None:
        self.model = om.model
        self.sampler = om.model.transitions
        self.rng = np.random.default_rng(int(seed) if first == 0 else [int(seed), int(first)])
        self.name = type(self.sampler).__name__

    def initial(self, E: int) -> np.ndarray:
        return self.rng.choice(self.model.n_states, size=E, p=self.model.mu0).astype(np.int64)

    def full(self, x: np.ndarray) -> np.ndarray:
        return np.stack(np.unravel_index(x, self.model.shape), axis=1).astype(np.int64)

    def terminal(self, x: np.ndarray) -> np.ndarray:
        return self.model.terminal[x]

    def reward(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.model.r_task[a, x]

    def draws(self, n: int) -> np.ndarray:
        return self.rng.random(n)

    def sample(self, x: np.ndarray, a: np.ndarray, alive: np.ndarray) -> np.ndarray:
        nxt = x.copy()
        if alive.any():
            nxt[alive] = self.sampler.sample(x[alive], a[alive], self.rng)
        return nxt

    def values(self, x: np.ndarray, e: int) -> dict[str, str]:
        return self.model.state_values(int(x[e]))


class _FactoredWorld:
    """Episodes in a factored model's DBN (ancestral sampling, SPEC §10): full states ``(E, n)``; episode ``e``
    draws from its own generator seeded by ``(seed, e)``, so any range of episodes is the same wherever it runs."""

    progress_every = 1

    def __init__(self, fm: FactoredMDP, seed: int, first: int) -> None:
        self.model = fm
        self.seed, self.first = int(seed), int(first)
        self.rngs: list[np.random.Generator] = []
        self.name = "FactoredMDP.sample"

    def initial(self, E: int) -> np.ndarray:
        self.rngs = [np.random.default_rng([self.seed, self.first + e]) for e in range(E)]
        return np.concatenate([self.model.initial(1, r) for r in self.rngs]).astype(np.int64)

    def full(self, x: np.ndarray) -> np.ndarray:
        return x

    def terminal(self, x: np.ndarray) -> np.ndarray:
        return self.model.is_terminal(x)

    def reward(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.model.reward(x, a)

    def draws(self, n: int) -> np.ndarray:  # pragma: no cover - no randomized policy runs in a factored model
        raise InvalidOptionError("/policy", "a randomized policy needs an option model")

    def sample(self, x: np.ndarray, a: np.ndarray, alive: np.ndarray) -> np.ndarray:
        nxt = x.copy()
        idx = np.flatnonzero(alive)
        if idx.size:
            U = np.stack([self.rngs[e].random(self.model.n_vars) for e in idx], axis=1)
            nxt[idx] = self.model.sample(x[idx], a[idx], U=U)
        return nxt

    def values(self, x: np.ndarray, e: int) -> dict[str, str]:
        return self.model.state_values(x[e])


@dataclass(frozen=True)
class EpisodeReturns:
    """The discounted ``G, I, K`` of a range of episodes (one entry each, in episode order), the trace of episode
    0 when the range starts there, and the decisions' counts (``decisions``, ``seconds`` and ``simulations`` of
    the online planner's, when it reports them)."""

    first: int
    G: np.ndarray
    I: np.ndarray
    K: np.ndarray
    trace: tuple[TraceStep, ...]
    trace_terminal: bool
    steps: int
    decisions: int
    decision_seconds: float
    decision_simulations: int


def run_episodes(model: OptionModel | FactoredMDP, policy: Any, episodes: int, seed: int = 0,
                 horizon: int | None = None, first: int = 0, progress: Progress | None = None) -> EpisodeReturns:
    """Episodes ``first .. first + episodes - 1`` of the hierarchical controller (``simulate``'s loop, without the
    summary).  In a factored model each episode has its own draws (seeded by ``(seed, episode)``) and the
    decisions are keyed ``(episode, time)``: the returns of a range do not depend on which other ranges run, so
    ranges run apart and concatenated are the run of the whole (``solver.batch.simulate_episodes``).  In an option
    model a range is one vectorised batch drawn from one generator (``seed``, or ``(seed, first)`` for a range
    that starts later): its episodes are not those of a longer run."""
    view, chooser, _, _ = _policy_of(model, policy)
    return _run(model, view, chooser, check_int(episodes, "/episodes", 1, MAX_EPISODES), check_int(seed, "/seed", 0),
                horizon_for(model) if horizon is None else check_int(horizon, "/horizon"),
                check_int(first, "/first", 0), progress)


def _run(model: OptionModel | FactoredMDP, view: OptionView, chooser: OptionChooser, E: int, seed: int, h: int,
         first: int, progress: Progress | None) -> EpisodeReturns:
    world: _FlatWorld | _FactoredWorld = _FactoredWorld(model, seed, first) if isinstance(model, FactoredMDP) \
        else _FlatWorld(model, seed, first)
    g = model.gamma
    dec_saves = view.convention == "paper-formula"
    x = world.initial(E)
    opt = np.zeros(E, dtype=np.int64)  # the running option
    length = np.zeros(E, dtype=np.int64)  # its t
    step = np.zeros(E, dtype=np.int64)  # steps of the option taken so far (0 = decision due)
    G, I, K = np.zeros(E), np.zeros(E), np.zeros(E)
    disc = 1.0
    trace: list[TraceStep] = []
    decisions, dec_s, dec_sims = 0, 0.0, 0
    episode_ids = first + np.arange(E, dtype=np.int64)
    tau = -1
    for tau in range(h):
        alive = ~world.terminal(x)
        if not alive.any():
            break
        X = world.full(x)
        due = alive & ((step == 0) | (step >= length))
        if due.any():
            u = world.draws(int(due.sum())) if chooser.needs_draw else None
            keys = np.stack([episode_ids[due], np.full(int(due.sum()), tau, dtype=np.int64)], axis=1)
            o = np.asarray(chooser.choose(X[due], keys, u), dtype=np.int64)
            if (o < 0).any():
                raise InvalidOptionError("/policy", "the policy has no option in a reached decision state")
            opt[due], length[due], step[due] = o, view.option_length[o], 0
            for d in getattr(chooser, "last_decisions", ()):
                decisions += 1
                dec_s += d.seconds
                dec_sims += d.simulations
        a = np.zeros(E, dtype=np.int64)
        a[alive] = view.action(opt[alive], X[alive])
        r = world.reward(x, a)
        first_step = step == 0
        save = np.where(first_step & ~np.bool_(dec_saves), 0.0, view.saving[view.option_mode[opt]])
        G += np.where(alive, disc * r, 0.0)
        I += np.where(alive, disc * save, 0.0)
        K += np.where(alive, disc * (view.full_cost - save), 0.0)
        if first == 0 and alive[0]:
            k, t = view.option(int(opt[0]))
            trace.append(TraceStep(tau, view.mode_names[k], t, int(step[0]) + 1, bool(first_step[0]),
                                   world.values(x, 0), view.actions[int(a[0])]))
        x = world.sample(x, a, alive)
        step = np.where(alive, step + 1, step)
        disc *= g
        if tau % world.progress_every == 0:
            check_progress(progress, min(0.99, (tau + 1) / h), f"simulating step {tau + 1}/{h}")
    trace_terminal = bool(world.terminal(x[:1])[0]) if first == 0 else False
    return EpisodeReturns(first, G, I, K, tuple(trace), trace_terminal, tau + 1 if h else 0, decisions, dec_s,
                          dec_sims)


def summarise(model: OptionModel | FactoredMDP, policy: Any, parts: Sequence[EpisodeReturns],
              weights: Sequence[float], seed: int, horizon: int, solve_time: float) -> SimulationResult:
    """One ``SimulationResult`` from the returns of consecutive ranges of episodes (``run_episodes``)."""
    view, _, kind, computed = _policy_of(model, policy)
    return _summary(model, policy, view, kind, computed, parts, weights, seed, horizon, solve_time)


def _summary(model: OptionModel | FactoredMDP, policy: Any, view: OptionView, kind: str, computed: dict[str, float],
             parts: Sequence[EpisodeReturns], weights: Sequence[float], seed: int, horizon: int,
             solve_time: float) -> SimulationResult:
    w = normalise_weights(weights)
    computed = dict(computed)
    if computed:
        computed["weighted"] = w[0] * computed["G"] + w[1] * computed["I"]
    parts = sorted(parts, key=lambda p: p.first)
    G, I, K = (np.concatenate([getattr(p, n) for p in parts]) for n in "GIK")
    E = G.size
    est = {}
    for name, arr in (("G", G), ("I", I), ("K", K), ("weighted", w[0] * G + w[1] * I)):
        mean = float(arr.mean())
        se = float(arr.std(ddof=1) / math.sqrt(E)) if E > 1 else math.inf
        est[name] = Estimate(mean, se, (mean - Z95 * se, mean + Z95 * se))
    g = model.gamma
    trunc = g ** horizon * _rmax(model) / (1.0 - g)
    head = parts[0]
    info: dict[str, Any] = {"steps_simulated": max(p.steps for p in parts),
                            "sampler": "FactoredMDP.sample" if isinstance(model, FactoredMDP)
                            else type(model.model.transitions).__name__}
    if kind == "online":
        n_dec = sum(p.decisions for p in parts)
        info.update({"decisions": n_dec,
                     "mean_decision_seconds": sum(p.decision_seconds for p in parts) / max(1, n_dec),
                     "mean_decision_simulations": sum(p.decision_simulations for p in parts) / max(1, n_dec),
                     "planner": policy.describe()})
    return SimulationResult(int(view.T), w, E, int(seed), int(horizon), trunc, est, computed, head.trace,
                            head.trace_terminal, kind, view.convention, solve_time, info)


def simulate(om: OptionModel | FactoredMDP, policy: SimulatedPolicy | OptionChooser,
             weights: Sequence[float] = (0.7, 0.3), episodes: int = 1000, seed: int = 0, horizon: int | None = None,
             progress: Progress | None = None) -> SimulationResult:
    """Run the hierarchical controller for many episodes and estimate ``G, I, K``.

    Parameters
    ----------
    om
        Where the episodes run: the option model ``M_T`` the policy belongs to, or, for an online planner
        (``solver.queries.online.OnlinePlanner``), the factored model it plans in (``planner.model``; its DBN's
        ancestral sampler draws the episodes, SPEC §10).
    policy
        An ``OptionPolicy``, an ``AttentionResult``, a ``RandomizedOptionPolicy`` or a ``ConstrainedResult`` (its
        stationary randomized policy); with a ``FactoredMDP``, an online planner.  Each is an ``OptionChooser``:
        asked for the option to start at each full observation, keyed ``(episode, time)``.
    weights
        ``(w_G, w_I)`` of the reported weighted value.
    episodes
        Number of episodes (one vectorised batch).
    seed
        Seed of the ``numpy`` random generator (same seed, same answer); in a factored model episode ``e`` draws
        from the generator of ``(seed, e)``.
    horizon
        Steps per episode; default: the smallest with ``gamma^h max|r| / (1 - gamma) < 1e-4``.
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.

    Returns
    -------
    SimulationResult
        Means, standard errors and 95% intervals of ``G, I, K, weighted``, the exact values of an offline policy
        (an online one has none), the truncation bound and the attention trace of the first episode; for an online
        planner ``info`` has its decisions, their mean time and particles.
    """
    t0 = time.perf_counter()
    w = normalise_weights(weights)
    E = check_int(episodes, "/episodes", 1, MAX_EPISODES)
    seed = check_int(seed, "/seed", 0)
    h = horizon_for(om) if horizon is None else check_int(horizon, "/horizon")
    view, chooser, kind, computed = _policy_of(om, policy)
    part = _run(om, view, chooser, E, seed, h, 0, progress)
    return _summary(om, policy, view, kind, computed, [part], w, seed, h, time.perf_counter() - t0)


__all__ = ["EpisodeReturns", "Estimate", "SimulationResult", "TraceStep", "horizon_for", "online_view", "run_episodes",
           "simulate", "summarise"]
