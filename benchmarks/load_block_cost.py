"""What a coalesced batch saves in a solver process: CPU a weight of ``Planner.solve_many`` (one block) against the
same weights solved one by one, on copies of one warm paper-4x4 planner (``T=4``, one solver thread).

    .venv/bin/python benchmarks/load_block_cost.py [--sizes 1,2,3,4,6,8,12,16] [--weights 48]

Each block size is measured on about ``--weights`` random weights (at least 4 repetitions), the block and the
one-by-one solves alternating on fresh copies of the same warm planner (a solver process that has served a sweep of
weights), so both see the same warm starts.  Prints CPU ms a weight and the ratio (one by one / block).
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np

import solver
from solver import Planner, load_model, preset_spec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1,2,3,4,6,8,12,16")
    ap.add_argument("--weights", type=int, default=48)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    solver.set_threads(1)
    warm = Planner(load_model(preset_spec("paper-4x4")))
    for w in np.linspace(0.05, 0.95, 11):
        warm.solve(4, (float(w), 1.0 - float(w)))
    rng = np.random.default_rng(args.seed)
    print("block  block ms/w  one-by-one ms/w  ratio")
    for n in (int(x) for x in args.sizes.split(",")):
        reps = max(4, args.weights // n)
        t_block = t_lone = 0.0
        for _ in range(reps):
            ws = [(float(w), 1.0 - float(w)) for w in rng.uniform(0.01, 0.99, n)]
            p = copy.deepcopy(warm)
            c0 = time.process_time()
            p.solve_many(4, ws)
            t_block += time.process_time() - c0
            p = copy.deepcopy(warm)
            c0 = time.process_time()
            for w in ws:
                p.solve(4, w)
            t_lone += time.process_time() - c0
        print(f"{n:5d}  {1000 * t_block / n / reps:10.1f}  {1000 * t_lone / n / reps:15.1f}  {t_lone / t_block:5.2f}",
              flush=True)


if __name__ == "__main__":
    main()
