"""Temporal-task benchmark (issue 24): the temporal preset's Pareto front, a large product through the matrix-free
engine, and Storm's reachability check on the same product where it fits (the ratio in the same run).

    .venv/bin/python benchmarks/bench_temporal.py [--large capture-8x8] [--T 1 2] [--out benchmarks/results-temporal.md]

Wall-clock times on a shared machine (the load average is written down): compare ratios within one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver.export import flat_mdp  # noqa: E402
from solver.model.presets import preset_model, preset_spec  # noqa: E402
from solver.model.spec import compile_spec  # noqa: E402
from solver.model.temporal import accepting_states  # noqa: E402
from solver.planner import Planner  # noqa: E402
from solver.queries import temporal as tq  # noqa: E402

LARGE = {  # capture worlds with the preset's task (agent 1, then agent 2, avoiding a cell)
    "capture-8x8": dict(kind="capture", rows=8, cols=8, walls=[[2, 2], [2, 3], [2, 6], [5, 5], [5, 1], [6, 6]],
                        robot=[0, 0], agents=[[7, 7], [0, 7]], penalty_cells=[[4, 5]]),
    "capture-6x6": dict(kind="capture", rows=6, cols=6, walls=[[2, 2], [3, 4]], robot=[0, 0], agents=[[5, 5], [0, 5]],
                        penalty_cells=[[3, 3]]),
}


def task_of(base: dict, bad: str) -> dict:
    spec = preset_spec("paper-4x4-task")
    return {**spec, "name": base.get("name", "large") + "-task", "model": base,
            "props": {**spec["props"], "bad": {"any_of": [{"robot": bad}]}}}


def storm_pmax(m) -> tuple[float, float, float]:
    """(export + build s, check s, value at x0) of Storm's Pmax=? [F "accept"] on the product's joint matrices."""
    from tests.oracles import storm

    t0 = time.perf_counter()
    model = storm.build(flat_mdp(m), labels={"accept": accepting_states(m)})
    t1 = time.perf_counter()
    v = storm.values(model, 'Pmax=? [ F "accept" ]', minmax=1e-6)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, float(m.mu0 @ v)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--T", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--large", nargs="*", default=["capture-8x8"])
    ap.add_argument("--out", default="benchmarks/results-temporal.md")
    args = ap.parse_args()
    t_start = time.time()
    load0 = os.getloadavg()
    lines: list[str] = []

    # ---------------------------------------------------------------- the preset: M_0, Storm, the front
    m = preset_model("paper-4x4-task")
    t0 = time.perf_counter()
    r = tq.task_m0(m, "probability", tol=1e-6)
    ours = time.perf_counter() - t0
    build, check, sv = storm_pmax(m)
    lines += ["## paper-4x4-task: M_0's largest P(satisfy), ours against Storm (same run)", "",
              f"{m.n_states:,} product states, {m.nnz:,} joint entries, operator {type(m.transitions).__name__}.", "",
              "| | time s | P(satisfy) at x0 | status |", "|---|---|---|---|",
              f"| attnplan `task_m0` (interval iteration, end components collapsed, policy evaluated) | {ours:.2f} | "
              f"{r.objectives['P']:.9f} | {r.status.value} |",
              f"| Storm `Pmax=? [F \"accept\"]` check only (precision 1e-6) | {check:.2f} | {sv:.9f} | – |",
              f"| Storm export + build | {build:.2f} | | |", "",
              f"Ratio ours / Storm's check: {ours / check:.1f}; ours / (Storm build + check): "
              f"{ours / (build + check):.1f}.", ""]
    pl = Planner(m)
    subs = pl.subpolicies()
    lines += ["## paper-4x4-task: the Pareto front of (P(satisfy), K) on M_T (gamma = 1)", "",
              "| T | vertices | weighted solves | status | certified error | time s | P range | K range |",
              "|---|---|---|---|---|---|---|---|"]
    for T in args.T:
        om = tq.undiscounted_options(m, subs, T)
        t0 = time.perf_counter()
        f = tq.task_pareto(m, om, tol=1e-6)
        dt = time.perf_counter() - t0
        pts = f.points()
        lines.append(f"| {T} | {len(f.vertices)} | {f.solves} | {f.status.value} | {f.error:.3g} | {dt:.1f} | "
                     f"{pts[:, 0].min():.6f} .. {pts[:, 0].max():.6f} | {pts[:, 1].min():.3f} .. "
                     f"{pts[:, 1].max():.3f} |")
        print(lines[-1], flush=True)
    lines.append("")

    # ---------------------------------------------------------------- a large product, matrix-free
    for name in args.large:
        base = {**LARGE[name], "name": name}
        r0, c0 = base["penalty_cells"][0]
        bad = f"({r0},{c0})"
        t0 = time.perf_counter()
        big = compile_spec(task_of(base, bad))
        tb = time.perf_counter() - t0
        t0 = time.perf_counter()
        rt = tq.task_m0(big, "time", tol=1e-6)
        tt = time.perf_counter() - t0
        lines += [f"## {name}-task: a large product through the matrix-free engine", "",
                  f"{big.n_states:,} product states, operator {type(big.transitions).__name__}, built (with the "
                  f"probability-0 states) in {tb:.1f} s.", "",
                  "| query | time s | sweeps | value | status |", "|---|---|---|---|---|",
                  f"| M_0 smallest expected steps (`task_m0(.., 'time')`) | {tt:.1f} | {rt.sweeps} | "
                  f"{rt.objectives['steps']:.6f} (P {rt.objectives['P']:.6f}) | {rt.status.value} |"]
        print(lines[-1], flush=True)
        t0 = time.perf_counter()
        rp = tq.task_m0(big, "probability", tol=1e-6)
        tp = time.perf_counter() - t0
        lines.append(f"| M_0 largest P(satisfy) (`task_m0(.., 'probability')`) | {tp:.1f} | {rp.sweeps} | "
                     f"{rp.objectives['P']:.9f} | {rp.status.value} |")
        print(lines[-1], flush=True)
        try:
            build, check, sv = storm_pmax(big)
            lines += ["", f"Storm on the same product: export + build {build:.1f} s, check {check:.1f} s, value "
                          f"{sv:.9f}; ratio ours / Storm's check {tp / check:.1f}."]
        except Exception as exc:  # too large for the joint matrices
            lines += ["", f"Storm on the same product: not run ({type(exc).__name__}: {str(exc)[:120]})."]
        lines.append("")

    head = ["# Temporal tasks benchmark (issue 24)", "",
            f"Generated by `.venv/bin/python benchmarks/bench_temporal.py {' '.join(sys.argv[1:])}` in "
            f"{time.time() - t_start:.0f} s ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).", "",
            f"**Machine:** {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with other "
            f"work); Python {platform.python_version()}, numpy {np.__version__}. Load average when the run started: "
            f"{' / '.join(f'{x:.1f}' for x in load0)}; at the end: "
            f"{' / '.join(f'{x:.1f}' for x in os.getloadavg())}.", ""]
    Path(args.out).write_text("\n".join(head + lines) + "\n", encoding="utf-8")
    print("\n".join(head + lines))


if __name__ == "__main__":
    main()
