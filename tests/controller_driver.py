"""Drive a controller through the real MDP with the simulator's own random draws (shared by the controller tests).

``simulate(om, policy, episodes=1, seed=s)`` draws, from one ``numpy`` generator seeded with ``s``: the initial
state (``rng.choice(S, size=1, p=mu0)``), then per step a uniform for a randomized decision (``rng.random(1)``)
and the successor (``sampler.sample(x, a, rng)``).  This driver makes the same draws in the same order, lets the
controller (in process, or over HTTP) decide, observes only what the controller asks to sense, and records the
trace in the simulator's ``TraceStep`` form, so the two traces can be compared for equality.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from solver.attention.options import OptionModel
from solver.queries.simulate import TraceStep, horizon_for

# step(observation, u) -> the controller's answer as a dict (ControlStep.to_dict() or the HTTP body)
StepFn = Callable[[dict[str, str], float | None], dict[str, Any]]


def drive(om: OptionModel, step: StepFn, seed: int, randomized: bool) -> tuple[list[TraceStep], bool]:
    model = om.model
    rng = np.random.default_rng(seed)
    x = rng.choice(model.n_states, size=1, p=model.mu0).astype(np.int64)
    sense = list(model.variables)  # the first observation is a full one
    trace: list[TraceStep] = []
    for tau in range(horizon_for(om)):
        if model.terminal[x[0]]:
            break
        state = model.state_values(int(x[0]))
        full = len(sense) == len(model.variables)
        u = float(rng.random(1)[0]) if randomized and full else None
        ans = step({v: state[v] for v in sense}, u)
        assert not ans["terminal"]
        assert ans["time"] == tau and ans["decision"] == full
        trace.append(TraceStep(tau, ans["mode"], ans["t"], ans["step"], ans["decision"], state, ans["action"]))
        a = np.array([model.actions.index(ans["action"])], dtype=np.int64)
        x = model.transitions.sample(x, a, rng)
        sense = list(ans["sense_next"])
    return trace, bool(model.terminal[x[0]])


def drive_factored(fm: Any, step: StepFn, seed: int, horizon: int) -> tuple[list[TraceStep], bool]:
    """The same for an online controller in a factored model (``solver.model.factored.FactoredMDP``), with
    ``simulate(fm, planner, seed=s)``'s draws of episode 0: one generator seeded ``(s, 0)`` draws the initial state
    (``fm.initial(1, rng)``), then per step ``n`` uniforms for the successor (``fm.sample(x, a, U=...)``)."""
    rng = np.random.default_rng([seed, 0])
    x = fm.initial(1, rng)
    sense = list(fm.variables)
    trace: list[TraceStep] = []
    for tau in range(horizon):
        if fm.is_terminal(x)[0]:
            break
        values = fm.state_values(x[0])
        ans = step({v: values[v] for v in sense}, None)
        assert not ans["terminal"]
        assert ans["time"] == tau and ans["decision"] == (len(sense) == fm.n_vars or ans["step"] == 1)
        trace.append(TraceStep(tau, ans["mode"], ans["t"], ans["step"], ans["decision"], values, ans["action"]))
        x = fm.sample(x, np.array([fm.actions.index(ans["action"])]), U=rng.random(fm.n_vars)[:, None])
        sense = list(ans["sense_next"])
    return trace, bool(fm.is_terminal(x)[0])
