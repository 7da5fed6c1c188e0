"""The occupancy LP's duals and certified gap on a constrained problem solved by hand."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from solver import InvalidOptionError, Planner, Status
from solver.backends import get_backend
from solver.backends.lp import solve_occupancy_lp
from solver.model.gridworld import CaptureSpec, build_capture

SMALL = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2),))


def test_constrained_lp_duals_and_gap_by_hand() -> None:
    """One state, two self-loop choices a, b, gamma 0.5: max rho_a s.t. rho_b >= 1.

    Flow: rho_a + rho_b - 0.5 (rho_a + rho_b) = 1, so rho_a + rho_b = 2 and the optimum is rho = (1, 1), value 1.
    Dual: min V - lam s.t. 0.5 V >= 1 (choice a) and 0.5 V - lam >= 0 (choice b): V = 2, lam = 1, value 1.
    """
    D = [sp.csr_matrix([[0.5]]), sp.csr_matrix([[0.5]])]
    r = np.array([[1.0], [0.0]])
    b = np.array([[0.0], [1.0]])
    sol = solve_occupancy_lp(D, r, np.array([1.0]), extra=[(b, 1.0)])
    assert sol.status is Status.OPTIMAL, sol.residuals
    assert sol.value == pytest.approx(1.0, abs=1e-7)
    np.testing.assert_allclose(sol.rho.ravel(), [1.0, 1.0], atol=1e-6)
    assert sol.V[0] == pytest.approx(2.0, abs=1e-6)
    assert sol.duals[0] == pytest.approx(1.0, abs=1e-6)
    assert sol.residuals["gap"] < 1e-7


def test_infeasible_bound_is_a_status() -> None:
    D = [sp.csr_matrix([[0.5]]), sp.csr_matrix([[0.5]])]
    sol = solve_occupancy_lp(D, np.array([[1.0], [0.0]]), np.array([1.0]), extra=[(np.array([[0.0], [1.0]]), 3.0)])
    assert sol.status is Status.INFEASIBLE  # rho_b <= 2 always


@pytest.mark.parametrize("tol", [1e-6, 1e-9])
def test_lp_honours_the_asked_tolerance(tol: float) -> None:
    """The LP's residuals and gap are certified at the tolerance asked for, on M_0 and M_T of a small model."""

    m = build_capture(SMALL)
    lp = get_backend("lp")
    flat = lp.solve_flat(m.transitions, m.r_task, m.gamma, tol=tol, terminal=m.terminal)
    om = Planner(m).option_model(2)
    opt = lp.solve_options(om, (0.7, 0.3), tol=tol)
    for sol in (flat, opt):
        assert sol.status is Status.OPTIMAL, sol.info
        scale = max(1.0, float(np.abs(sol.V).max()))
        for key in ("primal_residual", "dual_residual", "gap"):
            assert sol.info[key] <= tol * scale, (key, sol.info)


def test_options_a_backend_cannot_honour_are_rejected() -> None:

    m = build_capture(SMALL)
    om = Planner(m).option_model(1)
    with pytest.raises(InvalidOptionError) as exc:
        get_backend("lp").solve_options(om, (0.7, 0.3), tol=1e-6, V0=np.zeros(m.n_states))
    assert exc.value.field == "/warm_start"
