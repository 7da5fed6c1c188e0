"""Online attention-shift planning (issue 25): choose the next option ``(k, t)`` from the current full state.

Offline, attnplan solves ``M_T`` over every state; beyond about 2^24 states it cannot start.  The sub-policies are
small even then (each ``M_k`` lives on its attended variables, ``solver.attention.factored``), and what is left is
the decision taken at each full observation: which option to run next.  ``OnlinePlanner`` takes it from the
current state alone, by Monte-Carlo rollouts through the DBN's ancestral sampler (``FactoredMDP.sample``):

- **Candidates**: every option ``(k, t)`` of ``M_T`` (SPEC §4), ``k`` major, ``t`` minor.
- **Estimate of an option** ``Q(x, (k, t))``: particles start at ``x``, run ``pi_k`` for ``t`` steps (the option),
  then the *base policy* until ``depth`` steps from the decision, then add a leaf value; every step earns
  ``w_G r_task + w_I saving`` (the saving as SPEC §4's convention credits it), discounted.  This is sparse sampling
  of depth one over options with rollouts (a rollout algorithm in Bertsekas' sense: its choice is at least as good
  as the base policy's, up to the estimates' error).
- **Base policy and leaf**, from the sub-policies' values: at a decision state ``x`` the base policy runs the option
  ``(k*, T)`` with ``k* = argmax_k w_G V_k(f_k(x)) + w_I Ibar_k`` (``V_k``: ``M_k``'s optimal value;
  ``Ibar_k``: the saving of repeating ``(k, T)`` for ever, ``C_k sum_{j in saved steps} gamma^{j-1} /
  (1 - gamma^T)``); the leaf value of a state is that same maximum.  Both cost a table lookup per particle.
- **Anytime, with a budget**: rounds of ``batch`` particles per candidate still in the race, with *common random
  numbers* (every candidate's particles use the same draws in a round, so differences are estimated with less
  noise); after each round a candidate whose mean is below the best's by more than ``race`` times the combined
  standard error of the two leaves the race.  The rounds stop at ``simulations`` particles in all, or before
  a round that would pass ``time_limit`` seconds (each round's batch is cut to the time left at the last round's
  measured cost; a first decision starts with a pilot round of one particle per candidate), or when one candidate
  is left.  The choice is the best mean,
  ties by option order (SPEC §7).  Given a seed and a simulation budget the choice is deterministic (a time limit
  makes it depend on the machine's speed: the number of rounds is reported).

The planner is a policy like an offline one (``solver.queries.policy.OptionChooser``: ``choose`` at a full
observation, keyed ``(episode, time)``, and ``option_view``: what its options run): ``simulate(planner.model,
planner)`` runs its episodes and ``Controller(planner.model, planner)`` steps it for a robot, with the sensing
actually paid accounted as SPEC §4 charges it (``c_all`` on each decision step and the watched cost on each
sustaining step under ``decision-full``; ``K = F - I``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..attention.factored import FactoredSubPolicy, ProductWeights, factored_attentional_mdp
from ..attention.options import CONVENTIONS
from ..backends import get_backend
from ..common.checks import check_int, normalise_weights
from ..common.errors import InvalidOptionError
from ..common.params import QUERY_PARAMS
from ..model.factored import FactoredMDP
from ..model.transitions import JointTransitions
from .policy import OptionView

__all__ = ["FULL_OBSERVATION", "SUBPOLICY_TOL", "OnlineDecision", "OnlinePlanner", "default_depth",
           "factored_subpolicies"]

_P = QUERY_PARAMS["online"]  # defaults, ranges and meanings of the parameters (solver/common/params.py)

# The sub-policies' accuracy (SPEC §3: policy iteration to a Bellman-residual bound of 1e-11; the offline planner's
# ``solver.planner.SUBPOLICY_TOL`` is the same number, on a floor this module cannot import).
SUBPOLICY_TOL = 1e-11
# The one pseudo mode of the full-observation planner: every variable attended, options are primitive actions.
FULL_OBSERVATION = "full-observation"


def factored_subpolicies(fm: FactoredMDP, weights: ProductWeights | None = None) -> tuple[FactoredSubPolicy, ...]:
    """``pi_k`` of every declared mode, each solved on its joint-free ``M_k`` (SPEC §3 and §7) by the DP backend."""
    if not fm.modes:
        raise InvalidOptionError("/modes", "online attention planning needs attention modes: add \"modes\" to the "
                                           "spec (or import RDDL with \"modes\": \"by-object\")")
    subs = []
    for k in range(len(fm.modes)):
        ab = factored_attentional_mdp(fm, k, weights)
        sol = get_backend("dp").solve_flat(JointTransitions(ab.shape, ab.P), ab.r, ab.gamma, tol=SUBPOLICY_TOL)
        subs.append(FactoredSubPolicy(ab, np.asarray(sol.choice, dtype=np.int64), np.asarray(sol.V), float(sol.bound)))
    return tuple(subs)


class _Draws:
    """The uniform draws of a batch, step by step: ``base[j]`` (``(n, 1.., W)``) repeated over the candidates
    (``reps``) only when step ``j`` is taken, so every candidate's particles see the same draws (common random
    numbers) without holding ``steps x candidates`` copies."""

    def __init__(self, base: np.ndarray, reps: tuple[int, ...]) -> None:
        self.base, self.reps = base, reps

    def __getitem__(self, j: int) -> np.ndarray:
        b = self.base[j]
        return np.tile(b, (1,) + self.reps).reshape(b.shape[0], -1)


def default_depth(gamma: float) -> int:
    """Steps a rollout looks ahead when ``depth`` is not given: the smallest ``D`` with ``gamma^D <= 0.01`` (the leaf
    value carries what is left)."""
    return max(1, math.ceil(math.log(0.01) / math.log(gamma)))


@dataclass(frozen=True)
class OnlineDecision:
    """The planner's answer at one decision state.

    ``option``: index into ``OnlinePlanner.options`` (``(mode, t)``, ``k`` major) or, with ``full_observation``, an
    action index; ``q``/``std_err``: each candidate's estimated value and standard error (of the last round it
    ran in); ``simulations``: particles run in all; ``rounds``; ``left``: candidates still in the race at the end.
    """

    option: int
    q: np.ndarray
    std_err: np.ndarray
    simulations: int
    rounds: int
    left: int
    seconds: float


class OnlinePlanner:
    """Chooses options ``(k, t)`` online by rollouts through the DBN (see the module docstring).

    Parameters
    ----------
    model
        The factored model (``solver.model.spec.factored_model``).
    T
        Sustaining bound: candidates ``(k, t)``, ``t = 1..T``.
    weights
        ``(w_G, w_I)``, normalised (SPEC §4).
    convention
        ``"decision-full"`` or ``"paper-formula"`` (SPEC §4): which steps' savings are credited.
    simulations
        Particles per decision, summed over the candidates (the budget; at least one round always runs).
    time_limit
        Seconds per decision (checked between rounds), or None.
    depth
        Steps from the decision to the leaf (default ``default_depth(gamma)``; at least ``T``).
    batch
        Particles per candidate per round.
    race
        A candidate leaves the race when its mean is below the best's by more than ``race`` standard errors of
        their paired difference.
    seed
        Seed of every draw (with the decision's key: ``(episode, time)`` in the episode runners).
    full_observation
        Plan over primitive actions at every step instead (every variable sensed at no cost, no saving): the
        baseline of the price of attention; the same rollouts, base policy and leaf.
    levels, width
        Sparse sampling over options below the root: with ``levels = L > 0`` a root sample runs its candidate once
        and values the state it reaches by ``max_c`` of ``width`` samples per candidate, recursively, the rollouts
        of ``batch`` particles per candidate at the bottom (``levels = 0``: the rollouts alone).  The error of the
        rollouts' estimate is discounted by at least ``gamma^L``: with ``L`` and the widths large the choice is
        the optimal ``M_T`` option (tested on small models against the offline solver); the cost grows as
        ``(candidates x width)^L``.
    subpolicies
        The sub-policies (default: ``factored_subpolicies(model, disaggregation)``).
    """

    def __init__(self, model: FactoredMDP, T: int = _P["T"].default, weights: Sequence[float] = _P["weights"].default,
                 convention: str = _P["convention"].default, simulations: int = _P["simulations"].default,
                 time_limit: float | None = _P["time_limit"].default, depth: int | None = _P["depth"].default,
                 batch: int = _P["batch"].default, race: float = _P["race"].default, seed: int = _P["seed"].default,
                 full_observation: bool = _P["full_observation"].default, levels: int = _P["levels"].default,
                 width: int = _P["width"].default,
                 subpolicies: Sequence[FactoredSubPolicy] | None = None,
                 disaggregation: ProductWeights | None = None) -> None:
        if convention not in CONVENTIONS:
            raise InvalidOptionError("/convention", f"unknown sensing convention {convention!r}; choose one of "
                                                    f"{list(CONVENTIONS)}")
        self.model = fm = model
        self.T = check_int(T, "/T", 1)
        self.weights = normalise_weights(weights)
        self.convention = convention
        self.simulations = check_int(simulations, "/simulations", 1)
        if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, int | float)
                                       or not math.isfinite(time_limit) or time_limit <= 0):
            raise InvalidOptionError("/time_limit", f"must be a number of seconds > 0, got {time_limit!r}")
        self.time_limit = None if time_limit is None else float(time_limit)
        self.depth = max(self.T, default_depth(fm.gamma) if depth is None else check_int(depth, "/depth", 1))
        self.batch = check_int(batch, "/batch", 1)
        if isinstance(race, bool) or not isinstance(race, int | float) or not math.isfinite(race) or race < 0:
            raise InvalidOptionError("/race", f"must be a number >= 0, got {race!r}")
        self.race = float(race)
        self.seed = check_int(seed, "/seed", 0)
        if not isinstance(full_observation, bool | np.bool_):
            raise InvalidOptionError("/full_observation", f"must be a boolean, got {full_observation!r}")
        self.full_observation = bool(full_observation)
        self.levels = check_int(levels, "/levels", 0)
        self.width = check_int(width, "/width", 1)
        self.subpolicies = tuple(subpolicies) if subpolicies is not None else factored_subpolicies(fm, disaggregation)
        if len(self.subpolicies) != len(fm.modes):
            raise InvalidOptionError("/subpolicies", f"one sub-policy per mode ({len(fm.modes)})")
        m = len(self.subpolicies)
        self.mode_names = tuple(s.abstraction.name for s in self.subpolicies)
        self.options: tuple[tuple[str, int], ...] = tuple((self.mode_names[k], t) for k in range(m)
                                                          for t in range(1, self.T + 1))
        # Sensing: every step of the full-observation planner senses all at no cost (nothing to save).
        self.saving = np.zeros(m) if self.full_observation else np.array([fm.mode_saving(k) for k in range(m)])
        g = fm.gamma
        # Ibar_k: the saving of repeating (k, T) for ever (decision-full: steps 2..T of each option; paper: 1..T)
        first = 1 if self.convention == "decision-full" else 0
        per_option = sum(g ** j for j in range(first, self.T))
        self.base_saving = self.saving * per_option / (1.0 - g ** self.T)
        self._base_t = 1 if self.full_observation else self.T
        # Vectorised sub-policy lookup: attended variables padded to L (padding reads column 0 with stride 0)
        L = max(len(s.abstraction.attended) for s in self.subpolicies)
        self._att = np.zeros((m, L), dtype=np.int64)
        self._stride = np.zeros((m, L), dtype=np.int64)
        sizes = [s.abstraction.n_states for s in self.subpolicies]
        self._offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        for k, s in enumerate(self.subpolicies):
            att = s.abstraction.attended
            st = np.cumprod((1,) + tuple(s.abstraction.shape[::-1]))[:-1][::-1]
            self._att[k, :len(att)] = att
            self._stride[k, :len(att)] = st
        self._act = np.concatenate([s.action_of_y for s in self.subpolicies]).astype(np.int64)
        self._root_cost: float | None = None  # seconds of one root particle of one candidate (the last round's)
        self._val = np.concatenate([s.value_of_y for s in self.subpolicies])
        self.last_decisions: tuple[OnlineDecision, ...] = ()

    # ------------------------------------------------------------------ candidates
    @property
    def n_candidates(self) -> int:
        return self.model.n_actions if self.full_observation else len(self.options)

    def option(self, o: int) -> tuple[int, int]:
        """Option index -> ``(mode index, t)``."""
        return o // self.T, o % self.T + 1

    # ------------------------------------------------------------------ vectorised pieces
    def _abstract(self, Xp: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """Flat index into the concatenated ``Y_k`` tables of each particle's own mode."""
        rows = np.arange(Xp.shape[0])[:, None]
        return self._offset[modes] + (Xp[rows, self._att[modes]] * self._stride[modes]).sum(axis=1)

    def heuristic(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``max_k w_G V_k(f_k(x)) + w_I Ibar_k`` and its argmax (ties: the first mode) for a batch of states."""
        Xp = X
        m = len(self.subpolicies)
        Y = self._offset[None, :] + (Xp[:, self._att] * self._stride[None]).sum(axis=2)  # (E, m)
        H = self.weights[0] * self._val[Y] + self.weights[1] * self.base_saving[None, :]
        k = np.argmax(H, axis=1) if m else np.zeros(X.shape[0], dtype=np.int64)
        return H[np.arange(X.shape[0]), k], k

    def rollout(self, X0: np.ndarray, first: np.ndarray, U: _Draws) -> np.ndarray:
        """Weighted discounted returns of particles starting at ``X0`` (``(E, n)``) with candidates ``first``
        (``(E,)``) and uniforms ``U`` (``(depth, n, E)``): the candidate, then the base policy, then the leaf."""
        fm, g = self.model, self.model.gamma
        w_G, w_I = self.weights
        E = X0.shape[0]
        X = X0
        ret = np.zeros(E)
        disc = 1.0
        if self.full_observation:
            mode = np.zeros(E, dtype=np.int64)
            length = np.ones(E, dtype=np.int64)
            fixed = first.astype(np.int64)
        else:
            mode, length = first // self.T, first % self.T + 1
            fixed = None
        step = np.zeros(E, dtype=np.int64)
        dec_saves = self.convention == "paper-formula"
        for j in range(self.depth):
            alive = ~fm.is_terminal(X)
            if not alive.any():
                break
            if j > 0:
                due = step >= length
                if due.any():
                    _, k = self.heuristic(X[due])
                    mode[due], length[due], step[due] = k, self._base_t, 0
            a = self._act[self._abstract(X, mode)]
            if fixed is not None and j == 0:
                a = fixed
            r = fm.reward(X, a)
            save = np.where((step == 0) & (not dec_saves), 0.0, self.saving[mode])
            ret += disc * np.where(alive, w_G * r + w_I * save, 0.0)
            X = fm.sample(X, a, U=U[j])
            step += 1
            disc *= g
        leaf, _ = self.heuristic(X)
        ret += disc * np.where(fm.is_terminal(X), 0.0, leaf)
        return ret

    def segment(self, X: np.ndarray, first: np.ndarray, U: _Draws) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run each particle's candidate to its end (an option's ``t`` steps, or one step of an action): its
        weighted discounted return, ``gamma^t`` and the state reached (``U``: ``(t_max, n, E)``)."""
        fm, g = self.model, self.model.gamma
        w_G, w_I = self.weights
        E = X.shape[0]
        if self.full_observation:
            mode, length, fixed = np.zeros(E, dtype=np.int64), np.ones(E, dtype=np.int64), first
        else:
            mode, length, fixed = first // self.T, first % self.T + 1, None
        X = X.copy()
        ret = np.zeros(E)
        dec_saves = self.convention == "paper-formula"
        for j in range(int(length.max())):
            run = (j < length) & ~fm.is_terminal(X)
            if not run.any():
                break
            Xr = X[run]
            a = fixed[run] if fixed is not None else self._act[self._abstract(Xr, mode[run])]
            save = self.saving[mode[run]] if (j > 0 or dec_saves) else 0.0
            ret[run] += g ** j * (w_G * fm.reward(Xr, a) + w_I * save)
            X[run] = fm.sample(Xr, a, U=U[j][:, run])
        return ret, g ** length.astype(float), X

    def _t_max(self) -> int:
        return 1 if self.full_observation else self.T

    def estimate(self, X: np.ndarray, levels: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """``Q_levels(x, c)`` for every state of ``X`` and candidate, shape ``(E, C)``, and the particles run."""
        fm = self.model
        E, C, n = X.shape[0], self.n_candidates, fm.n_vars
        first = np.tile(np.arange(C), E)
        if levels == 0:
            W = self.batch
            U = _Draws(rng.random((self.depth, n, 1, 1, W)), (1, E, C, 1))
            ret = self.rollout(np.repeat(X, C * W, axis=0), np.repeat(first, W), U)
            return ret.reshape(E, C, W).mean(axis=2), E * C * W
        W = self.width
        U = _Draws(rng.random((self._t_max(), n, 1, 1, W)), (1, E, C, 1))
        ret, disc, Xn = self.segment(np.repeat(X, C * W, axis=0), np.repeat(first, W), U)
        V, used = self.value(Xn, levels - 1, rng)
        return (ret + disc * V).reshape(E, C, W).mean(axis=2), used

    def value(self, X: np.ndarray, levels: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """``max_c Q_levels(x, c)`` (0 on terminal states) and the particles run."""
        term = self.model.is_terminal(X)
        V = np.zeros(X.shape[0])
        if term.all():
            return V, 0
        Q, used = self.estimate(X[~term], levels, rng)
        V[~term] = Q.max(axis=1)
        return V, used

    # ------------------------------------------------------------------ as a policy (solver.queries.policy)
    needs_draw = False

    def choose(self, X: np.ndarray, keys: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """``OptionChooser``: the option (or, with ``full_observation``, the action) chosen at each full state of
        ``X`` with the draws of its key ``(episode, time)``; the decisions are kept in ``last_decisions``."""
        X = np.asarray(X, dtype=np.int64)
        keys = np.asarray(keys, dtype=np.int64).reshape(X.shape[0], -1)
        self.last_decisions = tuple(self.decide(X[e], key=tuple(int(v) for v in keys[e])) for e in range(X.shape[0]))
        return np.array([d.option for d in self.last_decisions], dtype=np.int64)

    def option_view(self) -> OptionView:
        """What the candidates run: the options ``(k, t)`` of the sub-policies, or, with ``full_observation``, one
        option per action under the pseudo mode ``FULL_OBSERVATION`` (every variable sensed, nothing priced)."""
        fm = self.model
        if self.full_observation:
            A = fm.n_actions
            return OptionView(1, fm.variables, fm.domains, fm.actions, (FULL_OBSERVATION,),
                              (tuple(range(fm.n_vars)),), (fm.shape,), (np.zeros(1, dtype=np.int64),), np.zeros(1),
                              np.zeros(A, dtype=np.int64), np.ones(A, dtype=np.int64), np.arange(A, dtype=np.int64),
                              fm.is_terminal, 0.0, self.convention)
        n = len(self.options)
        subs = self.subpolicies
        return OptionView(self.T, fm.variables, fm.domains, fm.actions, self.mode_names,
                          tuple(tuple(s.abstraction.attended) for s in subs),
                          tuple(tuple(s.abstraction.shape) for s in subs),
                          tuple(np.asarray(s.action_of_y, dtype=np.int64) for s in subs), np.asarray(self.saving),
                          np.arange(n) // self.T, np.arange(n) % self.T + 1, np.full(n, -1, dtype=np.int64),
                          fm.is_terminal, fm.full_cost, self.convention)

    def describe(self) -> dict[str, Any]:
        """The planner's parameters (JSON-friendly)."""
        return {"simulations": self.simulations, "time_limit": self.time_limit, "depth": self.depth,
                "batch": self.batch, "levels": self.levels, "width": self.width, "race": self.race,
                "seed": self.seed, "full_observation": self.full_observation, "weights": list(self.weights),
                "convention": self.convention}

    # ------------------------------------------------------------------ the decision
    def decide(self, x: np.ndarray, key: Sequence[int] = ()) -> OnlineDecision:
        """Choose the candidate at full state ``x`` (value indices, model order); ``key`` makes the draws of this
        decision distinct from another's (the episode runners pass ``(episode, time)``).  A single candidate is
        chosen without a simulation."""
        t0 = time.perf_counter()
        fm = self.model
        x = np.asarray(x, dtype=np.int64).reshape(1, -1)
        C, n, b = self.n_candidates, fm.n_vars, self.batch
        if C == 1:  # the choice is forced: nothing to estimate
            return OnlineDecision(0, np.full(1, np.nan), np.full(1, np.nan), 0, 0, 1, time.perf_counter() - t0)
        live = np.arange(C)
        returns: list[list[np.ndarray]] = [[] for _ in range(C)]
        q = np.full(C, np.nan)
        se = np.full(C, np.nan)
        used = rounds = 0
        while True:
            if self.time_limit is not None:
                # the round's batch fits the time left, at the measured cost of a root particle (a pilot round of
                # one particle per candidate when nothing is measured yet); at least one particle
                left = self.time_limit - (time.perf_counter() - t0)
                cost = self._root_cost
                b = 1 if cost is None else int(min(self.batch, max(1, left // (cost * live.size))))
            t_round = time.perf_counter()
            rng = np.random.default_rng([self.seed, *[int(v) for v in key], rounds])
            first = np.repeat(live, b)
            if self.levels == 0:
                U = _Draws(rng.random((self.depth, n, 1, b)), (1, live.size, 1))
                ret = self.rollout(np.repeat(x, live.size * b, axis=0), first, U)  # common random numbers
                step_used = live.size * b
            else:
                U = _Draws(rng.random((self._t_max(), n, 1, b)), (1, live.size, 1))
                r0, disc, Xn = self.segment(np.repeat(x, live.size * b, axis=0), first, U)
                V, step_used = self.value(Xn, self.levels - 1, rng)
                ret = r0 + disc * V
            self._root_cost = (time.perf_counter() - t_round) / (live.size * b)
            ret = ret.reshape(live.size, b)
            per_candidate = step_used / live.size
            for j, c in enumerate(live):
                returns[c].append(ret[j])
            used += step_used
            rounds += 1
            R = np.stack([np.concatenate(returns[c]) for c in live])  # (live, particles), paired by draw
            means = R.mean(axis=1)
            q[live] = means
            se[live] = R.std(axis=1, ddof=1) / math.sqrt(R.shape[1]) if R.shape[1] > 1 else np.inf
            best = int(np.argmax(means))
            if R.shape[1] > 1 and self.race > 0:
                dse = (R - R[best]).std(axis=1, ddof=1) / math.sqrt(R.shape[1])
                live = live[(means >= means[best]) | (means - means[best] + self.race * dse >= 0)]
            if live.size <= 1 or used + per_candidate * live.size > self.simulations:
                break
            if self.time_limit is not None and \
                    time.perf_counter() - t0 + self._root_cost * live.size > self.time_limit:
                break
        final = live[np.flatnonzero(q[live] == q[live].max())]
        return OnlineDecision(int(final.min()), q, se, used, rounds, int(live.size), time.perf_counter() - t0)


