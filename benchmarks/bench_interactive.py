"""Benchmark (run on demand, issue 12): interactive multi-objective speed, ours and Storm side by side in one run.

    .venv/bin/python benchmarks/bench_interactive.py                  # paper-4x4 front + weighted solves + Storm
    .venv/bin/python benchmarks/bench_interactive.py --budget         # also the 11x11 K-budget query (minutes)
    .venv/bin/python benchmarks/bench_interactive.py --only-budget    # the 11x11 K-budget query alone

On paper-4x4 at ``T`` (default 4), in one process run one after the other:

1. the exact (G, I) front at ``--tol`` (1e-6) with each speed change switched off and on (``--variants``), so the
   ratio of each change is measured on the same machine state;
2. uncached weighted solves on a warm planner (``M_T`` and ``M_0`` built, one earlier solve): median and spread
   over 15 distinct weights, in milliseconds;
3. Storm (stormpy) on the countdown MDP of the same ``M_T``: the multi-objective Pareto query at 1e-3 (sink trick,
   sound environment as in ``bench_pareto.py``, in a child process killed after ``--storm-timeout``) and one
   ``Cdiscount`` check (plain environment) per weight of the same 15 weighted rewards (median), precision 1e-6.

Writes markdown to ``benchmarks/results_interactive.md`` (or ``--out``) with the command, the machine, ``uptime``
before and after (the machine is shared: compare ratios from the same run), and prints it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import solver.backends.dp as dp  # noqa: E402
import solver.run.executor as executor  # noqa: E402
from solver import Planner  # noqa: E402
from solver.export import countdown_mdp, to_stormpy  # noqa: E402
from solver.model.presets import preset_model  # noqa: E402

WEIGHTS = [round(0.05 + 0.0625 * i, 4) for i in range(15)]  # 15 distinct w_G in (0, 1)
# name -> (module, attribute, value on, value off): each change measured alone
VARIANTS: dict[str, tuple[Any, str, Any, Any]] = {
    "krylov": (dp, "KRYLOV_START", True, False),  # BiCGSTAB starts of the exact evaluations
    "blocks": (executor, "PRICE_BLOCK", executor.PRICE_BLOCK, 1),  # a Pareto round's weights priced as blocks
}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "uptime unavailable"


def machine() -> str:
    cpu = "unknown cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False).stdout.strip()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, commit {commit or '?'}"


def set_variant(flags: dict[str, bool]) -> None:
    for name, on in flags.items():
        mod, attr, yes, no = VARIANTS[name]
        setattr(mod, attr, yes if on else no)


# ------------------------------------------------------------------------------------------------ ours
def ours_front(T: int, tol: float, flags: dict[str, bool], workers: int = 1) -> dict[str, Any]:
    set_variant(flags)
    planner = Planner(preset_model("paper-4x4"))
    planner.option_model(T)
    with executor.LocalExecutor(workers) as ex:  # workers=1 is the default executor (one thread)
        t0 = time.perf_counter()
        res = planner.pareto(T, ("G", "I"), tol=tol, executor=ex)
        el = time.perf_counter() - t0
    return {"time": el, "vertices": len(res.vertices), "solves": res.n_solves, "error": res.error,
            "status": res.status.value, "dp_time": res.info["dp_time"], "eval_time": res.info["evaluation_time"],
            "first": res.vertices[0].objectives}


def ours_weighted(T: int, flags: dict[str, bool]) -> dict[str, Any]:
    set_variant(flags)
    planner = Planner(preset_model("paper-4x4"))
    planner.option_model(T)
    planner.solve(T, (0.7, 0.3))  # warm: M_T, M_0 and one value for the nearest-weight start
    times, values = [], []
    for w in WEIGHTS:
        t0 = time.perf_counter()
        r = planner.solve(T, (w, 1.0 - w))
        times.append(time.perf_counter() - t0)
        assert r.status.ok, r.status
        values.append(r.objectives["weighted"])
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times), "max_ms": 1e3 * max(times),
            "values": values}


# ------------------------------------------------------------------------------------------------ Storm
def _storm_child(T: int, prec: float, kind: str, out: Any) -> None:
    try:
        import stormpy
        from stormpy import environments as envs

        planner = Planner(preset_model("paper-4x4"))
        cd = countdown_mdp(planner.option_model(T))
        g = float(cd["gamma"])
        r = cd["rewards"]
        # Pareto: the sound environment of bench_pareto.py (the 56.6 s); checks: the plain environment,
        # the faster of the two that bench_scale.py measures (a sound check was 10-30x slower here)
        env = envs.sound() if kind == "pareto" else envs.Environment()
        if kind == "pareto":
            shift = max(0.0, -float(np.min(r["G"])))
            data = dict(cd)
            data["rewards"] = {"G": r["G"] + shift, "I": r["I"]}
            t0 = time.perf_counter()
            M = to_stormpy(data, gamma=g)
            build = time.perf_counter() - t0
            env.solver().min_max().precision = stormpy.Rational("1/100000000")
            env.modelchecker().multi().precision = stormpy.Rational(repr(prec))  # absolute
            prop = stormpy.parse_properties('multi(R{"G"}max=? [ C ], R{"I"}max=? [ C ])')[0]
            t0 = time.perf_counter()
            res = stormpy.model_checking(M, prop, environment=env)
            query = time.perf_counter() - t0
            pts = np.array(res.get_under_approximation().vertices) - np.array([shift / (1 - g), 0.0])
            out.put({"ok": True, "build": build, "query": query, "points": len(pts), "max_G": float(pts[:, 0].max())})
        else:
            data = dict(cd)
            data["rewards"] = {f"w{i}": w * r["G"] + (1 - w) * r["I"] for i, w in enumerate(WEIGHTS)}
            t0 = time.perf_counter()
            M = to_stormpy(data)
            build = time.perf_counter() - t0
            env.solver().min_max().precision = stormpy.Rational(repr(prec))
            times, vals = [], []
            s0 = int(cd["s0"])
            for i in range(len(WEIGHTS)):
                prop = stormpy.parse_properties(f'R{{"w{i}"}}max=? [ Cdiscount={g!r} ]')[0]
                t0 = time.perf_counter()
                res = stormpy.model_checking(M, prop, environment=env)
                times.append(time.perf_counter() - t0)
                vals.append(float(res.get_value(s0)))
            out.put({"ok": True, "build": build, "median_ms": 1e3 * statistics.median(times),
                     "min_ms": 1e3 * min(times), "max_ms": 1e3 * max(times), "values": vals})
    except Exception as exc:  # noqa: BLE001 - reported in the table
        out.put({"ok": False, "error": f"{type(exc).__name__}: {exc}"})


def run_storm(T: int, prec: float, kind: str, timeout: float) -> dict[str, Any]:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    proc = ctx.Process(target=_storm_child, args=(T, prec, kind, q), daemon=True)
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


# ------------------------------------------------------------------------------------------------ budget
def budget_11x11(T: int, tol: float) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_core import GRIDS

    from solver import build_capture
    from solver.model.gridworld import CaptureSpec

    t0 = time.perf_counter()
    planner = Planner(build_capture(CaptureSpec(name="capture-11x11", **GRIDS["capture-11x11"])))
    om = planner.option_model(T)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    g_opt = planner.solve(T, (1.0, 0.0), tol=1e-8)
    k_min = planner.constrained(T, "K", [], method="colgen", tol=tol)
    extremes = time.perf_counter() - t0
    B = 0.5 * (k_min.value + g_opt.objectives["K"])
    t0 = time.perf_counter()
    res = planner.constrained(T, "G", [("K", "<=", B)], method="colgen", tol=tol)
    el = time.perf_counter() - t0
    return {"states": om.model.n_states, "build": build, "extremes": extremes, "B": B, "time": el,
            "status": res.status.value, "iterations": res.iterations, "gap": res.bound.value_error,
            "value": res.value, "dp_solves": res.info.get("dp_solves"), "dp_time": res.info.get("dp_time"),
            "eval_time": res.info.get("evaluation_time")}


# ------------------------------------------------------------------------------------------------ main
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--T", type=int, default=4)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), help="changes to measure off and on")
    ap.add_argument("--front-workers", type=int, default=0,
                    help="also the front with every change on, its rounds priced on this many threads")
    ap.add_argument("--storm-precision", type=float, default=1e-3)
    ap.add_argument("--storm-check-precision", type=float, default=1e-6)
    ap.add_argument("--storm-timeout", type=float, default=900.0)
    ap.add_argument("--no-storm", action="store_true")
    ap.add_argument("--budget", action="store_true", help="also the 11x11 K-budget query (after the rest)")
    ap.add_argument("--only-budget", action="store_true")
    ap.add_argument("--no-fronts", action="store_true", help="skip the fronts and Storm's Pareto query")
    ap.add_argument("--budget-tol", type=float, default=1e-6)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_interactive.md")
    args = ap.parse_args()
    cmd = "python benchmarks/bench_interactive.py " + " ".join(sys.argv[1:])
    L = ["# Interactive multi-objective speed (issue 12)", "", f"- command: `{cmd.strip()}`",
         f"- machine: {machine()}", f"- load before: `{uptime()}`", ""]

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    all_on = {v: True for v in args.variants}
    if not args.only_budget:
        T = args.T
        # ---- fronts, each change off / on, then all on
        configs = [("all changes on", all_on)] + [(f"without {v}", {**all_on, v: False}) for v in args.variants]
        fronts = []
        for label, flags in ([] if args.no_fronts else configs):
            log(f"front: {label}")
            fronts.append((label, ours_front(T, args.tol, flags)))
        if args.front_workers > 1 and not args.no_fronts:
            log(f"front: {args.front_workers} threads")
            fronts.append((f"all changes on, {args.front_workers} threads",
                           ours_front(T, args.tol, all_on, args.front_workers)))
        log("weighted solves")
        weighted = [(label, ours_weighted(T, flags)) for label, flags in configs]
        set_variant(all_on)
        storm_p = storm_w = None
        if not args.no_storm and not args.no_fronts:
            log("Storm Pareto")
            storm_p = run_storm(T, args.storm_precision, "pareto", args.storm_timeout)
        if not args.no_storm:
            log("Storm Cdiscount checks")
            storm_w = run_storm(T, args.storm_check_precision, "check", args.storm_timeout)
        L += [f"## paper-4x4, T = {T}: exact (G, I) front at {args.tol:g}", "",
              "| configuration | time s | vertices | solves | DP s | evaluation s | certified error | status |"
              " first vertex (G, I) |", "|---|---|---|---|---|---|---|---|---|"]
        for label, f in fronts:
            L.append(f"| {label} | {f['time']:.2f} | {f['vertices']} | {f['solves']} | {f['dp_time']:.2f} | "
                     f"{f['eval_time']:.2f} | {f['error']:.1e} | {f['status']} | "
                     f"({f['first']['G']:.9f}, {f['first']['I']:.6f}) |")
        base = fronts[0][1]["time"] if fronts else float("nan")
        for label, f in fronts[1:]:
            L.append(f"\n{label}: {f['time'] / base:.2f}x the time with every change on (one thread).")
        if storm_p is not None:
            if storm_p["ok"]:
                L.append(f"\nStorm Pareto query (precision {args.storm_precision:g}, same M_T as a countdown MDP): "
                         f"{storm_p['query']:.2f} s query ({storm_p['build']:.1f} s building the model), "
                         f"{storm_p['points']} points. **Ours / Storm = {base / storm_p['query']:.3f} "
                         f"(Storm / ours = {storm_p['query'] / base:.1f}x; target >= 20x)**.")
                for label, f in fronts[1:]:
                    if "threads" in label:
                        L.append(f"\nWith {label.split(', ')[-1]} (Storm's query runs on one): Storm / ours = "
                                 f"**{storm_p['query'] / f['time']:.1f}x**.")
            else:
                L.append(f"\nStorm Pareto query: {storm_p['error']} (wall {storm_p['wall']:.0f} s).")
        L += ["", f"## paper-4x4, T = {T}: uncached weighted solve on a warm planner (15 distinct weights)", "",
              "| configuration | median ms | min ms | max ms |", "|---|---|---|---|"]
        for label, w in weighted:
            L.append(f"| {label} | {w['median_ms']:.1f} | {w['min_ms']:.1f} | {w['max_ms']:.1f} |")
        if storm_w is not None:
            if storm_w["ok"]:
                ours_ms = weighted[0][1]["median_ms"]
                agree = max(abs(a - b) for a, b in zip(weighted[0][1]["values"], storm_w["values"]))
                L.append(f"| Storm `Cdiscount` check (precision {args.storm_check_precision:g}) | "
                         f"{storm_w['median_ms']:.1f} | {storm_w['min_ms']:.1f} | {storm_w['max_ms']:.1f} |")
                L.append(f"\n**Storm / ours (medians) = {storm_w['median_ms'] / ours_ms:.1f}x; target >= 20x.** "
                         f"Values at x0 agree to {agree:.1e} (Storm at precision {args.storm_check_precision:g}).")
            else:
                L.append(f"\nStorm checks: {storm_w['error']}")
    if args.budget or args.only_budget:
        log("11x11 budget query")
        b = budget_11x11(args.T, args.budget_tol)
        L += ["", f"## capture-11x11 ({b['states']:,} states), T = {args.T}: max G s.t. K <= B (colgen), alone", "",
              f"B = {b['B']:.6f} (midway between min K and K at the G optimum); model + M_T built in "
              f"{b['build']:.1f} s, the two extremes {b['extremes']:.1f} s (not counted).", "",
              "| time s | status | iterations | DP solves | DP s | evaluation s | certified gap | value |",
              "|---|---|---|---|---|---|---|---|",
              f"| {b['time']:.1f} | {b['status']} | {b['iterations']} | {b['dp_solves']} | {b['dp_time']:.1f} | "
              f"{b['eval_time']:.1f} | {b['gap']:.1e} | {b['value']:.6f} |", "",
              f"Target: under 180 s — **{'met' if b['time'] < 180 else 'MISSED'}**."]
    L += ["", f"- load after: `{uptime()}`", ""]
    text = "\n".join(L)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
