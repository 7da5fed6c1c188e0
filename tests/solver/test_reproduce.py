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
