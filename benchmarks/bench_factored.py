"""Factored-engine benchmark (issue #9): the matrix-free DBN operator against the joint matrices, and the capture
world written as a plain DBN (``CaptureSpec.to_factored``).

The capture world's own product-structure operator (``CaptureFactors``) was retired once the general operator
came within the issue's 1.5x of it (1.39x end to end on capture 11x11, T=1..4, in the run of 2026-12-16 06:10 UTC):
``build_capture`` now compiles the same DBN as ``to_factored()``, so there is no capture-specific case to measure.

Every case runs in its own subprocess (peak memory = that process's ``ru_maxrss``); baselines are measured in
the same run.  Writes ``benchmarks/results-factored.md``.

    .venv/bin/python benchmarks/bench_factored.py            # every case (about 10 minutes on 2 cores)
    .venv/bin/python benchmarks/bench_factored.py --case dbn5-operator   # one case, JSON on stdout

The DBN family of the issue: ``n`` variables of 10 values; variable ``i`` depends on itself and on its
neighbour ``i + 1`` (the last one on ``X_{n-2}``) in the current slice and moves to one of 3 next values
(``x_i - 1, x_i, x_i + 1`` mod 10) with probabilities drawn per (own value, neighbour value, action) from a seeded
Dirichlet;
2 actions; task reward ``x_0 / 9`` plus ``0.1`` for action ``b`` when ``x_1 >= 5``; sensing cost 1 per
variable; modes ``{X0, X1}`` and ``{X2, X3}``; ``gamma = 0.85``; ``x0 = 0``.  Weights (0.7, 0.3).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

WEIGHTS = (0.7, 0.3)
TOL = 1e-6
D = 10


def neighbour_dbn_spec(n: int, seed: int = 0, ring: bool = False) -> dict[str, Any]:
    """The issue's DBN family with ``n`` variables (``10^n`` states), as an ordinary factored spec.

    Variable ``i`` depends on itself and its neighbour ``i + 1``; the last one on ``X_{n-2}`` (a path), or on
    ``X_0`` with ``ring=True``.
    """
    rng = np.random.default_rng(seed)
    names = [f"X{i}" for i in range(n)]
    trans: dict[str, Any] = {}
    for i in range(n):
        j = (i + 1) % n if ring or i < n - 1 else n - 2
        cpt = {}
        for act in ("a", "b"):
            t = np.zeros((D, D, D))  # own value, neighbour value, next own value
            probs = rng.dirichlet(np.ones(3), size=(D, D))
            for k, step in enumerate((-1, 0, 1)):
                own = np.arange(D)[:, None]
                t[own, np.arange(D)[None, :], (own + step) % D] += probs[:, :, k]
            cpt[act] = t
        trans[names[i]] = {"parents": [names[i], names[j]], "cpt": cpt}
    bonus = np.where(np.arange(D) >= 5, 0.1, 0.0)
    return {
        "kind": "factored", "name": f"neighbour-dbn-{n}{'-ring' if ring else ''}", "gamma": 0.85,
        "variables": [{"name": v, "values": list(range(D))} for v in names],
        "actions": ["a", "b"], "transitions": trans,
        "objectives": {"task": {"terms": [{"vars": ["X0"], "table": np.arange(D) / (D - 1)},
                                          {"vars": ["X1"], "action": "b", "table": bonus}]}},
        "x0": [0] * n, "sensing_costs": [1.0] * n,
        "modes": [{"name": "f1", "attended": ["X0", "X1"]}, {"name": "f2", "attended": ["X2", "X3"]}],
    }


def _capture_spec() -> Any:
    from bench_core import GRIDS

    from solver.gridworld import CaptureSpec

    return CaptureSpec(name="capture-11x11", **GRIDS["capture-11x11"])


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _solve_sequence(model: Any, Ts: list[int], partial: Path | None, t_start: float) -> dict[str, Any]:
    from solver.planner import Planner

    t0 = time.perf_counter()
    p = Planner(model)
    out: dict[str, Any] = {"values": {}, "objectives": {}, "status": {}, "bound": {}, "elapsed_after_T": {}}
    for T in Ts:
        r = p.solve(T, WEIGHTS, tol=TOL)
        out["values"][T] = float(r.objectives["weighted"])
        out["objectives"][T] = {k: float(r.objectives[k]) for k in ("G", "I", "K")}
        out["status"][T] = r.status.value
        out["bound"][T] = float(r.bound.value_error) if hasattr(r.bound, "value_error") else None
        out["elapsed_after_T"][T] = time.perf_counter() - t_start
        if partial is not None:  # what a timed-out case still reports
            partial.write_text(json.dumps(dict(out, peak_mb=_peak_mb())))
    out["solve_s"] = time.perf_counter() - t0
    out["timings"] = {k: float(v) for k, v in p.timings.items()}
    return out


def case(name: str, partial: Path | None = None) -> dict[str, Any]:
    from dataclasses import replace

    from solver.spec import Limits, compile_spec
    from solver.transitions import JointTransitions

    t0 = time.perf_counter()
    if name.startswith("dbn"):
        n = int(name[3])
        Ts = [1, 2] if n == 5 else [1, 2, 3, 4]
        model = compile_spec(neighbour_dbn_spec(n), limits=Limits(max_transitions=2_000_000_000))
        if name.endswith("joint"):  # the path every factored model took before the DBN operator
            model = replace(model, transitions=JointTransitions(
                model.shape, model.transitions.joint(max_entries=2_000_000_000)))
    elif name == "capture-to-factored":
        Ts = [1, 2, 3, 4]
        model = compile_spec(_capture_spec().to_factored())
    else:
        raise SystemExit(f"unknown case {name!r}")
    build = time.perf_counter() - t0
    res = _solve_sequence(model, Ts, partial, t0)
    res.update(case=name, states=model.n_states, transitions=type(model.transitions).__name__,
               work_per_sweep=float(model.transitions.work_per_sweep), build_s=build,
               total_s=time.perf_counter() - t0, peak_mb=_peak_mb(), T=Ts)
    return res


CASES = ["capture-to-factored", "dbn5-joint", "dbn5-operator", "dbn6-operator"]


def run_child(name: str, timeout: float) -> dict[str, Any]:
    partial = HERE / "out" / f"factored-{name}.partial.json"
    partial.parent.mkdir(exist_ok=True)
    partial.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", name, "--partial", str(partial)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        done = json.loads(partial.read_text()) if partial.exists() else {}
        return {"case": name, "error": f"timed out after {timeout:.0f} s", "partial": done}
    if p.returncode != 0:
        return {"case": name, "error": (p.stderr or p.stdout).strip().splitlines()[-1][:300],
                "wall_s": time.perf_counter() - t0}
    return dict(json.loads(p.stdout.strip().splitlines()[-1]), wall_s=time.perf_counter() - t0)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1024 ** 3
    import scipy

    return (f"{cpu}, {os.cpu_count()} cores, {mem:.1f} GB RAM (shared with other work; load average "
            f"{' / '.join(f'{x:.1f}' for x in os.getloadavg())}); Python {platform.python_version()}, "
            f"numpy {np.__version__}, scipy {scipy.__version__}")


def _agree(a: dict[str, Any], b: dict[str, Any]) -> float:
    return max(abs(a["values"][T] - b["values"][T]) / max(1.0, abs(b["values"][T])) for T in b["values"])


def write(results: dict[str, dict[str, Any]], elapsed: float, path: Path) -> None:
    L = ["# Factored engine benchmark (issue #9)", "",
         f"Generated by `.venv/bin/python benchmarks/bench_factored.py` in {elapsed:.0f} s "
         f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).", "",
         f"**Machine:** {machine()}.", "",
         "Each case is one subprocess: build the model, then `Planner.solve(T, (0.7, 0.3), tol=1e-6)` for each T "
         "in turn (warm-started as the planner does). Peak = the subprocess's `ru_maxrss`. The DBN family is "
         "described in the script's docstring (variable i depends on itself and on i+1, the last one on "
         "X_{n-2}; 3 next values, 2 actions, modes {X0, X1} and {X2, X3}, gamma 0.85).", "",
         "| case | states | transitions | T | build s | total s | peak MB | work/sweep (flops) | "
         "weighted value at x0 per T | status |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for name in CASES:
        r = results.get(name)
        if r is None:
            continue
        if "error" in r:
            got = r.get("partial", {}).get("elapsed_after_T", {})
            done = ", ".join(f"T={T} done after {t:.0f} s" for T, t in got.items()) or "no T finished"
            L.append(f"| {name} | | | | | | | | {r['error']} ({done}) | not finished |")
            continue
        vals = ", ".join(f"T={T}: {v:.9f}" for T, v in r["values"].items())
        st = ", ".join(sorted(set(r["status"].values())))
        L.append(f"| {name} | {r['states']:,} | {r['transitions']} | {r['T'][0]}..{r['T'][-1]} | "
                 f"{r['build_s']:.2f} | {r['total_s']:.2f} | {r['peak_mb']:.0f} | {r['work_per_sweep']:.3g} | "
                 f"{vals} | {st} |")
    L += ["", "## Targets", ""]

    def ok(c: bool) -> str:
        return "**met**" if c else "**missed**"

    j, o = results.get("dbn5-joint", {}), results.get("dbn5-operator", {})
    if "total_s" in j and "total_s" in o:
        ratio = j["total_s"] / o["total_s"]
        L.append(f"- 1e5-state DBN, T=1..2: operator {o['total_s']:.2f} s vs joint path {j['total_s']:.2f} s = "
                 f"{ratio:.1f}x faster (target >= 10x: {ok(ratio >= 10)}); peak {o['peak_mb']:.0f} MB "
                 f"(target < 1024 MB: {ok(o['peak_mb'] < 1024)}); joint path peak {j['peak_mb']:.0f} MB; "
                 f"values agree to {_agree(o, j):.1e} relative.")
    else:
        L.append(f"- 1e5-state DBN: a case failed ({j.get('error') or o.get('error')}).")
    s6 = results.get("dbn6-operator", {})
    if "total_s" in s6:
        L.append(f"- 1e6-state DBN, T=1..4 weighted solve: {s6['total_s']:.1f} s (target < 120 s: "
                 f"{ok(s6['total_s'] < 120)}), peak {s6['peak_mb']:.0f} MB (target < 4096 MB: "
                 f"{ok(s6['peak_mb'] < 4096)}).")
    else:
        got = s6.get("partial", {}).get("elapsed_after_T", {})
        L.append(f"- 1e6-state DBN, T=1..4 weighted solve: **missed**: {s6.get('error')}"
                 + (" (" + ", ".join(f"T={T} finished after {t:.0f} s" for T, t in got.items()) + ")"
                    if got else "") + ".")
    cf = results.get("capture-to-factored", {})
    if "total_s" in cf:
        L.append(f"- Capture 11x11 (1.39e6 states), T=1..4: `to_factored()` through the DBN operator "
                 f"{cf['total_s']:.1f} s, peak {cf['peak_mb']:.0f} MB. The capture-specific operator it was "
                 "measured against (target within 1.5x: met, 1.39x on 2026-12-16) is retired: `build_capture` "
                 "compiles this same DBN.")
    else:
        L.append(f"- Capture 11x11: the case failed ({cf.get('error')}).")
    L += ["", "## Raw results", "", "```json", json.dumps(results, indent=1, sort_keys=True), "```", ""]
    path.write_text("\n".join(L))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=CASES, help="run one case in this process and print its JSON")
    ap.add_argument("--only", nargs="*", choices=CASES, help="cases to run (default: all)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per case")
    ap.add_argument("--out", type=Path, default=HERE / "results-factored.md")
    ap.add_argument("--partial", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(case(args.case, args.partial)))
        return
    t0 = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    for name in args.only or CASES:
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        results[name] = run_child(name, args.timeout)
        r = results[name]
        print("    " + (r["error"] if "error" in r else f"{r['total_s']:.2f} s, peak {r['peak_mb']:.0f} MB"),
              flush=True)
    write(results, time.perf_counter() - t0, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
