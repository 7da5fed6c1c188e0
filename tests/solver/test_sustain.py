"""The sustaining bound (SPEC §5): warm-started sweep over T, its stopping rule and the facts of SPEC §4."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from solver import InvalidOptionError, Planner, Status
from solver.model.presets import preset_model
from tests.known_models import capture_model


@cache
def small_planner() -> Planner:
    return Planner(capture_model("3x3"))


def test_value_curve_and_warm_starts() -> None:
    p = small_planner()
    res = p.sustaining_bound(T_max=6, tol=1e-6)
    assert res.status is Status.OPTIMAL and res.monotone
    assert [s.T for s in res.steps] == list(range(1, len(res.steps) + 1))
    assert not res.converged and res.T == 6  # the small model keeps gaining from sustaining longer
    # each T's value equals a fresh weighted solve, and Vhat_T is non-decreasing in T
    for s in res.steps:
        ref = Planner(capture_model("3x3")).solve(s.T, weights=(0.7, 0.3), backend="dp", tol=1e-10)
        for k in ("G", "I", "K", "weighted"):
            assert s.objectives[k] == pytest.approx(ref.objectives[k], rel=1e-7, abs=1e-7), (s.T, k)
    w = [s.objectives["weighted"] for s in res.steps]
    assert all(b >= a - 1e-9 for a, b in zip(w, w[1:]))
    assert all(s.min_increment is None or s.min_increment >= -1e-7 for s in res.steps)
    # warm starts from Vhat_{T-1} save sweeps against the cold solves, and both counts are reported
    assert res.sweeps_warm < res.sweeps_cold
    assert res.sweeps_saved == res.sweeps_cold - res.sweeps_warm
    assert res.steps[0].sweeps_warm == res.steps[0].sweeps_cold  # nothing to start from at T = 1
    d = res.to_dict()
    json.dumps(d)
    assert d["T"] == 6 and len(d["values"]) == 6


def test_stops_at_the_first_small_increment() -> None:
    p = small_planner()
    res = p.sustaining_bound(T_max=30, tol=0.2)
    assert res.converged
    incs = [s.max_increment for s in res.steps[1:]]
    assert incs[-1] <= 0.2 and all(i > 0.2 for i in incs[:-1])
    assert res.T == len(res.steps) - 1  # Vhat_{T+1} - Vhat_T <= tol first holds at this T


def test_lemma1_zero_costs_stop_at_T1() -> None:
    # With every C_k = 0 nothing is gained by sustaining: Vhat_1 = Vhat_T (SPEC §4, Lemma 1).
    m = capture_model("3x3", sensing_costs=(0.0, 0.0, 0.0))
    res = Planner(m).sustaining_bound(T_max=5, tol=1e-9)
    assert res.converged and res.T == 1
    assert res.steps[1].max_increment == pytest.approx(0.0, abs=1e-8)


def test_validation() -> None:
    p = small_planner()
    for kw, field in [({"T_max": 0}, "/T_max"), ({"T_max": 2.5}, "/T_max"), ({"tol": -1.0}, "/tol"),
                      ({"weights": (0.5,)}, "/weights"), ({"weights": (-1.0, 1.0)}, "/weights/0")]:
        with pytest.raises(InvalidOptionError) as exc:
            p.sustaining_bound(**kw)
        assert exc.value.field == field


@pytest.mark.slow
def test_paper_sweep() -> None:
    res = preset_planner().sustaining_bound(T_max=12, tol=1e-6)
    assert res.monotone and res.sweeps_warm < res.sweeps_cold
    G = np.array([s.objectives["I"] for s in res.steps])
    assert G[0] == 0.0 and (np.diff(G) > 0).all()  # the sensor reward rises from 0 at T = 1


@cache
def preset_planner() -> Planner:
    return Planner(preset_model("paper-4x4"))
