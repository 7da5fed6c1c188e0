"""The runtime controller of an ``M_T`` policy: what a robot calls every step (SPEC §4).

The semantics are those of ``solver.queries.simulate``: at a decision epoch the controller sees the full state and picks
an option ``(k, t)`` (deterministically, or by one uniform draw from a randomized stationary policy); for the
next ``t`` steps it answers ``pi_k(f_k(x))`` from the attended variables alone; after the ``t``-th step the next
observation is full again.  Driving a ``Controller`` with the simulator's random draws therefore reproduces
``simulate``'s trace exactly (tested).

The controller is a pure function of ``(ControllerState, observation) -> (ControlStep, ControllerState)``: the
option state is a small value the caller may keep (``Episode`` does), store, or carry as a signed token, so any
replica holding the same policy answers the same.  Draws the caller does not supply come from a generator seeded
by ``(seed, episode, time)``: reproducible, and no generator state to carry.

A temporal task (SPEC §8-9) is controlled by the same mechanism: ``om`` is the task's ``M_T`` with gamma = 1
(``solver.queries.temporal.undiscounted_options``) and the policy a ``TaskResult`` (or a ``TaskBudget``'s mixture).
The controller then keeps the DFA state (``ControllerState.task``) and reports it at every step: it reads
``task' = delta(task, L(x'))`` off what was observed whenever the propositions' variables are among the sensed
ones (then the observation may leave ``task`` out; given, it must agree), and asks for ``task`` (the monitor's
reading) when it cannot; the episode ends as soon as the DFA accepts or is trapped, with ``accepted`` said.

Budget (constrained) answers can be run two ways (``randomization``): ``"stationary"`` samples the randomized
stationary policy at every decision (as the simulator does), ``"mixture"`` draws one deterministic policy of the
mixture at the start of the episode ("flip a coin at t = 0") and follows it; both achieve the answer's objective
vector in expectation (``solver.queries.constrained.mix_policies``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..attention.options import OptionModel
from ..common.checks import check_int
from ..common.errors import InvalidModelError, InvalidOptionError
from ..model.factored import FactoredMDP
from .constrained import ConstrainedResult
from .policy import OptionChooser, OptionPolicy, OptionView, RandomizedOptionPolicy
from .simulate import online_view
from .temporal import TaskBudget, TaskResult
from .weighted import AttentionResult

ControlledPolicy = OptionPolicy | RandomizedOptionPolicy | AttentionResult | ConstrainedResult | TaskResult | TaskBudget
RANDOMIZATIONS = ("stationary", "mixture")


@dataclass(frozen=True)
class ControllerState:
    """The option state between two steps (everything the controller remembers; JSON-friendly integers).

    ``option`` is the running option's index (``k`` major, ``t`` minor; ``-1`` before the first decision),
    ``step`` how many of its steps were taken, ``component`` the mixture policy drawn for the episode (``-1``
    when the policy is not run as a mixture), ``done`` whether a terminal state was observed; ``task`` the DFA
    state after the last observation of a temporal task (``-1``: not a task, not started, or not known).
    """

    episode: int = 0
    time: int = 0
    option: int = -1
    step: int = 0
    component: int = -1
    done: bool = False
    task: int = -1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], field: str = "/state") -> ControllerState:
        names = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InvalidOptionError(f"{field}/{unknown[0]}", "unknown field of the controller state")
        vals: dict[str, Any] = {}
        for k in names & set(d):
            v = d[k]
            if k == "done":
                if not isinstance(v, bool):
                    raise InvalidOptionError(f"{field}/done", f"must be a boolean, got {v!r}")
            else:
                v = check_int(v, f"{field}/{k}", -1)
            vals[k] = v
        return cls(**vals)


@dataclass(frozen=True)
class ControlStep:
    """The controller's answer for one step.

    Attributes
    ----------
    time
        Step number in the episode (0 = first step).
    terminal
        The observed state is terminal: nothing to do (``action`` is None, nothing to sense).
    decision
        This step started a new option (the full state was observed).
    mode, t, step
        The running option ``(mode, t)`` and which of its steps this is (1 = the decision step).
    steps_left
        Steps of the option after this one (0: the next observation is a full one, a new decision).
    action
        The action to take now.
    sense_next
        The variables to sense for the next step: all of them when ``steps_left == 0``, else the mode's.
    attended
        The variables of the running mode.
    component
        The mixture policy drawn for this episode (``"mixture"`` randomization), else None.
    draw
        The uniform draw used for this step's decision (a randomized decision or the mixture draw), else None.
    task
        A temporal task's DFA state after this observation (None: not a task, or not known this step).
    accepted
        At the step a temporal task ends (``terminal``): whether it was satisfied; else None.
    """

    time: int
    terminal: bool
    decision: bool
    mode: str | None
    t: int | None
    step: int | None
    steps_left: int | None
    action: str | None
    sense_next: tuple[str, ...]
    attended: tuple[str, ...]
    component: int | None
    draw: float | None
    task: str | None = None
    accepted: bool | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sense_next"], d["attended"] = list(self.sense_next), list(self.attended)
        return d


def parse_observation(observation: Mapping[str, Any], expected: tuple[str, ...], var_index: Mapping[str, int],
                      values: Sequence[Mapping[str, int]], field: str) -> dict[int, int]:
    """An observation ``{variable: value name}`` read as ``{variable index: value index}``: exactly the ``expected``
    variables, each error naming its field."""
    if not isinstance(observation, Mapping):
        raise InvalidModelError(field, "must be an object {variable: value}")
    for name in observation:
        if name not in var_index:
            raise InvalidModelError(f"{field}/{name}", f"unknown variable {name!r}")
        if name not in expected:
            raise InvalidModelError(f"{field}/{name}", f"variable {name!r} is not sensed now (sense only "
                                                       f"{list(expected)})")
    missing = [v for v in expected if v not in observation]
    if missing:
        raise InvalidModelError(field, f"missing variable(s) {missing} (sense {list(expected)} now)")
    out = {}
    for name in expected:
        i = var_index[name]
        val = observation[name]
        j = values[i].get(val) if isinstance(val, str) else None
        if j is None:
            raise InvalidModelError(f"{field}/{name}", f"unknown value {val!r} of variable {name!r}")
        out[i] = j
    return out


def _check_draw(u: Any, field: str) -> float:
    if isinstance(u, bool) or not isinstance(u, (int, float, np.floating)) or not math.isfinite(u) \
            or not 0.0 <= u < 1.0:
        raise InvalidOptionError(field, f"must be a number in [0, 1), got {u!r}")
    return float(u)


class Controller:
    """Runs one policy of options step by step on the observations a robot makes: an offline policy of ``M_T`` or
    an online planner (SPEC §10), through the one interface both offer (``solver.queries.policy.OptionChooser``).

    Parameters
    ----------
    om
        The option model ``M_T`` the policy belongs to, or, for an online planner, the factored model it plans in
        (``planner.model``).
    policy
        An ``OptionPolicy``, ``RandomizedOptionPolicy``, ``AttentionResult``, ``ConstrainedResult``, or a temporal
        task's ``TaskResult`` / ``TaskBudget`` (on its ``M_T`` with gamma = 1: the DFA state in every step); with a
        ``FactoredMDP``, an online planner (``solver.queries.online.OnlinePlanner``: each decision is planned from
        the observed state with the draws of key ``(episode, time)``, so any replica holding the same planner
        answers the same).
    randomization
        For a ``ConstrainedResult``: ``"stationary"`` (default; sample its stationary randomized policy at every
        decision) or ``"mixture"`` (draw one deterministic policy of its mixture per episode).  Other policies
        accept only ``"stationary"``.
    seed
        Seed of the draws the caller does not supply (generator seeded by ``(seed, episode, time)``).
    """

    def __init__(self, om: OptionModel | FactoredMDP, policy: ControlledPolicy | OptionChooser,
                 randomization: str = "stationary", seed: int = 0) -> None:
        if randomization not in RANDOMIZATIONS:
            raise InvalidOptionError("/randomization", f"unknown randomization {randomization!r}; choose one of "
                                                       f"{list(RANDOMIZATIONS)}")
        self.om = om
        self.seed = check_int(seed, "/seed", 0)
        self.randomization = randomization
        self.components: tuple[OptionPolicy, ...] = ()
        self.component_probs = np.zeros(0)
        if isinstance(om, FactoredMDP):
            if randomization == "mixture":
                raise InvalidOptionError("/randomization", "\"mixture\" needs a budget (constrained) answer")
            self.view, self.policy = online_view(om, policy)
            self.kind = "online"
        else:
            self.view, self.policy = OptionView.of_option_model(om), self._offline_policy(om, policy, randomization)
            self.kind = "mixture" if self.components else \
                ("randomized" if isinstance(self.policy, RandomizedOptionPolicy) else "deterministic")
        view = self.view
        self._var_index = {v: i for i, v in enumerate(view.variables)}
        self._values = [{name: j for j, name in enumerate(dom)} for dom in view.domains]
        # A temporal task (M_T of a product model): the DFA state is tracked from the propositions' variables when
        # they are sensed.  An online planner's factored model carries no task.
        self.automaton = om.model.automaton if isinstance(om, OptionModel) else None
        if self.automaton is not None:
            self._trap = self.automaton.dfa.trap()
            self._shape = om.model.shape  # type: ignore[union-attr]

    def _offline_policy(self, om: OptionModel, policy: Any, randomization: str) -> OptionChooser:
        labels = tuple(om.option_labels())
        if isinstance(policy, TaskBudget):  # a mixture of (at most) two deterministic policies, drawn at the start
            if randomization != "mixture":
                raise InvalidOptionError("/randomization", "a task budget answer is a mixture of deterministic "
                                                           "policies drawn once per episode: use \"mixture\"")
            if not policy.mixture:
                raise InvalidOptionError("/policy", f"the task budget query has no policy (status "
                                                    f"{policy.status.value})")
            self.components = tuple(v.policy for _, v in policy.mixture)  # type: ignore[misc]
            self.component_probs = np.array([p for p, _ in policy.mixture], dtype=float)
            policy = self.components[0]
        elif isinstance(policy, ConstrainedResult):
            if policy.policy is None:
                raise InvalidOptionError("/policy", f"the constrained query has no policy (status "
                                                    f"{policy.status.value})")
            if randomization == "mixture":
                self.components = tuple(c.policy for c in policy.mixture)
                self.component_probs = np.array([c.probability for c in policy.mixture], dtype=float)
                policy = self.components[0]
            else:
                policy = policy.policy
        elif randomization == "mixture":
            raise InvalidOptionError("/randomization", "\"mixture\" needs a budget (constrained) answer")
        if isinstance(policy, (AttentionResult, TaskResult)):
            policy = policy.policy
        if not isinstance(policy, (OptionPolicy, RandomizedOptionPolicy)):
            hint = " (an online planner runs in its own FactoredMDP: planner.model)" \
                if hasattr(policy, "option_view") else ""
            raise InvalidOptionError("/policy", f"cannot control with a {type(policy).__name__}{hint}")
        if tuple(policy.options) != labels:
            raise InvalidOptionError("/policy", f"the policy's options do not match M_T's (T = {om.T})")
        for c in self.components:
            if tuple(c.options) != labels:
                raise InvalidOptionError("/policy", f"a mixture policy's options do not match M_T's (T = {om.T})")
        return policy

    # ------------------------------------------------------------------ episodes
    def start(self, episode: int = 0, u: float | None = None) -> ControllerState:
        """The state at the start of an episode; a mixture controller draws its policy here (``u`` or seeded)."""
        episode = check_int(episode, "/episode", 0)
        if not self.components:
            if u is not None:
                raise InvalidOptionError("/u", "this controller draws nothing at the start of an episode")
            return ControllerState(episode=episode)
        draw = self._draw(episode, -1) if u is None else _check_draw(u, "/u")
        cum = np.cumsum(self.component_probs)
        j = int(min(np.searchsorted(cum, draw * cum[-1], side="right"), len(self.components) - 1))
        return ControllerState(episode=episode, component=j)

    def episode(self, episode: int = 0, u: float | None = None) -> Episode:
        """A stateful wrapper around ``start``/``step`` for in-process use."""
        return Episode(self, self.start(episode, u))

    def _draw(self, episode: int, time: int) -> float:
        # time -1 is the mixture draw of the episode, >= 0 a decision's draw
        return float(np.random.default_rng([self.seed, episode, time + 1]).random())

    def needs_draw(self, state: ControllerState) -> bool:
        """Whether the next step, if it is a decision, samples the randomized policy."""
        return self.kind == "randomized" and self.decision_due(state)

    def decision_due(self, state: ControllerState) -> bool:
        """Whether the next observation must be a full one (a new option starts)."""
        return state.option < 0 or state.step >= self.view.option(state.option)[1]

    def _sensed(self, state: ControllerState) -> tuple[int, ...]:
        """The variables sensed at the next step: all of them at a decision, else the running mode's."""
        if self.decision_due(state):
            return tuple(range(len(self.view.variables)))
        return self.view.attended[self.view.option(state.option)[0]]

    def _tracks_task(self, state: ControllerState, sensed: tuple[int, ...]) -> bool:
        """Whether the controller reads the next DFA state itself: it knows the current one (or the episode
        starts) and the propositions' variables are sensed."""
        a = self.automaton
        return a is not None and (state.time == 0 or state.task >= 0) and set(a.read_vars()) <= set(sensed)

    def expected_variables(self, state: ControllerState) -> tuple[str, ...]:
        """The variables the next observation must contain (exactly these; a temporal task's ``task`` may be
        added when the controller reads it itself, and must then agree)."""
        sensed = self._sensed(state)
        if self.automaton is not None and self._tracks_task(state, sensed):
            sensed = tuple(i for i in sensed if i != self.automaton.variable)
        return tuple(self.view.variables[i] for i in sensed)

    def _parse(self, observation: Mapping[str, Any], expected: tuple[str, ...], field: str) -> dict[int, int]:
        return parse_observation(observation, expected, self._var_index, self._values, field)

    def step(self, state: ControllerState, observation: Mapping[str, Any], u: float | None = None,
             field: str = "/observation") -> tuple[ControlStep, ControllerState]:
        """One step: the action for what was observed, and the next option state.

        Parameters
        ----------
        state
            The option state returned by the previous step (or ``start``).
        observation
            ``{variable: value name}``: every variable at a decision epoch, exactly the running mode's attended
            variables while an option runs (``expected_variables(state)``).  Anything else is an
            ``InvalidModelError`` naming the field.
        u
            The uniform draw in ``[0, 1)`` for a randomized decision (default: the seeded generator); only
            accepted when a draw is made (``needs_draw(state)``).
        """
        view = self.view
        if state.done:
            raise InvalidOptionError("/state", "the episode has ended (a terminal state was observed)")
        if state.option >= view.n_options:
            raise InvalidOptionError("/state/option", f"no option {state.option} (there are {view.n_options}, "
                                                      f"T = {view.T})")
        if self.components and not 0 <= state.component < len(self.components):
            raise InvalidOptionError("/state/component", "no mixture policy drawn: start the episode first")
        if u is not None and not self.needs_draw(state):
            raise InvalidOptionError("/u", "no draw is made at this step")
        decision = self.decision_due(state)
        expected = self.expected_variables(state)
        given_task = None
        a = self.automaton
        if a is not None and view.variables[a.variable] not in expected and isinstance(observation, Mapping) \
                and view.variables[a.variable] in observation:
            observation = dict(observation)
            given_task = observation.pop(view.variables[a.variable])
        values = self._parse(observation, expected, field)
        comp = state.component if self.components else None
        draw: float | None = None
        q = -1
        if a is not None:
            q = self._task_state(state, values, given_task, f"{field}/{view.variables[a.variable]}")
            if q >= 0:
                values[a.variable] = q
                if a.dfa.accepting[q] or self._trap[q]:  # the task has ended, whatever the option
                    nxt = ControllerState(state.episode, state.time, -1, 0, state.component, True, q)
                    return ControlStep(state.time, True, decision, None, None, None, None, None, (), (), comp, None,
                                       a.dfa.states[q], bool(a.dfa.accepting[q])), nxt
        x = np.zeros((1, len(view.variables)), dtype=np.int64)  # the observed values (only these are read)
        for i, j in values.items():
            x[0, i] = j
        if decision:
            if view.terminal(x)[0]:
                nxt = ControllerState(state.episode, state.time, -1, 0, state.component, True, q)
                accepted = None if a is None else bool(a.accepting[int(np.ravel_multi_index(x[0], self._shape))])
                return ControlStep(state.time, True, True, None, None, None, None, None, (), (), comp, None,
                                   None if a is None or q < 0 else a.dfa.states[q], accepted), nxt
            policy = self.components[state.component] if self.components else self.policy
            if policy.needs_draw:
                draw = self._draw(state.episode, state.time) if u is None else _check_draw(u, "/u")
            o = int(policy.choose(x, np.array([[state.episode, state.time]]),
                                  None if draw is None else np.array([draw]))[0])
            if o < 0:
                raise InvalidOptionError("/policy", "the policy has no option in this decision state")
            steps = 0
        else:
            o, steps = state.option, state.step
        k, t = view.option(o)
        act = int(view.action(np.array([o]), x)[0])
        steps += 1
        attended = tuple(view.variables[i] for i in view.attended[k])
        sense = tuple(view.variables) if steps >= t else attended
        out = ControlStep(state.time, False, decision, view.mode_names[k], t, steps, t - steps, view.actions[act],
                          sense, attended, comp, draw, None if q < 0 or a is None else a.dfa.states[q])
        return out, ControllerState(state.episode, state.time + 1, o, steps, state.component, False, q)

    def _task_state(self, state: ControllerState, values: dict[int, int], given: Any, field: str) -> int:
        """The DFA state after this observation: read off the letter of the observed variables when the
        controller knows the previous one, else the observation's ``task`` (the monitor's reading); -1 when
        neither is known (a variable monitor not sensed now)."""
        a = self.automaton
        assert a is not None
        q = -1
        if self._tracks_task(state, tuple(values)):
            letter = a.letter(values)
            assert letter is not None
            prev = a.dfa.initial if state.time == 0 else state.task
            q = int(a.dfa.delta[prev, letter])
        if given is not None:
            names = self._values[a.variable]
            g = names.get(given) if isinstance(given, str) else None
            if g is None:
                raise InvalidModelError(field, f"unknown value {given!r} of the DFA state")
            if q >= 0 and g != q:
                raise InvalidModelError(field, f"the DFA state {given!r} does not follow from the observations: the "
                                               f"automaton is in {a.dfa.states[q]!r}")
            q = g
        elif a.variable in values:
            q = values[a.variable]
        return q

    def describe(self) -> dict[str, Any]:
        """What the controller runs (JSON-friendly); an online controller adds its planner's parameters."""
        view = self.view
        d: dict[str, Any] = {"T": view.T, "kind": self.kind, "randomization": self.randomization,
                             "seed": self.seed, "variables": list(view.variables),
                             "modes": [{"name": view.mode_names[k], "attended": [view.variables[i] for i in att]}
                                       for k, att in enumerate(view.attended)]}
        if self.components:
            d["mixture"] = [{"probability": float(p), "option_at_x0": c.at_initial()}
                            for p, c in zip(self.component_probs, self.components)]
        if self.kind == "online":
            d["online"] = self.policy.describe()  # type: ignore[attr-defined]  # the online planner's
        if self.automaton is not None:
            dfa = self.automaton.dfa
            d["task"] = {"variable": self.view.variables[self.automaton.variable], "states": list(dfa.states),
                         "accepting": [q for q, acc in zip(dfa.states, dfa.accepting, strict=True) if acc],
                         "props": list(dfa.props)}
        return d


class Episode:
    """A controller with its option state kept in memory: ``step(observation)`` is all a robot calls."""

    def __init__(self, controller: Controller, state: ControllerState) -> None:
        self.controller = controller
        self.state = state

    def step(self, observation: Mapping[str, Any], u: float | None = None) -> ControlStep:
        out, self.state = self.controller.step(self.state, observation, u)
        return out

    @property
    def sense_now(self) -> tuple[str, ...]:
        """The variables to observe for the next call."""
        return self.controller.expected_variables(self.state)


__all__ = ["ControlStep", "Controller", "ControllerState", "Episode", "RANDOMIZATIONS"]
