"""SPEC §4 facts on random small factored models (hypothesis; no Storm needed).

LP = DP (the Clarabel occupancy LP and value/policy iteration agree on ``M_0`` and ``M_T``), Lemma 1 (with every
``C_k = 0`` sustaining gains nothing), ``Vhat_T`` non-decreasing in ``T``, the ``T = 1`` task value below
``M_0``'s and no saving at ``T = 1`` under ``decision-full``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver import Planner
from tests.random_models import random_factored_model

WEIGHTS = (0.7, 0.3)
REL = 1e-6  # SPEC §7
CONVENTIONS = ("decision-full", "paper-formula")
PROPERTY = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)


def assert_close(got: Any, want: Any, what: str, rel: float = REL) -> None:
    """``|got - want| <= rel * max(1, |want|)`` element-wise, scaled by the largest ``|want|`` for vectors."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    scale = max(1.0, float(np.abs(want).max(initial=0.0)))
    err = float(np.abs(got - want).max(initial=0.0))
    assert err <= rel * scale, f"{what}: max |got - want| = {err:.3e} > {rel:.0e} * {scale:.6g}"


@PROPERTY
@given(seed=SEEDS)
def test_lp_equals_dp_on_random_models(seed: int) -> None:
    model = random_factored_model(np.random.default_rng(seed))
    p = Planner(model)
    dp0, lp0 = p.m0(backend="dp"), p.m0(backend="lp")
    assert dp0.status.ok and lp0.status.ok, (dp0.status, lp0.status)
    assert_close(lp0.objectives["G"], dp0.objectives["G"], "M_0 LP vs DP at x0")
    assert_close(lp0.V, dp0.V, "M_0 LP vs DP per state")
    for T in (1, 2, 3):
        dp, lp = p.solve(T, WEIGHTS, backend="dp"), p.solve(T, WEIGHTS, backend="lp")
        assert dp.status.ok and lp.status.ok, (T, dp.status, lp.status, lp.bound)
        assert_close(lp.objectives["weighted"], dp.objectives["weighted"], f"M_{T} LP vs DP at x0")
        assert_close(lp.values[:, 3], dp.values[:, 3], f"M_{T} LP vs DP per state")


@PROPERTY
@given(seed=SEEDS)
def test_lemma1_zero_costs_random(seed: int) -> None:
    """With every C_k = 0, committing to a mode for t steps gains nothing: Vhat_1 = Vhat_T."""
    model = random_factored_model(np.random.default_rng(seed), zero_costs=True)
    for conv in CONVENTIONS:
        p = Planner(model, convention=conv)
        V1 = p.solve(1, WEIGHTS, backend="dp").values[:, 3]
        for T in (2, 3, 4):
            assert_close(p.solve(T, WEIGHTS, backend="dp").values[:, 3], V1, f"Lemma 1 at T={T} ({conv})")


@PROPERTY
@given(seed=SEEDS)
def test_value_monotone_in_T_and_T1_below_m0(seed: int) -> None:
    model = random_factored_model(np.random.default_rng(seed))
    for conv in CONVENTIONS:
        p = Planner(model, convention=conv)
        m0 = p.m0()
        prev = None
        for T in (1, 2, 3, 4):
            res = p.solve(T, WEIGHTS, backend="dp")
            assert res.status.ok, res.status
            V = res.values[:, 3]
            tol = REL * max(1.0, float(np.abs(V).max()))
            if prev is not None:
                assert (V >= prev - tol).all(), f"Vhat_{T} < Vhat_{T - 1} by {(prev - V).max():.3e} ({conv})"
            prev = V
            if T == 1:
                tol0 = REL * max(1.0, float(np.abs(m0.V).max()))
                assert (res.values[:, 0] <= m0.V + tol0).all(), \
                    f"T=1 task value above M_0's by {(res.values[:, 0] - m0.V).max():.3e} ({conv})"
                assert res.objectives["G"] <= m0.objectives["G"] + tol0
                if conv == "decision-full":
                    assert np.abs(res.values[:, 1]).max() <= 1e-12 and abs(res.objectives["I"]) <= 1e-12
