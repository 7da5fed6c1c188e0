"""Core benchmark (run on demand): paper-4x4 end to end, LP vs DP on the same M_T, DP on generated capture models.

    .venv/bin/python benchmarks/bench_core.py [--quick] [--out benchmarks/out/core.md]

Each case runs in a fresh subprocess so its peak memory (ru_maxrss) is its own.  Times are wall-clock on a shared
machine: compare ratios within one run, not across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Generated capture models: 2 agents, a few walls (the sizes: ~3.5e4, ~2e5, ~1.4e6 states).
GRIDS = {
    "capture-6x6": dict(rows=6, cols=6, walls=((2, 2), (3, 4)), robot=(0, 0), agents=((5, 5), (0, 5)),
                        penalty_cells=((3, 3),)),
    "capture-8x8": dict(rows=8, cols=8, walls=((2, 2), (2, 3), (2, 6), (5, 5), (5, 1), (6, 6)), robot=(0, 0),
                        agents=((7, 7), (0, 7)), penalty_cells=((4, 5),)),
    "capture-11x11": dict(rows=11, cols=11, walls=((2, 2), (2, 3), (2, 7), (2, 8), (5, 5), (8, 2), (8, 3), (8, 7),
                                                   (8, 8), (5, 1)),
                          robot=(0, 0), agents=((10, 10), (0, 10)), penalty_cells=((5, 6),)),
}


def _case(name: str, T: int, backend: str) -> dict:
    from solver.model.gridworld import PRESETS, CaptureSpec, build_capture
    from solver.planner import Planner

    t0 = time.perf_counter()
    spec = PRESETS[name] if name in PRESETS else CaptureSpec(name=name, **GRIDS.get(name, {}))
    if name == "capture-3x3":
        spec = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)),
                           penalty_cells=((2, 0),), name=name)
    model = build_capture(spec)
    build = time.perf_counter() - t0
    planner = Planner(model)
    t1 = time.perf_counter()
    planner.subpolicies()
    subs = time.perf_counter() - t1
    t2 = time.perf_counter()
    m0 = planner.m0()
    m0_time = time.perf_counter() - t2
    rows = []
    for t in range(1, T + 1) if name == "paper-4x4" else [T]:
        t3 = time.perf_counter()
        r = planner.solve(t, weights=(0.7, 0.3), backend=backend, warm_start=False)
        rows.append({"T": t, "solve": time.perf_counter() - t3, "weighted": r.objectives["weighted"],
                     "G": r.objectives["G"], "bound": r.bound.value_error, "iterations": r.iterations,
                     "status": r.status.value})
    return {"name": name, "states": model.n_states, "transitions": model.nnz, "build": build,
            "subpolicies": subs, "m0": m0_time, "m0_G": m0.objectives["G"], "rows": rows,
            "total": time.perf_counter() - t0, "peak_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_case(name: str, T: int, backend: str, repeats: int) -> dict:
    """Run one case `repeats` times in subprocesses; keep the run with the median total time."""
    out = []
    for _ in range(repeats):
        proc = subprocess.run([sys.executable, __file__, "--child", name, str(T), backend], capture_output=True,
                              text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr)
        out.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    out.sort(key=lambda r: r["total"])
    return out[len(out) // 2]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 2e5-state model and the slow LP rows")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "core.md"))
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        name, T, backend = args.child
        print(json.dumps(_case(name, int(T), backend)))
        return
    lines = [f"# Core benchmark ({time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores)", ""]
    paper = run_case("paper-4x4", 4, "dp", args.repeats)
    everything = paper["build"] + paper["subpolicies"] + paper["m0"] + sum(r["solve"] for r in paper["rows"])
    lines += ["## paper-4x4 end to end, DP (median of runs)", "",
              f"build {paper['build']:.3f} s, sub-policies {paper['subpolicies']:.3f} s, M_0 {paper['m0']:.3f} s, "
              f"T=1..4 {sum(r['solve'] for r in paper['rows']):.3f} s; **everything {everything:.3f} s**, "
              f"peak {paper['peak_MB']:.0f} MB", "",
              "| T | G | weighted | solve s | bound |", "|---|---|---|---|---|"]
    for r in paper["rows"]:
        lines.append(f"| {r['T']} | {r['G']:.6f} | {r['weighted']:.6f} | {r['solve']:.3f} | {r['bound']:.1e} |")
    lines += ["", "## LP (Clarabel) vs DP on the same M_T", "",
              "| model | T | DP s | LP s | LP/DP | weighted DP | weighted LP | abs diff |",
              "|---|---|---|---|---|---|---|---|"]
    lp_cases = [("capture-3x3", t) for t in (1, 2, 3, 4)] + ([] if args.quick else [("paper-4x4", 1)])
    for name, T in lp_cases:
        dp = run_case(name, T, "dp", 1) if name != "paper-4x4" else None
        lp = run_case(name, T, "lp", 1)
        if name == "paper-4x4":
            dp_row, lp_row = paper["rows"][0], lp["rows"][0]
        else:
            dp_row, lp_row = dp["rows"][0], lp["rows"][0]
        lines.append(f"| {name} | {T} | {dp_row['solve']:.3f} | {lp_row['solve']:.2f} | "
                     f"{lp_row['solve'] / dp_row['solve']:.0f}x | {dp_row['weighted']:.9f} | "
                     f"{lp_row['weighted']:.9f} | {abs(dp_row['weighted'] - lp_row['weighted']):.1e} |")
    lines += ["", "## DP on generated capture models (T = 4, weights 0.7/0.3)", "",
              "| model | states | transitions | build s | sub-policies s | M_0 s | M_T solve s | peak MB | bound |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name in ["capture-6x6"] + ([] if args.quick else ["capture-8x8"]):
        r = run_case(name, 4, "dp", args.repeats)
        row = r["rows"][0]
        lines.append(f"| {name} | {r['states']} | {r['transitions']} | {r['build']:.2f} | {r['subpolicies']:.2f} | "
                     f"{r['m0']:.2f} | {row['solve']:.2f} | {r['peak_MB']:.0f} | {row['bound']:.1e} |")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
