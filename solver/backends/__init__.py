"""Solver backends: one registry in preference order, each with declared capabilities (cvxpy's ``defines.py``).

``choose_backend`` is the one rule for ``backend="auto"``: the first backend, in registry order, whose
``auto_max_variables`` admits the problem and that has every capability the query needs.

This package is the only door to the backends from above: a query uses the registry (``get_backend``,
``choose_backend``), the protocol (``base``), the DP kernel (``kernel``) and, for budget-constrained queries, the
LP backend's occupancy program (``solve_occupancy_lp``, ``option_transitions``), never ``dp.py`` or ``lp.py`` by
name (``tests/solver/test_architecture.py``).
"""

from __future__ import annotations

from ..common.errors import InvalidOptionError
from . import kernel
from .base import Backend, BackendSolution, Capabilities
from .dp import DPBackend
from .lp import LPBackend, LPSolution, option_transitions, solve_occupancy_lp

# Preference order for "auto": the exact LP while it is cheap, dynamic programming for everything else.
BACKENDS: dict[str, Backend] = {"lp": LPBackend(), "dp": DPBackend()}


def get_backend(name: str) -> Backend:
    try:
        return BACKENDS[name]
    except KeyError:
        raise InvalidOptionError("/backend", f"unknown backend {name!r}; choose one of "
                                             f"{['auto', *BACKENDS]}") from None


def choose_backend(requested: str, n_variables: int, constraints: bool = False) -> str | None:
    """The backend for a problem with ``n_variables`` decision states x choices.

    ``requested`` is ``"auto"`` or a backend name (checked to exist and to support ``constraints`` if asked).
    ``None`` when ``"auto"`` finds no backend for a constrained problem of this size (the caller then uses
    column generation, whose pricing is the DP backend).
    """
    if requested != "auto":
        be = get_backend(requested)
        if constraints and not be.capabilities.constraints:
            raise InvalidOptionError("/backend", f"backend {requested!r} cannot carry objective bounds")
        return requested
    for name, be in BACKENDS.items():
        caps = be.capabilities
        if constraints and not caps.constraints:
            continue
        if caps.auto_max_variables is None or n_variables <= caps.auto_max_variables:
            return name
    return None


__all__ = ["BACKENDS", "Backend", "BackendSolution", "Capabilities", "LPSolution", "choose_backend", "get_backend",
           "kernel", "option_transitions", "solve_occupancy_lp"]
