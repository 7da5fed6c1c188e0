"""The attention-shift semi-MDP ``M_T`` over options ``(k, t)`` (SPEC §4).

Nothing here forms ``P_k^t``: option rewards are accumulated by the backward recursion
``R_t = r_k + gamma P_k R_{t-1}`` (``t`` sparse products), and continuation values the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, TypeVar

import numpy as np
import scipy.sparse as sp

from ..common.checks import check_int
from ..common.errors import InvalidOptionError
from ..common.threads import blas_limited, engine_threads, parallel_map
from ..common.threads import set_threads as _set_threads
from ..model.compiled import CompiledMDP, reward_of_policy
from .abstraction import SubPolicy

CONVENTIONS = ("decision-full", "paper-formula")
_R = TypeVar("_R")
_A = TypeVar("_A")


# Below this many entries a sweep's products run in the calling thread: handing a small product to the pool costs
# more than it saves (measured: SysAdmin-1, 1,024 states and 10 modes, T=1 took 3.8 s with two threads against
# 2.1 s with one on a busy 2-core machine).
THREAD_MIN_ENTRIES = 200_000
CHAIN_CACHES = ("chains_T", "_discounted", "_discounted_T", "_shared")  # built on first use, shared by truncations


def set_threads(n: int) -> None:
    """How many threads apply the modes' chains in parallel (default: one per core; 1 turns threading off): the
    engine's pool, ``solver.common.threads.set_threads``."""
    _set_threads(n)


def mode_threads() -> int:
    """How many threads apply the modes' chains (``set_threads``)."""
    return engine_threads()


def per_mode(fn: Callable[[_A], _R], items: Iterable[_A], entries: int) -> list[_R]:
    """``[fn(x) for x in items]``, on the mode thread pool when there is more than one item and each product is
    over at least ``THREAD_MIN_ENTRIES`` entries (``entries``: the size of the vector or block each one moves)."""
    if entries < THREAD_MIN_ENTRIES:
        return [fn(x) for x in items]
    return parallel_map(fn, items)


def product(P: Any, X: np.ndarray) -> np.ndarray:
    """``P @ X`` for a chain (CSR matrix or matrix-free operator) and a vector or an ``(S, c)`` block.

    A CSR matrix times a block of two columns is done column by column: scipy's block kernel (``csr_matvecs``) took
    150 us there against 2 x 50 us for the vector kernel on paper-4x4 (from three columns on the block kernel costs
    the same or less, 0.41x at 16).  Either way each column's sums run in the order of its product alone.
    """
    if X.ndim == 2 and X.shape[1] == 2 and sp.issparse(P):
        return np.column_stack((P @ X[:, 0], P @ X[:, 1]))
    out: np.ndarray = P @ X
    return out


@dataclass(frozen=True, eq=False)
class OptionModel:
    """``M_T``: per mode the Markov chain of its sub-policy in the real MDP and the option rewards.

    Attributes
    ----------
    chains
        ``P_k`` (CSR ``(S, S)``): ``P_k[x, x'] = P(x' | x, pi_k(f_k(x)))``.  Terminal rows are self-loops.
    RG, RI, RF
        Shape ``(m, T, S)``; entry ``[k, t-1, x]`` is, for option ``(k, t)`` started at ``x``:
        ``RG`` the discounted task reward, ``RI`` the sensor-deactivating reward, ``RF`` the discounted cost of
        sensing every variable at each non-terminal step of the option.  The information cost actually paid is
        ``K = RF - RI`` (full sensing minus what the option switched off).
    saving
        ``C_k`` per mode (the one-step sensor-deactivating reward).
    """

    model: CompiledMDP
    subpolicies: tuple[SubPolicy, ...]
    mode_names: tuple[str, ...]
    T: int
    convention: str
    chains: tuple[Any, ...]  # CSR matrices or matrix-free chain operators (solver.model.transitions, solver.model.dbn)
    RG: np.ndarray
    RI: np.ndarray
    RF: np.ndarray
    saving: np.ndarray

    @property
    def n_modes(self) -> int:
        return len(self.chains)

    @property
    def n_options(self) -> int:
        return self.n_modes * self.T

    @property
    def gamma(self) -> float:
        return self.model.gamma

    @property
    def active(self) -> np.ndarray:
        """Decision states (non-terminal)."""
        return ~self.model.terminal

    @property
    def exact_block_columns(self) -> bool:
        """Whether a column of a block solve on this option model (``solver.queries.weighted.solve_weighted_many``)
        is bit for bit the lone solve of its weights with the same start (objectives, values, certificate): true
        when every chain is a sparse matrix, whose product with a block sums each column's terms in the order of the
        product with that column alone, or a chain that computes a block column by column (``columns_exact``: the DBN
        operator's ``DBNChain``).  The one rule a caller that gathers requests into blocks and promises each its
        lone answer reads."""
        return all(sp.issparse(c) or getattr(c, "columns_exact", False) for c in self.chains)

    def saving_bound(self) -> float:
        """An upper bound on ``I`` from any state, over every policy of ``M_T``: the largest one-step saving (never
        below 0) times the discount of the steps that can save.  Every step may save under ``paper-formula``
        (``1 / (1 - gamma)``); under ``decision-full`` a decision step never does, and a decision comes at least
        every ``T`` steps, so the decision steps take at least ``sum_n gamma^(nT) = 1 / (1 - gamma^T)`` of it (0 at
        ``T = 1``).  Steps after a terminal state count for nothing, which only lowers ``I``; ``inf`` when
        undiscounted."""
        c = max(0.0, float(self.saving.max(initial=0.0)))
        g = self.gamma
        if c == 0.0:
            return 0.0
        if g >= 1.0:  # (undiscounted: no bound without the expected time to termination)
            return math.inf
        if self.convention == "decision-full":
            return c * (1.0 / (1.0 - g) - 1.0 / (1.0 - g ** self.T))
        return c / (1.0 - g)

    def option(self, o: int) -> tuple[int, int]:
        """Option index -> (mode index, t), ``k`` major and ``t`` minor (SPEC §4)."""
        return o // self.T, o % self.T + 1

    def option_labels(self) -> list[tuple[str, int]]:
        return [(self.mode_names[k], t) for k in range(self.n_modes) for t in range(1, self.T + 1)]

    def truncated(self, T: int) -> OptionModel:
        """The same model restricted to ``t <= T`` (shares every array)."""
        if not 1 <= T <= self.T:
            raise InvalidOptionError("/T", f"must be in 1..{self.T}")
        return self._sharing_chains(OptionModel(self.model, self.subpolicies, self.mode_names, T, self.convention,
                                                self.chains, self.RG[:, :T], self.RI[:, :T], self.RF[:, :T],
                                                self.saving))

    def with_T(self, T: int) -> OptionModel:
        """``M_T`` for any ``T``: a truncation when ``T <= self.T``, else extended by continuing the recursions
        ``R_t = r_k + gamma P_k R_{t-1}`` from the last ``t`` (the chains and the shorter options are reused)."""
        T = check_int(T, "/T")
        if T <= self.T:
            return self if T == self.T else self.truncated(T)
        model, g, c = self.model, self.gamma, self.model.full_cost
        nt = (~model.terminal).astype(float)
        m, S, T0 = self.n_modes, model.n_states, self.T
        RG = np.empty((m, T - T0, S))
        H = np.empty((m, T - T0, S))  # H[k, t-1, x] = E[sum_{j=1}^{t} gamma^{j-1} 1[x_j not terminal]]
        for k, sub in enumerate(self.subpolicies):
            rk = reward_of_policy(model, sub.action_of_x) * nt
            g_acc = self.RG[k, -1]
            # R^F = c H; with c = 0 every sensing reward is 0 whatever H is, so H need not be recovered then
            h_acc = self.RF[k, -1] / c if c > 0 else np.zeros(S)
            for t in range(T - T0):
                g_acc = rk + g * (self.chains[k] @ g_acc)
                h_acc = nt + g * (self.chains[k] @ h_acc)
                RG[k, t], H[k, t] = g_acc, h_acc
        RI, RF = _sensing_rewards(model, self.saving, H, nt, self.convention)
        return self._sharing_chains(OptionModel(model, self.subpolicies, self.mode_names, T, self.convention,
                                                self.chains, np.concatenate([self.RG, RG], axis=1),
                                                np.concatenate([self.RI, RI], axis=1),
                                                np.concatenate([self.RF, RF], axis=1), self.saving))

    # ------------------------------------------------------------------ operators
    @cached_property
    def _shared(self) -> Any:
        """The modes' chains applied to one vector at once (``DBNTransitions.shared_chains``), where the chains are
        matrix-free chains of one DBN that differ from its default in a few factors each and that is planned
        cheaper; else ``None``."""
        op = getattr(self.chains[0], "op", None) if self.chains else None
        if op is None or not hasattr(op, "shared_chains") or not all(
                getattr(c, "op", None) is op and not c.transpose for c in self.chains):
            return None
        return op.shared_chains(self.chains)

    def first_steps(self, V: np.ndarray) -> list[np.ndarray] | None:
        """``[gamma P_k V for every mode k]`` computed at once where ``_shared`` allows (a block column by
        column, each as a vector), else ``None`` (the caller steps each mode)."""
        shared = self._shared
        if shared is None:
            return None
        g = self.gamma
        if V.ndim == 1:
            outs = shared(V)
            for x in outs:  # (new arrays: scaled in place, the same numbers as g * x)
                x *= g
            return outs
        cols = [shared(np.ascontiguousarray(V[:, j])) for j in range(V.shape[1])]
        return [g * np.stack([cols[j][k] for j in range(V.shape[1])], axis=-1) for k in range(self.n_modes)]

    def continuations(self, V: np.ndarray) -> np.ndarray:
        """``gamma^t (P_k^t V)(x)`` for every option, shape ``(m, T, S)`` (or ``(m, T, S, c)`` for a block ``V``)."""
        if V.ndim == 2 and V.shape[1] == 1:  # one column: the chains' vector products are the cheaper ones
            return self.continuations(V[:, 0])[..., None]
        out = np.empty((self.n_modes, self.T) + V.shape)
        first = self.first_steps(V)

        def one(k: int) -> None:
            c = V
            for t in range(self.T):
                c = first[k] if first is not None and t == 0 else self.step(k, c)
                out[k, t] = c

        per_mode(one, range(self.n_modes), V.size)
        return out

    def best_values(self, V: np.ndarray, Rw: np.ndarray) -> np.ndarray:
        """``max_o Rw[o] + gamma^t (P_k^t V)`` over the options ``o = (k, t)`` (``Rw``: ``(n_options, S)``, or
        ``(n_options, S, c)`` for a block ``V``): the Bellman operator's maximum without forming every option's
        value (a block's ``(n_options, S, c)`` values outgrow the cache).  The same numbers as
        ``continuations(V) + Rw`` maximised over options (a maximum is exact in any order)."""
        if V.ndim == 2 and V.shape[1] == 1:  # one column: the chains' vector products are the cheaper ones
            return self.best_values(V[:, 0], Rw[..., 0])[:, None]

        first = self.first_steps(V)

        def one(k: int) -> np.ndarray:
            c = V
            best: np.ndarray | None = None
            for t in range(self.T):
                c = first[k] if first is not None and t == 0 else self.step(k, c)
                q = c + Rw[k * self.T + t]
                best = q if best is None else np.maximum(best, q, out=best)
            assert best is not None
            return best

        parts = per_mode(one, range(self.n_modes), V.size)
        out = parts[0]
        for part in parts[1:]:
            np.maximum(out, part, out=out)
        return out

    def weighted_rewards(self, weights: Sequence[float] | np.ndarray) -> np.ndarray:
        """``w_G R^G + w_I R^I (+ w_F R^F)`` per option, shape ``(n_options, S)``.

        Two weights are the scalarisation of SPEC §4; a third weight on ``R^F`` (full-sensing cost) lets callers
        price any linear combination of ``G, I, K`` (``K = F - I``), e.g. the duals of a budget constraint.
        Weights may be negative here (pricing); user-facing weights are checked by the planner.
        """
        if len(weights) not in (2, 3):
            raise InvalidOptionError("/weights", f"two (w_G, w_I) or three (w_G, w_I, w_F) weights, got {len(weights)}")
        R = weights[0] * self.RG + weights[1] * self.RI
        if len(weights) == 3 and weights[2] != 0:
            R = R + weights[2] * self.RF
        return R.reshape(self.n_options, -1)

    def q_values(self, V: np.ndarray, weights: Sequence[float] | np.ndarray) -> np.ndarray:
        """Option values ``R^w + gamma^t P_k^t V``, shape ``(n_options, S)`` in option order.

        ``weights`` may also be the precomputed ``weighted_rewards(weights)`` array (value iteration passes it,
        so the ``(n_options, S)`` sum is not rebuilt every sweep).
        """
        Rw = weights if isinstance(weights, np.ndarray) and weights.ndim == 2 else self.weighted_rewards(weights)
        Q = self.continuations(V).reshape(self.n_options, -1)
        Q += Rw
        return Q

    def _selection(self, choice: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
        """``(k, t_max, masks[t])`` per used mode: ``masks[t-1] = (choice == (k, t))`` (cached for the last choice).

        ``choice`` is one policy ``(S,)`` or one policy per column ``(S, c)``; the masks have its shape (a single
        column ``(S, 1)`` gives masks over states, as one policy does).
        """
        cache = self.__dict__.get("_sel_cache")
        if cache is not None and cache[0] is choice:
            return cache[1]  # type: ignore[no-any-return,unused-ignore]
        key = choice
        if choice.ndim == 2 and choice.shape[1] == 1:
            choice = choice[:, 0]
        out = []
        for k in range(self.n_modes):
            lo = k * self.T
            masks = [choice == lo + t for t in range(self.T)]
            used = [t for t in range(self.T) if masks[t].any()]
            if used:
                out.append((k, used[-1] + 1, np.stack(masks[:used[-1] + 1])))
        self.__dict__["_sel_cache"] = (key, out)  # a cache, not state: the model stays immutable
        return out

    @staticmethod
    def _where(mask: np.ndarray, V: np.ndarray) -> np.ndarray:
        """A state mask ``(S,)`` broadcast over the columns of a block ``V``, or a per-column mask as it is."""
        return mask[:, None] if mask.ndim < V.ndim else mask

    def apply_policy(self, choice: np.ndarray, V: np.ndarray) -> np.ndarray:
        """``(D_pi V)(x) = gamma^t P_k^t V(x)`` for the option ``choice[x]`` (``-1`` on terminal states -> 0).

        ``V`` may be a block of shape ``(S, c)``, and ``choice`` then one policy per column ``(S, c)``; costs
        ``m * T`` sparse products (of the block), one per (mode, step).
        """
        if V.ndim == 2 and V.shape[1] == 1:  # one column: as a vector (see ``continuations``)
            return self.apply_policy(choice, V[:, 0])[:, None]
        out = np.zeros_like(V)
        selection = self._selection(choice)
        # (shared or not never depends on which modes the policies use: a column's numbers are those it gets alone)
        first = self.first_steps(V)

        def one(sel: tuple[int, int, np.ndarray]) -> None:
            k, tmax, masks = sel
            c = V
            for t in range(tmax):
                c = first[k] if first is not None and t == 0 else self.step(k, c)
                # modes write disjoint entries (each state takes one option), so threads never collide
                np.copyto(out, c, where=self._where(masks[t], V))

        per_mode(one, selection, V.size)
        return out

    def apply_policy_transpose(self, choice: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``D_pi^T y``: pushes a measure over decision states one decision epoch forward (``choice`` and ``y`` as
        in ``apply_policy``).

        Horner form per mode, ``z <- gamma P_k^T (z + 1[choice = (k, t)] y)`` for ``t = T..1``, so it costs the
        same ``m * T`` sparse products as ``apply_policy``.
        """
        if y.ndim == 2 and y.shape[1] == 1:  # one column: as a vector (see ``continuations``)
            return self.apply_policy_transpose(choice, y[:, 0])[:, None]

        selection = self._selection(choice)
        shared = self._shared  # (as in apply_policy: never dependent on the modes the policies use)

        def one(sel: tuple[int, int, np.ndarray]) -> np.ndarray:
            k, tmax, masks = sel
            z = np.zeros_like(y)
            for t in range(tmax, 0, -1):
                np.add(z, y, out=z, where=self._where(masks[t - 1], y))
                if t > 1 or shared is None:
                    z = self.step(k, z, transpose=True)
            return z  # with ``shared``: before its last step, which the modes then take together

        out = np.zeros_like(y)
        parts = per_mode(one, selection, y.size)
        if shared is not None:  # sum_k gamma P_k^T z_k at once (a block column by column, each as a vector)
            zs = [np.zeros_like(y) for _ in range(self.n_modes)]  # a mode no state chose: nothing to push
            for sel, z in zip(selection, parts, strict=True):
                zs[sel[0]] = z
            if y.ndim == 1:
                return self.gamma * shared.transpose_sum(zs)
            for j in range(y.shape[1]):
                out[:, j] = self.gamma * shared.transpose_sum([np.ascontiguousarray(z[:, j]) for z in zs])
            return out
        for z in parts:
            out += z
        return out

    @cached_property
    def chains_T(self) -> tuple[sp.csr_matrix, ...]:
        """``P_k^T`` in CSR (built on first use; the transposed products run as fast as the forward ones)."""
        return tuple(Pk.T.tocsr() if sp.issparse(Pk) else Pk.T for Pk in self.chains)

    @cached_property
    def _discounted(self) -> tuple[Any, ...]:
        """``gamma P_k`` as a CSR matrix for each sparse chain (``None`` for a matrix-free one), built on first use:
        a step then costs one sparse product and no scaling of its result."""
        g = self.gamma
        return tuple((g * Pk).tocsr() if sp.issparse(Pk) else None for Pk in self.chains)

    @cached_property
    def _discounted_T(self) -> tuple[Any, ...]:
        """``gamma P_k^T`` in CSR for each sparse chain (``None`` for a matrix-free one), built on first use."""
        return tuple(None if M is None else M.T.tocsr() for M in self._discounted)

    def step(self, k: int, X: np.ndarray, transpose: bool = False) -> np.ndarray:
        """``gamma P_k X`` (``gamma P_k^T X`` with ``transpose``): one step of mode ``k``'s chain, the one product
        behind every operator below."""
        M = (self._discounted_T if transpose else self._discounted)[k]
        if M is not None:
            return product(M, X)
        return self.gamma * product((self.chains_T if transpose else self.chains)[k], X)

    def _sharing_chains(self, other: OptionModel) -> OptionModel:
        """``other`` (made of the same chains) with this model's chain caches: a truncation or an extension does
        not build its transposed or discounted chains again."""
        other.__dict__.update({k: self.__dict__[k] for k in CHAIN_CACHES if k in self.__dict__})
        return other

    def policy_rewards(self, choice: np.ndarray) -> np.ndarray:
        """Per-state option rewards of a policy: columns ``G, I, F``, shape ``(S, 3)`` (0 on terminal states)."""
        S = self.model.n_states
        out = np.zeros((S, 3))
        act = choice >= 0
        k, t = np.divmod(choice[act], self.T)
        xs = np.flatnonzero(act)
        out[act, 0] = self.RG[k, t, xs]
        out[act, 1] = self.RI[k, t, xs]
        out[act, 2] = self.RF[k, t, xs]
        return out


def _sensing_rewards(model: CompiledMDP, saving: np.ndarray, H: np.ndarray, nt: np.ndarray, convention: str
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``R^I`` and ``R^F`` from the discounted count ``H`` of non-terminal steps of each option (SPEC §4)."""
    if convention == "decision-full":  # the decision step senses everything: no saving at j = 1
        RI = saving[:, None, None] * (H - nt[None, None, :])
    else:
        RI = saving[:, None, None] * H
    return RI, model.full_cost * H


@blas_limited
def option_model(model: CompiledMDP, subpolicies: Sequence[SubPolicy], T: int,
                 convention: str = "decision-full") -> OptionModel:
    """Build ``M_T`` from the sub-policies (SPEC §4).

    Parameters
    ----------
    model
        The compiled MDP.
    subpolicies
        One sub-policy per mode offered as options (``SubPolicy.abstraction.mode == -1`` is the null mode).
    T
        Sustaining bound: options ``(k, t)`` for ``t = 1..T``.
    convention
        ``"decision-full"`` (default: the decision step senses everything) or ``"paper-formula"``.
    """
    if convention not in CONVENTIONS:
        raise InvalidOptionError("/convention", f"unknown sensing convention {convention!r}; "
                                                f"choose one of {list(CONVENTIONS)}")
    T = check_int(T, "/T")
    S = model.n_states
    chains = tuple(model.chain(sub.action_of_x) for sub in subpolicies)
    saving = np.array([0.0 if sub.abstraction.mode == -1 else model.mode_saving(sub.abstraction.mode)
                       for sub in subpolicies], dtype=float)
    names = tuple(sub.abstraction.name for sub in subpolicies)
    nt = (~model.terminal).astype(float)
    RG = np.empty((len(subpolicies), 1, S))
    for k, sub in enumerate(subpolicies):
        RG[k, 0] = reward_of_policy(model, sub.action_of_x) * nt
    H1 = np.broadcast_to(nt, RG.shape)
    RI, RF = _sensing_rewards(model, saving, H1, nt, convention)
    one = OptionModel(model=model, subpolicies=tuple(subpolicies), mode_names=names, T=1, convention=convention,
                      chains=chains, RG=RG, RI=RI, RF=RF, saving=saving)
    return one.with_T(T)
