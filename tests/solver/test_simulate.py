"""Monte-Carlo simulation of the hierarchical controller: intervals contain the exact values (SPEC §4)."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from solver import InvalidOptionError, Planner, Status
from solver.model.gridworld import PRESETS, build_capture
from solver.queries.simulate import horizon_for
from tests.known_models import capture_model

EPISODES = 20_000
SEED = 0


@cache
def planner(transitions: str = "joint") -> Planner:
    return Planner(build_capture(PRESETS["paper-4x4"], transitions=transitions))


def assert_covers(res) -> None:
    for k in ("G", "I", "K", "weighted"):
        lo, hi = res.estimates[k].ci95
        assert lo <= res.computed[k] <= hi, f"{k}: {res.computed[k]} not in [{lo}, {hi}]"


def test_weighted_policy_intervals_contain_the_values() -> None:
    p = planner()
    r = p.solve(4, weights=(0.7, 0.3), backend="dp")
    res = p.simulate(4, episodes=EPISODES, seed=SEED, policy=r.policy)
    assert res.policy_kind == "deterministic" and res.episodes == EPISODES
    for k in ("G", "I", "K"):
        assert res.computed[k] == pytest.approx(r.objectives[k], rel=1e-9)
    assert_covers(res)
    # the truncation is reported and below 1e-4
    assert res.truncation_bound < 1e-4 and res.horizon == horizon_for(p.option_model(4))
    g = p.model.gamma
    assert g ** (res.horizon - 1) * max(np.abs(p.model.r_task).max(), p.model.full_cost) / (1 - g) >= 1e-4


def test_constrained_randomized_policy_intervals_contain_the_values() -> None:
    p = planner()
    c = p.constrained(4, "G", [("K", "<=", 70.0)])
    assert c.status is Status.OPTIMAL and c.policy.randomized_states.size > 0
    res = p.simulate(4, episodes=EPISODES, seed=SEED, policy=c)
    assert res.policy_kind == "randomized"
    for k in ("G", "I", "K"):
        assert res.computed[k] == pytest.approx(c.objectives[k], abs=1e-7)
    assert_covers(res)


def test_seeded_and_reproducible() -> None:
    p = planner()
    a = p.simulate(2, episodes=500, seed=7)
    b = p.simulate(2, episodes=500, seed=7)
    c = p.simulate(2, episodes=500, seed=8)
    assert a.to_dict()["estimates"] == b.to_dict()["estimates"]
    assert a.estimates["G"].mean != c.estimates["G"].mean
    json.dumps(a.to_dict())


def test_factored_sampler_agrees() -> None:
    # A capture world kept as the matrix-free DBN operator samples ancestrally from its CPTs instead of CSR rows.  This
    # is a second sampler checked on the same seed, so a 99.9% band (3.29 standard errors) keeps the four
    # comparisons together at a small false-alarm rate; a biased sampler is off by far more at 20 000 episodes.
    res = planner("factored").simulate(4, episodes=EPISODES, seed=SEED)
    assert res.info["sampler"] == "DBNTransitions"
    for k in ("G", "I", "K", "weighted"):
        est = res.estimates[k]
        assert abs(est.mean - res.computed[k]) <= 3.29 * est.std_err, k


def test_trace_follows_the_controller() -> None:
    p = planner()
    res = p.simulate(4, episodes=10, seed=3)
    tr = res.trace
    assert tr and tr[0].time == 0 and tr[0].step == 1 and tr[0].full_sensing
    om = p.option_model(4)
    r = p.solve(4, weights=(0.7, 0.3), backend="dp")
    x0 = p.model.state_index(tr[0].state)
    assert {"mode": tr[0].mode, "t": tr[0].t} == r.policy.at_index(x0)
    for a, b in zip(tr, tr[1:]):
        assert b.time == a.time + 1
        if a.step < a.t:  # sustaining: same mode, only the attended variables are sensed
            assert (b.mode, b.t, b.step, b.full_sensing) == (a.mode, a.t, a.step + 1, False)
        else:  # a new decision epoch with full sensing
            assert b.step == 1 and b.full_sensing
    # the action during sustaining is pi_k of the attended values only
    for s in tr:
        k = list(om.mode_names).index(s.mode)
        sub = om.subpolicies[k]
        x = p.model.state_index(s.state)
        assert p.model.actions[int(sub.action_of_x[x])] == s.action
    if res.trace_terminal:
        assert len(tr) < res.horizon


def test_T1_never_sustains() -> None:
    res = planner().simulate(1, episodes=2000, seed=1)
    assert res.estimates["I"].mean == 0.0 and all(s.full_sensing for s in res.trace)


def test_validation() -> None:
    p = planner()
    for kw, field in [({"episodes": 0}, "/episodes"), ({"seed": -1}, "/seed"), ({"horizon": 0}, "/horizon"),
                      ({"policy": "greedy"}, "/policy")]:
        with pytest.raises(InvalidOptionError) as exc:
            p.simulate(2, **kw)
        assert exc.value.field == field
    with pytest.raises(InvalidOptionError) as exc:  # a policy of another T
        p.simulate(3, policy=p.solve(2, backend="dp").policy)
    assert exc.value.field == "/policy"


def test_small_model_explicit_horizon() -> None:
    m = capture_model("3x3")
    res = Planner(m).simulate(2, episodes=300, seed=0, horizon=5)
    assert res.horizon == 5 and res.truncation_bound > 1e-4 and len(res.trace) <= 5
