"""Temporal-task queries (SPEC §9) beyond the Storm checks (tests/oracles/test_temporal_storm.py): Monte-Carlo
estimates against the certified values, the two readings of the DFA state under attention, the front's shape,
the preset and the CLI (exit 2 with one line on bad input)."""

from __future__ import annotations

import json
import shutil
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from solver.cli import main
from solver.common.errors import InvalidModelError, InvalidOptionError
from solver.model.presets import preset_names, preset_spec
from solver.model.spec import compile_spec
from solver.planner import Planner
from solver.queries import temporal as tq

pytestmark = pytest.mark.skipif(shutil.which("mona") is None, reason="MONA (Debian 'mona') is not installed")

CAPTURE = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "penalty_cells": [[0, 2]],
           "robot": [0, 0], "agents": [[2, 2], [2, 0]], "sensing_costs": [2, 1, 1]}
TASK = {"kind": "temporal", "model": CAPTURE,
        "props": {"one": {"any_of": [{"agent1": "captured"}]}, "two": {"any_of": [{"agent2": "captured"}]},
                  "bad": {"any_of": [{"robot": "(0,2)"}, {"robot": "(2,1)"}]}},
        "formula": "(!bad & !two) U (one & (!bad U two))"}


@cache
def setup(monitor: str = "always", cost: float = 0.0, T: int = 2):
    m = compile_spec({**TASK, "monitor": monitor, "monitor_cost": cost})
    return m, tq.undiscounted_options(m, Planner(m).subpolicies(), T)


def test_simulation_estimates_cover_the_certified_values() -> None:
    m, om = setup()
    r = tq.task_weighted(m, om, (0.8, 0.2), tol=1e-9)
    assert r.status.value == "optimal"
    sim = tq.simulate_task(m, om, r.policy, episodes=4000, seed=7)
    assert sim.unfinished == 0
    for k in ("P", "K"):
        est, lo, hi = getattr(sim, k)
        assert lo <= r.objectives[k] <= hi, (k, r.objectives[k], getattr(sim, k))
    # the trace carries the DFA state, and its last step says whether the task was accepted
    assert all("task" in step and step["task"] in m.domains[-1] for step in sim.trace)
    assert "accepted" in sim.trace[-1]


def test_the_simulation_horizon_is_a_parameter(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """``horizon`` (the table's ``task`` entry) bounds every episode's steps.  By hand on TASK: from the robot's
    (0, 0) no agent can be caught and no bad cell entered within one step except agent 2 stepping onto the robot
    (which fails the task), so with a horizon of one step nothing is accepted and every episode runs exactly one
    step; the episodes still running are the unfinished ones."""
    m, om = setup()
    r = tq.task_weighted(m, om, (0.8, 0.2), tol=1e-9)
    sim = tq.simulate_task(m, om, r.policy, episodes=500, seed=3, horizon=1)
    assert sim.horizon == 1 and sim.P[0] == 0.0 and sim.steps[0] == 1.0 and 0 < sim.unfinished <= 500
    assert all(step["step"] <= 1 for step in sim.trace)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(InvalidOptionError) as e:
            tq.simulate_task(m, om, r.policy, episodes=2, horizon=bad)
        assert e.value.field == "/horizon"
    planner = Planner(m)
    _, via = planner.simulate_task(2, (0.8, 0.2), episodes=500, seed=3, horizon=1)
    assert via.horizon == 1 and via.steps[0] == 1.0 and via.P[0] == 0.0
    f = tmp_path / "task.json"
    f.write_text(json.dumps(TASK))
    assert main(["task", "--model", str(f), "--query", "simulate", "--T", "2", "--episodes", "50",
                 "--horizon", "1", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["horizon"] == 1 and d["steps"][0] == 1.0 and d["P"][0] == 0.0
    assert main(["task", "--model", str(f), "--query", "simulate", "--horizon", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--horizon" in err[0], err


def test_the_two_readings_of_the_dfa_state() -> None:
    """'always': every mode watches 'task' and pays its cost; 'variable': a mode does not watch it, so a
    sustaining step saves its cost too (C_k larger by monitor_cost), and the modes are the base model's."""
    ma, oa = setup("always", 0.5)
    mv, ov = setup("variable", 0.5)
    qi = ma.variables.index("task")
    assert all(qi in mode.attended for mode in ma.modes) and not any(qi in mode.attended for mode in mv.modes)
    assert np.allclose(ov.saving - oa.saving, 0.5)
    # both are valid M_T's; with the task state unwatched the sub-policies act without it, so neither reading's
    # probability can beat full observation
    p0 = tq.task_m0(ma, "probability", tol=1e-9).objectives["P"]
    for m, om in ((ma, oa), (mv, ov)):
        r = tq.task_weighted(m, om, (1.0, 0.0), tol=1e-9)
        assert r.status.value == "optimal" and r.objectives["P"] <= p0 + 1e-9


def test_front_extremes_and_budget() -> None:
    m, om = setup()
    f = tq.task_pareto(m, om, tol=1e-6)
    assert f.status.value == "optimal" and len(f.vertices) >= 2
    top = tq.task_weighted(m, om, (1.0, 0.0), tol=1e-9)
    cheap = tq.task_weighted(m, om, (0.0, 1.0), tol=1e-9)
    pts = f.points()
    assert abs(pts[-1, 0] - top.objectives["P"]) <= 1e-6 and abs(pts[0, 1] - cheap.objectives["K"]) <= 1e-6
    # every weighted optimum lies on or below the front's outer approximation
    for w in (0.3, 0.7, 0.95):
        r = tq.task_weighted(m, om, (w, 1 - w), tol=1e-9)
        best = max(w * p - (1 - w) * k for p, k in pts)
        assert r.value <= best + f.error + 1e-9
    mid = float(pts[:, 1].mean())
    b = tq.task_budget(m, om, mid, front=f)
    assert b.K <= mid + 1e-9 and sum(p for p, _ in b.mixture) == pytest.approx(1.0)
    assert pts[0, 0] <= b.P <= pts[-1, 0]
    with pytest.raises(InvalidOptionError) as e:
        tq.task_budget(m, om, -1.0, front=f)
    assert e.value.field == "/budget"


def test_queries_refuse_plain_models_and_bad_weights() -> None:
    with pytest.raises(InvalidModelError) as e:
        tq.task_m0(compile_spec(CAPTURE))
    assert e.value.field == "/kind"
    m, om = setup()
    with pytest.raises(InvalidOptionError) as e:
        tq.task_weighted(m, om, (-1.0, 1.0))
    assert e.value.field == "/weights"
    with pytest.raises(InvalidOptionError) as e:
        tq.task_m0(m, "fastest")
    assert e.value.field == "/objective"


def test_preset_is_the_capture_world_with_its_task() -> None:
    assert "paper-4x4-task" in preset_names()
    spec = preset_spec("paper-4x4-task")
    assert spec["kind"] == "temporal" and spec["model"] == preset_spec("paper-4x4")


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "task.json"
    f.write_text(json.dumps(TASK))
    assert main(["task", "--model", str(f), "--query", "m0", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    m = compile_spec(TASK)
    assert d["status"] == "optimal"
    assert d["objectives"]["P"] == pytest.approx(tq.task_m0(m).objectives["P"], abs=1e-6)
    assert main(["task", "--model", str(f), "--query", "weighted", "--T", "1", "--weights", "0.5,0.5"]) == 0
    assert "M_T optimal" in capsys.readouterr().out
    for argv, what in ((["task", "--model", str(f), "--query", "budget"], "--budget: "),
                       (["task", "--preset", "paper-4x4"], "not a temporal task"),
                       (["task", "--model", str(f), "--tol", "2"], "--tol: "),
                       # an option the query does not read is an error, never silently ignored
                       (["task", "--model", str(f), "--T", "2"], "--T: not read by the m0 query"),
                       (["task", "--model", str(f), "--query", "weighted", "--episodes", "5"],
                        "--episodes: not read by the weighted query"),
                       (["task", "--model", str(f), "--query", "pareto", "--budget", "1"],
                        "--budget: not read by the pareto query"),
                       (["task", "--model", str(f), "--query", "simulate", "--T-max", "3"],
                        "--T-max: not read by the simulate query")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0], err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**TASK, "formula": "G one"}))
    assert main(["task", "--model", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "/formula" in err and "G (always)" in err and "\n" not in err


def test_sustaining_bound_is_monotone_and_stops() -> None:
    m, om = setup()
    s = tq.task_sustain(m, om, (0.9, 0.1), T_max=6, increment=1e-3)
    vals = [r.value for r in s.curve]
    ups = [r.upper for r in s.curve]
    # an M_T policy is an M_{T+1} policy: the certified optimum never falls (up to the brackets)
    assert all(ups[i + 1] >= vals[i] - 1e-9 for i in range(len(vals) - 1))
    assert s.status.value == "optimal"
    if s.converged:
        assert s.curve[s.T].upper - s.curve[s.T - 1].value <= 1e-3
    with pytest.raises(InvalidOptionError) as e:
        tq.task_sustain(m, om, increment=0.0)
    assert e.value.field == "/increment"


# A cell chain 0 -> 1 -> 2 (goal) where 'go' from 0 falls into a pit w.p. 0.2 (0.5 on, 0.3 back) and 'stay'
# keeps the cell: {cell 0} under 'stay' is an end component of reward 0.  By hand the largest probability of
# "!inpit U goal" from cell 0 is 0.5 / (0.5 + 0.2) = 5/7 (always go); the upper iterate cannot fall below 1 in
# cell 0 while 'stay' repeats it.
EC_TASK = {"kind": "temporal", "formula": "!inpit U goal",
           "props": {"goal": {"any_of": [{"cell": "2"}]}, "inpit": {"any_of": [{"cell": "pit"}]}},
           "model": {"kind": "factored", "gamma": 0.9,
                     "variables": [{"name": "cell", "values": ["0", "1", "2", "pit"]},
                                   {"name": "lamp", "values": ["off", "on"]}],
                     "actions": ["go", "stay"],
                     "transitions": {"cell": {"parents": ["cell"], "cpt": {
                         "go": [[0.3, 0.5, 0, 0.2], [0, 0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                         "stay": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}},
                         "lamp": {"parents": ["lamp"], "cpt": {"default": [[1, 0], [0, 1]]}}},
                     "objectives": {"r": {"terms": [{"vars": ["cell"], "table": [0, 0, 1, 0]}]}},
                     "sensing_costs": {"cell": 1, "lamp": 2}, "x0": {"cell": "0", "lamp": "off"},
                     "modes": [{"name": "m", "attended": ["cell"]}]}}


def test_an_end_component_without_joint_matrices_is_closed_by_an_inductive_upper_bound() -> None:
    """Without the joint matrices (a model too large for them) no end component is collapsed; optimistic value
    iteration's guess, checked inductive (B G <= G), certifies the bracket anyway: the same optimum as the
    collapsed solve, within the tolerance of the hand value."""
    from solver.backends.undiscounted import flat_choices, solve

    m = compile_spec(EC_TASK)
    collapsed = solve(flat_choices(m, joint=True), {"P": 1.0}, tol=1e-6)
    assert collapsed.collapsed_end_components >= 1 and collapsed.status.value == "optimal"
    flat = solve(flat_choices(m, joint=False), {"P": 1.0}, tol=1e-6, max_sweeps=5000)
    assert flat.collapsed_end_components == 0 and flat.info.get("optimistic_upper_bounds", 0) >= 1
    assert flat.status.value == "optimal", (flat.status, flat.lower, flat.upper)
    assert flat.lower <= 5 / 7 <= flat.upper and flat.upper - flat.lower <= 1e-6
    assert abs(flat.lower - collapsed.lower) <= 1e-9
    # the guess is a true upper bound in every state, not only at x0 (5/7 from cell 0, 1 from cell 1)
    for cell, exact in (("0", 5 / 7), ("1", 1.0)):
        s = m.state_index({"cell": cell, "lamp": "off", "task": "q0"})
        assert flat.V_lower[s] - 1e-12 <= exact <= flat.V_upper[s] + 1e-12
    # a guess below the optimum is never accepted: from the lower iterate at 0, every guess fails its check
    import numpy as np

    from solver.backends.undiscounted import _inductive_upper

    ch = flat_choices(m, joint=False)
    R = np.where(ch.live[None, :], ch.rewards["P"], -np.inf)
    zero = np.zeros(m.n_states)
    assert _inductive_upper(ch, R, ch.live, zero, np.where(ch.live, 1.0, 0.0), 0.5) is None
