"""PRISM import (#14): values of the imported model equal Storm's own discounted checks on the same program."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

stormpy = pytest.importorskip("stormpy")

from solver.common.errors import InvalidModelError  # noqa: E402
from solver.model.spec import compile_spec  # noqa: E402
from solver.queries.weighted import solve_flat_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PROGRAM = (ROOT / "examples" / "robot-door.prism").read_text()


def _storm_values(program: str, formula: str, constants: dict[str, float], tmp_path: Path) -> dict[tuple, float]:
    """Storm's value of ``formula`` per state, keyed by the state's valuation (built independently of attnplan)."""
    path = tmp_path / "m.prism"
    path.write_text(program)
    prog = stormpy.parse_prism_program(str(path))
    if constants:
        prog, _ = stormpy.instantiate_constants(prog, constants)
    props = stormpy.parse_properties(formula, prog)
    opts = stormpy.BuilderOptions(build_full=True)
    opts.set_build_state_valuations()
    m = stormpy.build_model(prog, options=opts)
    env = stormpy.Environment()
    env.solver().min_max().precision = stormpy.Rational("1e-12")
    values = np.asarray(stormpy.model_checking(m, props[0], environment=env).get_value_vector(), dtype=float)
    out = {}
    for s in range(m.nr_states):
        val = json.loads(str(m.state_valuations.to_json(s)))
        out[(str(val["x"]), str(val["open"]).lower())] = values[s]
    return out


@pytest.mark.parametrize("gamma, p", [(0.9, 0.8), (0.5, 0.3)])
def test_values_equal_storm_discounted(tmp_path, gamma, p):
    src = {"kind": "prism", "program": PROGRAM, "gamma": gamma, "constants": {"p": p}}
    model = compile_spec(src)
    assert model.variables == ("x", "open")
    assert sorted(model.actions) == ["back", "go", "stay"]  # command labels, in the order Storm first meets them
    assert model.objectives == ("score", "steps")
    assert [(m.name, m.attended) for m in model.modes] == [("robot", (0,)), ("door", (1,))]
    res = solve_flat_model(model, tol=1e-12)
    storm = _storm_values(PROGRAM, f'R{{"score"}}max=? [ Cdiscount={gamma!r} ]', {"p": p}, tmp_path)
    for key, v in storm.items():
        s = model.state_index(list(key))
        assert abs(res.V[s] - v) < 1e-6, (key, res.V[s], v)


def test_hand_row_and_disabled_label(tmp_path):
    model = compile_spec({"kind": "prism", "program": PROGRAM, "gamma": 0.9, "constants": {"p": 0.8}})
    P = model.joint()
    s = model.state_index(["0", "false"])
    go = np.asarray(P[model.actions.index("go")][s].todense()).ravel().reshape(3, 2)
    np.testing.assert_allclose(go, [[0.1, 0.1], [0.4, 0.4], [0, 0]], atol=1e-12)
    # "back" is not enabled at x = 0: it behaves as the state's first enabled choice ("go")
    back = np.asarray(P[model.actions.index("back")][s].todense()).ravel().reshape(3, 2)
    np.testing.assert_allclose(back, go, atol=1e-12)
    assert model.R[model.objectives.index("score"), model.actions.index("go"), s] == pytest.approx(-0.1)


@pytest.mark.parametrize("src, field", [
    ({"program": PROGRAM}, "/gamma"),
    ({"program": PROGRAM, "gamma": 0.9}, "/constants"),  # p undefined
    ({"program": "mdp\nmodule m x : [0..1] init 0; endmodule oops", "gamma": 0.9}, "/program"),
    ({"program": PROGRAM, "gamma": 0.9, "constants": {"q": 1}}, "/constants/q"),
    ({"program": PROGRAM, "gamma": 0.9, "sensing_costs": {"y": 1}}, "/sensing_costs/y"),
    ({"program": PROGRAM, "gamma": 1.5}, "/gamma"),
    ({"program": PROGRAM, "gamma": 0.9, "colour": 1}, "/colour"),
])
def test_errors_name_the_field(src, field):
    if "constants" not in src and "gamma" in src and src["gamma"] != 0.9 or "colour" in src or "sensing_costs" in src:
        src = {**src, "constants": {"p": 0.8}}
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "prism", **src})
    assert ei.value.field == field


HUGE = """mdp
module m
  a : [0..1000] init 0;
  b : [0..1000] init 0;
  c : [0..1000] init 0;
  [go] a < 1000 -> (a'=a+1);
  [up] b < c -> (b'=b+1) & (c'=c-1);
endmodule
rewards "r" [go] true : 1; endrewards
"""


def test_the_declared_product_is_checked_before_storm_builds_anything(monkeypatch):
    """Three [0..1000] variables declare 1e9 states (a 1 KB program used to grow the process by gigabytes while
    the importer listed the product space): refused at /program before Storm explores a state.  The ordering is
    checked on ``extract`` (what the child process runs) in this process, where ``build_model`` can be replaced."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.importers.storm import extract
    from solver.model.spec import Limits

    def no_build(*args, **kwargs):
        raise AssertionError("stormpy.build_model must not run for a program that is too large")

    monkeypatch.setattr(stormpy, "build_model", no_build)
    with pytest.raises(ModelTooLargeError) as ei:
        extract(HUGE, {}, Limits(max_states=200_000))
    assert ei.value.field == "/program"
    assert "1e+09 states > limit 200000" in ei.value.reason and "a 1001" in ei.value.reason
    # the same through compile_spec (Storm in its child process)
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec({"kind": "prism", "program": HUGE, "gamma": 0.9}, limits=Limits(max_states=200_000))
    assert ei.value.field == "/program" and "1e+09 states > limit 200000" in ei.value.reason
    with pytest.raises(ModelTooLargeError, match="variables > limit 2"):
        compile_spec({"kind": "prism", "program": HUGE, "gamma": 0.9}, limits=Limits(max_variables=2))


def test_a_program_within_the_limits_still_imports():
    from solver.model.spec import Limits

    small = HUGE.replace("1000", "9")
    model = compile_spec({"kind": "prism", "program": small, "gamma": 0.9}, limits=Limits(max_states=1000))
    assert model.n_states == 1000


# ---------------------------------------------------------------- stormpy's own example programs (#23)
EXAMPLES = Path(stormpy.__file__).parent / "examples" / "files"


def _storm_by_valuation(program: str, formula: str, tmp_path: Path) -> dict[tuple[str, ...], float]:
    """Storm's value of ``formula`` per reachable state, keyed by the values of every variable in declaration
    order (globals first), built here independently of attnplan."""
    path = tmp_path / "storm.prism"
    path.write_text(program)
    prog = stormpy.parse_prism_program(str(path))
    names = [v.name for v in [*prog.global_boolean_variables, *prog.global_integer_variables]]
    for mod in prog.modules:
        names += [v.name for v in [*mod.boolean_variables, *mod.integer_variables]]
    opts = stormpy.BuilderOptions(build_full=True)
    opts.set_build_state_valuations()
    m = stormpy.build_model(prog, options=opts)
    env = stormpy.Environment()
    env.solver().min_max().precision = stormpy.Rational("1e-12")
    props = stormpy.parse_properties(formula, prog)
    vals = np.asarray(stormpy.model_checking(m, props[0], environment=env).get_value_vector(), dtype=float)
    out = {}
    for s in range(m.nr_states):
        val = json.loads(str(m.state_valuations.to_json(s)))
        out[tuple(str(val[n]).lower() if isinstance(val[n], bool) else str(val[n]) for n in names)] = vals[s]
    return out


# The shape of stormpy's mdp/coin2-2.nm that ended the process by SIGSEGV: a global bound given by a constant
# that is itself an expression of constants (Storm's evaluate_as_int on it, before substitution, crashes).
DERIVED_BOUND = """mdp
const int N = 2;
const int K = 2;
const int range = 2*(K+1)*N;
global counter : [0..range] init 0;
module m
  x : [0..1] init 0;
  [up] counter < range -> 0.5 : (counter'=counter+1) + 0.5 : (x'=1-x);
  [down] counter > 0 -> (counter'=counter-1);
endmodule
module n
  y : [0..1] init 0;
  [flip] true -> 0.5 : (y'=0) + 0.5 : (y'=1);
endmodule
rewards "r" counter = range & y = 1 : 1; endrewards
"""


def test_a_bound_given_by_derived_constants_imports_with_storms_values(tmp_path):
    model = compile_spec({"kind": "prism", "program": DERIVED_BOUND, "gamma": 0.9})
    assert model.variables == ("counter", "x", "y")
    assert model.domains[0] == tuple(str(i) for i in range(13))  # range = 2 * 3 * 2
    res = solve_flat_model(model, tol=1e-12)
    storm = _storm_by_valuation(DERIVED_BOUND, 'R{"r"}max=? [ Cdiscount=0.9 ]', tmp_path)
    assert len(storm) == 52
    for key, v in storm.items():
        assert abs(res.V[model.state_index(list(key))] - v) < 1e-6, key


def test_coin2_2_is_refused_with_a_reason_not_a_crash():
    """stormpy's mdp/coin2-2.nm: its bounds now evaluate; it is refused because two unlabelled commands are
    enabled in one state (attnplan needs one choice per action and state)."""
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "prism", "program": (EXAMPLES / "mdp" / "coin2-2.nm").read_text(), "gamma": 0.9})
    assert ei.value.field == "/program"
    assert "two choices labelled 'tau'" in ei.value.reason and "distinct labels" in ei.value.reason


@pytest.mark.parametrize("name, states", [("dtmc/brp-16-2.pm", "3.95e+08"), ("dtmc/leader-3-5.pm", "1.6e+07")])
def test_large_examples_are_refused_before_storm_builds_them(monkeypatch, name, states):
    """brp-16-2 and leader-3-5 used to be built (and their product space listed: 6.5 GB) before the size check."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.importers.storm import extract
    from solver.model.spec import Limits

    text = (EXAMPLES / name).read_text()
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec({"kind": "prism", "program": text, "gamma": 0.9})
    assert ei.value.field == "/program" and f"{states} states > limit" in ei.value.reason

    def no_build(*args, **kwargs):
        raise AssertionError("stormpy.build_model must not run")

    monkeypatch.setattr(stormpy, "build_model", no_build)
    with pytest.raises(ModelTooLargeError):
        extract(text, {}, Limits())


@pytest.mark.parametrize("name, constants, field, words", [
    ("mdp/coin2.nm", {}, "/constants", "leaves ['K'] undefined"),
    ("mdp/coin2.nm", {"K": 0.5}, "/constants/K", "is a int constant"),
    ("mdp/coin2.nm", {"N": 3}, "/constants/N", "defines this constant itself"),
    ("smg/example_smg.nm", {}, "/program", "Storm could not read the program"),
    ("mdp/system_composition.nm", {}, "/program", "custom system compositions"),
    ("mdp/coin2-2-illegalSynchronizingWrite.nm", {}, "/program", "at line 48"),
])
def test_programs_storm_cannot_take_are_named_errors(name, constants, field, words):
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "prism", "program": (EXAMPLES / name).read_text(), "gamma": 0.9,
                      "constants": constants})
    assert ei.value.field == field
    assert words in ei.value.reason and "\n" not in ei.value.reason and "/tmp" not in ei.value.reason


def test_a_crashed_storm_child_becomes_an_error(monkeypatch, tmp_path):
    """The child process that runs Storm dies by a signal: the importer reports it at /program (this process
    lives on).  The child is replaced by one that kills itself with SIGSEGV, as Storm did on coin2-2."""
    import solver.model.importers.storm as storm

    crash = tmp_path / "crash"
    crash.write_text("#!/bin/sh\nkill -SEGV $$\n")
    crash.chmod(0o755)
    monkeypatch.setattr(storm.sys, "executable", str(crash))
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "prism", "program": PROGRAM, "gamma": 0.9, "constants": {"p": 0.8}})
    assert ei.value.field == "/program" and "Storm crashed (SIGSEGV)" in ei.value.reason


def test_a_one_module_program_solves_m0_and_says_attention_needs_modes(tmp_path):
    """stormpy's mdp/slipgrid.nm (one module): M_0 equals Storm's discounted value; attention queries name
    /modes with the hint; ``"modes": "by-variable"`` gives one mode per variable, and then they run."""
    from solver.common.errors import InvalidOptionError
    from solver.planner import Planner

    text = (EXAMPLES / "mdp" / "slipgrid.nm").read_text()
    model = compile_spec({"kind": "prism", "program": text, "gamma": 0.9})
    assert model.modes == ()
    planner = Planner(model)
    m0 = planner.m0(tol=1e-12)
    storm = _storm_by_valuation(text, "Rmax=? [ Cdiscount=0.9 ]", tmp_path)  # its one (unnamed) structure
    assert m0.objectives["G"] == pytest.approx(storm[("1", "1")], abs=1e-6)  # x0: x = 1, y = 1 (the init)
    with pytest.raises(InvalidOptionError) as ei:
        planner.solve(2)
    assert ei.value.field == "/modes" and '"modes": "by-variable"' in ei.value.reason
    modal = compile_spec({"kind": "prism", "program": text, "gamma": 0.9, "modes": "by-variable"})
    assert [(m.name, m.attended) for m in modal.modes] == [("x", (0,)), ("y", (1,))]
    res = Planner(modal).solve(2)
    assert res.status.ok and res.objectives["G"] <= m0.objectives["G"] + 1e-9
