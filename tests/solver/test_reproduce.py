"""``attnplan reproduce``: the four figures (PNG + SVG), results.md and results.csv, with a progress bar."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from solver import PlannerError
from solver.reproduce import FIGURES, reproduce


@pytest.mark.slow
def test_reproduce_paper(tmp_path: Path) -> None:
    seen: list[tuple[float, str]] = []
    res = reproduce("paper-4x4", tmp_path / "out", episodes=500, progress=lambda f, m: seen.append((f, m)))
    out = tmp_path / "out"
    for stem in FIGURES:
        for ext in ("png", "svg"):
            f = out / f"{stem}.{ext}"
            assert f.is_file() and f.stat().st_size > 1000, f
    assert (out / "results.md").read_text().startswith("# paper-4x4")
    rows = list(csv.DictReader(open(out / "results.csv")))
    per_T = [r for r in rows if r["section"] == "weighted_vs_T"]
    assert [int(r["T"]) for r in per_T] == [1, 2, 3, 4]
    assert len([r for r in rows if r["section"] == "weight_grid"]) == 9
    assert len([r for r in rows if r["section"] == "pareto_vertex"]) == res.numbers["pareto"]["n_vertices"]
    # SPEC §6 shapes: task reward falls with T and stays below M_0; the sensor reward rises from 0
    G = [float(r["G"]) for r in per_T]
    I = [float(r["I"]) for r in per_T]
    assert G[-1] < G[0] <= res.numbers["M0_G"] + 1e-9 and I[0] == 0.0 and I[-1] > I[0]
    fractions = [f for f, _ in seen]  # the progress callback: never backwards, ending at 1
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and seen[-1][1].startswith("done: ")


def test_missing_matplotlib_names_the_plot_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """matplotlib is the optional ``plot`` extra: without it ``reproduce`` says what to install, before any work."""
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes ``import matplotlib`` raise ImportError
    with pytest.raises(PlannerError, match=r"pip install 'attnplan\[plot\]'"):
        reproduce("paper-4x4", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    from solver.cli import main

    assert main(["reproduce", "paper-4x4", "--out", str(tmp_path / "cli")]) == 2


@pytest.mark.slow
def test_reproduce_task(tmp_path: Path) -> None:
    """A temporal task preset gets the task's figures (SPEC §9): the front of (P(satisfy), K), P(satisfy) vs the
    sustaining bound T, and a simulated trace with the DFA state; the numbers obey what holds of any model."""
    from solver import preset_model
    from solver.model.temporal import task_dfa
    from solver.reproduce import TASK_FIGURES

    seen: list[tuple[float, str]] = []
    out = tmp_path / "task"
    res = reproduce("paper-4x4-task", out, pareto_tol=1e-3, episodes=2000,
                    progress=lambda f, m: seen.append((f, m)))
    for stem in TASK_FIGURES:
        for ext in ("png", "svg"):
            f = out / f"{stem}.{ext}"
            assert f.is_file() and f.stat().st_size > 1000, f
    assert not any((out / f"{stem}.png").exists() for stem in FIGURES)  # the paper's figures belong to plain presets
    assert (out / "results.md").read_text().startswith("# paper-4x4-task")
    rows = list(csv.DictReader(open(out / "results.csv")))
    n = res.numbers
    P0 = float(next(r for r in rows if r["section"] == "m0")["P"])
    assert P0 == pytest.approx(n["M0"]["objectives"]["P"])
    # the front: as many rows as vertices, K increasing and P increasing (non-dominated), none above M_0's optimum
    front = [r for r in rows if r["section"] == "pareto_vertex"]
    assert len(front) == len(n["pareto"]["vertices"]) >= 2
    P, K = [float(r["P"]) for r in front], [float(r["K"]) for r in front]
    assert all(a < b for a, b in zip(K, K[1:])) and all(a < b for a, b in zip(P, P[1:]))
    assert max(P) <= P0 + 1e-6
    # the budget halfway along the front's K: on the segment of the front that meets it
    (bud,) = [r for r in rows if r["section"] == "budget"]
    B, PB, KB = float(bud["budget"]), float(bud["P"]), float(bud["K"])
    assert B == pytest.approx(0.5 * (K[0] + K[-1])) and KB <= B + 1e-9
    i = max(j for j in range(len(K)) if K[j] <= B)
    assert P[i] <= PB <= P[i + 1] + 1e-12
    # the sustain curve: T = 1 .. T_max, the weighted optimum non-decreasing in T (certified brackets)
    sus = n["sustain"]["curve"]
    assert [c["T"] for c in sus] == list(range(1, n["T_max"] + 1))
    assert all(b["upper"] >= a["value"] - 1e-9 for a, b in zip(sus, sus[1:]))
    assert [int(r["T"]) for r in rows if r["section"] == "sustain"] == [c["T"] for c in sus]
    # the simulation: the exact P(satisfy) and K of the simulated policy inside the 95% intervals (2000 episodes)
    sim, exact = n["simulation"], n["weighted"]["objectives"]
    assert sim["P"][1] <= exact["P"] <= sim["P"][2] and sim["K"][1] <= exact["K"] <= sim["K"][2]
    # the trace: the DFA state starts at the automaton's initial state; an episode that ends accepted ends in an
    # accepting DFA state, one that fails in a state from which no acceptance is reachable
    dfa = task_dfa(preset_model("paper-4x4-task"))
    tr = sim["trace"]
    assert tr[0]["task"] == dfa.states[dfa.initial] and all(s["task"] == s["state"]["task"] for s in tr)
    last = dfa.states.index(tr[-1]["task"])
    if "accepted" in tr[-1]:
        assert bool(dfa.accepting[last]) == tr[-1]["accepted"]
        assert tr[-1]["accepted"] or dfa.trap()[last]
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and seen[-1][1].startswith("done: ")
