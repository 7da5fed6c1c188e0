"""Benchmark (run on demand): exact Pareto fronts of ``M_T`` against Storm's Pareto query on the same model.

    .venv/bin/python benchmarks/bench_pareto.py                 # paper-4x4 and the ~2.2e5-state capture model
    .venv/bin/python benchmarks/bench_pareto.py --fine 1e-9     # also paper-4x4 at a 1e-9 tolerance
    .venv/bin/python benchmarks/bench_pareto.py --models paper-4x4 --storm-timeout 300

For each model: our exact (G, I) front at ``T`` (dichotomic search, certified error), with time, weighted solves,
vertex count and time per vertex; then Storm's multi-objective Pareto query on the countdown MDP of ``M_T`` (sink
trick, rewards shifted to be >= 0) at precision 1e-3, in a child process killed after ``--storm-timeout`` seconds,
and how the two fronts compare: Storm's points against our certified outer approximation, our vertices against
Storm's over-approximation.  Prints a markdown table.  Storm is skipped (with the reason) when the countdown MDP
has more transitions than ``--storm-max-entries`` (building a stormpy model goes through Python lists).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver import CaptureSpec, Planner, build_capture  # noqa: E402
from solver.model.presets import preset_model  # noqa: E402

BIG = CaptureSpec(rows=8, cols=8, walls=((2, 2), (2, 5), (5, 2), (5, 5)), robot=(0, 0), agents=((7, 7), (0, 7)),
                  penalty_cells=((4, 4), (3, 6)), name="capture-8x8-2agents")


def model_of(name: str, transitions: str = "auto") -> Any:
    if name == "paper-4x4":
        return preset_model(name)
    if name == "capture-8x8":
        return build_capture(BIG, transitions=transitions)
    raise SystemExit(f"unknown model {name!r}")


def _storm_child(name: str, T: int, objectives: tuple[str, ...], prec: float, out: Any) -> None:
    """Child process: countdown MDP -> stormpy -> Pareto query; sends (points, halfspaces, timings) back."""
    try:
        from solver.export import countdown_mdp
        from tests.oracles import storm

        t0 = time.perf_counter()
        planner = Planner(model_of(name, transitions="joint"))
        cd = countdown_mdp(planner.option_model(T))
        r = cd["rewards"]
        data = {"n": cd["n"], "row_state": cd["row_state"], "P": cd["P"], "s0": cd["s0"],
                "rewards": {"G": r["G"], "I": r["I"], "K": r["F"] - r["I"]}}
        sm = storm.MultiObjective(data, cd["gamma"], {"G": "max", "I": "max", "K": "min"})
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        pts, hs = sm.pareto(objectives, prec, minmax=1e-8)
        t_query = time.perf_counter() - t0
        out.put({"ok": True, "points": pts, "halfspaces": hs, "build": t_build, "query": t_query,
                 "states": int(cd["n"]) + 1, "transitions": int(cd["P"].nnz)})
    except Exception as exc:  # noqa: BLE001 - reported in the table
        out.put({"ok": False, "error": f"{type(exc).__name__}: {exc}"})


def run_storm(name: str, T: int, objectives: tuple[str, ...], prec: float, timeout: float) -> dict[str, Any]:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    proc = ctx.Process(target=_storm_child, args=(name, T, objectives, prec, q), daemon=True)
    t0 = time.perf_counter()
    proc.start()
    try:
        res = q.get(timeout=timeout)
    except Exception:  # noqa: BLE001 - queue.Empty: the query did not finish in time
        res = {"ok": False, "error": f"timeout after {timeout:.0f} s"}
    proc.join(timeout=5)
    if proc.is_alive():
        proc.kill()  # the child this script started
        proc.join()
    res["wall"] = time.perf_counter() - t0
    return res


def countdown_entries(planner: Planner, T: int) -> int:
    """Transitions of the countdown MDP (without building it): every row copies one row of some ``P[a]``."""
    m = planner.model
    per_state = m.nnz / (m.n_states * m.n_actions)
    om = planner.option_model(T)
    rows = int(om.active.sum()) * (om.n_options + om.n_modes * (T - 1))
    return int(rows * per_state)


def compare(ours: Any, storm: dict[str, Any], objectives: tuple[str, ...]) -> dict[str, float]:
    """Max violation of Storm's points against our outer approximation, of our vertices against Storm's
    over-approximation, and the largest gap between Storm's over-approximation and our front."""
    sign = np.array([1.0 if o != "K" else -1.0 for o in objectives])
    pts = storm["points"]
    P = ours.points
    v1 = max(float(((pts * sign) @ np.array(w) - off).max()) for w, off in ours.outer) if len(pts) else 0.0
    v2 = max(float((P @ n - off).max()) for n, off in storm["halfspaces"]) if storm["halfspaces"] else 0.0
    gap = max(float(off - (P @ n).max()) for n, off in storm["halfspaces"]) if storm["halfspaces"] else 0.0
    return {"storm_outside_our_outer": max(0.0, v1), "ours_outside_storm_outer": max(0.0, v2),
            "storm_outer_minus_our_front": gap}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["paper-4x4", "capture-8x8"])
    ap.add_argument("--T", type=int, default=4)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--fine", type=float, default=None, help="also run paper-4x4 at this tolerance (e.g. 1e-9)")
    ap.add_argument("--storm-precision", type=float, default=1e-3)
    ap.add_argument("--storm-timeout", type=float, default=900.0)
    ap.add_argument("--storm-max-entries", type=float, default=3e7)
    ap.add_argument("--no-storm", action="store_true")
    args = ap.parse_args()
    objectives = ("G", "I")
    rows = []
    for name in args.models:
        t0 = time.perf_counter()
        model = model_of(name)
        planner = Planner(model)
        planner.option_model(args.T)
        build = time.perf_counter() - t0
        print(f"[{name}] {model.n_states} states, built in {build:.1f} s", file=sys.stderr, flush=True)
        tols = [args.tol] + ([args.fine] if args.fine and name == "paper-4x4" else [])
        fronts = {}
        for tol in tols:
            res = planner.pareto(args.T, objectives=objectives, tol=tol)
            fronts[tol] = res
            n = len(res.vertices)
            print(f"[{name}] ours tol {tol:g}: {n} vertices, {res.n_solves} solves, {res.solve_time:.1f} s",
                  file=sys.stderr, flush=True)
            rows.append({"model": name, "states": model.n_states, "tool": "attnplan (dichotomic, exact)",
                         "tol": f"{tol:g} rel", "vertices": n, "solves": res.n_solves,
                         "time": res.solve_time, "per_vertex": res.solve_time / max(1, n),
                         "error": f"{res.error:.1e} (certified)", "note": res.status.value})
        if args.no_storm:
            continue
        entries = countdown_entries(planner, args.T)
        if entries > args.storm_max_entries:
            why = f"not run: countdown MDP has ~{entries:.2e} transitions (> {args.storm_max_entries:.0e})"
            rows.append({"model": name, "states": model.n_states, "tool": "Storm (countdown MDP)",
                         "tol": f"{args.storm_precision:g}", "vertices": "-", "solves": "-", "time": None,
                         "per_vertex": None, "error": "-", "note": why})
            continue
        st = run_storm(name, args.T, objectives, args.storm_precision, args.storm_timeout)
        if not st["ok"]:
            rows.append({"model": name, "states": model.n_states, "tool": "Storm (countdown MDP)",
                         "tol": f"{args.storm_precision:g}", "vertices": "-", "solves": "-", "time": st["wall"],
                         "per_vertex": None, "error": "-", "note": st["error"]})
            continue
        cmp_ = compare(fronts[args.tol], st, objectives)
        n = len(st["points"])
        rows.append({"model": name, "states": model.n_states, "tool": "Storm (countdown MDP)",
                     "tol": f"{args.storm_precision:g}", "vertices": n, "solves": "-", "time": st["query"],
                     "per_vertex": st["query"] / max(1, n), "error": f"{args.storm_precision:g}",
                     "note": f"build {st['build']:.1f} s, {st['states']} states / {st['transitions']} transitions; "
                             f"Storm pts outside our outer {cmp_['storm_outside_our_outer']:.1e}, ours outside "
                             f"Storm's {cmp_['ours_outside_storm_outer']:.1e}, Storm outer - our front "
                             f"{cmp_['storm_outer_minus_our_front']:.1e}"})
    print(f"\n### Exact Pareto front (G, I) of M_T, T = {args.T}\n")
    print("| model | states | tool | tolerance | vertices | solves | time (s) | s / vertex | error | note |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = "-" if r["time"] is None else f"{r['time']:.1f}"
        pv = "-" if r["per_vertex"] is None else f"{r['per_vertex']:.3f}"
        print(f"| {r['model']} | {r['states']} | {r['tool']} | {r['tol']} | {r['vertices']} | {r['solves']} | "
              f"{t} | {pv} | {r['error']} | {r['note']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
