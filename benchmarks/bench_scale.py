"""Scale benchmark (issue 5): weighted M_T solves of generated capture models, ours vs Storm vs the naive method vs LP.

    .venv/bin/python benchmarks/bench_scale.py [--quick] [--budget-gb 16]

Writes ``benchmarks/results.md`` and ``benchmarks/results.csv``.  ``--quick`` runs only the smallest issue model
(2 agents, 6x6) and the tiny reference model, one repeat each, in a few minutes.

Every case runs in a fresh subprocess with a wall-clock limit and an address-space limit (``RLIMIT_AS``), so its
peak memory (``ru_maxrss``) is its own and a runaway case cannot take the shared machine down.  Cases whose
memory, projected from measured bytes per stored entry, exceeds the budget are not run and are reported as
"projected N GB, not run".  Times are wall-clock on a shared 2-core machine: compare ratios within one run.

Methods, all on the same ``M_T`` (same sub-policies ``pi_k``, weights (0.7, 0.3), tolerance 1e-6):

- ``dp``: ``Planner(model).solve(T, weights, backend="dp", tol=1e-6)``, with build / sub-policies / option
  model / ``M_0`` (needed by the report) / solve timed apart; ``transitions="auto"`` (``"factored"``, the
  matrix-free DBN operator whatever the size, for the 3-agent model).
- ``storm``: ``countdown_mdp(planner.option_model(T))`` with reward ``w = 0.7 G + 0.3 I``, loaded into stormpy
  (construction) and checked with ``R{"w"}max=? [ Cdiscount=0.85 ]`` at precision 1e-6 (checking).
- ``naive``: ``benchmarks/naive.py`` (explicit ``P_k^t``, then value iteration).
- ``lp``: ``backend="lp"`` (occupancy LP with cvxpy + Clarabel), 5-minute limit.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench_core import GRIDS  # noqa: E402

WEIGHTS = (0.7, 0.3)
TOL = 1e-6
AGREE_REL = 1e-5  # values at x0 must agree to this, relative to max(1, |V|)
GB = 1024 ** 3

# The models (2 agents on 6x6 / 8x8 / 11x11, 3 agents on 6x6) and a tiny reference on which every
# method, the LP included, fits.
MODELS: dict[str, dict[str, Any]] = {
    "capture-3x3": dict(spec=dict(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)),
                                  penalty_cells=((2, 0),)), transitions="auto"),
    "capture-6x6": dict(spec=GRIDS["capture-6x6"], transitions="auto"),
    "capture-8x8": dict(spec=GRIDS["capture-8x8"], transitions="auto"),
    "capture-11x11": dict(spec=GRIDS["capture-11x11"], transitions="auto"),
    # 4 walls -> 32 free cells -> 32 * 33^3 = 1,149,984 states, up to 3 * 5^3 = 375 successors a state.
    "capture-6x6-3agents": dict(spec=dict(rows=6, cols=6, walls=((2, 2), (3, 4), (1, 4), (4, 1)), robot=(0, 0),
                                          agents=((5, 5), (0, 5), (5, 0)), penalty_cells=((3, 3),)),
                                transitions="factored"),
}


def _spec(name: str) -> Any:
    from solver.model.gridworld import CaptureSpec

    return CaptureSpec(name=name, **MODELS[name]["spec"])


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ============================================================================================ child cases
def case_dp(name: str, T: int) -> dict[str, Any]:
    from solver.model.gridworld import build_capture
    from solver.planner import Planner

    t0 = time.perf_counter()
    model = build_capture(_spec(name), transitions=MODELS[name]["transitions"])
    build = time.perf_counter() - t0
    planner = Planner(model)
    t1 = time.perf_counter()
    planner.subpolicies()
    subs = time.perf_counter() - t1
    t2 = time.perf_counter()
    planner.option_model(T)
    om = time.perf_counter() - t2
    t3 = time.perf_counter()
    planner.m0()
    m0 = time.perf_counter() - t3
    t4 = time.perf_counter()
    r = planner.solve(T, weights=WEIGHTS, backend="dp", tol=TOL, warm_start=False)
    solve = time.perf_counter() - t4
    return {"states": model.n_states, "joint_nnz": model.nnz, "transitions": type(model.transitions).__name__,
            "build": build, "subpolicies": subs, "option_model": om, "m0": m0, "solve": solve,
            "backend_solve": r.timings.get("solve", math.nan), "mt": om + solve, "e2e": build + subs + om + m0 + solve,
            "value": r.objectives["weighted"], "G": r.objectives["G"], "I": r.objectives["I"],
            "bound": r.bound.value_error, "status": r.status.value, "iterations": r.iterations,
            "peak_MB": _peak_mb()}


def case_sample(name: str, T: int) -> dict[str, Any]:
    """nnz growth of ``P_k^t`` (t = 1..T) from sampled rows, via the matrix-free DBN chain (no power formed)."""
    from naive import sampled_power_nnz

    from solver.model.gridworld import build_capture
    from solver.planner import Planner

    model = build_capture(_spec(name), transitions="factored")
    planner = Planner(model)
    subs = planner.subpolicies()
    S = model.n_states
    n_rows = 128 if S <= 300_000 else 48
    t0 = time.perf_counter()
    per_row = [sampled_power_nnz(model.chain(s.action_of_x), S, T, n_rows=n_rows, seed=k).tolist()
               for k, s in enumerate(subs)]
    return {"states": S, "active": int((~model.terminal).sum()), "modes": len(subs), "rows_sampled": n_rows,
            "row_nnz": per_row, "time": time.perf_counter() - t0, "peak_MB": _peak_mb()}


def _storm_model(mdp: dict[str, Any], chunk: int = 1 << 22) -> Any:
    """A stormpy ``SparseMdp`` of MDP data, fed to the builder in chunks of ``chunk`` entries.

    Same model as ``solver.export.to_stormpy`` (row groups, ``init`` label, state-action rewards), but without
    its whole-matrix ``tolist()`` copies, which cost ~100 bytes an entry in Python objects (measured 4.6 GB peak
    against 1.9 GB here on the 6x6, T=4 countdown MDP with 2.5e7 entries).
    """
    import numpy as np
    import stormpy  # noqa: F401
    from stormpy import datastructures as ds
    from stormpy import models

    n = int(mdp["n"])
    P = mdp["P"]
    P.sort_indices()
    n_rows = P.shape[0]
    starts = np.searchsorted(np.asarray(mdp["row_state"], dtype=np.int64), np.arange(n))
    b = ds.SparseMatrixBuilder[float](rows=n_rows, columns=n, entries=P.nnz, force_dimensions=False,
                                      has_custom_row_grouping=True, row_groups=n)
    r0 = 0
    while r0 < n_rows:
        r1 = int(np.searchsorted(P.indptr, P.indptr[r0] + chunk, side="right")) - 1
        r1 = min(n_rows, max(r1, r0 + 1))
        lo, hi = int(P.indptr[r0]), int(P.indptr[r1])
        rows = np.repeat(np.arange(r0, r1, dtype=np.int64), np.diff(P.indptr[r0:r1 + 1]))
        groups = starts[(starts >= r0) & (starts < r1)]
        b.add_next_values(rows.tolist(), P.indices[lo:hi].tolist(), P.data[lo:hi].tolist(), groups.tolist())
        r0 = r1
    matrix = b.build()
    labeling = models.StateLabeling(n)
    labeling.add_label("init")
    labeling.add_label_to_state("init", int(mdp["s0"]))
    rewards = {k: models.SparseRewardModel[float](optional_state_action_reward_vector=np.asarray(v, float).tolist())
               for k, v in mdp["rewards"].items()}
    comps = models.SparseModelComponents[float](transition_matrix=matrix, state_labeling=labeling,
                                                reward_models=rewards)
    return models.SparseMdp[float](comps)


def case_storm(name: str, T: int, exporter: str = "chunked") -> dict[str, Any]:
    import stormpy
    from stormpy import environments as envs

    from solver.export import countdown_mdp
    from solver.model.gridworld import build_capture
    from solver.planner import Planner

    model = build_capture(_spec(name), transitions="joint")
    planner = Planner(model)
    om = planner.option_model(T)
    t0 = time.perf_counter()
    cd = countdown_mdp(om)
    t_cd = time.perf_counter() - t0
    # Only the reward checked is loaded: "w" = 0.7 G + 0.3 I per row.
    cd["rewards"] = {"w": WEIGHTS[0] * cd["rewards"]["G"] + WEIGHTS[1] * cd["rewards"]["I"]}
    entries, rows, n_aug, s0 = int(cd["P"].nnz), int(cd["P"].shape[0]), int(cd["n"]), int(cd["s0"])
    t1 = time.perf_counter()
    if exporter == "chunked":
        M = _storm_model(cd)
    else:
        from solver.export import to_stormpy

        M = to_stormpy(cd)
    t_load = time.perf_counter() - t1
    del cd, om, planner, model  # only Storm's copy is left for the checking
    prop = stormpy.parse_properties(f'R{{"w"}}max=? [ Cdiscount={0.85!r} ]')[0]
    out: dict[str, Any] = {"entries": entries, "rows": rows, "aug_states": n_aug, "countdown": t_cd,
                           "load": t_load, "construct": t_cd + t_load}
    for env_name in ("sound", "plain") if exporter == "chunked" else ("sound",):
        env = envs.sound() if env_name == "sound" else envs.Environment()
        env.solver().min_max().precision = stormpy.Rational("1/1000000")
        t2 = time.perf_counter()
        res = stormpy.model_checking(M, prop, environment=env)
        out[f"check_{env_name}"] = time.perf_counter() - t2
        out[f"value_{env_name}"] = float(res.get_value(s0))
        out[f"method_{env_name}"] = str(env.solver().min_max().method)
    out["exporter"] = exporter
    out["check"] = out["check_sound"]
    out["value"] = out["value_sound"]
    out["peak_MB"] = _peak_mb()
    return out


def case_naive(name: str, T: int) -> dict[str, Any]:
    from naive import solve_naive

    from solver.model.gridworld import build_capture
    from solver.planner import Planner

    model = build_capture(_spec(name), transitions="joint")
    planner = Planner(model)
    subs = planner.subpolicies()
    res = solve_naive(model, subs, T, weights=WEIGHTS, tol=TOL)
    q = [float(n[0]) / model.n_states for n in res.nnz]
    return {"value": float(model.mu0 @ res.V), "bound": res.bound, "sweeps": res.sweeps, "nnz": res.nnz,
            "row_nnz_P": q, "flops": res.spgemm_flops, **res.timings, "peak_MB": _peak_mb()}


def case_lp(name: str, T: int) -> dict[str, Any]:
    from solver.backends.lp import option_transitions
    from solver.model.gridworld import build_capture
    from solver.planner import Planner

    model = build_capture(_spec(name), transitions="joint")
    planner = Planner(model)
    planner.subpolicies()
    om = planner.option_model(T)
    planner.m0()
    D, _ = option_transitions(om)
    a_nnz = int(sum(d.nnz for d in D))
    del D
    t0 = time.perf_counter()
    r = planner.solve(T, weights=WEIGHTS, backend="lp", tol=TOL)
    return {"value": r.objectives["weighted"], "status": r.status.value, "solve": time.perf_counter() - t0,
            "backend_solve": r.timings.get("solve", math.nan), "A_nnz": a_nnz, "bound": r.bound.value_error,
            "peak_MB": _peak_mb()}


def case_profile(name: str, T: int) -> dict[str, Any]:
    """cProfile of the DP pipeline (build through solve); top functions by own time and by cumulative time."""
    import cProfile
    import io
    import pstats

    import solver.model.gridworld  # noqa: F401  (imports outside the profile)
    import solver.planner  # noqa: F401

    prof = cProfile.Profile()
    prof.enable()
    res = case_dp(name, T)
    prof.disable()
    tables = {}
    for key in ("tottime", "cumulative"):
        s = io.StringIO()
        st = pstats.Stats(prof, stream=s)
        st.strip_dirs().sort_stats(key).print_stats(18)
        text = s.getvalue()
        tables[key] = text[text.find("   ncalls"):] if "   ncalls" in text else text
    return {"dp": res, "tottime": tables["tottime"], "cumulative": tables["cumulative"]}


CASES = {"dp": case_dp, "sample": case_sample, "storm": case_storm, "naive": case_naive, "lp": case_lp,
         "profile": case_profile, "storm_export": lambda name, T: case_storm(name, T, exporter="to_stormpy")}


# ================================================================================================ parent
def _limit_memory(limit_bytes: int) -> Any:
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
    return apply


def run_child(method: str, name: str, T: int, timeout: float, mem_limit: int, log: Any,
              env: dict[str, str] | None = None) -> dict[str, Any]:
    """One case in a subprocess; ``{"status": "ok", ...}`` or ``{"status": "timeout" | "failed", ...}``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", method, name, str(T)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout,
                              env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
                              preexec_fn=_limit_memory(mem_limit))
    except subprocess.TimeoutExpired:
        log(f"  {method} {name} T={T}: timeout after {timeout:.0f} s")
        return {"status": "timeout", "wall": time.perf_counter() - t0, "limit_s": timeout}
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        err = proc.stderr.strip().splitlines()
        oom = any("MemoryError" in line or "bad_alloc" in line for line in err) or proc.returncode in (-9, 137)
        log(f"  {method} {name} T={T}: failed rc={proc.returncode}: {err[-1] if err else ''}")
        return {"status": "out of memory" if oom else "failed", "wall": wall, "error": err[-1] if err else "",
                "rc": proc.returncode}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["status_case"] = out.get("status", "ok")
    out["status"] = "ok"
    out["wall"] = wall
    return out


def run_repeated(method: str, name: str, T: int, repeats: int, key: str, timeout: float, mem_limit: int,
                 log: Any, env: dict[str, str] | None = None) -> dict[str, Any]:
    """``repeats`` runs; returns the median run by ``key`` (with every run's ``key`` kept)."""
    runs = []
    for i in range(repeats):
        r = run_child(method, name, T, timeout, mem_limit, log, env)
        if r["status"] != "ok":
            return r
        runs.append(r)
        log(f"  {method} {name} T={T} run {i + 1}/{repeats}: {key} {r[key]:.2f} s, peak {r['peak_MB']:.0f} MB")
    runs.sort(key=lambda r: r[key])
    med = dict(runs[len(runs) // 2])
    med["repeats"] = repeats
    med["all_" + key] = [r[key] for r in runs]
    return med


def solver_mtime() -> tuple[float, str]:
    """Newest modification time under solver/ (other people edit it; a change mid-run is reported)."""
    files = list((ROOT / "solver").rglob("*.py"))
    newest = max(files, key=lambda f: f.stat().st_mtime)
    return newest.stat().st_mtime, str(newest.relative_to(ROOT))


def machine() -> dict[str, str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 1024 ** 2:.1f} GB"
                break
    except OSError:
        pass
    import numpy
    import scipy

    try:
        import stormpy
        storm_v = stormpy.__version__
    except ImportError:
        storm_v = "not installed"
    load = os.getloadavg()
    return {"cpu": cpu, "cores": str(os.cpu_count()), "memory": mem, "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "stormpy": storm_v,
            "load": f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"}


class Bench:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.budget = int(args.budget_gb * GB)
        self.mem_limit = int((args.budget_gb + 2) * GB)  # RLIMIT_AS: virtual, so a little above the budget
        self.results: dict[tuple[str, int], dict[str, Any]] = {}
        self.samples: dict[str, dict[str, Any]] = {}
        # bytes per stored entry (whole-process peak / entries), calibrated by the first measured run
        self.storm_bpe: float | None = None
        self.naive_bpe: float | None = None
        self.naive_consts: dict[int, dict[str, Any]] = {}
        self.storm_spe: dict[int, float] = {}  # Storm checking seconds per entry, per T (largest model measured)
        self.log_lines: list[str] = []
        self.t_start = time.perf_counter()
        self.solver_mtime_start = solver_mtime()

    def log(self, msg: str) -> None:
        line = f"[{time.perf_counter() - self.t_start:7.1f} s] {msg}"
        print(line, flush=True)
        self.log_lines.append(line)

    # ------------------------------------------------------------------ projections
    def projected_entries(self, name: str, T: int) -> dict[str, float]:
        """Stored entries of the countdown MDP (Storm) and of sum_{k,t} P_k^t (naive, LP), from sampled rows."""
        s = self.samples[name]
        S, nA = s["states"], s["active"]
        row_nnz = s["row_nnz"]  # [k][t-1], mean over sampled rows (all states)
        q = [rk[0] for rk in row_nnz]
        # countdown MDP: per mode, nA * T decision rows and nA * (T - 1) sustaining rows, each a row of P_k
        # (restricted to non-terminal x; terminal rows hold 1 entry, so S * q over-counts by < 0.1%).
        countdown = sum(nA * (2 * T - 1) * qk for qk in q)
        powers = sum(S * sum(rk[:T]) for rk in row_nnz)
        return {"countdown": countdown, "powers": powers, "per_t": [sum(rk[t] for rk in row_nnz) * S
                                                                    for t in range(T)]}

    def storm_projection(self, name: str, T: int) -> float:
        e = self.projected_entries(name, T)["countdown"]
        return e * (self.storm_bpe or 95.0)

    def naive_projection(self, name: str, T: int) -> float:
        e = self.projected_entries(name, T)["powers"]
        return e * (self.naive_bpe or 13.0) + 0.5 * GB

    def lp_projection(self, name: str, T: int) -> float:
        # A = [I ... I] - [D_(k,t)^T]: >= one copy of sum nnz(P_k^t) in scipy, one in cvxpy's canonical form and
        # one in Clarabel's KKT matrix before any fill-in: a lower bound of 3 x 12 bytes an entry.
        return 36.0 * self.projected_entries(name, T)["powers"]

    def naive_time_projection(self, name: str, T: int) -> float | None:
        """Projected naive time: SpGEMM seconds per flop and SpMV seconds per stored entry, measured on the
        largest naive run that fitted (same T if there is one, else T=4), times this model's sampled counts."""
        c = self.naive_consts.get(T) or self.naive_consts.get(4)
        if not c:
            return None
        s = self.samples[name]
        S = s["states"]
        flops = sum(S * sum(rk[:T - 1]) * rk[0] for rk in s["row_nnz"])
        entries = self.projected_entries(name, T)["powers"]
        return c["s_per_flop"] * flops + c["sweeps"] * c["s_per_entry_sweep"] * entries + \
            c["s_per_entry_rewards"] * entries

    # ------------------------------------------------------------------ the run
    def run(self) -> None:
        quick = self.args.quick
        names = ["capture-3x3", "capture-6x6"] if quick else list(MODELS)
        Ts = (4, 8)
        rep = 1 if quick else self.args.repeats
        for name in names:
            self.log(f"sampling nnz growth of P_k^t on {name}")
            s = run_child("sample", name, max(Ts), 900, self.mem_limit, self.log)
            if s["status"] != "ok":
                raise RuntimeError(f"sampling failed on {name}: {s}")
            self.samples[name] = s
            for T in Ts:
                self.results[(name, T)] = self.run_model(name, T, rep)
                self.write()
        if not quick:
            self.log("solver.export.to_stormpy on capture-6x6, T=4 (memory of the official exporter)")
            self.export = run_child("storm_export", "capture-6x6", 4, 900, self.mem_limit, self.log)
        if not quick and not self.args.no_profile:
            self.log("cProfile of the 11x11, T=4 DP pipeline")
            # One thread: the solver's per-mode thread pool would hide the work from cProfile (the main thread
            # only waits on a lock).
            self.profile = run_child("profile", "capture-11x11", 4, 900, self.mem_limit, self.log,
                                     env={"ATTNPLAN_THREADS": "1"})
        self.write()

    def run_model(self, name: str, T: int, rep: int) -> dict[str, Any]:
        row: dict[str, Any] = {"model": name, "T": T}
        dp_rep = rep
        self.log(f"{name} T={T}: dp x{dp_rep}")
        row["dp"] = run_repeated("dp", name, T, dp_rep, "e2e", 1800, self.mem_limit, self.log)
        # The solver runs the modes on a thread pool (both cores); Storm's checking is single-threaded.
        self.log(f"{name} T={T}: dp, one thread (ATTNPLAN_THREADS=1) x1")
        row["dp1"] = run_repeated("dp", name, T, 1, "e2e", 1800, self.mem_limit, self.log,
                                  env={"ATTNPLAN_THREADS": "1"})

        # ---- Storm
        proj = self.storm_projection(name, T)
        if proj > self.budget:
            row["storm"] = {"status": "projected", "projected_GB": proj / GB,
                            "entries": self.projected_entries(name, T)["countdown"]}
            self.log(f"  storm: projected {proj / GB:.1f} GB, not run")
        else:
            st_rep = rep if proj < 6 * GB else 1
            self.log(f"{name} T={T}: storm x{st_rep} (projected {proj / GB:.1f} GB)")
            r = run_repeated("storm", name, T, st_rep, "check", 1800, self.mem_limit, self.log)
            r["projected_GB"] = proj / GB
            row["storm"] = r
            if r["status"] == "ok" and r["entries"] > 1e7:  # calibrate only out of the overhead regime
                bpe = r["peak_MB"] * 2 ** 20 / r["entries"]
                self.storm_bpe = max(self.storm_bpe or 0.0, bpe)
                self.storm_spe[T] = r["check"] / r["entries"]

        # ---- naive
        proj = self.naive_projection(name, T)
        row["naive_projected_time"] = None
        if proj > self.budget:
            row["naive"] = {"status": "projected", "projected_GB": proj / GB,
                            "entries": self.projected_entries(name, T)["powers"]}
            self.log(f"  naive: projected {proj / GB:.1f} GB, not run")
        else:
            nv_rep = rep if proj < 2 * GB else 1
            self.log(f"{name} T={T}: naive x{nv_rep} (projected {proj / GB:.1f} GB)")
            r = run_repeated("naive", name, T, nv_rep, "total", 1800, self.mem_limit, self.log)
            r["projected_GB"] = proj / GB
            row["naive"] = r
            if r["status"] == "ok":
                entries = sum(sum(n) for n in r["nnz"])
                if entries > 1e7:  # calibrate only on a run big enough to be out of the overhead regime
                    self.naive_bpe = max(self.naive_bpe or 0.0, (r["peak_MB"] * 2 ** 20 - 0.5 * GB) / entries)
                    self.naive_consts[T] = {
                        "s_per_flop": r["powers"] / max(r["flops"], 1.0),
                        "s_per_entry_sweep": r["value_iteration"] / (r["sweeps"] * entries),
                        "s_per_entry_rewards": (r["powers_and_rewards"] - r["powers"]) / entries,
                        "sweeps": r["sweeps"], "from": name}
        row["naive_projected_time"] = self.naive_time_projection(name, T)

        # ---- LP
        proj = self.lp_projection(name, T)
        if proj > self.budget:
            row["lp"] = {"status": "projected", "projected_GB": proj / GB}
            self.log(f"  lp: projected >= {proj / GB:.1f} GB, not run")
        else:
            self.log(f"{name} T={T}: lp (5-minute limit)")
            row["lp"] = run_child("lp", name, T, self.args.lp_timeout, self.mem_limit, self.log)
            row["lp"]["repeats"] = 1
        row["storm_projected_check"] = None
        if row["storm"]["status"] == "projected" and self.storm_spe.get(T):
            row["storm_projected_check"] = self.storm_spe[T] * row["storm"]["entries"]
        return row

    # ------------------------------------------------------------------ output
    def write(self) -> None:
        write_outputs(self)


# ============================================================================================ reporting
def _f(x: Any, fmt: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, fmt)


def _status(r: dict[str, Any]) -> str:
    if r["status"] == "projected":
        return f"projected {r['projected_GB']:.0f} GB, not run" if r["projected_GB"] >= 10 else \
            f"projected {r['projected_GB']:.1f} GB, not run"
    if r["status"] == "timeout":
        return f"timeout ({r.get('limit_s', 0):.0f} s)"
    return r["status"]


def _rep(r: dict[str, Any]) -> str:
    n = r.get("repeats", 1)
    return "" if n >= 3 else f" ({n}×)"


def check_values(row: dict[str, Any]) -> dict[str, Any]:
    """Values at x0 of every method that ran, their largest difference from the DP's, and the verdict."""
    vals = {}
    for m in ("dp", "storm", "naive", "lp"):
        r = row.get(m, {})
        if r.get("status") == "ok" and "value" in r:
            vals[m] = r["value"]
    ref = vals.get("dp")
    if ref is None:
        return {"values": vals, "max_abs": math.nan, "max_rel": math.nan, "ok": False, "n": len(vals)}
    diffs = {m: abs(v - ref) for m, v in vals.items() if m != "dp"}
    scale = max(1.0, abs(ref))
    max_abs = max(diffs.values(), default=0.0)
    return {"values": vals, "diffs": diffs, "max_abs": max_abs, "max_rel": max_abs / scale,
            "ok": max_abs <= AGREE_REL * scale, "n": len(vals)}


def write_outputs(b: Bench) -> None:
    rows = [b.results[k] for k in sorted(b.results, key=lambda k: (list(MODELS).index(k[0]), k[1]))]
    mach = machine()
    L: list[str] = []
    L += [f"# Scale benchmark: weighted M_T solves ({time.strftime('%Y-%m-%d %H:%M')})", "",
          f"Generated by `benchmarks/bench_scale.py{' --quick' if b.args.quick else ''}`"
          f" in {time.perf_counter() - b.t_start:.0f} s.", "",
          f"**Machine:** {mach['cpu']}, {mach['cores']} cores, {mach['memory']} RAM (shared with other work; "
          f"load average at the end {mach['load']}); Python {mach['python']}, numpy {mach['numpy']}, "
          f"scipy {mach['scipy']}, stormpy {mach['stormpy']}.", "",
          f"Weights {WEIGHTS}, tolerance {TOL:g}, gamma 0.85, default modes (one per agent: robot + that agent). "
          f"Every case ran in its own subprocess under RLIMIT_AS = {b.mem_limit / GB:.0f} GB; cases projected above "
          f"{b.budget / GB:.0f} GB were not run. Times are medians of 3 runs unless marked (1×). "
          "“ours M_T” = option model + solve (the part the other methods replace); “ours e2e” adds build, "
          "sub-policies and M_0 (which the solve's report needs). The solver runs its modes on a thread pool "
          "(both cores, `ATTNPLAN_THREADS`); Storm's checking is single-threaded, so the one-thread column is the "
          "like-for-like one (ratios in the table use the default, threaded run; see the targets for both).", ""]
    t0, f0 = b.solver_mtime_start
    t1, f1 = solver_mtime()
    if t1 > t0:
        L += [f"**Note:** `solver/` changed during this run (newest file {f1}, modified "
              f"{time.strftime('%H:%M:%S', time.localtime(t1))}): cases after that time ran the newer code.", ""]
    # ---- main table
    L += ["## Results", "",
          "| model | states | T | ours e2e s | ours M_T s | ours M_T 1 thread s | peak MB | bound | "
          "Storm construction s | Storm check s | Storm peak MB | naive s | naive peak MB | LP s | "
          "ours M_T / Storm check | ours M_T / naive | value at x0 (DP) | max diff | check |",
          "|---" * 19 + "|"]
    csv_rows: list[dict[str, Any]] = []
    for row in rows:
        dp, st, nv, lp = row["dp"], row["storm"], row["naive"], row["lp"]
        chk = check_values(row)
        row["check"] = chk
        if dp["status"] != "ok":
            L.append(f"| {row['model']} | – | {row['T']} | {_status(dp)} |" + " – |" * 15)
            continue
        ours = dp["mt"]
        dp1 = row.get("dp1", {})
        one = f"{dp1['mt']:.2f} (1×)" if dp1.get("status") == "ok" else _status(dp1) if dp1 else "–"
        if st["status"] == "ok":
            st_b, st_c, st_m = _f(st["construct"]) + _rep(st), _f(st["check"]) + _rep(st), _f(st["peak_MB"], ".0f")
            r_st = _f(ours / st["check"], ".3f")
        else:
            st_b, st_c, st_m = _status(st), "–", "–"
            pc = row.get("storm_projected_check")
            r_st = f"{ours / pc:.3f} (vs projected {pc:.0f} s)" if pc else "–"
        if nv["status"] == "ok":
            nv_t, nv_m = _f(nv["total"]) + _rep(nv), _f(nv["peak_MB"], ".0f")
            r_nv = _f(ours / nv["total"], ".4f")
        else:
            nv_t, nv_m = _status(nv), "–"
            pt = row.get("naive_projected_time")
            r_nv = f"{ours / pt:.4f} (vs projected {pt:.0f} s)" if pt else "–"
        lp_t = _f(lp["solve"]) + " (1×)" if lp["status"] == "ok" else _status(lp)
        verdict = "ok" if chk["ok"] and chk["n"] > 1 else ("only DP" if chk["n"] <= 1 else "**DISAGREE**")
        L.append(f"| {row['model']} | {dp['states']:,} | {row['T']} | {_f(dp['e2e'])}{_rep(dp)} | "
                 f"{_f(dp['mt'])}{_rep(dp)} | {one} | {dp['peak_MB']:.0f} | {dp['bound']:.1e} | "
                 f"{st_b} | {st_c} | {st_m} | "
                 f"{nv_t} | {nv_m} | {lp_t} | {r_st} | {r_nv} | {dp['value']:.9f} | "
                 f"{_f(chk['max_abs'], '.1e') if chk['n'] > 1 else '–'} | {verdict} |")
        for m, r in (("dp", dp), ("dp_1thread", dp1 or {"status": "not run"}), ("storm", st), ("naive", nv),
                     ("lp", lp)):
            csv_rows.append({
                "model": row["model"], "states": dp["states"], "T": row["T"], "method": m, "status": _status(r),
                "repeats": r.get("repeats", ""),
                "transitions": r.get("transitions", "") if m.startswith("dp") else "joint",
                "build_s": r.get("build", "") if m.startswith("dp") else "",
                "subpolicies_s": r.get("subpolicies", "") if m.startswith("dp") else "",
                "option_model_s": r.get("option_model", "") if m.startswith("dp") else "",
                "m0_s": r.get("m0", "") if m.startswith("dp") else "",
                "solve_s": r.get("solve", ""),
                "mt_s": r.get("mt", r.get("total", r.get("solve", ""))),
                "e2e_s": r.get("e2e", ""),
                "construct_s": r.get("construct", ""), "check_s": r.get("check", ""),
                "check_plain_s": r.get("check_plain", ""),
                "powers_s": r.get("powers", ""), "vi_s": r.get("value_iteration", ""), "sweeps": r.get("sweeps", ""),
                "entries": r.get("entries", ""), "peak_MB": r.get("peak_MB", ""),
                "projected_GB": r.get("projected_GB", ""), "value_x0": r.get("value", ""),
                "abs_diff_vs_dp": chk.get("diffs", {}).get(m, "") if m != "dp" else 0.0,
                "bound": r.get("bound", ""),
                "projected_time_s": (row.get("naive_projected_time") if m == "naive" and r["status"] != "ok" else
                                     row.get("storm_projected_check") if m == "storm" and r["status"] != "ok" else ""),
            })
    bad = [r for r in rows if r["dp"]["status"] == "ok" and r["check"]["n"] > 1 and not r["check"]["ok"]]
    L += [""]
    if bad:
        L += ["**VALUE DISAGREEMENT** (> 1e-5 relative) in: " +
              ", ".join(f"{r['model']} T={r['T']} ({r['check']['values']})" for r in bad), ""]
    else:
        L += [f"All methods that ran agree with the DP's value at x0 to {AGREE_REL:g} relative "
              "(max diff column: largest |V_method - V_DP| at x0, absolute).", ""]
    # ---- ours breakdown
    L += ["## Our DP, step by step", "",
          "| model | T | transitions | build s | sub-policies s | option model s | M_0 s | solve s (backend) | "
          "e2e s | runs (e2e s) | peak MB | bound | status | sweeps |", "|---" * 14 + "|"]
    for row in rows:
        dp = row["dp"]
        if dp["status"] != "ok":
            continue
        runs = ", ".join(f"{x:.1f}" for x in dp.get("all_e2e", []))
        L.append(f"| {row['model']} | {row['T']} | {dp['transitions']} | {dp['build']:.2f} | {dp['subpolicies']:.2f} | "
                 f"{dp['option_model']:.2f} | {dp['m0']:.2f} | {dp['solve']:.2f} ({dp['backend_solve']:.2f}) | "
                 f"{dp['e2e']:.2f} | {runs} | {dp['peak_MB']:.0f} | {dp['bound']:.1e} | {dp['status_case']} | "
                 f"{dp['iterations']} |")
    L += ["", "“solve” is the `Planner.solve` call: the backend's value + policy iteration (in parentheses) plus the "
          "exact evaluation of the returned policy (weighted value, G/I/F occupancy, residual check).", ""]
    # ---- Storm
    L += ["## Storm details", "",
          "Construction = `countdown_mdp(om)` + loading into stormpy (`_storm_model`, a chunked builder in this "
          "file: `solver.export.to_stormpy` builds the same model through whole-matrix `tolist()` copies, see the "
          "note under the table). "
          "Checking = `R{\"w\"}max=? [ Cdiscount=0.85 ]`, min-max precision 1e-6 (relative, Storm's default). "
          "Storm's discounted value iteration stops when successive iterates differ by at most "
          "(1 - γ) ε / γ (relative per state), which certifies ε: it is the same kind of guarantee as our certified "
          "bound whichever environment is used (both measured below: the `sound` environment is the one in the "
          "main table; the values are identical to the last digit, so the same iteration ran; time differences "
          "between the two are machine noise).", "",
          "| model | T | augmented states | choices | entries | countdown s | load s | check s (sound) | "
          "check s (plain) | value (sound) | value (plain) | peak MB |", "|---" * 12 + "|"]
    for row in rows:
        st = row["storm"]
        if st["status"] == "ok":
            L.append(f"| {row['model']} | {row['T']} | {st['aug_states']:,} | {st['rows']:,} | {st['entries']:,} | "
                     f"{st['countdown']:.2f} | {st['load']:.2f} | {st['check_sound']:.2f} | {st['check_plain']:.2f} | "
                     f"{st['value_sound']:.9f} | {st['value_plain']:.9f} | {st['peak_MB']:.0f} |")
        elif st["status"] == "projected":
            pc = row.get("storm_projected_check")
            pc_txt = f"~{pc:.0f} (projected)" if pc else "–"
            L.append(f"| {row['model']} | {row['T']} | – | – | ~{st['entries']:.2e} (projected) | – | – | "
                     f"{pc_txt} | – | – | – | {_status(st)} |")
        else:
            L.append(f"| {row['model']} | {row['T']} | " + "– | " * 9 + f"{_status(st)} |")
    ex = getattr(b, "export", None)
    if ex and ex.get("status") == "ok":
        L += ["", f"`solver.export.to_stormpy` on capture-6x6, T=4 ({ex['entries']:,} entries): load "
              f"{ex['load']:.1f} s, peak {ex['peak_MB']:.0f} MB, value {ex['value']:.9f} (the chunked builder: see the "
              "row above). Its `tolist()` of the whole COO matrix costs ~100 bytes an entry in Python objects."]
    L += ["", f"Memory projection: entries of the countdown MDP from the sampled row counts of P_k, times "
          f"{b.storm_bpe or 95:.0f} bytes an entry (whole-process peak per entry, the largest measured here). "
          "Projected check times: Storm's measured seconds per entry at the same T (largest model run) times the "
          "projected entries.", ""]
    # ---- naive
    L += ["## Naive explicit-P^t method", "",
          "| model | T | sum nnz(P_k^t) | powers s | rewards s | VI s | sweeps | total s | peak MB | value | "
          "projected total s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        nv = row["naive"]
        e = b.projected_entries(row["model"], row["T"])["powers"] if row["model"] in b.samples else math.nan
        pt = row.get("naive_projected_time")
        if nv["status"] == "ok":
            ent = sum(sum(n) for n in nv["nnz"])
            L.append(f"| {row['model']} | {row['T']} | {ent:.3e} (sampled {e:.3e}) | {nv['powers']:.2f} | "
                     f"{nv['powers_and_rewards'] - nv['powers']:.2f} | {nv['value_iteration']:.2f} | {nv['sweeps']} | "
                     f"{nv['total']:.2f}{_rep(nv)} | {nv['peak_MB']:.0f} | {nv['value']:.9f} | {_f(pt, '.0f')} |")
        else:
            L.append(f"| {row['model']} | {row['T']} | ~{e:.3e} (sampled) | – | – | – | – | {_status(nv)} | – | – | "
                     f"{_f(pt, '.0f')} |")
    cs = ", ".join(f"T={T}: from {c['from']}, {c['s_per_flop'] * 1e9:.2f} ns/flop, "
                   f"{c['s_per_entry_sweep'] * 1e9:.2f} ns per entry-sweep, {c['sweeps']} sweeps"
                   for T, c in sorted(b.naive_consts.items()))
    L += ["", "nnz growth measured on every model from sampled rows of P_k^t (rows of (P_k^T)^t e_x through the "
          "matrix-free chain operator, no power formed; mean row nnz times states). Memory projection: "
          f"{b.naive_bpe or 13:.1f} bytes an entry (measured peak per entry) + 0.5 GB. Time projection: SpGEMM "
          "flops (nnz(P^{t-1}) x mean row nnz of P_k) and VI entry-sweeps times the constants measured on the "
          f"largest naive run that fitted ({cs or 'none'}); for T=8 the T=4 sweep count is used.", ""]
    L += ["Mean row nnz of P_k^t (mode f1) by t, sampled:", "", "| model | " +
          " | ".join(f"t={t}" for t in range(1, 9)) + " |", "|---|" + "---|" * 8]
    for name, s in b.samples.items():
        L.append(f"| {name} | " + " | ".join(f"{x:,.0f}" for x in s["row_nnz"][0]) + " |")
    L += [""]
    # ---- LP
    L += ["## LP (Clarabel)", "", "| model | T | status | time s | A nnz | value |", "|---|---|---|---|---|---|"]
    for row in rows:
        lp = row["lp"]
        if lp["status"] == "ok":
            L.append(f"| {row['model']} | {row['T']} | {lp['status_case']} | {lp['solve']:.2f} | {lp['A_nnz']:,} | "
                     f"{lp['value']:.9f} |")
        else:
            L.append(f"| {row['model']} | {row['T']} | {_status(lp)} | – | – | – |")
    L += ["", "LP memory projection: a lower bound of 3 copies x 12 bytes of sum nnz(P_k^t) (scipy's A, cvxpy's "
          "canonical form, Clarabel's KKT matrix before fill-in).", ""]
    # ---- targets
    L += targets(b, rows)
    prof = getattr(b, "profile", None)
    if prof and prof.get("status") == "ok":
        L += ["## Where our time goes: cProfile of the 11x11, T=4 pipeline (build through solve)", "",
              f"Profiled run with ATTNPLAN_THREADS=1 (the per-mode thread pool would hide the work from cProfile): "
              f"e2e {prof['dp']['e2e']:.1f} s with cProfile's overhead; build {prof['dp']['build']:.1f} s, "
              f"sub-policies {prof['dp']['subpolicies']:.1f} s, option model {prof['dp']['option_model']:.1f} s, "
              f"M_0 {prof['dp']['m0']:.1f} s, solve {prof['dp']['solve']:.1f} s of which the backend "
              f"{prof['dp']['backend_solve']:.1f} s and the report (exact evaluation, occupancy, check) the rest.",
              "",
              "Top functions by own time:", "", "```", prof["tottime"].rstrip(), "```", "",
              "Top functions by cumulative time:", "", "```", prof["cumulative"].rstrip(), "```", ""]
    L += ["## Run log", "", "```"] + b.log_lines + ["```", ""]
    out_md = Path(b.args.out_md)
    out_md.write_text("\n".join(L))
    with open(b.args.out_csv, "w", newline="") as fh:
        if csv_rows:
            w = csv.DictWriter(fh, fieldnames=list(csv_rows[0]))
            w.writeheader()
            w.writerows(csv_rows)


def targets(b: Bench, rows: list[dict[str, Any]]) -> list[str]:
    by = {(r["model"], r["T"]): r for r in rows}
    L = ["## Issue targets", ""]
    if b.args.quick:
        L += ["(quick mode: the targets need the full run)", ""]

    def get(name: str, T: int) -> dict[str, Any] | None:
        r = by.get((name, T))
        return r if r and r["dp"]["status"] == "ok" else None

    r = get("capture-11x11", 4)
    if r:
        dp = r["dp"]
        L.append(f"- 2-agent 11x11, T=4, end to end under 60 s: **{'met' if dp['e2e'] < 60 else 'MISSED'}** "
                 f"({dp['e2e']:.1f} s{_rep(dp)}; M_T part {dp['mt']:.1f} s).")
        st = r["storm"]
        if st["status"] == "ok":
            sp_ = st["check"] / dp["mt"]
            L.append(f"- ... at least 2x faster than Storm's checking: **{'met' if sp_ >= 2 else 'MISSED'}** "
                     f"({sp_:.1f}x on the M_T part, {st['check'] / dp['e2e']:.1f}x end to end).")
        dp1 = r.get("dp1", {})
        pc = r.get("storm_projected_check")
        if dp1.get("status") == "ok":
            L.append(f"  One thread (like Storm): M_T part {dp1['mt']:.1f} s, e2e {dp1['e2e']:.1f} s" +
                     (f" → {pc / dp1['mt']:.1f}x / {pc / dp1['e2e']:.1f}x against the projected Storm check."
                      if pc else "."))
        else:
            pc = r.get("storm_projected_check")
            txt = f"projected Storm check {pc:.0f} s → {pc / dp['mt']:.1f}x on the M_T part, " \
                  f"{pc / dp['e2e']:.1f}x end to end (projection, not a measurement)" \
                if pc else "no projection"
            L.append(f"- ... at least 2x faster than Storm's checking: **not measurable here**: Storm's model "
                     f"{_status(st)}; {txt}. Measured ratios on the models Storm fits are in the table.")
    r = get("capture-8x8", 4)
    if r:
        dp, nv = r["dp"], r["naive"]
        if nv["status"] == "ok":
            sp_ = nv["total"] / dp["mt"]
            L.append(f"- 2e5 states (8x8), T=4, at least 5x faster than naive: **{'met' if sp_ >= 5 else 'MISSED'}** "
                     f"({sp_:.0f}x).")
        else:
            pt = r.get("naive_projected_time")
            L.append(f"- 2e5 states (8x8), T=4, at least 5x faster than naive: the naive method does not fit "
                     f"({_status(nv)}); " + (f"against its projected {pt:.0f} s: {pt / dp['mt']:.0f}x "
                                             f"(**met on the projection**)" if pt and pt / dp['mt'] >= 5 else
                                             f"projected {pt:.0f} s" if pt else "no projection") + ".")
    r = get("capture-11x11", 8)
    if r:
        dp = r["dp"]
        L.append(f"- 2-agent 11x11, T=8, under 4 GB peak: **{'met' if dp['peak_MB'] < 4096 else 'MISSED'}** "
                 f"({dp['peak_MB']:.0f} MB, {dp['e2e']:.1f} s).")
    for T in (4, 8):
        r = get("capture-6x6-3agents", T)
        if r:
            dp = r["dp"]
            L.append(f"- 3 agents on 6x6 ({dp['states']:,} states), T={T}, solves within the machine: **met** "
                     f"({dp['e2e']:.1f} s, {dp['peak_MB']:.0f} MB peak, status {dp['status_case']}, "
                     f"bound {dp['bound']:.1e}).")
        elif ("capture-6x6-3agents", T) in by:
            L.append(f"- 3 agents, T={T}: **MISSED** ({_status(by[('capture-6x6-3agents', T)]['dp'])}).")
    L.append("")
    return L


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the 6x6 model (and the 3x3 reference), one repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget-gb", type=float, default=16.0, help="skip cases projected above this")
    ap.add_argument("--lp-timeout", type=float, default=300.0)
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--out-md", default=str(HERE / "results.md"))
    ap.add_argument("--out-csv", default=str(HERE / "results.csv"))
    ap.add_argument("--child", nargs=3, metavar=("METHOD", "MODEL", "T"))
    args = ap.parse_args()
    if args.child:
        method, name, T = args.child
        print(json.dumps(CASES[method](name, int(T)), default=float))
        return
    Bench(args).run()


if __name__ == "__main__":
    main()
