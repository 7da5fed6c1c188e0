"""Small models with answers worked out by hand (in the docstrings), shared by the solver tests."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cache
from typing import Any

import numpy as np
import scipy.sparse as sp

from solver import CaptureSpec, CompiledMDP, build_capture, load_model, preset_model, preset_spec
from solver.model.compiled import AttentionMode
from solver.model.transitions import JointTransitions

# The small capture world of the tests: 3x3 grid, wall in the centre, robot top-left, two agents, one penalty
# cell; 8 free cells, so 8 x 9 x 9 = 648 states (SPEC §6 dynamics; modes {robot, agent i}, cost 5 each).
CAPTURE_3X3 = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)),
                          penalty_cells=((2, 0),), name="capture-3x3")


@cache
def capture_model(name: str = "3x3", slip: str = "lateral", transitions: str = "auto",
                  sensing_costs: tuple[float, ...] | None = None) -> CompiledMDP:
    """``"3x3"`` (``CAPTURE_3X3``) or ``"paper-4x4"``, optionally with another slip mode or sensing costs.

    ``transitions`` is passed to ``build_capture`` (``"factored"``: the matrix-free DBN operator, which builds the
    joint matrices only when a step asks for them).
    Cached: build each variant once per test session (the models are frozen).
    """
    if name == "paper-4x4":
        if transitions != "auto":
            raise ValueError("paper-4x4 variants are compiled from the preset's spec (transitions 'auto')")
        if slip == "lateral" and sensing_costs is None:
            return preset_model("paper-4x4")
        spec_dict = {**preset_spec("paper-4x4"), "slip": slip}
        if sensing_costs is not None:
            spec_dict["sensing_costs"] = list(sensing_costs)
        return load_model(spec_dict)
    if name != "3x3":
        raise KeyError(name)
    spec = replace(CAPTURE_3X3, slip=slip)
    if sensing_costs is not None:
        spec = replace(spec, sensing_costs=sensing_costs)
    return build_capture(spec, transitions=transitions)


def tabular(shape: tuple[int, ...], actions: list[str], next_of: dict[tuple[int, str], dict[tuple[int, ...], float]],
            reward: dict[tuple[int, str], float], mu0_state: tuple[int, ...], gamma: float, costs: list[float],
            modes: list[tuple[str, tuple[int, ...]]], terminal: list[tuple[int, ...]] = ()) -> CompiledMDP:
    """Build a CompiledMDP from dictionaries keyed by flat state index (test helper, not the spec parser)."""
    n = int(np.prod(shape))
    P = []
    for a in actions:
        rows, cols, vals = [], [], []
        for s in range(n):
            for nxt, p in next_of[(s, a)].items():
                rows.append(s)
                cols.append(int(np.ravel_multi_index(nxt, shape)))
                vals.append(p)
        P.append(sp.csr_matrix((vals, (rows, cols)), shape=(n, n)))
    R = np.zeros((1, len(actions), n))
    for (s, a), r in reward.items():
        R[0, actions.index(a), s] = r
    mu0 = np.zeros(n)
    mu0[int(np.ravel_multi_index(mu0_state, shape))] = 1.0
    term = np.zeros(n, dtype=bool)
    for t in terminal:
        term[int(np.ravel_multi_index(t, shape))] = True
    return CompiledMDP(
        variables=tuple(f"X{i}" for i in range(len(shape))),
        domains=tuple(tuple(str(v) for v in range(d)) for d in shape), actions=tuple(actions),
        transitions=JointTransitions(tuple(shape), tuple(P)), R=R,
        objectives=("task",), mu0=mu0, terminal=term, gamma=gamma, sensing_costs=np.array(costs, dtype=float),
        modes=tuple(AttentionMode(nm, att) for nm, att in modes)).validate()


@dataclass
class Known:
    model: CompiledMDP
    answers: dict[str, Any] = field(default_factory=dict)


def two_state() -> Known:
    """One variable X0 in {0, 1}; actions stay/go; gamma 0.5.

    r(0,stay)=0 (stay at 0), r(0,go)=1 (to 1), r(1,stay)=2 (stay at 1), r(1,go)=0 (to 0).
    V(1) = 2 / (1 - 0.5) = 4;  V(0) = max(1 + 0.5 * 4, 0 + 0.5 V(0)) = 3.  Policy (go, stay).
    """
    shape = (2,)
    nxt = {(0, "stay"): {(0,): 1.0}, (0, "go"): {(1,): 1.0}, (1, "stay"): {(1,): 1.0}, (1, "go"): {(0,): 1.0}}
    rew = {(0, "go"): 1.0, (1, "stay"): 2.0}
    m = tabular(shape, ["stay", "go"], nxt, rew, (0,), 0.5, [1.0], [("all", (0,))])
    return Known(m, {"V": [3.0, 4.0], "policy": [1, 0]})


def find_target(T: int = 1) -> Known:
    """X0 = robot cell in {0, 1}, X1 = target cell in {0, 1} (static); actions L (X0 := 0), R (X0 := 1).

    r(x, a) = 1 if the robot's new cell equals the target.  gamma = 0.9; costs c0 = 0, c1 = 1.
    Mode f1 = {X0} (target unseen, C_1 = 1); mode f2 = {X0, X1} (C_2 = 0).
    M_1: uniform over X1 gives r_1(y, L) = r_1(y, R) = 0.5, so pi_1 = L (tie -> first action).
    pi_2 moves onto the target.  Optimal M_T policy: target at 0 -> (f1, T) (L is right and saves C_1 on
    steps 2..T); target at 1 -> (f2, 1) (f2 saves nothing, so every t ties and t = 1 is first).
    Target at 0, decision-full: G = 1/(1-0.9) = 10; I = 10 - 1/(1 - 0.9^T); K = F - I = 1/(1 - 0.9^T)
    with F = c_all * 10 = 10.  Target at 1: G = 10, I = 0, K = 10.
    """
    shape = (2, 2)
    nxt: dict[tuple[int, str], dict[tuple[int, ...], float]] = {}
    rew: dict[tuple[int, str], float] = {}
    for s in range(4):
        x0, x1 = np.unravel_index(s, shape)
        for a, cell in (("L", 0), ("R", 1)):
            nxt[(s, a)] = {(cell, int(x1)): 1.0}
            rew[(s, a)] = 1.0 if cell == x1 else 0.0
    m = tabular(shape, ["L", "R"], nxt, rew, (0, 0), 0.9, [0.0, 1.0], [("f1", (0,)), ("f2", (0, 1))])
    I0 = 10.0 - 1.0 / (1.0 - 0.9**T)
    return Known(m, {"G": 10.0, "I_target0": I0, "K_target0": 1.0 / (1.0 - 0.9**T), "I_target1": 0.0,
                     "K_target1": 10.0})


def flip_chain() -> Known:
    """One action; X0 flips 0 <-> 1 each step, X1 in {0, 1} static; r = 1 when X0 = 0; gamma 0.5.

    Costs c0 = 1, c1 = 2; f1 = {X0} (C_1 = 2), f2 = {X1} (C_2 = 1).  From X0 = 0:
    G = 1 + 0.25 + ... = 4/3.  The best option is (f1, T): it saves 2 on steps 2..T of each option.
    T = 2: I = 2 * 0.5 / (1 - 0.25) = 4/3.  T = 3: I = 2 (0.5 + 0.25) / (1 - 0.125) = 12/7.
    F = 3 / (1 - 0.5) = 6, K = F - I.
    """
    shape = (2, 2)
    nxt, rew = {}, {}
    for s in range(4):
        x0, x1 = np.unravel_index(s, shape)
        nxt[(s, "go")] = {(1 - int(x0), int(x1)): 1.0}
        rew[(s, "go")] = 1.0 if x0 == 0 else 0.0
    m = tabular(shape, ["go"], nxt, rew, (0, 0), 0.5, [1.0, 2.0], [("f1", (0,)), ("f2", (1,))])
    return Known(m, {"G": 4.0 / 3.0, "I": {1: 0.0, 2: 4.0 / 3.0, 3: 12.0 / 7.0}, "F": 6.0})


def bell_light_spec() -> tuple[dict[str, Any], dict[str, Any]]:
    """A factored spec with an intra-slice arc and a deterministic variable (function table).

    ``light`` in {off, on}: ``wait`` keeps it, ``toggle`` flips it (function tables).  ``bell`` in {silent, ring}
    depends on the *next* light (parent ``"light'"``): it rings with 0.8 when ``light'`` is on, 0.1 when off.
    Reward 1 while the bell rings (any action); gamma = 0.5.

    Either light value is reachable from either one, so with ``W(l') = E[V(l', bell')]`` the optimum picks
    ``max_l' W``: ``W* = 0.8 + 0.5 W*`` gives ``W* = 1.6`` (aim for light on), hence ``V(l, silent) = 0.5 W* = 0.8``
    and ``V(l, ring) = 1.8``; policy: ``toggle`` when the light is off, ``wait`` when it is on.
    Mode {bell} is not parent-closed; uniform over the light, ``P(bell' = ring) = (0.1 + 0.8) / 2 = 0.45`` for
    either action.  Mode {light} is parent-closed: its CPT is the light's own.
    """
    spec = {
        "kind": "factored", "name": "bell-light", "gamma": 0.5,
        "variables": [{"name": "light", "values": ["off", "on"]}, {"name": "bell", "values": ["silent", "ring"]}],
        "actions": ["wait", "toggle"],
        "transitions": {
            "light": {"parents": ["light"], "function": {"wait": ["off", "on"], "toggle": ["on", "off"]}},
            "bell": {"parents": ["light'"], "cpt": {"default": [[0.9, 0.1], [0.2, 0.8]]}},
        },
        "objectives": {"task": {"terms": [{"vars": ["bell"], "table": [0, 1]}]}},
        "x0": {"light": "off", "bell": "silent"},
        "sensing_costs": {"light": 1, "bell": 1},
        "modes": [{"name": "bell-only", "attended": ["bell"]}, {"name": "light-only", "attended": ["light"]}],
    }
    answers = {"V": [0.8, 1.8, 0.8, 1.8], "policy": [1, 1, 0, 0],
               "P_bell": [[0.55, 0.45], [0.55, 0.45]], "P_light": {"wait": [[1, 0], [0, 1]],
                                                                  "toggle": [[0, 1], [1, 0]]}}
    return spec, answers


def find_target_one_mode(start: tuple[int, int] = (0, 0)) -> Known:
    """``find_target`` with only the mode f1 = {X0} declared (the target unseen, C_1 = 1), starting at ``start``.

    pi_1 = L under the uniform disaggregation (tie -> first action), right for target 0 and wrong for target 1.
    With the null mode offered (every variable attended, saving 0) its sub-policy moves onto the target.
    At T = 4, weights (0.7, 0.3):

    - target 0: (f1, 4) as in ``find_target``: G = 10, I = 10 - 1/(1 - 0.9^4), K = 1/(1 - 0.9^4).
    - target 1, null mode offered: (null, 1) (every t ties: no saving, t = 1 first): G = 10, I = 0,
      K = c_all / (1 - 0.9) = 10, weighted 7.  Repeating (f1, 4) instead gives G = 0 and
      I = 0.9 (1 - 0.9^3) / 0.1 / (1 - 0.9^4) = 7.0922..., weighted 2.13 < 7.
    - target 1, no null mode: only f1's options; (f1, 4) saves the most: G = 0, I = 7.0922..., K = 10 - I.
    """
    base = find_target().model
    shape = (2, 2)
    nxt: dict[tuple[int, str], dict[tuple[int, ...], float]] = {}
    rew: dict[tuple[int, str], float] = {}
    for s in range(4):
        x0, x1 = np.unravel_index(s, shape)
        for a, cell in (("L", 0), ("R", 1)):
            nxt[(s, a)] = {(cell, int(x1)): 1.0}
            rew[(s, a)] = 1.0 if cell == x1 else 0.0
    m = tabular(shape, list(base.actions), nxt, rew, start, 0.9, [0.0, 1.0], [("f1", (0,))])
    I_f1 = 0.9 * (1 - 0.9**3) / 0.1 / (1 - 0.9**4)
    return Known(m, {"I_f1_target1": I_f1, "I_target0": 10.0 - 1.0 / (1.0 - 0.9**4),
                     "K_target0": 1.0 / (1.0 - 0.9**4)})
