"""The command line (``attnplan solve``): in process through ``solver.cli.main`` and once as a subprocess.

Numbers on the example models are checked against the reference written from docs/SPEC.md
(``tests/oracles/reference.py``: exact policy iteration for ``M_0``, the occupancy LP of ``M_T`` by HiGHS); on
``paper-4x4`` the output is checked against the library call it stands for.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from solver import Planner, load_model, preset_model
from solver.cli import main
from tests.oracles import reference

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.json"))


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main(["solve", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)  # type: ignore[no-any-return]


def test_examples_exist() -> None:
    assert {p.name for p in EXAMPLES} >= {"light-door-explicit.json", "light-door-factored.json"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_solve_example_matches_the_reference(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "--model", str(path), "--T", "1..3", "--weights", "0.6,0.4")
    model = load_model(json.loads(path.read_text()))
    # M_0: exact policy iteration on the model's own matrices
    V, _ = reference.policy_iteration([Pa.toarray() for Pa in model.joint()], model.R[model.task], model.gamma)
    assert doc["m0"]["status"] == "optimal"
    assert doc["m0"]["objectives"]["G"] == pytest.approx(float(model.mu0 @ V), rel=1e-8, abs=1e-8)
    assert doc["model"]["n_states"] == model.n_states
    assert [r["T"] for r in doc["results"]] == [1, 2, 3]
    modes = [(m.name, m.attended, reference.sub_policy_actions(model, m.attended)) for m in model.modes]
    for r in doc["results"]:
        assert r["status"] == "optimal" and r["weights"] == pytest.approx([0.6, 0.4])
        assert r["convention"] == "decision-full" and r["backend"] == "dp"
        sm = reference.semi_mdp(model, modes, r["T"])
        best = reference.occupancy_lp(sm, {"G": 0.6, "I": 0.4})
        o = r["objectives"]
        assert o["weighted"] == pytest.approx(best.value, rel=1e-7, abs=1e-8), r["T"]
        assert o["weighted"] == pytest.approx(0.6 * o["G"] + 0.4 * o["I"], rel=1e-9, abs=1e-9)
        assert r["bound"]["value_error"] <= 1e-6


def test_the_two_example_files_give_the_same_answers(capsys: pytest.CaptureFixture[str]) -> None:
    """docs/model-format.md: the explicit example is the factored one written state by state."""
    docs = [run_json(capsys, "--model", str(ROOT / "examples" / name), "--T", "2", "--convention", "paper-formula")
            for name in ("light-door-explicit.json", "light-door-factored.json")]
    a, b = (d["results"][0]["objectives"] for d in docs)
    for k in ("G", "I", "K", "weighted"):
        assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12), k


def test_solve_paper_preset_json_is_the_library_answer(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "--preset", "paper-4x4", "--T", "1,4")
    planner = Planner(preset_model("paper-4x4"))
    assert doc["model"]["n_states"] == 3150
    assert doc["m0"]["objectives"]["G"] == pytest.approx(planner.m0().objectives["G"], rel=1e-12)
    for r, T in zip(doc["results"], (1, 4)):
        lib = planner.solve(T, weights=(0.7, 0.3), backend="dp", tol=1e-8)
        assert r["T"] == T and r["status"] == "optimal"
        for k in ("G", "I", "K", "weighted"):
            assert r["objectives"][k] == pytest.approx(lib.objectives[k], rel=1e-10), (T, k)
        assert r["option_at_x0"] == lib.option_at_x0
    assert doc["results"][0]["objectives"]["I"] == pytest.approx(0.0, abs=1e-12)  # SPEC §4: no saving at T = 1


def test_solve_table_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["solve", "--preset", "paper-4x4", "--T", "2", "--include-null"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("model paper-4x4: 3150 states, 4 actions")
    assert out[1] == "weights (w_G, w_I) = (0.7, 0.3), convention decision-full"
    assert out[2].startswith("M_0 (full observation) task value G = ")
    header = out[3].split()
    assert header[:6] == ["T", "G", "I", "K", "weighted", "G/M_0"] and header[-1] == "status"
    row = out[5].split()
    assert row[0] == "2" and row[-1] == "optimal" and len(out) == 7 and out[6].startswith("build ")


@pytest.mark.parametrize("argv, message", [
    (["solve", "--T", "0"], "--T: values must be integers >= 1"),
    (["solve", "--T", "x"], "--T: expected N, A..B or a comma list"),
    (["solve", "--weights", "0.7"], "--weights: expected two numbers"),
    (["solve", "--backend", "simplex"], "invalid choice: 'simplex'"),
    (["solve", "--convention", "sometimes"], "invalid choice: 'sometimes'"),
    (["solve", "--preset", "paper-4x4", "--model", "m.json"], "not allowed with argument"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
])
def test_bad_arguments_exit_non_zero_with_a_message(argv: list[str], message: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["solve", "--preset", "paper-5x5"], "--preset: unknown preset 'paper-5x5'"),
    (["solve", "--preset", "paper-4x4", "--T", "1", "--weights", "0,0"], "--weights: "),
    (["solve", "--preset", "paper-4x4", "--T", "1", "--tol", "2"], "--tol: "),
])
def test_planner_errors_exit_2_with_the_field(argv: list[str], message: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("attnplan: error: ") and message in err


def test_invalid_model_file_names_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = json.loads((ROOT / "examples" / "light-door-explicit.json").read_text())
    spec["gamma"] = 1.5
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(spec))
    assert main(["solve", "--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"attnplan: error: {path}: /gamma: ")  # a pointer into the JSON the user wrote


def test_subprocess_solve_and_failure() -> None:
    """The installed entry point's module, as a separate process: JSON on stdout, errors on stderr, exit codes."""
    cmd = [sys.executable, "-m", "solver.cli", "solve", "--model", str(ROOT / "examples" / "light-door-factored.json"),
           "--T", "2", "--json"]
    ok = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert ok.returncode == 0, ok.stderr
    doc = json.loads(ok.stdout)
    assert doc["results"][0]["status"] == "optimal" and np.isfinite(doc["results"][0]["objectives"]["weighted"])
    bad = subprocess.run([sys.executable, "-m", "solver.cli", "solve", "--T", "0..2"], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--T: values must be integers >= 1" in bad.stderr and not bad.stdout


# ------------------------------------------------------------------ every user mistake: exit 2 and one line (#23)
def _subcommands() -> list[str]:
    from solver.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    return sorted(sub.choices)


def _mistakes(tmp: Path) -> list[tuple[str, list[str]]]:
    """(what, argv) for every subcommand: a missing file, a file or flag that is not JSON, a reversed range, a flag
    that does not exist."""
    missing, bad = str(tmp / "missing.json"), tmp / "bad.json"
    bad.write_text('{"kind": "explicit",')
    cases: list[tuple[str, list[str]]] = []
    for q in ("solve", "constrained", "pareto", "simulate", "sustain", "export"):
        out = ["--out", str(tmp / "x")] if q == "export" else []
        cases += [("missing file", [q, "--model", missing, *out]), ("bad JSON", [q, "--model", str(bad), *out])]
        cases.append(("reversed range", [q, "--T-max", "4..1"] if q == "sustain" else [q, "--T", "4..1", *out]))
    cases += [
        ("missing file", ["validate", missing]),
        ("missing file", ["import", "prism", str(tmp / "missing.pm"), "--gamma", "0.9"]),
        ("missing file", ["import", "rddl", str(tmp / "missing.rddl")]),
        ("missing file", ["import", "rddl", "SysAdmin_MDP_ippc2011", "--instance", str(tmp / "missing.rddl")]),
        ("missing file", ["batch", str(tmp / "missing.jsonl")]),
        ("missing file", ["reproduce", "no-such-preset", "--out", str(tmp / "r")]),
        ("bad JSON", ["import", "prism", str(ROOT / "examples" / "robot-door.prism"), "--constants", "{p: 0.8}",
                      "--gamma", "0.9"]),
        ("bad JSON", ["import", "rddl", str(ROOT / "examples" / "lamps.rddl"), "--sidecar", str(bad)]),
        ("bad JSON", ["batch", str(bad)]),
        ("reversed range", ["serve", "--port", "80..8"]),
    ]
    positional = {"batch": ["items.jsonl"], "validate": ["m.json"], "import": ["rddl"], "export": ["--out", "x"]}
    cases += [("bad flag", [c, *positional.get(c, []), "--frobnicate"]) for c in _subcommands()]
    return cases


def test_every_subcommand_answers_a_mistake_with_exit_2_and_one_line(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    cases = _mistakes(tmp_path)
    assert {argv[0] for _, argv in cases} == set(_subcommands())  # every subcommand is driven
    for what, argv in cases:
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            rc = exc.code
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert rc == 2, (what, argv, rc, err)
        assert len(lines) == 1 and "Traceback" not in err and not out, (what, argv, err)
        assert "error" in lines[0], (what, argv, err)
        if what == "bad flag":
            assert "--frobnicate" in lines[0] and "--help" in lines[0]


def test_mistakes_say_what_the_user_typed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The flag or file a mistake is in, never a JSON pointer where no JSON was given."""
    def err_of(*argv: str) -> str:
        try:
            main(list(argv))
        except SystemExit:
            pass
        return capsys.readouterr().err.strip()

    assert err_of("solve", "--T", "4..1") == ("attnplan solve: error: argument --T: the range '4..1' is empty: write "
                                             "the smaller end first (1..4) (attnplan solve --help)")
    assert err_of("solve", "--model", str(tmp_path / "m.json")).endswith("m.json: No such file or directory")
    e = err_of("import", "prism", str(ROOT / "examples" / "robot-door.prism"), "--constants", "{p: 0.8}")
    assert e.startswith("attnplan: error: --constants: not JSON") and "/constants" not in e
    e = err_of("import", "prism", str(ROOT / "examples" / "robot-door.prism"), "--gamma", "0.9",
               "--constants", '{"q": 1}')
    assert e.startswith("attnplan: error: --constants: not a constant of the program") and "/" not in e.split(":")[2]
    e = err_of("import", "prism", str(ROOT / "examples" / "robot-door.prism"), "--constants", '{"p": 0.8}')
    assert e.startswith("attnplan: error: --gamma: required")
    e = err_of("import", "rddl", "SysAdmin_MDP_ippc2012", "--instance", "1")
    assert e.startswith("attnplan: error: SysAdmin_MDP_ippc2012: ") and "close: SysAdmin_MDP_ippc2011" in e


def test_import_rddl_by_repository_name_and_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``attnplan import rddl NAME --instance N`` takes rddlrepository's names (it used to look for a file of that
    name), and ``--list`` shows them with their instance ids."""
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    from rddlrepository.core.manager import RDDLRepoManager

    from solver.model.spec import compile_spec

    assert main(["import", "rddl", "--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = RDDLRepoManager().list_problems()
    assert out[0].startswith(f"{len(names)} rddlrepository problems")
    assert any(ln.split() == ["SysAdmin_MDP_ippc2011", "instances", "1..10"] for ln in out[1:])
    assert len(out) == 1 + len(names)
    path = tmp_path / "sysadmin.json"
    assert main(["import", "rddl", "SysAdmin_MDP_ippc2011", "--instance", "1", "--gamma", "0.9", "--out",
                 str(path)]) == 0
    a = compile_spec(json.loads(path.read_text()))
    b = compile_spec({"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "1", "gamma": 0.9})
    assert a.variables == b.variables and a.actions == b.actions and a.n_states == b.n_states
    np.testing.assert_array_equal(a.R, b.R)


def test_solve_on_a_model_without_modes_answers_m0_and_the_hint(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A one-module PRISM program imports without modes: ``solve`` prints M_0 (it used to refuse the model) and
    says how to declare modes; ``--modes by-variable`` on import gives the attention rows."""
    stormpy = pytest.importorskip("stormpy")
    program = Path(stormpy.__file__).parent / "examples" / "files" / "mdp" / "slipgrid.nm"
    plain, modal = tmp_path / "plain.json", tmp_path / "modal.json"
    assert main(["import", "prism", str(program), "--gamma", "0.9", "--out", str(plain)]) == 0
    assert main(["import", "prism", str(program), "--gamma", "0.9", "--modes", "by-variable", "--out",
                 str(modal)]) == 0
    capsys.readouterr()
    assert main(["solve", "--model", str(plain), "--T", "1..2"]) == 0
    out = capsys.readouterr().out
    assert "M_0 (full observation) task value G = " in out and "no T rows: the model declares no attention mode" in out
    assert '"modes": "by-variable"' in out
    doc = run_json(capsys, "--model", str(modal), "--T", "1..2")
    assert [r["T"] for r in doc["results"]] == [1, 2] and doc["results"][0]["status"] == "optimal"
    assert doc["results"][1]["objectives"]["G"] <= doc["m0"]["objectives"]["G"] + 1e-9
