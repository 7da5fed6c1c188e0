"""Factored-engine benchmark (issues #9 and #20): the DBN operator on every DBN shape and on IPPC domains, its
measured throughput against the machine's dense ``tensordot`` rate, and Storm on the models that fit it.

Every case runs in its own subprocess (peak memory = that process's ``ru_maxrss``; a case past ``--timeout`` is
killed and reported as "timeout after N s" with the steps it finished); every baseline (``tensordot`` rate,
Storm) is measured in the same run.  Only the public API is used (``compile_spec``, ``rddl_to_spec``,
``Planner``, ``TransitionOperator.apply_actions`` / ``chain`` / ``work_per_sweep``, ``solver.export``), so the
script runs unchanged on the old and the new contraction engine.  Writes ``benchmarks/results-factored.md``.

    .venv/bin/python benchmarks/bench_factored.py --timeout 150       # every case (~40 min on the old engine)
    .venv/bin/python benchmarks/bench_factored.py --only ring5 sysadmin1 --timeout 120
    .venv/bin/python benchmarks/bench_factored.py --case ring5        # one case in this process, JSON on stdout
    .venv/bin/python benchmarks/bench_factored.py --case storm-m0:sysadmin1   # Storm's M_0 of one case, JSON

Cases (``--list`` prints them):

- ``dbn5-joint``, ``dbn5-operator``, ``dbn6-operator`` (issue #9): the chain-shaped DBN family below, 1e5 / 1e6
  states; ``dbn5-joint`` forces the joint CSR matrices.  ``capture-to-factored``: capture 11x11 (1.39e6 states)
  written as a plain DBN (``CaptureSpec.to_factored``), T=1..4.
- ``ring5`` (1e5 states, T=1..2), ``ring6`` (1e6, T=1..4): the same family with parents on a cycle (``X_{n-1}``
  depends on ``X_0``; ``neighbour_dbn_spec(n, ring=True)``).
- ``grid2x3`` (7 values, 117,649 states), ``grid3x3`` (4 values, 262,144 states), T=1..2: variables on a 2-D
  torus, each depending on itself and its (distinct) grid neighbours (``grid_dbn_spec``).
- IPPC instances through ``solver.model.importers.rddl`` (``rddlrepository``; gamma 0.9, modes by object, the
  importer's defaults): ``sysadmin1`` (SysAdmin 2011 inst. 1, 1,024 states, M_0 + T=1..4), ``sysadmin3`` (inst.
  3, 20 computers, 1,048,576 states, M_0 + T=1..2), ``gameoflife1`` / ``gameoflife4`` (Game of Life 2011 inst. 1,
  3x3, and inst. 4, 4x4 = 65,536 states, M_0 + T=1..4), and two more domains: ``wildfire1`` (Wildfire 2014
  inst. 1, 262,144 states, 19 actions: fire spreading on a 2-D grid of cells, M_0 + T=1..2) and ``academic1``
  (AcademicAdvising 2014 inst. 1, 1,048,576 states, 11 actions: course prerequisites, a DAG of parents, M_0 +
  T=1..2).  A model the default ``Limits`` refuse is compiled again with raised limits (the refusal is reported).
- ``capture-7x6``: a two-agent capture world of 62,400 states (39 free cells), option model + T=4 weighted
  solve against Storm's ``Cdiscount`` check of the same ``M_T`` at 1e-6 (``bench_scale.case_dp`` /
  ``case_storm``, reused: the child ``storm-mt:capture-7x6``).

Per case, up to three subprocesses (each builds the model: import + compile):

- ``op:NAME``, the operator measurement: the dense reference rate (``np.tensordot`` of an ``(n/d, d)`` by ``(d, d)``
  array, ``n`` the states, ``d`` = max(largest domain, 8); best time of repeats, measured before and after the
  operator, the faster kept; the rate at the largest domain itself too); ``apply_actions`` on a random vector
  (first call, with its planning, apart; then repeated for ``--op-budget`` s), throughput = ``work_per_sweep`` /
  best time; the same for the matrix-free ``DBNTransitions`` of the model's DBN when the model kept the joint
  matrices; a random policy's chain products (vector, 3 columns, transposed).  Apart from the query, so that its
  temporaries do not count in the query's peak memory.
- ``NAME``, the whole query: ``Planner.m0()`` then ``Planner.solve(T, (0.7, 0.3), tol=1e-6)`` for each T in turn
  (warm-started as the planner does; sub-policies and option models included); peak memory taken here; then each
  mode's sub-policy chain products (times only: no flop count of a chain is public).
- ``storm-m0:NAME``, for a model whose joint matrices have at most ``--storm-max-entries`` entries: ``M_0``
  exported (``solver.export.flat_mdp``), loaded into stormpy, ``R{"G"}max=? [ Cdiscount=gamma ]`` checked at
  precision 1e-6 (plain environment); its value is compared with attnplan's ``M_0`` value at x0.

The DBN family of issue #9: ``n`` variables of 10 values; variable ``i`` depends on itself and on its
neighbour ``i + 1`` (the last one on ``X_{n-2}``) in the current slice and moves to one of 3 next values
(``x_i - 1, x_i, x_i + 1`` mod 10) with probabilities drawn per (own value, neighbour value, action) from a seeded
Dirichlet;
2 actions; task reward ``x_0 / 9`` plus ``0.1`` for action ``b`` when ``x_1 >= 5``; sensing cost 1 per
variable; modes ``{X0, X1}`` and ``{X2, X3}``; ``gamma = 0.85``; ``x0 = 0``.  Weights (0.7, 0.3).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shlex
import statistics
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
RDDL_GAMMA = 0.9  # the IPPC instances are undiscounted (discount 1.0); the planner is discounted (bench_import's)
STORM_PRECISION = 1e-6
# A DBN model's joint entries are counted exactly (``nnz``: one contraction) when its cheap upper bound is above
# 5e7 but within this factor of it (Wildfire 1: bound 1.9e9, exact 3.2e7); above, the bound decides.
STORM_BOUND_SLACK = 100
GB = 1024 ** 3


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


def grid_dbn_spec(rows: int, cols: int, d: int, seed: int = 0) -> dict[str, Any]:
    """A random DBN with ``rows * cols`` variables of ``d`` values on a torus (``d^(rows*cols)`` states).

    Variable ``(r, c)`` (``X_{r*cols+c}``) depends on itself and its distinct neighbours ``(r +- 1, c)``,
    ``(r, c +- 1)`` (mod the torus), and moves to one of ``x - 1, x, x + 1`` (mod ``d``) with probabilities drawn
    per (parent values, action) from a seeded Dirichlet.  Otherwise as ``neighbour_dbn_spec``: 2 actions, reward
    ``x_0 / (d - 1)`` plus 0.1 for ``b`` when ``x_1 >= d / 2``, sensing cost 1 each, modes ``{X0, X1}`` and
    ``{X2, X3}``, gamma 0.85, ``x0 = 0``.
    """
    rng = np.random.default_rng(seed)
    n = rows * cols
    names = [f"X{i}" for i in range(n)]
    trans: dict[str, Any] = {}
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            nb = [((r + dr) % rows) * cols + (c + dc) % cols for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
            parents = [i] + sorted(set(nb) - {i})
            k = len(parents)
            cpt = {}
            for act in ("a", "b"):
                probs = rng.dirichlet(np.ones(3), size=(d,) * k)  # (parent values..., 3)
                t = np.zeros((d,) * k + (d,))
                own = np.arange(d).reshape((d,) + (1,) * (k - 1))
                idx = np.indices((d,) * k)
                for j, step in enumerate((-1, 0, 1)):
                    t[tuple(idx) + (np.broadcast_to((own + step) % d, (d,) * k),)] += probs[..., j]
                cpt[act] = t
            trans[names[i]] = {"parents": [names[p] for p in parents], "cpt": cpt}
    bonus = np.where(np.arange(d) >= d / 2, 0.1, 0.0)
    return {
        "kind": "factored", "name": f"grid-dbn-{rows}x{cols}-d{d}", "gamma": 0.85,
        "variables": [{"name": v, "values": list(range(d))} for v in names],
        "actions": ["a", "b"], "transitions": trans,
        "objectives": {"task": {"terms": [{"vars": ["X0"], "table": np.arange(d) / (d - 1)},
                                          {"vars": ["X1"], "action": "b", "table": bonus}]}},
        "x0": [0] * n, "sensing_costs": [1.0] * n,
        "modes": [{"name": "f1", "attended": ["X0", "X1"]}, {"name": "f2", "attended": ["X2", "X3"]}],
    }


# name -> how to build it and which T to solve ("m0": M_0 is solved first and timed apart in every case)
CASES: dict[str, dict[str, Any]] = {
    "capture-to-factored": dict(kind="capture-factored", Ts=[1, 2, 3, 4]),
    "dbn5-joint": dict(kind="dbn", n=5, joint=True, Ts=[1, 2]),
    "dbn5-operator": dict(kind="dbn", n=5, Ts=[1, 2]),
    "dbn6-operator": dict(kind="dbn", n=6, Ts=[1, 2, 3, 4]),
    "ring5": dict(kind="ring", n=5, Ts=[1, 2]),
    "ring6": dict(kind="ring", n=6, Ts=[1, 2, 3, 4]),
    "grid2x3": dict(kind="grid", rows=2, cols=3, d=7, Ts=[1, 2]),
    "grid3x3": dict(kind="grid", rows=3, cols=3, d=4, Ts=[1, 2]),
    "sysadmin1": dict(kind="rddl", problem="SysAdmin_MDP_ippc2011", instance="1", Ts=[1, 2, 3, 4]),
    "sysadmin3": dict(kind="rddl", problem="SysAdmin_MDP_ippc2011", instance="3", Ts=[1, 2]),
    "gameoflife1": dict(kind="rddl", problem="GameOfLife_MDP_ippc2011", instance="1", Ts=[1, 2, 3, 4]),
    "gameoflife4": dict(kind="rddl", problem="GameOfLife_MDP_ippc2011", instance="4", Ts=[1, 2, 3, 4]),
    "wildfire1": dict(kind="rddl", problem="Wildfire_MDP_ippc2014", instance="1", Ts=[1, 2]),
    "academic1": dict(kind="rddl", problem="AcademicAdvising_MDP_ippc2014", instance="1", Ts=[1, 2]),
    "capture-7x6": dict(kind="capture-storm", Ts=[4]),
}
# A held-out-style two-agent capture world: 7x6 with 3 walls = 39 free cells, 39 * 40^2 = 62,400 states.
CAPTURE_7X6 = dict(rows=7, cols=6, walls=((2, 2), (3, 4), (5, 1)), robot=(0, 0), agents=((6, 5), (0, 5)),
                   penalty_cells=((3, 3),))
# What a model refused by the default Limits is compiled with instead (the refusal is reported).
RAISED_LIMITS = dict(max_work_per_sweep=10 ** 12, max_transitions=200_000_000, max_modes=64)


def _capture_spec() -> Any:
    from bench_core import GRIDS

    from solver.model.gridworld import CaptureSpec

    return CaptureSpec(name="capture-11x11", **GRIDS["capture-11x11"])


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _compile(spec: dict[str, Any], limits: Any = None) -> tuple[Any, dict[str, Any]]:
    """``compile_spec`` with the default ``Limits`` (or ``limits``); a refusal by the defaults is reported and
    the model compiled again with ``RAISED_LIMITS``."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.spec import Limits, compile_spec

    info: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        model = compile_spec(spec, limits=limits or Limits())
    except ModelTooLargeError as exc:
        info["refused_by_default_limits"] = f"{exc.field}: {exc.reason}"[:300]
        info["limits"] = dict(RAISED_LIMITS)
        model = compile_spec(spec, limits=Limits(**RAISED_LIMITS))
    info["compile_s"] = time.perf_counter() - t0
    return model, info


def build_model(name: str) -> tuple[Any, dict[str, Any]]:
    """The compiled model of a case and how it was built (import / compile times, limits)."""
    from dataclasses import replace

    from solver.model.spec import Limits
    from solver.model.transitions import JointTransitions

    c = CASES[name]
    kind = c["kind"]
    info: dict[str, Any] = {}
    if kind == "dbn":  # the issue #9 cases, as they were measured (joint matrices allowed up to 2e9 entries)
        model, info = _compile(neighbour_dbn_spec(c["n"]), Limits(max_transitions=2_000_000_000))
        if c.get("joint"):  # the path every factored model took before the DBN operator
            t0 = time.perf_counter()
            model = replace(model, transitions=JointTransitions(
                model.shape, model.transitions.joint(max_entries=2_000_000_000)))
            info["joint_build_s"] = time.perf_counter() - t0
    elif kind == "ring":
        model, info = _compile(neighbour_dbn_spec(c["n"], ring=True))
    elif kind == "grid":
        model, info = _compile(grid_dbn_spec(c["rows"], c["cols"], c["d"]))
    elif kind == "capture-factored":
        model, info = _compile(_capture_spec().to_factored())
    elif kind == "capture-storm":
        from solver.model.gridworld import CaptureSpec, build_capture

        t0 = time.perf_counter()
        model = build_capture(CaptureSpec(name=name, **CAPTURE_7X6))
        info["compile_s"] = time.perf_counter() - t0
    elif kind == "rddl":
        t0 = time.perf_counter()
        import pyRDDLGym.core.env  # noqa: F401  (the library itself, once per process: not the import's time)

        info["rddl_library_import_s"] = time.perf_counter() - t0
        from solver.model.importers.rddl import rddl_to_spec

        t0 = time.perf_counter()
        spec = rddl_to_spec({"kind": "rddl", "domain": c["problem"], "instance": c["instance"],
                             "gamma": RDDL_GAMMA})
        info["import_s"] = time.perf_counter() - t0
        model, more = _compile(spec)
        info.update(more)
    else:
        raise SystemExit(f"unknown case kind {kind!r}")
    return model, info


# ------------------------------------------------------------------------------------------ measurements
def _timed(fn: Any, budget: float, max_reps: int = 50) -> dict[str, Any]:
    """The first call (with whatever it plans or caches) timed alone, then repeats for ``budget`` seconds."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times: list[float] = []
    while sum(times) + first < budget and len(times) < max_reps:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"first_s": first, "reps": len(times), "s": statistics.median(times) if times else first,
            "min_s": min(times) if times else first}


def tensordot_rate(n: int, d: int, budget: float = 0.5) -> dict[str, Any]:
    """flop/s of ``np.tensordot`` of a random ``(n // d, d)`` array with a ``(d, d)`` one (2 flops a multiply-add)."""
    rng = np.random.default_rng(2)
    rows = max(1, n // d)
    X, M = rng.random((rows, d)), rng.random((d, d))
    t = _timed(lambda: np.tensordot(X, M, axes=(1, 0)), budget, max_reps=1000)
    flops = 2.0 * rows * d * d
    return {"n": n, "d": d, "flops": flops, "s": t["s"], "min_s": t["min_s"], "reps": t["reps"],
            "flops_per_s": flops / t["min_s"], "flops_per_s_median": flops / t["s"]}


def _operator_rate(tr: Any, V: np.ndarray, budget: float) -> dict[str, Any]:
    wps = float(tr.work_per_sweep)
    t = _timed(lambda: tr.apply_actions(V), budget)
    return {"operator": type(tr).__name__, "work_per_sweep": wps, "apply_first_s": t["first_s"],
            "apply_s": t["s"], "apply_min_s": t["min_s"], "apply_reps": t["reps"], "flops_per_s": wps / t["min_s"],
            "flops_per_s_median": wps / t["s"]}


def measure_operator(model: Any, budget: float, partial: Any) -> dict[str, Any]:
    """Throughput of the kept operator (and of the DBN operator when the joint matrices were kept) on random
    vectors, against the dense ``tensordot`` rate measured here and now."""
    from solver.model.dbn import DBN, DBNTransitions

    n = model.n_states
    dmax = max(model.transitions.shape)
    out: dict[str, Any] = {"tensordot": tensordot_rate(n, max(dmax, 8))}
    partial(op=out)
    if dmax != max(dmax, 8):
        out["tensordot_at_domain"] = tensordot_rate(n, dmax)
    rng = np.random.default_rng(1)
    V = rng.random(n)
    tr = model.transitions
    out["kept"] = _operator_rate(tr, V, budget)
    partial(op=out)
    structure = getattr(tr, "structure", None)
    if isinstance(structure, DBN):  # joint kept: the matrix-free operator of the same DBN, for the record
        out["dbn"] = _operator_rate(DBNTransitions(structure, model.terminal), V, budget)
        partial(op=out)
    if out["kept"]["apply_first_s"] <= 10 * budget:
        out["random_chain"] = _chain_times(model.chain(rng.integers(model.n_actions, size=n)), V, budget / 2)
    else:
        out["random_chain_skipped"] = f"apply_actions took {out['kept']['apply_first_s']:.0f} s"
    partial(op=out)
    # the reference again, after the operator (the machine is shared): the faster of the two counts
    again = tensordot_rate(n, out["tensordot"]["d"])
    out["tensordot_runs"] = [out["tensordot"]["flops_per_s"], again["flops_per_s"]]
    if again["flops_per_s"] > out["tensordot"]["flops_per_s"]:
        out["tensordot"] = again
    ref = out["tensordot"]["flops_per_s"]
    out["ratio"] = out["kept"]["flops_per_s"] / ref
    if "dbn" in out:
        out["dbn_ratio"] = out["dbn"]["flops_per_s"] / ref
    bound = getattr(tr, "joint_entries_bound", None)
    if tr.__class__.__name__ == "JointTransitions":
        out["joint_entries"], out["joint_entries_exact"] = int(tr.nnz), True
    elif callable(bound):
        out["joint_entries"], out["joint_entries_exact"] = int(bound()), False
        if STORM_BOUND_SLACK * 5e7 >= out["joint_entries"] > 5e7:  # a loose bound: count them (one sweep's work)
            t0 = time.perf_counter()
            out["joint_entries"], out["joint_entries_exact"] = int(tr.nnz), True
            out["joint_entries_count_s"] = time.perf_counter() - t0
    return out


def _query(model: Any, Ts: list[int], partial: Any) -> dict[str, Any]:
    """M_0, then the weighted solve for each T in turn (warm-started as the planner does)."""
    from solver.planner import Planner

    t0 = time.perf_counter()
    p = Planner(model)
    out: dict[str, Any] = {"values": {}, "objectives": {}, "status": {}, "bound": {}, "elapsed_after_T": {}}
    m0 = p.m0()
    out["m0_s"] = time.perf_counter() - t0
    out["m0_value"] = float(m0.objectives.get("G", math.nan))
    out["m0_status"] = m0.status.value
    partial(query=out)
    for T in Ts:
        r = p.solve(T, WEIGHTS, tol=TOL)
        out["values"][T] = float(r.objectives["weighted"])
        out["objectives"][T] = {k: float(r.objectives[k]) for k in ("G", "I", "K")}
        out["status"][T] = r.status.value
        out["bound"][T] = float(r.bound.value_error) if hasattr(r.bound, "value_error") else None
        out["elapsed_after_T"][T] = time.perf_counter() - t0
        partial(query=out)
    out["query_s"] = time.perf_counter() - t0
    out["solve_s"] = out["query_s"]  # the issue #9 key
    out["timings"] = {k: float(v) for k, v in p.timings.items()}
    out["_planner"] = p
    return out


def _chain_times(C: Any, V: np.ndarray, budget: float) -> dict[str, Any]:
    """A policy chain's products as the pipeline does them: ``P_pi V``, ``P_pi X`` on 3 columns (G, I, K at
    once), ``P_pi^T mu`` (occupancies); each first call (planning) apart."""
    X = np.repeat(V[:, None], 3, axis=1) * np.array([1.0, 0.5, 0.25])
    out: dict[str, Any] = {}
    for key, fn in (("vec", lambda: C @ V), ("block3", lambda: C @ X), ("transpose", lambda: C.T @ V)):
        t = _timed(fn, budget / 3, max_reps=10)
        out[key] = {"first_s": t["first_s"], "s": t["s"], "reps": t["reps"]}
    return out


def _subpolicy_chains(model: Any, planner: Any, budget: float) -> dict[str, Any]:
    """Each mode's sub-policy chain (the products ``M_T`` is built of): ``_chain_times`` with no repeats."""
    subs = planner.subpolicies()
    V = np.random.default_rng(3).random(model.n_states)
    per: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    for s in subs:
        if time.perf_counter() - t_all > budget:
            break
        per.append(_chain_times(model.chain(s.action_of_x), V, 0.0))
    med = {k: statistics.median([x[k]["s"] for x in per]) for k in ("vec", "block3", "transpose")} if per else {}
    return {"modes": len(subs), "measured": len(per), "per_mode": per, "median_s": med,
            "max_first_s": max(x[k]["first_s"] for x in per for k in x) if per else None}


def case(name: str, partial_path: Path | None = None, op_budget: float = 2.0) -> dict[str, Any]:
    """One subprocess's work: ``NAME`` (build + whole query), ``op:NAME`` (build + operator measurement, apart so
    that its temporaries do not count in the query's peak memory), ``storm-m0:NAME``, ``storm-mt:NAME``."""
    if name.startswith("storm-m0:"):
        return storm_m0(name.split(":", 1)[1])
    if name.startswith("storm-mt:"):
        return storm_mt(name.split(":", 1)[1])
    measure = name.startswith("op:")
    name = name.split(":", 1)[1] if measure else name
    c = CASES[name]
    state: dict[str, Any] = {"case": name}

    def partial(**kw: Any) -> None:  # what a timed-out case still reports
        state.update(kw)
        if partial_path is not None:
            partial_path.write_text(json.dumps(dict(state, peak_mb=_peak_mb(), at=time.time())))

    t0 = time.perf_counter()
    model, info = build_model(name)
    build = time.perf_counter() - t0 - info.get("rddl_library_import_s", 0.0)
    tr = model.transitions
    base = dict(case=name, states=model.n_states, actions=model.n_actions, modes=len(model.modes),
                variables=len(model.shape), transitions=type(tr).__name__, build_s=build, build=info, T=c["Ts"])
    partial(**base)
    if measure:
        op = measure_operator(model, op_budget, partial)
        return dict(base, case=f"op:{name}", op=op, peak_mb=_peak_mb())
    if c["kind"] == "capture-storm":  # bench_scale's measurement of ours on M_T, reused
        import bench_scale

        bench_scale.MODELS[name] = dict(spec=CAPTURE_7X6, transitions="auto")
        dp = bench_scale.case_dp(name, c["Ts"][-1])
        res = {"capture_dp": dp, "query_s": dp["e2e"] - dp["build"], "mt_s": dp["mt"],
               "m0_s": dp["m0"], "m0_value": None, "values": {c["Ts"][-1]: dp["value"]},
               "status": {c["Ts"][-1]: dp["status"]}, "elapsed_after_T": {}}
        peak = _peak_mb()
    else:
        res = _query(model, c["Ts"], partial)
        planner = res.pop("_planner")
        peak = _peak_mb()
        partial(query=res, subpolicy_chains="measuring")
        res["subpolicy_chains"] = _subpolicy_chains(model, planner, op_budget * 5)
    return dict(base, **res, work_per_sweep=float(tr.work_per_sweep), total_s=build + res["query_s"],
                peak_mb=peak, peak_mb_with_chains=_peak_mb())


# ------------------------------------------------------------------------------------------ Storm
def storm_m0(name: str) -> dict[str, Any]:
    """Storm's discounted value of ``M_0`` at x0: the model exported (``flat_mdp``), loaded, checked."""
    import stormpy
    from bench_scale import _storm_model

    from solver.export import flat_mdp

    model, info = build_model(name)
    t0 = time.perf_counter()
    fm = flat_mdp(model)
    fm["rewards"] = {"G": fm["rewards"]["G"]}
    export = time.perf_counter() - t0
    entries, s0, g = int(fm["P"].nnz), int(fm["s0"]), float(model.gamma)
    t0 = time.perf_counter()
    M = _storm_model(fm)
    load = time.perf_counter() - t0
    del fm, model
    env = stormpy.Environment()
    env.solver().min_max().precision = stormpy.Rational(repr(STORM_PRECISION))
    prop = stormpy.parse_properties(f'R{{"G"}}max=? [ Cdiscount={g!r} ]')[0]
    t0 = time.perf_counter()
    res = stormpy.model_checking(M, prop, environment=env)
    check = time.perf_counter() - t0
    return {"case": f"storm-m0:{name}", "entries": entries, "export_s": export, "load_s": load, "check_s": check,
            "value": float(res.get_value(s0)), "method": str(env.solver().min_max().method),
            "precision": STORM_PRECISION, "peak_mb": _peak_mb()}


def storm_mt(name: str) -> dict[str, Any]:
    """Storm's check of the same ``M_T`` (countdown MDP) at 1e-6: ``bench_scale.case_storm``, reused."""
    import bench_scale

    bench_scale.MODELS[name] = dict(spec=CAPTURE_7X6, transitions="auto")
    out = bench_scale.case_storm(name, CASES[name]["Ts"][-1])
    out["peak_mb"] = out.pop("peak_MB")
    return dict(out, case=f"storm-mt:{name}")


# ------------------------------------------------------------------------------------------ driver
def _limit_memory(limit_bytes: int) -> Any:
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
    return apply


def run_child(name: str, timeout: float, mem_gb: float, op_budget: float) -> dict[str, Any]:
    safe = name.replace(":", "-")
    partial = HERE / "out" / f"factored-{safe}.partial.json"
    partial.parent.mkdir(exist_ok=True)
    partial.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", name, "--partial", str(partial),
           "--op-budget", str(op_budget)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                           preexec_fn=_limit_memory(int(mem_gb * GB)))
    except subprocess.TimeoutExpired:
        done = json.loads(partial.read_text()) if partial.exists() else {}
        return {"case": name, "error": f"timeout after {timeout:.0f} s", "timeout": True, "partial": done}
    if p.returncode != 0:
        err = (p.stderr or p.stdout).strip().splitlines()
        done = json.loads(partial.read_text()) if partial.exists() else {}
        oom = any("MemoryError" in line or "bad_alloc" in line for line in err) or p.returncode in (-9, 137)
        return {"case": name, "error": ("out of memory: " if oom else "") + (err[-1][:300] if err else
                                                                            f"exit {p.returncode}"),
                "wall_s": time.perf_counter() - t0, "partial": done}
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


def commit() -> str:
    def last(*path: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h %cd",
                               "--date=format:%Y-%m-%d %H:%M", "--", *path],
                              capture_output=True, text=True, check=False).stdout.strip() or "?"

    out = f"{last()}; solver/ last changed at {last('solver')}"
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "solver"], capture_output=True,
                           text=True, check=False).stdout.strip()
    return out + (" (solver/ has uncommitted changes)" if dirty else "")


def _view(r: dict[str, Any]) -> dict[str, Any]:
    """A case's result, or what its partial file says it finished (a timed-out or failed case)."""
    if "error" not in r:
        return r
    p = r.get("partial", {})
    q = p.get("query", {})
    keep = ("states", "actions", "modes", "transitions", "build", "build_s", "op")
    return dict({k: p[k] for k in keep if k in p}, m0_s=q.get("m0_s"), m0_value=q.get("m0_value"),
                values=q.get("values", {}), status=q.get("status", {}), elapsed_after_T=q.get("elapsed_after_T", {}),
                peak_mb=p.get("peak_mb"), error=r["error"])


def _with_op(results: dict[str, dict[str, Any]], name: str) -> dict[str, Any]:
    """The query's view of a case with the operator measurement of its ``op:`` subprocess (or its error)."""
    r = dict(_view(results[name]))
    o = results.get(f"op:{name}")
    if o is not None:
        ov = _view(o)
        r["op"] = dict(ov.get("op") or {}, error=ov["error"]) if "error" in ov else ov.get("op", {})
        for k in ("states", "actions", "modes", "transitions"):
            r.setdefault(k, ov.get(k))
    return r


def _f(x: Any, fmt: str = ".2f", none: str = "–") -> str:
    return none if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _gf(x: Any) -> str:
    return _f(None if x is None else x / 1e9, ".3g")


def _unstable(runs: list[float] | None) -> str:
    """A warning when the two measurements of the reference rate differ by more than 2x (a loaded machine)."""
    if not runs or len(runs) < 2 or min(runs) <= 0 or max(runs) / min(runs) <= 2:
        return ""
    return f" (unstable: {' / '.join(_gf(x) for x in runs)})"


def _ok(c: bool) -> str:
    return "**met**" if c else "**not met**"


def write(results: dict[str, dict[str, Any]], elapsed: float, path: Path, command: str, load_before: str,
          storm_limit: float = 4e7, storm: bool = True, label: str = "") -> None:
    L = ["# Factored engine benchmark (issues #9 and #20)", ""] + ([f"**{label}**", ""] if label else []) + [
         f"Generated by `{command}` in {elapsed:.0f} s ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}), "
         f"tree at commit {commit()}.", "",
         f"**Machine:** {machine()}. Load average when the run started: {load_before}.", "",
         "Per case, separate subprocesses (each under `RLIMIT_AS`, each building the model): `op:NAME` measures "
         "the operator; `NAME` runs the whole query `Planner.m0()` then `Planner.solve(T, (0.7, 0.3), tol=1e-6)` "
         "for each T in turn (sub-policies and option models included), its peak = its `ru_maxrss` before the "
         "sub-policy chain timings; `storm-m0:NAME` runs Storm where the model fits. BLAS threads: "
         f"{os.environ.get('OPENBLAS_NUM_THREADS', 'inherited (not set)')}. The cases and the DBN families are "
         "described in the script's docstring.", "",
         "## Whole queries", "",
         "| case | states | actions | modes | operator kept | build s | M_0 s | elapsed after each T (query clock) | "
         "query s | peak MB | M_0 value | weighted value at x0 per T | status |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    names = [n for n in CASES if n in results]
    for name in names:
        r = _with_op(results, name)
        el = ", ".join(f"T={T}: {t:.1f}" for T, t in r.get("elapsed_after_T", {}).items())
        vals = ", ".join(f"T={T}: {v:.9f}" for T, v in r.get("values", {}).items())
        st = ", ".join(sorted(set(r.get("status", {}).values()))) if "error" not in r else \
            f"**{r['error']}**" + (f" ({st})" if (st := ", ".join(sorted(set(r.get("status", {}).values()))))
                                   else "")
        if name == "capture-7x6" and "capture_dp" in r:
            el = f"option model + T=4 solve {r['mt_s']:.2f}"
        build = r.get("build", {})
        bs = _f(r.get("build_s"))
        if build.get("import_s") is not None:
            bs += f" (import {build['import_s']:.2f})"
        if build.get("refused_by_default_limits"):
            bs += " ‡"
        L.append(f"| {name} | {_f(r.get('states'), ',')} | {_f(r.get('actions'), 'd')} | {_f(r.get('modes'), 'd')} | "
                 f"{r.get('transitions') or '–'} | {bs} | {_f(r.get('m0_s'))} | {el or '–'} | {_f(r.get('query_s'))} | "
                 f"{_f(r.get('peak_mb'), '.0f')} | {_f(r.get('m0_value'), '.6f')} | {vals or '–'} | {st} |")
    refused = [(n, _with_op(results, n).get("build", {}).get("refused_by_default_limits")) for n in names]
    for n, why in refused:
        if why:
            L.append(f"\n‡ {n}: refused by the default `Limits` ({why}); compiled with `Limits(**{RAISED_LIMITS})`.")
    L += ["", "## Operator throughput against the dense `tensordot` rate (same subprocess, same run)", "",
          "flop/s = the operator's `work_per_sweep` (its own flop count of one `apply_actions`) / the best time "
          "of `apply_actions` on a random vector (repeated for `--op-budget` s; the first call, with its planning, "
          "apart and used only when it is the only one; medians in the raw results). Dense reference, best time "
          "too (the machine is shared; measured before and after the operator, the faster kept): "
          "`np.tensordot` of a random `(n/d, d)` by `(d, d)` array, `n` the states, `d` = max(largest domain, 8) "
          "(the rate at the largest domain itself, when smaller, in brackets). When the model kept the joint CSR "
          "matrices, the matrix-free `DBNTransitions` of its DBN is measured too. Chain products: "
          "`model.chain(pi) @ V` for a random policy and for each mode's sub-policy (no flop count is public for "
          "them, so times only).", "",
          "| case | states | operator kept | flops/sweep | `apply_actions` ms, best (first) | GF/s | tensordot d | "
          "tensordot GF/s | ratio | DBN operator: flops/sweep, ms (first), GF/s, ratio | random-policy chain ms: "
          "vector / 3 columns / transposed | sub-policy chains ms (median over modes): vector / 3 columns / "
          "transposed |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        r = _with_op(results, name)
        op = r.get("op") or {}
        k = op.get("kept")
        if not k:
            L.append(f"| {name} | {_f(r.get('states'), ',')} | {r.get('transitions') or '–'} | | | | | | | | | "
                     f"measurement: {op.get('error', 'not run')} |")
            continue
        td = op["tensordot"]
        tdd = op.get("tensordot_at_domain")
        dbn = op.get("dbn")
        dbest = None if not dbn else dbn.get("apply_min_s", dbn["apply_s"])
        dcell = "–" if not dbn else (f"{dbn['work_per_sweep']:.3g}, {1e3 * dbest:.1f} "
                                     f"({1e3 * dbn['apply_first_s']:.1f}), {_gf(dbn['flops_per_s'])}, "
                                     f"{op['dbn_ratio']:.1%}")
        rc = op.get("random_chain")
        sc = r.get("subpolicy_chains") or {}
        scell = "–" if not sc.get("median_s") else (" / ".join(f"{1e3 * sc['median_s'][k]:.1f}" for k in (
            "vec", "block3", "transpose")) + f" ({sc['measured']} of {sc['modes']} modes; first calls up to "
                                                   f"{1e3 * sc['max_first_s']:.0f})")
        L.append(f"| {name} | {_f(r.get('states'), ',')} | {k['operator']} | {k['work_per_sweep']:.3g} | "
                 f"{1e3 * k.get('apply_min_s', k['apply_s']):.1f} ({1e3 * k['apply_first_s']:.1f}) | "
                 f"{_gf(k['flops_per_s'])} | {td['d']} | "
                 f"{_gf(td['flops_per_s'])}" + (f" [{_gf(tdd['flops_per_s'])} at d={tdd['d']}]" if tdd else "")
                 + _unstable(op.get("tensordot_runs"))
                 + f" | {op['ratio']:.1%} | {dcell} | "
                 + (" / ".join(f"{1e3 * rc[k]['s']:.1f}" for k in ("vec", "block3", "transpose") if k in rc)
                    if rc else "–") + f" | {scell} |")
    # ---- Storm
    L += ["", "## Storm on the models that fit it (same run)", "",
          f"`M_0` exported by `solver.export.flat_mdp`, loaded into stormpy (bench_scale's chunked builder), "
          f"`R{{\"G\"}}max=? [ Cdiscount=gamma ]` at precision {STORM_PRECISION:g} (plain environment). Run for "
          "a model whose joint matrices have at most the `--storm-max-entries` entries (exact for a model that "
          "kept them, else `joint_entries_bound()`).", "",
          "| case | joint entries | Storm export + load s | Storm check s | Storm peak MB | Storm value at x0 | "
          "attnplan M_0 s | attnplan M_0 value | abs diff |", "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        s = results.get(f"storm-m0:{name}")
        r = _with_op(results, name)
        ent = (r.get("op") or {}).get("joint_entries")
        if s is None:
            if ent is not None and name not in ("dbn5-joint", "capture-7x6"):
                why = "not run: above the entry limit" if ent > storm_limit else "not run (`--no-storm`)"
                L.append(f"| {name} | {ent:,} | {why} | | | | {_f(r.get('m0_s'))} | "
                         f"{_f(r.get('m0_value'), '.9f')} | |")
            continue
        if "error" in s:
            L.append(f"| {name} | {_f(ent, ',')} | {s['error']} | | | | {_f(r.get('m0_s'))} | "
                     f"{_f(r.get('m0_value'), '.9f')} | |")
            continue
        diff = abs(s["value"] - r["m0_value"]) if r.get("m0_value") is not None else None
        L.append(f"| {name} | {s['entries']:,} | {s['export_s'] + s['load_s']:.2f} | {s['check_s']:.2f} | "
                 f"{s['peak_mb']:.0f} | {s['value']:.9f} | {_f(r.get('m0_s'))} | {_f(r.get('m0_value'), '.9f')} | "
                 f"{_f(diff, '.1e')} |")
    cap, smt = results.get("capture-7x6"), results.get("storm-mt:capture-7x6")
    if cap is not None:
        L += ["", "Capture world 7x6 (62,400 states, two agents), T = 4, weights (0.7, 0.3): ours = option model + "
              "weighted solve (`bench_scale.case_dp`, cold start); Storm = `bench_scale.case_storm` on the countdown "
              "MDP of the same `M_T` at 1e-6 (sound and plain environments).", ""]
        if "error" in cap or smt is None or "error" in smt:
            L.append(f"- not compared: ours {cap.get('error', 'ok')}, Storm "
                     f"{(smt or {}).get('error', 'not run' if smt is None else 'ok')}.")
        else:
            dp = cap["capture_dp"]
            L.append(f"- ours: option model {dp['option_model']:.2f} s + solve {dp['solve']:.2f} s = "
                     f"{dp['mt']:.2f} s (build {dp['build']:.2f} s, sub-policies {dp['subpolicies']:.2f} s, M_0 "
                     f"{dp['m0']:.2f} s apart); value {dp['value']:.9f}, operator {dp['transitions']}.")
            L.append(f"- Storm: countdown MDP {smt['entries']:,} entries, construction {smt['construct']:.2f} s; "
                     f"check sound {smt['check_sound']:.2f} s (value {smt['value_sound']:.9f}), plain "
                     f"{smt['check_plain']:.2f} s (value {smt['value_plain']:.9f}).")
    # ---- targets
    L += ["", "## Issue #20 targets", ""]

    def q(name: str) -> dict[str, Any]:
        return _with_op(results, name) if name in results else {"error": "not run"}

    def timed_target(label: str, name: str, secs: float, mb: float | None) -> None:
        r = q(name)
        if name not in results:
            L.append(f"- {label}: not run in this run.")
        elif "error" in r:
            got = ", ".join(f"T={T} after {t:.0f} s" for T, t in r.get("elapsed_after_T", {}).items())
            m0 = f"M_0 after {r['m0_s']:.0f} s" if r.get("m0_s") is not None else "M_0 not finished"
            L.append(f"- {label}: **not met**: {r['error']} ({m0}" + (f", {got}" if got else "") + ").")
        else:
            line = f"- {label}: query {r['query_s']:.2f} s (target < {secs:g} s: {_ok(r['query_s'] < secs)})"
            if mb is not None:
                line += f", peak {r['peak_mb']:.0f} MB (target < {mb:g} MB: {_ok(r['peak_mb'] < mb)})"
            L.append(line + f"; build {r['build_s']:.2f} s apart.")

    timed_target("Ring DBN 1e5 states (5 x 10), T=1..2, < 5 s, < 1 GB", "ring5", 5, 1024)
    timed_target("Ring DBN 1e6 states (6 x 10), T=1..4, < 60 s, < 4 GB", "ring6", 60, 4096)
    timed_target("SysAdmin instance 1, M_0 + T=1..4 (sub-policies included), < 2 s", "sysadmin1", 2, None)
    timed_target("GameOfLife instance 4, M_0 + T=1..4, < 60 s, < 2 GB", "gameoflife4", 60, 2048)
    timed_target("SysAdmin instance 3 (1,048,576 states), M_0 + T=1..2, < 300 s, < 8 GB", "sysadmin3", 300, 8192)
    big = [n for n in names if (q(n).get("states") or 0) >= 100_000 and n != "dbn5-joint"]
    rows = []
    for n in big:
        op = q(n).get("op") or {}
        if "ratio" in op:
            rows.append((n, op["ratio"], op["kept"]["flops_per_s"], op["tensordot"]["flops_per_s"],
                         op["kept"]["operator"]))
    missing = [n for n in big if n not in {x[0] for x in rows}]
    allok = bool(rows) and not missing and all(x[1] >= 0.25 for x in rows)
    if not big:
        L.append("- Operator throughput >= 25% of the `tensordot` rate: no case of 1e5 states or more in this run.")
    else:
        L.append(f"- Operator throughput >= 25% of the same run's `tensordot` rate on every case of 1e5 states or "
                 f"more ({len(big)} cases; `dbn5-joint`, the forced joint path, left out): {_ok(allok)}: "
                 + "; ".join(f"{n} {x:.1%} ({_gf(a)} of {_gf(b)} GF/s, {o})" for n, x, a, b, o in rows)
                 + (f"; not measured: {', '.join(missing)}" if missing else "") + ".")
    if cap is not None and smt is not None and "error" not in cap and "error" not in smt:
        ratio = smt["check"] / cap["mt_s"]
        L.append(f"- Capture world ~60k states (62,400, two agents), option model + T=4 solve >= 10x faster than "
                 f"Storm's check of the same M_T at 1e-6: {cap['mt_s']:.2f} s vs {smt['check']:.2f} s (sound; plain "
                 f"{smt['check_plain']:.2f} s) = {ratio:.1f}x ({_ok(ratio >= 10)}; against the plain check "
                 f"{smt['check_plain'] / cap['mt_s']:.1f}x); values {cap['capture_dp']['value']:.9f} vs "
                 f"{smt['value']:.9f}.")
    elif "capture-7x6" in results:
        L.append(f"- Capture world ~60k states vs Storm: **not met**: ours {cap.get('error', 'ok') if cap else '-'}, "
                 f"Storm {(smt or {}).get('error', 'not run')}.")
    storm_rows = [(n, results[f"storm-m0:{n}"], q(n)) for n in names if f"storm-m0:{n}" in results]
    agree = [abs(s["value"] - r["m0_value"]) / max(1.0, abs(s["value"])) for n, s, r in storm_rows
             if "error" not in s and r.get("m0_value") is not None]
    if agree:
        L.append(f"- M_0 values against Storm (precision {STORM_PRECISION:g}): largest relative difference "
                 f"{max(agree):.1e} over {len(agree)} models.")
    # ---- the issue #9 targets, as before
    L += ["", "## Issue #9 targets (kept)", ""]
    j, o = results.get("dbn5-joint", {}), results.get("dbn5-operator", {})
    if "total_s" in j and "total_s" in o:
        ratio = j["total_s"] / o["total_s"]
        L.append(f"- 1e5-state DBN, T=1..2: operator {o['total_s']:.2f} s vs joint path {j['total_s']:.2f} s = "
                 f"{ratio:.1f}x faster (target >= 10x: {_ok(ratio >= 10)}); peak {o['peak_mb']:.0f} MB "
                 f"(target < 1024 MB: {_ok(o['peak_mb'] < 1024)}); joint path peak {j['peak_mb']:.0f} MB; "
                 f"values agree to {_agree(o, j):.1e} relative.")
    elif j or o:
        L.append(f"- 1e5-state DBN: a case failed ({j.get('error') or o.get('error')}).")
    s6 = results.get("dbn6-operator")
    if s6 is not None and "total_s" in s6:
        L.append(f"- 1e6-state DBN, T=1..4 weighted solve: {s6['total_s']:.1f} s (target < 120 s: "
                 f"{_ok(s6['total_s'] < 120)}), peak {s6['peak_mb']:.0f} MB (target < 4096 MB: "
                 f"{_ok(s6['peak_mb'] < 4096)}).")
    elif s6 is not None:
        L.append(f"- 1e6-state DBN, T=1..4 weighted solve: **not met**: {s6.get('error')}.")
    cf = results.get("capture-to-factored")
    if cf is not None and "total_s" in cf:
        L.append(f"- Capture 11x11 (1.39e6 states), T=1..4: `to_factored()` through the DBN operator "
                 f"{cf['total_s']:.1f} s, peak {cf['peak_mb']:.0f} MB (the capture-specific operator it was "
                 "measured against is retired: `build_capture` compiles this same DBN).")
    elif cf is not None:
        L.append(f"- Capture 11x11: the case failed ({cf.get('error')}).")
    L += ["", f"Load average when the run ended: {' / '.join(f'{x:.1f}' for x in os.getloadavg())}.", "",
          "## Raw results", "", "```json", json.dumps(results, indent=1, sort_keys=True, default=str), "```", ""]
    path.write_text("\n".join(L))


def _agree(a: dict[str, Any], b: dict[str, Any]) -> float:
    return max(abs(a["values"][T] - b["values"][T]) / max(1.0, abs(b["values"][T])) for T in b["values"])


def storm_fits(op_result: dict[str, Any], limit: float) -> bool:
    """Whether Storm's M_0 is run for a case, from its operator measurement (also when our own query timed out:
    Storm's time is still news)."""
    ent = (_view(op_result).get("op") or {}).get("joint_entries")
    return ent is not None and ent <= limit


def main() -> None:
    names = list(CASES) + [f"op:{n}" for n in CASES] + \
        [f"storm-m0:{n}" for n in CASES if n not in ("dbn5-joint", "capture-7x6")] + ["storm-mt:capture-7x6"]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=names, metavar="NAME", help="run one case in this process, print its JSON")
    ap.add_argument("--only", nargs="*", choices=list(CASES), metavar="NAME", help="cases to run (default: all)")
    ap.add_argument("--list", action="store_true", help="print the case names")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per case subprocess (default 600)")
    ap.add_argument("--mem-gb", type=float, default=12.0, help="address-space limit per case subprocess")
    ap.add_argument("--op-budget", type=float, default=2.0, help="seconds of repeated products per measurement")
    ap.add_argument("--storm-max-entries", type=float, default=4e7, help="run Storm's M_0 up to this many entries")
    ap.add_argument("--no-storm", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE / "results-factored.md")
    ap.add_argument("--blas-threads", type=int, default=0,
                    help="set OPENBLAS/OMP/MKL_NUM_THREADS for every case subprocess (default: inherit); on a loaded "
                         "machine 1 keeps the operator and the tensordot reference like for like and stable")
    ap.add_argument("--label", default="", help="a line put under the title (e.g. which engine this run measures)")
    ap.add_argument("--partial", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.list:
        print("\n".join(names))
        return
    if args.case:
        print(json.dumps(case(args.case, args.partial, args.op_budget), default=str))
        return
    if args.blas_threads > 0:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(args.blas_threads)  # inherited by the case subprocesses
    command = shlex.join([".venv/bin/python", "benchmarks/bench_factored.py"] + sys.argv[1:])
    load_before = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    t0 = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}

    def run(name: str) -> dict[str, Any]:
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        r = run_child(name, args.timeout, args.mem_gb, args.op_budget)
        if "error" in r:
            print(f"    {r['error']}", flush=True)
        else:
            got = {k: r[k] for k in ("query_s", "check_s", "check", "peak_mb") if isinstance(r.get(k), float)}
            if "op" in r:
                got["GF/s"] = r["op"]["kept"]["flops_per_s"] / 1e9
                got["ratio"] = r["op"]["ratio"]
            print("    " + ", ".join(f"{k} {v:.3g}" for k, v in got.items()), flush=True)
        return r

    for name in args.only or list(CASES):
        results[f"op:{name}"] = run(f"op:{name}")
        results[name] = run(name)
        if args.no_storm:
            continue
        if name == "capture-7x6":
            results["storm-mt:capture-7x6"] = run("storm-mt:capture-7x6")
        elif name != "dbn5-joint" and storm_fits(results[f"op:{name}"], args.storm_max_entries):
            results[f"storm-m0:{name}"] = run(f"storm-m0:{name}")
    write(results, time.perf_counter() - t0, args.out, command, load_before, args.storm_max_entries,
          not args.no_storm, args.label)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
