"""Scale-out benchmark (#11): a batch of budget scenarios, an exact Pareto front and a Pareto-style map on the
local executor, on a 1-node and on a 2-node Ray cluster on this machine (one CPU per node), and Ray's overhead per
task.

Everything Ray runs inside a network namespace with only ``lo`` (tests/ray_support.py: nothing can leave the
machine), with Ray's token authentication on.  Usage (as root, from the repository)::

    .venv/bin/python benchmarks/bench_distributed.py [--models 16] [--budgets 4] [--front-T 4]
        [--front-tol 1e-9] [--out FILE.md]

(smoke test: ``--models 2 --budgets 2 --front-T 2 --front-tol 1e-4 --out /tmp/x.md``)

The batch: ``models`` capture worlds (paper-4x4 with different sensing costs), each asked ``budgets`` budget
questions (max G subject to K <= B at T = 3): ``models x budgets`` scenarios, one warm planner (actor) per model.
The front: ``solver.queries.pareto.pareto`` of (G, I) on paper-4x4's ``M_{front_T}`` at ``front_tol`` (the default, 1e-9
at T = 4, has about 1,600 vertices), its rounds priced on the executor (the extremes and the search's bookkeeping
in the driver).  The Pareto-style map: ``price_weights`` of 32 weights on paper-4x4's M_4 (the step a Pareto
search repeats for its open intervals), the option model put into the object store once.  Speedups are ratios of
wall times measured in the same run; the machine's load average is printed beside them (the machine is shared).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import pickle
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.ray_support import LocalCluster, netns_missing, ray_missing, run_inside, strip_timings  # noqa: E402

COSTS = [1.0 + 0.5 * i for i in range(64)]
BUDGETS = [60.0, 64.0, 68.0, 72.0, 76.0, 80.0, 84.0, 88.0]


def scenarios(models: int, budgets: int) -> list[dict[str, Any]]:
    from solver import preset_spec

    items = []
    for c in COSTS[:models]:
        spec = copy.deepcopy(preset_spec("paper-4x4"))
        spec["sensing_costs"] = [c, c, c]
        spec["name"] = f"paper-4x4-c{c:g}"
        for B in BUDGETS[:budgets]:
            items.append({"query": "constrained", "model": spec, "T": 3, "maximize": "G",
                          "bounds": [["K", "<=", B]], "id": f"c{c:g}-B{B:g}"})
    return items


def _noop(x: int) -> int:
    return x


def _sleep(seconds: float, x: int) -> int:
    time.sleep(seconds)
    return x


def load() -> float:
    return round(os.getloadavg()[0], 2)


def front_signature(res: Any) -> Any:
    """A front's answer bit for bit (timings aside), with its vertices' policies."""
    return [strip_timings(res.to_dict()), [v.policy.choice.tolist() for v in res.vertices]]


def measure(label: str, ex: Any, items: list[dict[str, Any]], om: Any, C: list[Any], out: dict[str, Any],
            front_om: Any, front_tol: float) -> Any:
    from solver.batch import run_batch
    from solver.queries.pareto import pareto
    from solver.queries.pricing import price_weights

    rec: dict[str, Any] = {"load_before": load()}
    t0 = time.perf_counter()
    res = run_batch(items, ex)
    rec["batch_s"] = time.perf_counter() - t0
    rec["batch_counts"] = res.counts
    rec["item_run_s_sum"] = sum(o.run_s for o in res.items)
    rec["load_after_batch"] = load()
    rounds: list[int] = [0]

    def count_rounds(fraction: float, message: str) -> bool:
        m = re.search(r"round (\d+)", message)
        if m:
            rounds[0] = max(rounds[0], int(m.group(1)))
        return True

    t0 = time.perf_counter()
    front = pareto(front_om, ("G", "I"), tol=front_tol, executor=ex, progress=count_rounds)
    rec["front_s"] = time.perf_counter() - t0
    rec["front_rounds"] = rounds[0]
    rec["front_vertices"] = len(front.vertices)
    rec["front_solves"] = front.n_solves
    rec["front_tasks"] = sum(1 for w, _ in front.outer if min(w) > 0.0)  # weights priced on the executor
    rec["front_task_s_sum"] = float(front.info["dp_time"] + front.info["evaluation_time"])
    rec["front_status"] = front.status.value
    rec["load_after_front"] = load()
    t0 = time.perf_counter()
    handle = ex.share(om)
    rec["share_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cols = price_weights(ex, handle, C, 1e-10)
    rec["map_s"] = time.perf_counter() - t0
    n = 200
    t0 = time.perf_counter()
    ex.map(_noop, range(n))
    rec["noop_per_task_ms"] = (time.perf_counter() - t0) / n * 1e3
    rec["load_after"] = load()
    out[label] = rec
    print(label, json.dumps(rec), flush=True)
    return res, cols, front_signature(front)


def inside(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from solver import Planner, preset_model
    from solver.batch import parse_item
    from solver.run.executor import LocalExecutor, RayExecutor

    out: dict[str, Any] = {"models": args.models, "budgets": args.budgets, "front_T": args.front_T,
                           "front_tol": args.front_tol}
    items = scenarios(args.models, args.budgets)
    planner = Planner(preset_model("paper-4x4"))
    om = planner.option_model(4)
    front_om = planner.option_model(args.front_T)
    C = [np.array([w, 1.0 - w, 0.0]) for w in np.linspace(0.0, 1.0, 32)]
    out["sizes"] = {"spec_bytes": len(pickle.dumps(parse_item(items[0]).spec)),
                    "option_model_bytes": len(pickle.dumps(om, protocol=5)),
                    "n_states": om.model.n_states, "n_options": om.n_options}
    local = LocalExecutor()
    lres, lcols, lfront = measure("local", local, items, om, C, out, front_om, args.front_tol)
    local.close()
    with tempfile.TemporaryDirectory(prefix="attnplan-bench-") as tmp:
        cluster = LocalCluster(Path(tmp))
        try:
            t0 = time.perf_counter()
            cluster.start_head()
            import ray

            ray.init(address=cluster.address, namespace="attnplan", log_to_driver=False)
            cluster.wait_nodes(1)
            out["head_up_s"] = time.perf_counter() - t0
            ex = RayExecutor(cluster.address)
            ex.map(_noop, range(4))  # a first worker process exists
            r1, c1, f1 = measure("ray-1-node", ex, items, om, C, out, front_om, args.front_tol)
            t0 = time.perf_counter()
            cluster.add_node()
            cluster.wait_nodes(2)
            out["second_node_up_s"] = time.perf_counter() - t0
            ex.map(_noop, range(4))
            r2, c2, f2 = measure("ray-2-nodes", ex, items, om, C, out, front_om, args.front_tol)
            # a keyed call on a new key (a new warm state on a running planner actor), trivial state
            starts = []
            for i in range(6):
                t0 = time.perf_counter()
                ex.submit_keyed(f"k{i}", dict, _keyed_noop, i).result()
                starts.append(time.perf_counter() - t0)
                ex.release(f"k{i}")
            out["actor_start_s"] = sorted(starts)[len(starts) // 2]
            ex.close()
            ray.shutdown()
        finally:
            cluster.stop()
    same = [strip_timings(r.to_dict()["items"]) == strip_timings(lres.to_dict()["items"]) for r in (r1, r2)]
    out["batch_identical_to_local"] = same
    out["front_identical_to_local"] = [f == lfront for f in (f1, f2)]
    out["map_identical_to_local"] = [all(np.array_equal(a.choice, b.choice) and a.ub == b.ub for a, b in
                                         zip(c, lcols)) for c in (c1, c2)]
    return out


def _keyed_noop(state: dict[str, Any], x: int) -> int:
    return x


def report(res: dict[str, Any], cmd: str) -> str:
    loc, one, two = res["local"], res["ray-1-node"], res["ray-2-nodes"]
    n = res["models"] * res["budgets"]
    cpu = subprocess.run(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"], capture_output=True,
                         text=True).stdout.strip()
    lines = [
        "# Scale-out on Ray: measured (benchmarks/bench_distributed.py)", "",
        f"Machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"Ray {__import__('ray').__version__}; shared with other engineers' builds and tests (load averages below, "
        "1-minute, before/after each phase). Cluster: head + 1 worker node on this machine, one CPU each, inside a "
        "loopback-only network namespace, token authentication on.", "",
        f"Command: `{cmd}`", "",
        f"Batch: {n} scenarios = {res['models']} paper-4x4 variants (sensing costs) x {res['budgets']} budgets "
        "(max G s.t. K <= B, T = 3), one planner per model. Map: `price_weights` of 32 weights on paper-4x4's M_4 "
        f"({res['sizes']['n_states']} states, {res['sizes']['n_options']} options).", "",
        f"Front: the exact (G, I) Pareto front of paper-4x4's M_{res['front_T']} at tol {res['front_tol']:g}: "
        f"{loc['front_vertices']} vertices, {loc['front_solves']} weighted solves of which {loc['front_tasks']} "
        f"priced as tasks in {loc['front_rounds']} rounds (the rest: the lexicographic extremes, in the driver).", "",
        "| executor | batch wall s | batch speedup vs 1 node | sum of item run s | front wall s | front speedup vs "
        "1 node | sum of front task s | map (32 weights) s | no-op task ms | load before / after batch / after "
        "front / end |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in (("local (1 thread)", loc), ("Ray, 1 node", one), ("Ray, 2 nodes", two)):
        lines.append(f"| {label} | {r['batch_s']:.1f} | {one['batch_s'] / r['batch_s']:.2f} | "
                     f"{r['item_run_s_sum']:.1f} | {r['front_s']:.1f} | {one['front_s'] / r['front_s']:.2f} | "
                     f"{r['front_task_s_sum']:.1f} | {r['map_s']:.1f} | {r['noop_per_task_ms']:.2f} | "
                     f"{r['load_before']} / {r['load_after_batch']} / {r['load_after_front']} / {r['load_after']} |")
    def outside_ms(r: dict[str, Any]) -> float:  # the front's wall time not spent in its tasks, per priced weight
        return (r["front_s"] - r["front_task_s_sum"] / (2.0 if r is two else 1.0)) / max(1, r["front_tasks"]) * 1e3

    lines += [
        "",
        f"- 2 nodes vs 1 node on the batch: **{one['batch_s'] / two['batch_s']:.2f}x** (target 1.8x); "
        f"on the front: **{one['front_s'] / two['front_s']:.2f}x**; on the map: {one['map_s'] / two['map_s']:.2f}x.",
        f"- The front's wall time outside its tasks, per priced weight (wall minus the tasks' summed time, halved "
        f"on 2 nodes, over {one['front_tasks']} tasks: the driver's extremes and bookkeeping between rounds, "
        f"dispatch and transfer): local {outside_ms(loc):.1f} ms, 1 node {outside_ms(one):.1f} ms, 2 nodes "
        f"{outside_ms(two):.1f} ms.",
        f"- Ray overhead per task (no-op map of 200 tasks, round trip from the driver): "
        f"{one['noop_per_task_ms']:.2f} ms on 1 node, {two['noop_per_task_ms']:.2f} ms on 2 nodes "
        f"(local thread pool {loc['noop_per_task_ms']:.3f} ms).",
        f"- A keyed call on a new model id (new state on a running planner actor, trivial state): "
        f"{res['actor_start_s'] * 1e3:.1f} ms (median of 6).",
        f"- Object sizes: a model spec {res['sizes']['spec_bytes']} bytes (pickled; sent with each call to a planner "
        f"actor, so that a restarted one can rebuild the planner); paper-4x4's option model M_4 "
        f"{res['sizes']['option_model_bytes'] / 1e6:.1f} MB "
        f"(`ray.put` once: {one['share_s']:.3f} s), not once per task.",
        f"- Cluster start: head {res['head_up_s']:.1f} s, second node {res['second_node_up_s']:.1f} s.",
        f"- Answers identical to the local executor (timings aside): batch {res['batch_identical_to_local']}, "
        f"front {res['front_identical_to_local']}, map {res['map_identical_to_local']} (1 node, 2 nodes).",
        f"- Counts: {two['batch_counts']}.",
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=int, default=16)
    ap.add_argument("--budgets", type=int, default=4)
    ap.add_argument("--front-T", dest="front_T", type=int, default=4)
    ap.add_argument("--front-tol", dest="front_tol", type=float, default=1e-9)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results_distributed.md"))
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--report-from", help="only write the markdown of a results JSON written by an earlier run "
                    "(its command given by --command)")
    ap.add_argument("--command", help="with --report-from: the command of that run")
    args = ap.parse_args()
    if args.report_from:
        text = report(json.loads(Path(args.report_from).read_text()), args.command or "")
        Path(args.out).write_text(text)
        print(text)
        return 0
    if args.inside:
        print("RESULT " + json.dumps(inside(args)), flush=True)
        return 0
    reason = ray_missing() or netns_missing()
    if reason:
        print(f"cannot run: {reason}")
        return 1
    p = run_inside([str(Path(__file__).resolve()), "--inside", f"--models={args.models}",
                    f"--budgets={args.budgets}", f"--front-T={args.front_T}", f"--front-tol={args.front_tol}"],
                   timeout=7200)
    sys.stderr.write(p.stderr[-3000:] if p.returncode else "")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        print(p.stdout[-3000:])
        return 1
    res = json.loads(lines[-1][len("RESULT "):])
    cmd = " ".join([".venv/bin/python", "benchmarks/bench_distributed.py", *sys.argv[1:]])
    text = report(res, cmd)
    Path(args.out).write_text(text)
    Path(args.out).with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
