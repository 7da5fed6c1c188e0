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
  standard error of the two leaves the race.  The rounds stop at ``simulations`` particles in all, or at
  ``time_limit`` seconds (checked between rounds), or when one candidate is left.  The choice is the best mean,
  ties by option order (SPEC §7).  Given a seed and a simulation budget the choice is deterministic (a time limit
  makes it depend on the machine's speed: the number of rounds is reported).

Sensing actually paid is accounted by the episode runners (``simulate_online``, ``OnlineController``), as SPEC §4
charges it: ``c_all`` on each decision step and the watched cost on each sustaining step (``decision-full``), and
``K = F - I``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..attention.factored import FactoredSubPolicy, ProductWeights, factored_attentional_mdp
from ..attention.options import CONVENTIONS
from ..backends import get_backend
from ..common.checks import check_int, normalise_weights
from ..common.errors import InvalidOptionError
from ..model.factored import FactoredMDP
from ..model.transitions import JointTransitions

__all__ = ["SUBPOLICY_TOL", "factored_subpolicies"]

# The sub-policies' accuracy (SPEC §3: policy iteration to a Bellman-residual bound of 1e-11; the offline planner's
# ``solver.planner.SUBPOLICY_TOL`` is the same number, on a floor this module cannot import).
SUBPOLICY_TOL = 1e-11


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
