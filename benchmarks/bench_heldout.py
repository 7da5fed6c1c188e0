"""Held-out scan (issue #20): IPPC instances and random DBN shapes that ``bench_factored.py`` does not have.

Per case, each in its own subprocess (300 s each): the model built, the kept operator's ``apply_actions`` against
the dense ``tensordot`` rate measured in the same process (``bench_factored.measure_operator``, ``OPB`` seconds of
repeats, default 4), then ``M_0`` and the weighted solves at ``T = 1, 2`` (``bench_factored._query``) with the
count of policy-chain products.  A scan for shapes the engine is slow on, not a results table: its lines are
copied into a results file by hand (benchmarks/results-factored-heldout.md).

    .venv/bin/python benchmarks/bench_heldout.py [NAME ...] [--op]     # --op: the operator rates only
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))


def random_dbn(name: str, sizes: list[int], parents: list[list[Any]], seed: int = 0,
               dense: bool = True) -> dict[str, Any]:
    """A random DBN: variable ``i`` of ``sizes[i]`` values on ``parents[i]``; dense Dirichlet(0.5) CPTs, or moves of
    -1, 0, +1 (mod) with Dirichlet probabilities (``dense=False``); 2 actions; reward ``x_0 / (d_0 - 1)`` plus 0.1
    for ``b`` in the upper half of ``x_1``; sensing cost 1 each; modes {X0, X1} and {X2, X3}; gamma 0.85."""
    rng = np.random.default_rng(seed)
    n = len(sizes)
    names = [f"X{i}" for i in range(n)]
    trans: dict[str, Any] = {}
    for i in range(n):
        ps = [p if isinstance(p, int) else int(p[:-1]) for p in parents[i]]  # "3'": the next value of X3
        shp = tuple(sizes[p] for p in ps)
        cpt = {}
        for act in ("a", "b"):
            if dense:
                t = rng.dirichlet(np.ones(sizes[i]) * 0.5, size=shp)
            else:
                t = np.zeros(shp + (sizes[i],))
                pr = rng.dirichlet(np.ones(3), size=shp)
                own = np.indices(shp)[ps.index(i)] if i in ps else np.zeros(shp, int)
                for k, step in enumerate((-1, 0, 1)):
                    np.add.at(t, tuple(np.indices(shp)) + ((own + step) % sizes[i],), pr[..., k])
            cpt[act] = t
        trans[names[i]] = {"parents": [names[p] if isinstance(p, int) else names[int(p[:-1])] + "'"
                                       for p in parents[i]], "cpt": cpt}
    d0, d1 = sizes[0], sizes[1]
    task = [{"vars": ["X0"], "table": np.arange(d0) / (d0 - 1)},
            {"vars": ["X1"], "action": "b", "table": np.where(np.arange(d1) >= d1 / 2, 0.1, 0.0)}]
    return {"kind": "factored", "name": name, "gamma": 0.85,
            "variables": [{"name": v, "values": list(range(s))} for v, s in zip(names, sizes, strict=True)],
            "actions": ["a", "b"], "transitions": trans, "objectives": {"task": {"terms": task}},
            "x0": [0] * n, "sensing_costs": [1.0] * n,
            "modes": [{"name": "f1", "attended": ["X0", "X1"]}, {"name": "f2", "attended": ["X2", "X3"]}]}


# name -> (sizes, parents, dense CPTs)
SHAPES: dict[str, tuple[list[int], list[list[Any]], bool]] = {
    "star6x10": ([10] * 6, [[i, 0] if i else [0, 1] for i in range(6)], False),
    "densering5x10": ([10] * 5, [[i, (i + 1) % 5] for i in range(5)], True),
    "mixed2-9": ([2, 3, 4, 5, 6, 7, 8, 9], [sorted({i, (i - 1) % 8, (i + 2) % 8}) for i in range(8)], False),
    "allparents4x8": ([8] * 4, [[0, 1, 2, 3]] * 4, True),
    "binring17": ([2] * 17, [sorted({i, (i - 1) % 17, (i + 1) % 17}) for i in range(17)], True),
    "back2_7x7": ([7] * 7, [sorted({i, (i - 1) % 7, (i - 2) % 7}) for i in range(7)], False),
    # synchronic arcs: X_i' also on X_{i-1}' (a chain through the next slice)
    "sync6x10": ([10] * 6, [[i, (i + 1) % 6] + ([f"{i - 1}'"] if i else []) for i in range(6)], False),
    "syncbin18": ([2] * 18, [[i, (i + 5) % 18] + ([f"{i - 1}'"] if i else []) for i in range(18)], True),
}
IPPC: dict[str, tuple[str, str]] = {
    "gol2": ("GameOfLife_MDP_ippc2011", "2"), "gol3": ("GameOfLife_MDP_ippc2011", "3"),
    "sysadmin2": ("SysAdmin_MDP_ippc2011", "2"), "wildfire2": ("Wildfire_MDP_ippc2014", "2"),
    "elevators1": ("Elevators_MDP_ippc2011", "1"), "skill1": ("SkillTeaching_MDP_ippc2011", "1"),
    "tire1": ("TriangleTireworld_MDP_ippc2014", "1"), "tamarisk1": ("Tamarisk_MDP_ippc2014", "1"),
    "crossing1": ("CrossingTraffic_MDP_ippc2011", "1"), "nav1": ("Navigation_MDP_ippc2011", "1"),
    "academic2": ("AcademicAdvising_MDP_ippc2014", "2"), "recon1": ("CooperativeRecon_MDP_ippc2011", "1"),
    "traffic1": ("Traffic_MDP_ippc2014", "1"),
}


def register() -> Any:
    """``bench_factored`` with these cases added to its ``CASES`` and ``build_model``."""
    import bench_factored as bf

    for k, (dom, inst) in IPPC.items():
        bf.CASES[k] = dict(kind="rddl", problem=dom, instance=inst, Ts=[1, 2])
    orig = bf.build_model

    def build(name: str) -> Any:
        if name in SHAPES:
            sizes, parents, dense = SHAPES[name]
            return bf._compile(random_dbn(name, sizes, parents, dense=dense))
        return orig(name)
    bf.build_model = build
    for k in SHAPES:
        bf.CASES[k] = dict(kind="shape", Ts=[1, 2])
    return bf


def one(name: str) -> None:
    """One case in this process (``op:NAME`` for the operator rates); prints its JSON."""
    bf = register()
    from solver.model import dbn

    count = [0]
    matmul = dbn.DBNChain.__matmul__

    def counted(self: Any, X: np.ndarray) -> np.ndarray:
        count[0] += X.shape[1] if X.ndim == 2 else 1
        return matmul(self, X)
    dbn.DBNChain.__matmul__ = counted  # type: ignore[method-assign]
    r = bf.case(name, op_budget=float(os.environ.get("OPB", "4")))
    r["chain_products"] = count[0]
    print("JSON" + json.dumps(r, default=str))


def main() -> None:
    names = [a for a in sys.argv[1:] if not a.startswith("-")] or list(SHAPES) + list(IPPC)
    kinds = ("op:",) if "--op" in sys.argv else ("op:", "")
    for n in names:
        for pre in kinds:
            try:
                p = subprocess.run([sys.executable, __file__, "--one", pre + n], capture_output=True, text=True,
                                   timeout=300)
            except subprocess.TimeoutExpired:
                print(n, pre, "timeout after 300 s", flush=True)
                continue
            line = [x for x in p.stdout.splitlines() if x.startswith("JSON")]
            if not line:
                print(n, pre, "failed:", p.stderr.strip().splitlines()[-1:], flush=True)
                break
            r = json.loads(line[0][4:])
            if pre:
                op = r["op"]
                print(f"{n}: {r['states']} states, {r['actions']} actions, {r['modes']} modes, {r['transitions']}, "
                      f"built in {r['build_s']:.1f} s; apply_actions {op['kept']['apply_min_s']:.3f} s for "
                      f"{op['kept']['work_per_sweep']:.2e} flops, {op['ratio']:.2f} of tensordot", flush=True)
            else:
                print(f"   query {r['query_s']:.1f} s (M_0 {r['m0_s']:.1f} s; after T: {r['elapsed_after_T']}), "
                      f"{r['status']}, {r['chain_products']} chain products, peak {r['peak_mb']:.0f} MB", flush=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        one(sys.argv[2])
    else:
        main()
