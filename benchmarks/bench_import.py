"""Importing IPPC instances (#14): how long RDDL import takes against compiling and solving what it produces.

Rows (IPPC 2011 instances shipped by rddlrepository):

- SysAdmin 1 (10 computers, 1024 states, 11 actions) and Game of Life 1 (3x3, 512 states, 10 actions): import,
  compile, M_0 and the weighted attention-shift solve for T = 1..2 (modes by object);
- Game of Life 4 (4x4, 65 536 states, 17 actions, the largest instance of these two domains within the default
  Limits): import, compile and one Bellman sweep ``P_a V`` over every action (the unit of every DP solve);
- with ``--large``: SysAdmin 3 (20 computers, 1 048 576 states, 21 actions; its estimated 4.2e9 flops a sweep
  exceed the default ``max_work_per_sweep`` of 4e9, so it is compiled with a raised limit): the same.

The ratio column is the import time over the compile time of the spec it produced, measured in the same run (the
baseline: what the model costs anyway once it is written as an ordinary factored spec).  Writes
``benchmarks/results-import.md``.  Run: ``.venv/bin/python benchmarks/bench_import.py [--large]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from solver.model.importers.rddl import rddl_to_spec  # noqa: E402
from solver.model.spec import Limits, compile_spec  # noqa: E402
from solver.planner import Planner  # noqa: E402


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def row(problem: str, inst: str, solve: bool, limits: Limits) -> dict[str, object]:
    src = {"kind": "rddl", "domain": problem, "instance": inst, "gamma": 0.9}
    t0 = time.perf_counter()
    spec = rddl_to_spec(src)
    t1 = time.perf_counter()
    model = compile_spec(spec, limits=limits)
    t2 = time.perf_counter()
    out: dict[str, object] = {
        "instance": f"{problem} {inst}", "states": model.n_states, "actions": model.n_actions,
        "modes": len(model.modes), "import_s": t1 - t0, "compile_s": t2 - t1, "ratio": (t1 - t0) / (t2 - t1),
        "operator": type(model.transitions).__name__,
    }
    V = np.random.default_rng(0).random(model.n_states)
    t3 = time.perf_counter()
    model.transitions.apply_actions(V)
    out["sweep_s"] = time.perf_counter() - t3
    if solve:
        planner = Planner(model)
        t4 = time.perf_counter()
        m0 = planner.m0()
        t5 = time.perf_counter()
        res = [planner.solve(T, weights=(0.7, 0.3)) for T in (1, 2)]
        t6 = time.perf_counter()
        out.update(m0_s=t5 - t4, solve_s=t6 - t5, G_m0=m0.objectives["G"],
                   G=[round(r.objectives["G"], 4) for r in res], status=[r.status.value for r in res])
    out["peak_mb"] = _peak_mb()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", action="store_true", help="also SysAdmin 3 (1e6 states; minutes a sweep here)")
    args = ap.parse_args()
    t = time.perf_counter()
    import pyRDDLGym.core.env  # noqa: F401  (imported once, outside the timed rows)

    t_import_lib = time.perf_counter() - t
    rows = [row("SysAdmin_MDP_ippc2011", "1", True, Limits()), row("GameOfLife_MDP_ippc2011", "1", True, Limits()),
            row("GameOfLife_MDP_ippc2011", "4", False, Limits())]
    if args.large:
        rows.append(row("SysAdmin_MDP_ippc2011", "3", False, Limits(max_work_per_sweep=10**10)))
    lines = [
        "# RDDL import benchmark (#14)", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared), Python {platform.python_version()}; "
        f"command: `.venv/bin/python benchmarks/bench_import.py{' --large' if args.large else ''}`; "
        f"pyRDDLGym import itself: {t_import_lib:.1f} s (once per process, not in the rows).", "",
        "| instance | states | actions | modes | import s | compile s | import/compile | sweep s | M_0 s | "
        "T=1..2 s | G(M_0) | G(T=1,2) | peak MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        def f(k: str, fmt: str = ".2f", r: dict[str, object] = r) -> str:
            v = r.get(k)
            return "—" if v is None else (format(v, fmt) if isinstance(v, float) else str(v))
        lines.append(f"| {r['instance']} | {r['states']} | {r['actions']} | {r['modes']} | {f('import_s')} | "
                     f"{f('compile_s')} | {f('ratio', '.1f')} | {f('sweep_s')} | {f('m0_s')} | {f('solve_s')} | "
                     f"{f('G_m0', '.4f')} | {f('G')} | {f('peak_mb', '.0f')} |")
        print(lines[-1], flush=True)
    Path(__file__).with_name("results-import.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
