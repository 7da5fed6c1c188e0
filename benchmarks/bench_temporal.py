"""Temporal-task benchmark (issue 24): the temporal preset's Pareto front, a large product through the matrix-free
engine, and Storm's reachability check on the same product where it fits (the ratio in the same run).

    .venv/bin/python benchmarks/bench_temporal.py [--large capture-8x8] [--T 1 2] [--out benchmarks/results-temporal.md]

``--storm-beside capture-8x8`` (with ``--T --large`` to skip the rest): Storm's ``Pmax=? [F "accept"]`` on the
~1e6-state product itself, the model streamed into Storm's matrix builder (``solver.export.to_stormpy``: no joint
matrices kept), in Storm's sound environment, beside the library's certified ``task_m0``; Storm runs in a forked
child with a time limit; the process's address space is capped (``--mem-gib``).

Wall-clock times on a shared machine (the load average is written down): compare ratios within one run.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver.backends.undiscounted import flat_choices, solve  # noqa: E402
from solver.export import flat_mdp, to_stormpy  # noqa: E402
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


STORM_PRECISION = 1e-6  # Storm's min-max precision (relative, its default criterion) in the sound environment


def _storm_child(big, queue) -> None:  # type: ignore[no-untyped-def]
    """In a forked child: stream the product into Storm, check ``Pmax=? [F "accept"]`` soundly, report."""
    try:
        import stormpy
        from stormpy import environments

        t0 = time.perf_counter()
        model = to_stormpy(big, labels={"accept": accepting_states(big)})
        t1 = time.perf_counter()
        env = environments.sound()
        mm = env.solver().min_max()
        mm.precision = stormpy.Rational(repr(STORM_PRECISION))
        prop = stormpy.parse_properties('Pmax=? [ F "accept" ]')[0]
        res = stormpy.model_checking(model, prop, environment=env)
        t2 = time.perf_counter()
        v = np.asarray(res.get_value_vector(), dtype=float)
        queue.put({"build": t1 - t0, "check": t2 - t1, "value": float(big.mu0 @ v), "states": model.nr_states,
                   "choices": model.nr_choices, "transitions": model.nr_transitions,
                   "method": f"{mm.method} (sound), relative={mm.relative_termination_criterion}",
                   "rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20})
    except BaseException as exc:  # noqa: BLE001 - reported in the results
        queue.put({"error": f"{type(exc).__name__}: {str(exc)[:300]}"})


def storm_beside(name: str, timeout: float) -> list[str]:
    """Storm's sound Pmax on the ~1e6-state product against the matrix-free engine's certified P(satisfy)."""
    base = {**LARGE[name], "name": name}
    r0, c0 = base["penalty_cells"][0]
    t0 = time.perf_counter()
    big = compile_spec(task_of(base, f"({r0},{c0})"))
    tb = time.perf_counter() - t0
    nnz = big.nnz
    t0 = time.perf_counter()
    r = tq.task_m0(big, "probability", tol=1e-6)
    tp = time.perf_counter() - t0
    ours_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    lo, hi = r.brackets["P"]
    out = [f"## {name}-task: Storm's Pmax=? [F \"accept\"] beside the matrix-free engine, same product", "",
           f"{big.n_states:,} product states, {big.n_actions} actions, {nnz:,} transitions (counted, not built), "
           f"operator {type(big.transitions).__name__}; built in {tb:.1f} s.", "",
           "| | time s | P(satisfy) at x0 | certified / guaranteed | peak RSS GiB |", "|---|---|---|---|---|",
           f"| attnplan `task_m0(.., 'probability', tol=1e-6)` (interval iteration, matrix-free, no end component "
           f"collapsed; policy evaluated) | {tp:.1f} | {r.objectives['P']:.9f} | [{lo:.9f}, {hi:.9f}], "
           f"{r.status.value}, {r.sweeps} sweeps | {ours_rss:.2f} |"]
    print(out[-1], flush=True)
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_storm_child, args=(big, queue))
    t0 = time.perf_counter()
    child.start()
    got: dict = {}
    try:
        got = queue.get(timeout=timeout)
    except Exception:  # noqa: BLE001 - the time limit
        got = {"error": f"no answer within {timeout:.0f} s"}
    child.join(30)
    if child.is_alive():
        child.kill()
        child.join()
    wall = time.perf_counter() - t0
    if "error" in got:
        out += [f"| Storm | – | – | not finished: {got['error']} (after {wall:.0f} s) | – |", ""]
        return out
    sv = got["value"]
    agree = lo - STORM_PRECISION * sv <= sv <= hi + STORM_PRECISION * sv
    out += [f"| Storm 'Pmax=? [ F \"accept\" ]', sound environment ({got['method']}, precision "
            f"{STORM_PRECISION:g}): check | {got['check']:.1f} | {sv:.9f} | within {STORM_PRECISION:g} (relative) "
            f"of the optimum | {got['rss_gib']:.2f} |",
            f"| Storm: the model streamed in (`solver.export.to_stormpy`, {got['transitions']:,} transitions, "
            f"{got['choices']:,} choices) | {got['build']:.1f} | | | |", "",
            f"Ratio ours / Storm's check: {tp / got['check']:.2f}; ours / (Storm's build + check): "
            f"{tp / (got['build'] + got['check']):.2f}. Storm's value {'lies' if agree else 'does NOT lie'} in "
            f"our certified bracket widened by Storm's guarantee ({STORM_PRECISION:g} relative); "
            f"difference to our midpoint {sv - r.objectives['P']:+.2e}.", ""]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--T", type=int, nargs="*", default=[1, 2], help="T of the preset's fronts (none: skip them)")
    ap.add_argument("--large", nargs="*", default=["capture-8x8"])
    ap.add_argument("--out", default="benchmarks/results-temporal.md")
    ap.add_argument("--large-sweeps", type=int, default=3000, help="sweep cap of the large product's P(satisfy)")
    ap.add_argument("--storm-beside", nargs="*", default=[], help="products for Storm's Pmax beside task_m0")
    ap.add_argument("--storm-timeout", type=float, default=3600.0, help="seconds for Storm's build and check")
    ap.add_argument("--mem-gib", type=float, default=20.0, help="cap of the process's address space (GiB)")
    args = ap.parse_args()
    cap = int(args.mem_gib * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    t_start = time.time()
    load0 = os.getloadavg()
    lines: list[str] = []

    def write(done: bool) -> None:  # after every section: an interrupted run keeps what it measured
        head = ["# Temporal tasks benchmark (issue 24)", "",
                f"Generated by `.venv/bin/python benchmarks/bench_temporal.py {' '.join(sys.argv[1:])}` in "
                f"{time.time() - t_start:.0f} s ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})"
                + ("" if done else ", **interrupted: the sections below are those finished**") + ".", "",
                f"**Machine:** {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with "
                f"other work); Python {platform.python_version()}, numpy {np.__version__}. Load average when the run "
                f"started: {' / '.join(f'{x:.1f}' for x in load0)}; at the end: "
                f"{' / '.join(f'{x:.1f}' for x in os.getloadavg())}.", ""]
        Path(args.out).write_text("\n".join(head + lines) + "\n", encoding="utf-8")

    lines += [f"Address space capped at {args.mem_gib:g} GiB (RLIMIT_AS).", ""]
    for name in args.storm_beside:
        lines += storm_beside(name, args.storm_timeout)
        write(False)
    if not args.T and not args.large:
        write(True)
        print(Path(args.out).read_text(encoding="utf-8"))
        return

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
    write(False)
    pl = Planner(m)
    subs = pl.subpolicies()
    lines += [] if not args.T else ["## paper-4x4-task: the Pareto front of (P(satisfy), K) on M_T (gamma = 1)", "",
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
        write(False)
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
        write(False)
        t0 = time.perf_counter()
        ch = flat_choices(big)  # joint matrices too large: no end-component collapse, the gap is what it is
        sol = solve(ch, {"P": 1.0}, tol=1e-6, max_sweeps=args.large_sweeps)
        tp = time.perf_counter() - t0
        a0 = float(big.mu0 @ accepting_states(big))
        lines.append(f"| M_0 largest P(satisfy) (`undiscounted.solve(flat_choices(..), {{'P': 1}})`, at most "
                     f"{args.large_sweeps} sweeps) | {tp:.1f} | {sol.sweeps} | policy {a0 + sol.lower:.9f}, "
                     f"optimum <= {a0 + sol.upper:.9f} (joint matrices: "
                     f"{'collapsed end components' if ch.joint is not None else 'too large, no collapse'}; "
                     f"optimistic upper bounds found inductive: {int(sol.info.get('optimistic_upper_bounds', 0))}) | "
                     f"{sol.status.value} |")
        print(lines[-1], flush=True)
        write(False)
        try:
            build, check, sv = storm_pmax(big)
            lines += ["", f"Storm on the same product: export + build {build:.1f} s, check {check:.1f} s, value "
                          f"{sv:.9f}; ratio ours / Storm's check {tp / check:.1f}."]
        except Exception as exc:  # too large for the joint matrices
            lines += ["", f"Storm on the same product: not run ({type(exc).__name__}: {str(exc)[:120]})."]
        lines.append("")

    write(True)
    print(Path(args.out).read_text(encoding="utf-8"))


if __name__ == "__main__":
    main()
