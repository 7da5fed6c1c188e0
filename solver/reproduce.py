"""``attnplan reproduce``: the paper's four figures and its numbers, recomputed on one of our presets.

Figures (PNG and SVG, matplotlib's Agg backend): task reward vs ``T`` with the ``M_0`` line; sensor-deactivating
reward vs ``T``; the Pareto front at the largest ``T`` (our exact vertices, and the paper's weight-grid points
labelled ``w_G``); the attention-shift trace of one episode at ``T = 1`` and at the largest ``T`` on the same
seed.  A temporal task preset (SPEC §8-9) gets its own three (``TASK_FIGURES``): the exact Pareto front of
``(P(satisfy), K)`` with ``M_0``'s largest ``P(satisfy)`` and a budgeted answer; ``P(satisfy)`` and ``K`` of the
weighted optimum against the sustaining bound ``T``; one simulated episode's attention modes and DFA state.
Numbers go to ``results.md`` and ``results.csv``; progress goes to the caller's callback.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .backends.base import Progress
from .common.errors import PlannerError
from .common.results import jsonable
from .model.presets import preset_model, preset_query
from .model.temporal import TASK_VARIABLE, task_dfa
from .planner import Planner
from .queries.temporal import task_budget

FIGURES = ("task_reward_vs_T", "sensor_reward_vs_T", "pareto_front", "attention_trace")
TASK_FIGURES = ("task_pareto_front", "task_probability_vs_T", "task_trace")  # a temporal task preset's (SPEC §9)
TASK_CSV_COLUMNS = ("section", "T", "P", "P_lo", "P_hi", "K", "K_lo", "K_hi", "budget", "decision_at_x0")


class _Stages:
    """The caller's progress callback (or nothing), fed stage by stage and never run backwards (stages estimate
    their work)."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress = progress
        self._frac = 0.0

    def __call__(self, frac: float, msg: str = "") -> None:
        self._frac = min(1.0, max(self._frac, float(frac)))
        if self.progress is not None:
            self.progress(self._frac, msg)


@dataclass(frozen=True)
class ReproduceResult:
    """What ``reproduce`` wrote, and the numbers behind it."""

    preset: str
    out_dir: str
    files: tuple[str, ...]
    numbers: dict[str, Any]
    solve_time: float
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"preset": self.preset, "out_dir": self.out_dir, "files": list(self.files),
                         "numbers": self.numbers, "solve_time": self.solve_time, "timings": self.timings})


def _stage(bar: _Stages, lo: float, hi: float) -> Any:
    """A progress callback mapping a stage's ``[0, 1]`` onto ``[lo, hi]`` of the bar."""
    def cb(frac: float, msg: str) -> None:
        bar(lo + (hi - lo) * min(1.0, max(0.0, frac)), msg)
    return cb


def reproduce(preset: str = "paper-4x4", out_dir: str | Path | None = None, seed: int = 0,
              pareto_tol: float = 1e-6, episodes: int = 2000, progress: Progress | None = None,
              w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)) -> ReproduceResult:
    """Recompute the paper's experiment on a preset and write its figures, ``results.md`` and ``results.csv``.

    A plain preset gets the paper's experiment (``FIGURES``); a temporal task preset (``kind: temporal``, SPEC §8)
    gets the task's (``TASK_FIGURES``, SPEC §9): the exact Pareto front of ``(P(satisfy), K)`` with ``M_0``'s largest
    ``P(satisfy)`` and a budgeted answer, ``P(satisfy)`` and ``K`` of the weighted optimum against the sustaining
    bound ``T`` (the sustain query's curve), and one simulated episode's trace with the DFA state.

    Parameters
    ----------
    preset
        Name of a built-in model (``solver.model.presets``); its query gives the ``T`` values and the weights
        (of a task preset: ``T``, ``(w_P, w_K)`` and the sustain query's ``T_max``).
    out_dir
        Output directory (created); default ``out/<preset>``.
    seed
        Seed of the simulated episodes (the same seed for every ``T``, so the traces are comparable).
    pareto_tol
        Relative tolerance of the exact Pareto front.
    episodes
        Monte-Carlo episodes per ``T`` (estimates with 95% intervals next to the exact values).
    progress
        ``progress(fraction, message)`` as the work goes (fractions never decrease); the command line passes its
        progress bar, drawn only on a terminal.
    w_G
        The paper's weight grid (``w_I = 1 - w_G``; not used by a task preset).

    Returns
    -------
    ReproduceResult
        The files written and the numbers in them.
    """
    plt = _pyplot()

    t_start = time.perf_counter()
    bar = _Stages(progress)
    out = Path(f"out/{preset}" if out_dir is None else out_dir)
    bar(0.0, f"building {preset}")
    t0 = time.perf_counter()
    model = preset_model(preset)
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(preset, Planner(model), preset_query(preset), out, bar, plt, seed, pareto_tol, episodes,
               {"build": time.perf_counter() - t0})
    experiment = _task_experiment if model.kind == "temporal" else _paper_experiment
    files, numbers = experiment(run, w_G)
    bar(1.0, f"done: {len(files)} files in {out}")
    return ReproduceResult(preset, str(out), tuple(files), numbers, time.perf_counter() - t_start, run.timings)


@dataclass
class _Run:
    """What every experiment of ``reproduce`` works with: the preset, its planner and query, where the files go,
    the progress bar, pyplot, the shared settings and the stages' timings."""

    preset: str
    planner: Planner
    query: dict[str, Any]
    out: Path
    bar: _Stages
    plt: Any
    seed: int
    pareto_tol: float
    episodes: int
    timings: dict[str, float]

    def timed(self, stage: str, t0: float) -> None:
        self.timings[stage] = time.perf_counter() - t0


def _paper_experiment(run: _Run, w_G: Sequence[float]) -> tuple[list[str], dict[str, Any]]:
    """The paper's four figures (SPEC §6) and their tables on a plain preset."""
    planner, bar, plt, out, preset, seed, episodes = (run.planner, run.bar, run.plt, run.out, run.preset, run.seed,
                                                      run.episodes)
    pareto_tol = run.pareto_tol
    t0 = time.perf_counter()
    query = run.query
    Ts = [int(T) for T in query.get("T", [1, 2, 3, 4])]
    weights = tuple(float(w) for w in query.get("weights", [0.7, 0.3]))
    T_top = max(Ts)
    m0 = planner.m0()
    run.timed("m0", t0)

    # ---- weighted solves per T (figures 1 and 2) and Monte-Carlo checks
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    sims = {}
    for i, T in enumerate(Ts):
        bar(0.02 + 0.18 * i / len(Ts), f"weighted solve T = {T}")
        r = planner.solve(T, weights=weights, backend="dp", tol=1e-9)
        sim = planner.simulate(T, weights=weights, episodes=episodes, seed=seed, policy=r.policy)
        sims[T] = sim
        rows.append({"T": T, **{k: float(v) for k, v in r.objectives.items()},
                     "G_over_M0": r.objectives["G"] / m0.objectives["G"] if m0.objectives["G"] else math.nan,
                     "option_at_x0": _option_text(r.option_at_x0), "bound": r.bound.value_error,
                     "status": r.status.value,
                     **{f"sim_{k}": sim.estimates[k].mean for k in ("G", "I", "K")},
                     **{f"sim_{k}_halfwidth": sim.estimates[k].mean - sim.estimates[k].ci95[0]
                        for k in ("G", "I", "K")}})
    if T_top != 1 and 1 not in sims:
        sims[1] = planner.simulate(1, weights=weights, episodes=episodes, seed=seed)
    run.timed("weighted", t0)

    # ---- weight grid and exact front at the largest T (figure 3)
    t0 = time.perf_counter()
    grid = planner.weight_grid(T_top, w_G=w_G, progress=_stage(bar, 0.2, 0.3))
    run.timed("weight_grid", t0)
    t0 = time.perf_counter()
    front = planner.pareto(T_top, objectives=("G", "I"), tol=pareto_tol, progress=_stage(bar, 0.3, 0.8))
    run.timed("pareto", t0)

    # ---- a budgeted query and the sustaining bound, for the tables
    t0 = time.perf_counter()
    top = rows[-1]
    budget = 0.5 * (top["K"] + min(v.objectives["K"] for v in front.vertices))
    con = planner.constrained(T_top, maximize="G", bounds=[("K", "<=", budget)], progress=_stage(bar, 0.8, 0.85))
    run.timed("constrained", t0)
    t0 = time.perf_counter()
    sus = planner.sustaining_bound(T_max=max(8, T_top), tol=1e-6, weights=weights, progress=_stage(bar, 0.85, 0.93))
    run.timed("sustaining_bound", t0)

    # ---- figures
    bar(0.93, "drawing figures")
    files: list[str] = []
    G = [r["G"] for r in rows]
    I_ = [r["I"] for r in rows]

    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(Ts, G, "o-", label=r"$M_T$ (weighted policy)")
    ax.axhline(m0.objectives["G"], color="k", ls="--", label=r"$M_0$ (full observation)")
    ax.set_xlabel("T (sustaining bound)")
    ax.set_ylabel("task reward G at $x_0$")
    ax.set_xticks(Ts)
    ax.set_title(f"{preset}: task reward vs T, w = {weights}")
    ax.legend(loc="best")
    files += _save(fig, out, FIGURES[0])

    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(Ts, I_, "s-", color="tab:green")
    ax.set_xlabel("T (sustaining bound)")
    ax.set_ylabel("sensor-deactivating reward I at $x_0$")
    ax.set_xticks(Ts)
    ax.set_title(f"{preset}: sensor-deactivating reward vs T")
    files += _save(fig, out, FIGURES[1])

    fig, ax = plt.subplots(figsize=(6, 4.5))
    P = front.points
    ax.plot(P[:, 0], P[:, 1], "-", color="tab:blue", lw=1, label=f"exact front ({len(front.vertices)} vertices)")
    ax.plot(P[:, 0], P[:, 1], ".", color="tab:blue", ms=3)
    gx = [p.objectives["G"] for p in grid.points]
    gy = [p.objectives["I"] for p in grid.points]
    ax.plot(gx, gy, "o", mfc="none", color="tab:red", ms=8, label=r"weight grid $w_G$ = 0.1..0.9")
    for p in grid.points:
        ax.annotate(f"{p.w_G:g}", (p.objectives["G"], p.objectives["I"]), textcoords="offset points",
                    xytext=(5, 4), fontsize=8, color="tab:red")
    ax.set_xlabel("task reward G")
    ax.set_ylabel("sensor-deactivating reward I")
    ax.set_title(f"{preset}: Pareto front at T = {T_top}")
    ax.legend(loc="lower left", fontsize=8)
    files += _save(fig, out, FIGURES[2])

    trace_Ts = sorted({1, T_top})
    fig, axes = plt.subplots(len(trace_Ts), 1, figsize=(7, 1.9 * len(trace_Ts) + 0.6), sharex=True, squeeze=False)
    mode_names = list(planner.option_model(T_top).mode_names)
    for ax, T in zip(axes[:, 0], trace_Ts):
        tr = sims[T].trace
        xs = [s.time for s in tr]
        ys = [mode_names.index(s.mode) for s in tr]
        _mode_trace(ax, xs, ys, [s.full_sensing for s in tr], [not s.full_sensing for s in tr], mode_names)
        end = "captured all" if sims[T].trace_terminal else "horizon"
        ax.set_title(f"T = {T}: attention trace (seed {seed}, {len(tr)} steps, {end})", fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time step")
    files += _save(fig, out, FIGURES[3])
    plt.close("all")

    # ---- tables
    bar(0.97, "writing results.md and results.csv")
    numbers: dict[str, Any] = {
        "preset": preset, "weights": list(weights), "M0_G": m0.objectives["G"], "per_T": rows,
        "weight_grid": [p.to_dict() for p in grid.points],
        "pareto": {"T": T_top, "n_vertices": len(front.vertices), "n_solves": front.n_solves,
                   "error": front.error, "relative_error": front.relative_error, "tol": pareto_tol,
                   "solve_time": front.solve_time,
                   "time_per_vertex": front.solve_time / max(1, len(front.vertices)),
                   "vertices": [{"G": v.objectives["G"], "I": v.objectives["I"], "K": v.objectives["K"],
                                 "w_G_interval": list(v.weight_interval or ())} for v in front.vertices]},
        "constrained": con.to_dict(),
        "sustaining_bound": sus.to_dict(),
        "simulation": {T: s.to_dict() for T, s in sims.items()},
    }
    files.append(_write_csv(out / "results.csv", PAPER_CSV_COLUMNS, _paper_csv_rows(rows, grid, front)))
    files.append(_write_md(out / "results.md", preset, weights, m0.objectives["G"], rows, grid, front, con, sus,
                           episodes, seed, run.timings))
    return files, numbers


def _task_experiment(run: _Run, w_G: Sequence[float]) -> tuple[list[str], dict[str, Any]]:
    """A temporal task preset's figures (SPEC §9) and their tables: the exact front of ``(P(satisfy), K)`` at the
    preset's ``T`` (with ``M_0``'s largest ``P(satisfy)`` and the budgeted answer halfway along the front's ``K``),
    the sustain query's curve of the weighted optimum for ``T = 1 .. T_max``, and one simulated episode of that
    optimum at ``T`` with the DFA state.  ``w_G`` (the paper's grid) has no meaning here."""
    planner, bar, plt, out, preset = run.planner, run.bar, run.plt, run.out, run.preset
    model = planner.model
    T = int(run.query.get("T", 4))
    weights = tuple(float(w) for w in run.query.get("weights", (0.9, 0.1)))
    T_max = max(T, int(run.query.get("T_max", 8)))

    t0 = time.perf_counter()
    bar(0.01, "M_0: the largest P(satisfy)")
    m0 = planner.task_m0("probability", tol=1e-9)
    run.timed("m0", t0)
    t0 = time.perf_counter()
    front = planner.task_pareto(T, tol=run.pareto_tol, progress=_stage(bar, 0.05, 0.6))
    run.timed("pareto", t0)
    t0 = time.perf_counter()
    Ks = [v.objectives["K"] for v in front.vertices]
    budget = 0.5 * (min(Ks) + max(Ks))
    bud = task_budget(model, planner.task_options(T), budget, front=front)
    run.timed("budget", t0)
    t0 = time.perf_counter()
    sus = planner.task_sustain(weights, T_max=T_max, increment=1e-6, progress=_stage(bar, 0.6, 0.85))
    run.timed("sustain", t0)
    t0 = time.perf_counter()
    bar(0.85, f"simulating T = {T}")
    res, sim = planner.simulate_task(T, weights, episodes=run.episodes, seed=run.seed, tol=1e-9,
                                     progress=_stage(bar, 0.85, 0.92))
    run.timed("simulate", t0)

    bar(0.93, "drawing figures")
    files: list[str] = []
    P0 = m0.objectives["P"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    pts = front.points()
    ax.plot(pts[:, 1], pts[:, 0], "-", color="tab:blue", lw=1, label=f"exact front ({len(front.vertices)} vertices)")
    ax.plot(pts[:, 1], pts[:, 0], ".", color="tab:blue", ms=4)
    ax.axhline(P0, color="k", ls="--", label=rf"$M_0$ (full observation): P = {P0:.4f}")
    if bud.status.ok:
        ax.plot([bud.K], [bud.P], "D", color="tab:red", ms=7, label=f"budget K <= {budget:.1f}: P = {bud.P:.4f}")
    ax.set_xlabel("information cost K paid until the task ends")
    ax.set_ylabel("P(satisfy)")
    ax.set_title(f"{preset}: Pareto front of (P, K) at T = {T}")
    ax.legend(loc="lower right", fontsize=8)
    files += _save(fig, out, TASK_FIGURES[0])

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    cT = [int(c.T or 0) for c in sus.curve]
    cP = np.array([c.brackets["P"] for c in sus.curve])
    ax.errorbar(cT, cP.mean(axis=1), yerr=0.5 * (cP[:, 1] - cP[:, 0]), fmt="o-", color="tab:blue", capsize=2,
                label="P(satisfy) of the weighted optimum")
    ax.axhline(P0, color="k", ls="--", label=r"$M_0$: the largest P(satisfy)")
    ax.set_xlabel("T (sustaining bound)")
    ax.set_ylabel("P(satisfy)")
    ax.set_xticks(cT)
    ax2 = ax.twinx()
    ax2.plot(cT, [c.objectives["K"] for c in sus.curve], "s:", color="tab:green", label="K (information cost)")
    ax2.set_ylabel("K", color="tab:green")
    ax.set_title(f"{preset}: P(satisfy) vs T, (w_P, w_K) = {weights}", fontsize=9)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", bbox_to_anchor=(0.01, 0.92), fontsize=7)
    files += _save(fig, out, TASK_FIGURES[1])

    files += _task_trace_figure(run, sim, T)
    plt.close("all")

    bar(0.97, "writing results.md and results.csv")
    numbers: dict[str, Any] = {
        "preset": preset, "T": T, "weights": list(weights), "T_max": T_max, "M0": m0.to_dict(),
        "pareto": front.to_dict(), "budget": bud.to_dict(), "sustain": sus.to_dict(), "weighted": res.to_dict(),
        "simulation": sim.to_dict(),
    }
    numbers["budget"].pop("front", None)
    rows = [{"section": "m0", "P": P0, "P_lo": m0.brackets["P"][0], "P_hi": m0.brackets["P"][1]}]
    rows += [{"section": "pareto_vertex", "T": T, "P": v.objectives["P"], "K": v.objectives["K"],
              "P_lo": v.brackets["P"][0], "P_hi": v.brackets["P"][1], "K_lo": v.brackets["K"][0],
              "K_hi": v.brackets["K"][1], "decision_at_x0": _option_text(v.policy.at_initial())}
             for v in front.vertices]
    rows += [{"section": "sustain", "T": c.T, "P": c.objectives["P"], "K": c.objectives["K"],
              "P_lo": c.brackets["P"][0], "P_hi": c.brackets["P"][1], "K_lo": c.brackets["K"][0],
              "K_hi": c.brackets["K"][1], "decision_at_x0": _option_text(c.policy.at_initial())} for c in sus.curve]
    rows.append({"section": "budget", "T": T, "budget": budget, "P": bud.P, "K": bud.K})
    rows.append({"section": "simulation", "T": T, "P": sim.P[0], "P_lo": sim.P[1], "P_hi": sim.P[2], "K": sim.K[0],
                 "K_lo": sim.K[1], "K_hi": sim.K[2]})
    files.append(_write_csv(out / "results.csv", TASK_CSV_COLUMNS, rows))
    files.append(_write_task_md(out / "results.md", run, T, weights, m0, front, bud, sus, res, sim))
    return files, numbers


def _task_trace_figure(run: _Run, sim: Any, T: int) -> list[str]:
    """One simulated episode: the attention mode (carried from each decision's option) and the DFA state."""
    model, plt = run.planner.model, run.plt
    tr = list(sim.trace)
    mode_names = list(run.planner.task_options(T).mode_names)
    q_names = list(model.domains[model.variables.index(TASK_VARIABLE)])
    dfa = task_dfa(model)
    modes, mode = [], None
    for s in tr:
        if s["option"] is not None:
            mode = s["option"][0]
        modes.append(mode_names.index(mode) if mode is not None else math.nan)
    xs = [s["step"] for s in tr]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 4.2), sharex=True)
    _mode_trace(ax1, xs, modes, [s["option"] is not None for s in tr],
                [s["option"] is None and s["action"] is not None for s in tr], mode_names)
    ax1.legend(loc="upper right", fontsize=7)
    qs = [q_names.index(s["task"]) for s in tr]
    ax2.step(xs, qs, where="post", color="tab:purple", lw=1.5)
    ax2.plot(xs, qs, ".", color="tab:purple", ms=4)
    trap = dfa.trap()
    ax2.set_yticks(range(len(q_names)))
    ax2.set_yticklabels([f"{q} (accept)" if dfa.accepting[i] else f"{q} (fail)" if trap[i] else q
                         for i, q in enumerate(q_names)], fontsize=8)
    ax2.set_ylabel("DFA state")
    ax2.set_xlabel("time step")
    last = tr[-1] if tr else {}
    end = ("accepted" if last.get("accepted") else "failed") if "accepted" in last else "horizon"
    ax1.set_title(f"{run.preset}: one episode at T = {T} (seed {run.seed}, {len(xs)} steps, {end})", fontsize=9)
    return _save(fig, run.out, TASK_FIGURES[2])


def _pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend; matplotlib is the optional ``plot`` extra (not in the service)."""
    try:
        import matplotlib
    except ImportError as exc:
        raise PlannerError("attnplan reproduce draws its figures with matplotlib, which is not installed; "
                           "install the plot extra: pip install 'attnplan[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _option_text(o: dict[str, Any] | None) -> str:
    if not o:
        return ""
    if o.get("terminal"):
        return "terminal"
    return f"({o['mode']}, {o['t']})"


def _mode_trace(ax: Any, xs: Sequence[float], modes: Sequence[float], decision: Sequence[bool],
                sustained: Sequence[bool], mode_names: Sequence[str]) -> None:
    """An episode's attention mode against time: the step line, decision steps (full sensing) filled, sustained
    steps (attended variables only) open; the one drawing of both experiments' traces."""
    ax.step(xs, modes, where="post", color="0.5", lw=1)
    full = [(x, m) for x, m, d in zip(xs, modes, decision, strict=True) if d]
    sus_ = [(x, m) for x, m, k in zip(xs, modes, sustained, strict=True) if k]
    if full:
        ax.plot(*zip(*full), "o", color="tab:red", ms=6, label="decision (full sensing)")
    if sus_:
        ax.plot(*zip(*sus_), "o", mfc="none", color="tab:blue", ms=6, label="sustained (attended only)")
    ax.set_yticks(range(len(mode_names)))
    ax.set_yticklabels(mode_names)


def _save(fig: Any, out: Path, stem: str) -> list[str]:
    fig.tight_layout()
    paths = []
    for ext in ("png", "svg"):
        p = out / f"{stem}.{ext}"
        fig.savefig(p, dpi=150 if ext == "png" else None)
        paths.append(str(p))
    return paths


PAPER_CSV_COLUMNS = ("section", "T", "w_G", "G", "I", "K", "weighted", "G_over_M0", "option_at_x0", "w_lo", "w_hi")


def _paper_csv_rows(rows: list[dict[str, Any]], grid: Any, front: Any) -> list[dict[str, Any]]:
    out = [{"section": "weighted_vs_T", **r} for r in rows]
    out += [{"section": "weight_grid", "T": grid.T, "w_G": p.w_G, **p.objectives,
             "option_at_x0": _option_text(p.option_at_x0)} for p in grid.points]
    for v in front.vertices:
        lo, hi = v.weight_interval or (math.nan, math.nan)
        out.append({"section": "pareto_vertex", "T": front.T, **v.objectives,
                    "option_at_x0": _option_text(v.option_at_x0), "w_lo": lo, "w_hi": hi})
    return out


def _write_csv(path: Path, columns: Sequence[str], rows: list[dict[str, Any]]) -> str:
    """One CSV of an experiment's rows, each naming its ``section`` (columns a row lacks stay empty)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        wr.writeheader()
        wr.writerows(rows)
    return str(path)


def _write_md(path: Path, preset: str, weights: tuple[float, ...], m0G: float, rows: list[dict[str, Any]],
              grid: Any, front: Any, con: Any, sus: Any, episodes: int, seed: int, timings: dict[str, float]) -> str:
    L: list[str] = [f"# {preset}: the paper's experiment on our model", ""]
    L += [f"Weights (w_G, w_I) = {weights}; M_0 (full observation) task value G = {m0G:.6f}.", ""]
    L += ["## Weighted policy vs T (figures 1-2)", "",
          "| T | G | I | K | weighted | G / M_0 | option at x0 | bound | simulated G (95% half-width) |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['T']} | {r['G']:.6f} | {r['I']:.6f} | {r['K']:.6f} | {r['weighted']:.6f} | "
                 f"{r['G_over_M0']:.4f} | {r['option_at_x0']} | {r['bound']:.1e} | "
                 f"{r['sim_G']:.3f} (±{r['sim_G_halfwidth']:.3f}) |")
    if len(rows) > 1:
        g1, gT = rows[0]["G"], rows[-1]["G"]
        L += ["", f"Task reward change from T = {rows[0]['T']} to T = {rows[-1]['T']}: {100 * (gT - g1) / g1:+.2f}%; "
                  f"M_T (T = {rows[-1]['T']}) vs M_0: {100 * (gT - m0G) / m0G:+.2f}%."]
    L += ["", f"Monte-Carlo: {episodes} episodes per T, seed {seed}.", "",
          f"## Weight grid at T = {grid.T} (figure 3, red points)", "",
          "| w_G | G | I | K | weighted | option at x0 |", "|---|---|---|---|---|---|"]
    for p in grid.points:
        o = p.objectives
        L.append(f"| {p.w_G:g} | {o['G']:.6f} | {o['I']:.6f} | {o['K']:.6f} | {o['weighted']:.6f} | "
                 f"{_option_text(p.option_at_x0)} |")
    n = len(front.vertices)
    L += ["", f"## Exact Pareto front (G, I) at T = {front.T} (figure 3, blue)", "",
          f"{n} vertices from {front.n_solves} weighted solves in {front.solve_time:.2f} s "
          f"({front.solve_time / max(1, n):.3f} s per vertex); certified error {front.error:.2e} "
          f"(relative {front.relative_error:.1e}, tolerance {front.tol:g}); status {front.status.value}.", "",
          "| # | G | I | K | w_G interval | option at x0 |", "|---|---|---|---|---|---|"]
    for i, v in enumerate(front.vertices):
        lo, hi = v.weight_interval or (math.nan, math.nan)
        L.append(f"| {i} | {v.objectives['G']:.6f} | {v.objectives['I']:.6f} | {v.objectives['K']:.6f} | "
                 f"[{lo:.6f}, {hi:.6f}] | {_option_text(v.option_at_x0)} |")
    (obj, op, b), = con.bounds
    L += ["", f"## Budgeted query at T = {con.T}: max G s.t. {obj} {op} {b:.6f}", "",
          f"Status {con.status.value}; G = {con.value:.6f} (dual bound {con.dual_bound:.6f}); "
          f"achieved G, I, K = {con.objectives['G']:.6f}, {con.objectives['I']:.6f}, {con.objectives['K']:.6f}; "
          f"method {con.method}, {con.iterations} iterations.", "",
          "| probability | G | I | K | option at x0 |", "|---|---|---|---|---|"]
    for c in con.mixture:
        o = c.objectives
        L.append(f"| {c.probability:.6f} | {o['G']:.6f} | {o['I']:.6f} | {o['K']:.6f} | "
                 f"{_option_text(c.option_at_x0)} |")
    L += ["", f"## Sustaining bound (tol {sus.tol:g}, T_max {sus.T_max})", "",
          f"T = {sus.T} ({'converged' if sus.converged else 'not converged by T_max'}); value-iteration sweeps "
          f"warm {sus.sweeps_warm} vs cold {sus.sweeps_cold}.", "",
          "| T | weighted | max increment | sweeps warm | sweeps cold |", "|---|---|---|---|---|"]
    for s in sus.steps:
        inc = "" if s.max_increment is None else f"{s.max_increment:.3e}"
        L.append(f"| {s.T} | {s.objectives['weighted']:.6f} | {inc} | {s.sweeps_warm} | {s.sweeps_cold} |")
    L += ["", "## Timings (s)", "", "| stage | seconds |", "|---|---|"]
    L += [f"| {k} | {v:.2f} |" for k, v in timings.items()]
    L += ["", "Figures: " + ", ".join(f"`{f}.png`/`.svg`" for f in FIGURES), ""]
    path.write_text("\n".join(L), encoding="utf-8")
    return str(path)


def _write_task_md(path: Path, run: _Run, T: int, weights: tuple[float, ...], m0: Any, front: Any, bud: Any,
                   sus: Any, res: Any, sim: Any) -> str:
    model = run.planner.model
    dfa = task_dfa(model)
    L: list[str] = [f"# {run.preset}: a temporal task on our model", ""]
    L += [f"Product: {model.n_states} states, DFA of {dfa.n_states} states over ({', '.join(dfa.props)}); "
          f"M_T with gamma = 1 at T = {T}, weights (w_P, w_K) = {weights}.", "",
          f"M_0 (full observation): the largest P(satisfy) = {m0.objectives['P']:.9f} "
          f"(certified in [{m0.brackets['P'][0]:.9f}, {m0.brackets['P'][1]:.9f}]).", "",
          f"## Exact Pareto front of (P(satisfy), K) at T = {T} (figure {TASK_FIGURES[0]})", "",
          f"{len(front.vertices)} vertices from {front.solves} weighted solves in {front.solve_time:.2f} s; certified "
          f"error {front.error:.2e} (relative {front.info.get('relative_error', math.nan):.1e}, tolerance "
          f"{run.pareto_tol:g}); status {front.status.value}.", "",
          "| # | P(satisfy) | K | decision at x0 |", "|---|---|---|---|"]
    for i, v in enumerate(front.vertices):
        L.append(f"| {i} | {v.objectives['P']:.9f} | {v.objectives['K']:.6f} | "
                 f"{_option_text(v.policy.at_initial())} |")
    L += ["", f"## Budgeted query at T = {T}: max P(satisfy) s.t. K <= {bud.budget:.6f}", "",
          f"Status {bud.status.value}; P = {bud.P:.9f}, K = {bud.K:.6f}; a mixture of "
          f"{len(bud.mixture)} deterministic policies (drawn once at the start):", "",
          "| probability | P(satisfy) | K |", "|---|---|---|"]
    L += [f"| {p:.6f} | {v.objectives['P']:.9f} | {v.objectives['K']:.6f} |" for p, v in bud.mixture]
    L += ["", f"## P(satisfy) vs T: the sustain query (increment 1e-6, T_max {len(sus.curve) and sus.curve[-1].T}; "
              f"figure {TASK_FIGURES[1]})", "",
          f"Sustaining bound T = {sus.T} ({'converged' if sus.converged else 'not converged by T_max'}).", "",
          "| T | weighted value | upper bound | P(satisfy) | K | decision at x0 |", "|---|---|---|---|---|---|"]
    for c in sus.curve:
        L.append(f"| {c.T} | {c.value:.9f} | {c.upper:.9f} | {c.objectives['P']:.9f} | {c.objectives['K']:.6f} | "
                 f"{_option_text(c.policy.at_initial())} |")
    L += ["", f"## Simulation at T = {T} (figure {TASK_FIGURES[2]}: the trace of episode 0)", "",
          f"{sim.episodes} episodes, seed {run.seed}, horizon {sim.horizon} ({sim.unfinished} unfinished): "
          f"P(satisfy) = {sim.P[0]:.4f} [{sim.P[1]:.4f}, {sim.P[2]:.4f}], K = {sim.K[0]:.3f} "
          f"[{sim.K[1]:.3f}, {sim.K[2]:.3f}], steps = {sim.steps[0]:.2f} (95% intervals); the simulated policy's "
          f"exact P = {res.objectives['P']:.6f}, K = {res.objectives['K']:.6f}.", ""]
    L += ["## Timings (s)", "", "| stage | seconds |", "|---|---|"]
    L += [f"| {k} | {v:.2f} |" for k, v in run.timings.items()]
    L += ["", "Figures: " + ", ".join(f"`{f}.png`/`.svg`" for f in TASK_FIGURES), ""]
    path.write_text("\n".join(L), encoding="utf-8")
    return str(path)


__all__ = ["FIGURES", "TASK_FIGURES", "ReproduceResult", "reproduce"]
