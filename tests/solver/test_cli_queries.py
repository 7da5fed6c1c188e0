"""The query subcommands of the CLI (constrained, pareto, simulate, sustain, export, validate), in process and
with ``--url`` against a server started here on 127.0.0.1."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import httpx
import pytest

from solver import Planner, preset_model
from solver.cli import main
from tests.service.support import TINY, free_port, start_uvicorn


@cache
def planner() -> Planner:
    return Planner(preset_model("paper-4x4"))


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


# ------------------------------------------------------------------------------------------- in process
def test_constrained(capsys) -> None:
    d = run_json(capsys, "constrained", "--T", "4", "--bound", "K<=68")
    lib = planner().constrained(4, "G", [("K", "<=", 68.0)])
    assert d["status"] == "optimal" and d["value"] == pytest.approx(lib.value, rel=1e-9)
    assert [m["probability"] for m in d["mixture"]] == pytest.approx([m.probability for m in lib.mixture])
    assert d["objectives"]["K"] <= 68 + 1e-6
    rc, out, err = run(capsys, "constrained", "--T", "4", "--bound", "K<=68")
    assert rc == 0 and err == ""  # not a terminal: no progress bar
    assert "status optimal" in out and f"{lib.value:.6f}"[:8] in out and out.count("p = ") == len(lib.mixture)


def test_constrained_infeasible_reports_the_best_achievable(capsys) -> None:
    rc, out, _ = run(capsys, "constrained", "--T", "4", "--bound", "K<=66")
    lib = planner().constrained(4, "G", [("K", "<=", 66.0)])
    assert rc == 0 and "status infeasible" in out
    assert f"K <= {lib.best_achievable['K <=']:.6f}" in out


def test_pareto(capsys) -> None:
    d = run_json(capsys, "pareto", "--T", "2", "--tol", "1e-3")
    lib = planner().pareto(2, objectives=("G", "I"), tol=1e-3)
    assert len(d["vertices"]) == len(lib.vertices) > 2
    for v, w in zip(d["vertices"], lib.vertices):
        assert v["objectives"]["G"] == pytest.approx(w.objectives["G"], rel=1e-9)
    rc, out, _ = run(capsys, "pareto", "--T", "2", "--tol", "1e-3")
    rows = [ln for ln in out.splitlines() if ln[:4].strip().isdigit()]
    assert rc == 0 and len(rows) == len(lib.vertices)


def test_pareto_on_two_local_workers_is_the_same_front(capsys) -> None:
    """``--workers 2`` prices each round on two threads (the option pattern of ``attnplan batch``): the same
    front, to the last digit printed; an executor option with ``--url`` is refused (it would be ignored)."""
    one = run_json(capsys, "pareto", "--T", "2", "--tol", "1e-3")
    two = run_json(capsys, "pareto", "--T", "2", "--tol", "1e-3", "--workers", "2")
    assert [v["objectives"] for v in two["vertices"]] == [v["objectives"] for v in one["vertices"]]
    assert two["outer"] == one["outer"] and two["n_solves"] == one["n_solves"]
    rc, _, err = run(capsys, "pareto", "--T", "2", "--workers", "2", "--url", "http://127.0.0.1:9")
    assert rc == 2 and "--executor: " in err and "ATTNPLAN_EXECUTOR" in err
    rc, _, err = run(capsys, "pareto", "--T", "2", "--address", "127.0.0.1:6379")
    assert rc == 2 and "--address: " in err


def test_simulate(capsys) -> None:
    d = run_json(capsys, "simulate", "--T", "4", "--episodes", "300", "--seed", "5")
    lib = planner().simulate(4, episodes=300, seed=5)
    assert d["estimates"]["G"]["mean"] == pytest.approx(lib.estimates["G"].mean, rel=1e-12)
    assert len(d["trace"]) == len(lib.trace)
    rc, out, _ = run(capsys, "simulate", "--T", "4", "--episodes", "300", "--seed", "5")
    assert rc == 0 and "attention trace" in out and "sense all" in out


def test_sustain(capsys) -> None:
    d = run_json(capsys, "sustain", "--T-max", "4")
    lib = planner().sustaining_bound(T_max=4)
    assert d["T"] == lib.T == 4 and not d["converged"]
    assert [v["objectives"]["G"] for v in d["values"]] == pytest.approx([s.objectives["G"] for s in lib.steps])
    rc, out, _ = run(capsys, "sustain", "--T-max", "4")
    assert rc == 0 and out.startswith("not converged: no sustaining bound up to T_max = 4")


def test_export_files(capsys, tmp_path: Path) -> None:
    m = preset_model("paper-4x4")
    d = run_json(capsys, "export", "--what", "m0", "--out", str(tmp_path / "m0"))
    tra = Path(d["tra"]).read_text().splitlines()
    # Storm's explicit format: the model hint, then one line "state choice successor probability" per entry
    assert tra[0] == "mdp" and len(tra) - 1 == m.nnz
    d = run_json(capsys, "export", "--what", "mt", "--T", "2", "--out", str(tmp_path / "mt"))
    assert set(d["transrew"]) == {"G", "I", "F"} and all(Path(p).exists() for p in d["transrew"].values())
    d = run_json(capsys, "export", "--what", "mk", "--mode", "f1", "--out", str(tmp_path / "mk"))
    assert Path(d["lab"]).exists()
    rc, _, err = run(capsys, "export", "--what", "mk", "--mode", "f9", "--out", str(tmp_path / "x"))
    assert rc == 2 and "--mode: unknown mode 'f9'" in err


def test_validate(capsys, tmp_path: Path) -> None:
    good, bad, broken = tmp_path / "good.json", tmp_path / "bad.json", tmp_path / "broken.json"
    good.write_text(json.dumps(TINY))
    bad.write_text(json.dumps({**TINY, "gamma": 1.5}))
    broken.write_text('{"kind": ')
    rc, out, _ = run(capsys, "validate", str(good))
    assert rc == 0 and "ok (72 states" in out
    rc, out, _ = run(capsys, "validate", str(good), str(bad), str(broken))
    assert rc == 1
    assert f"{bad}: /gamma: must be in (0, 1)" in out and f"{broken}: not JSON (line 1" in out
    rows = run_json_rc(capsys, 1, "validate", str(bad))
    assert rows == [{"file": str(bad), "ok": False, "errors": [{"pointer": "/gamma", "detail": rows[0]["errors"][0]
                                                                ["detail"]}]}]


def run_json_rc(capsys, want: int, *argv: str) -> Any:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == want, err
    return json.loads(out)


def test_progress_bar_only_when_asked_or_on_a_terminal(capsys) -> None:
    rc, out, err = run(capsys, "sustain", "--T-max", "3", "--progress", "always")
    assert rc == 0 and "%" in err and "sustaining bound" in out
    rc, _, err = run(capsys, "sustain", "--T-max", "3", "--progress", "never")
    assert rc == 0 and err == ""


def test_usage_errors(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["constrained", "--bound", "K=68"])
    assert e.value.code == 2 and "--bound" in capsys.readouterr().err
    rc, _, err = run(capsys, "pareto", "--model-id", "abc")
    assert rc == 2 and "--url" in err
    rc, _, err = run(capsys, "constrained", "--T", "0")
    assert rc == 2 and "--T: must be an integer >= 1" in err


# ------------------------------------------------------------------------------------------- --url
@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    proc = start_uvicorn(port, tmp_path_factory.mktemp("cli"), ATTNPLAN_SOLVER_WORKERS="1")
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        else:
            raise AssertionError("the service did not become ready")
        yield base
    finally:
        import os
        import signal

        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)


def test_url_solve_gives_the_library_answer(capsys, url: str) -> None:
    """``solve --url``: one POST /v1/solve per T, the same objectives as the library's, printed the same way."""
    local = run_json(capsys, "solve", "--T", "1..3")
    remote = run_json(capsys, "solve", "--T", "1..3", "--url", url)
    assert [r["T"] for r in remote["results"]] == [1, 2, 3]
    for a, b in zip(remote["results"], local["results"], strict=True):
        for k in ("G", "I", "K", "weighted"):
            assert a["objectives"][k] == pytest.approx(b["objectives"][k], rel=1e-8)
        assert a["option_at_x0"] == b["option_at_x0"]
    assert remote["m0"]["objectives"]["G"] == pytest.approx(local["m0"]["objectives"]["G"], rel=1e-9)
    rc, out, _ = run(capsys, "solve", "--T", "2", "--url", url)
    rows = [ln.split() for ln in out.splitlines() if ln[:3].strip() == "2"]
    assert rc == 0 and len(rows) == 1 and float(rows[0][1]) == pytest.approx(local["results"][1]["objectives"]["G"])
    rc, _, err = run(capsys, "solve", "--include-null", "--url", url)
    assert rc == 2 and "--include-null: " in err


@pytest.mark.parametrize("argv", [
    ("constrained", "--T", "4", "--bound", "K<=68"),
    ("pareto", "--T", "2", "--tol", "1e-3"),
    ("simulate", "--T", "4", "--episodes", "200", "--seed", "1"),
    ("sustain", "--T-max", "3"),
])
def test_url_gives_the_library_answer(capsys, url: str, argv: tuple[str, ...]) -> None:
    local = run_json(capsys, *argv)
    remote = run_json(capsys, *argv, "--url", url)
    for key in ("status", "T", "value", "converged"):
        if key in local:
            assert remote[key] == local[key]
    if "objectives" in local and isinstance(local["objectives"], dict):
        for k in ("G", "I", "K"):
            assert remote["objectives"][k] == pytest.approx(local["objectives"][k], rel=1e-9)
    for key, sub in (("vertices", "objectives"), ("mixture", "objectives"), ("values", "objectives")):
        if key in local:
            assert [v[sub]["G"] for v in remote[key]] == pytest.approx([v[sub]["G"] for v in local[key]], rel=1e-9)
    if "estimates" in local:
        assert remote["estimates"] == local["estimates"] and remote["trace"] == local["trace"]
    rc, out, _ = run(capsys, *argv, "--url", url)  # the same table from the service's answer
    rc2, out2, _ = run(capsys, *argv)
    assert rc == rc2 == 0 and out.splitlines()[0] == out2.splitlines()[0]


def test_url_validate_export_and_errors(capsys, url: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**TINY, "gamma": 1.5}))
    good = tmp_path / "good.json"
    good.write_text(json.dumps(TINY))
    rows = run_json_rc(capsys, 1, "validate", str(good), str(bad), "--url", url)
    assert rows[0]["ok"] and rows[0]["id"] and rows[0]["summary"]["n_states"] == 72
    assert not rows[1]["ok"] and rows[1]["errors"][0]["pointer"] == "/gamma"
    d = run_json(capsys, "export", "--what", "m0", "--model-id", rows[0]["id"], "--url", url,
                 "--out", str(tmp_path / "e"))
    local = run_json(capsys, "export", "--what", "m0", "--model", str(good), "--out", str(tmp_path / "f"))
    assert Path(d["tra"]).read_text() == Path(local["tra"]).read_text()
    rc, _, err = run(capsys, "pareto", "--T", "0", "--url", url)
    assert rc == 2 and "--T: " in err and "greater than or equal to 1" in err  # the 422's pointer, as the flag
    rc, _, err = run(capsys, "pareto", "--url", "http://127.0.0.1:9")  # nothing listens on the discard port
    assert rc == 2 and "cannot reach" in err
