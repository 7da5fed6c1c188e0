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
    the importer listed the product space): refused at /program before Storm explores a state."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.spec import Limits

    def no_build(*args, **kwargs):
        raise AssertionError("stormpy.build_model must not run for a program that is too large")

    monkeypatch.setattr(stormpy, "build_model", no_build)
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec({"kind": "prism", "program": HUGE, "gamma": 0.9}, limits=Limits(max_states=200_000))
    assert ei.value.field == "/program"
    assert "1e+09 states > limit 200000" in ei.value.reason and "a 1001" in ei.value.reason
    with pytest.raises(ModelTooLargeError, match="variables > limit 2"):
        compile_spec({"kind": "prism", "program": HUGE, "gamma": 0.9}, limits=Limits(max_variables=2))


def test_a_program_within_the_limits_still_imports():
    from solver.model.spec import Limits

    small = HUGE.replace("1000", "9")
    model = compile_spec({"kind": "prism", "program": small, "gamma": 0.9}, limits=Limits(max_states=1000))
    assert model.n_states == 1000
