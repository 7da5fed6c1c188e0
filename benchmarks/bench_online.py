"""Online attention-shift planning (issue 25) measured against the exact optimum and against baselines.

Three parts, each written to the results file with the command that produced it:

- ``exact``: where the exact answer exists (paper-4x4, SysAdmin 1, GameOfLife 1 of IPPC 2011): the exact ``M_T``
  optimum at x0 (offline DP, certified) against the online policy's mean discounted weighted return over
  ``--episodes`` episodes (95% CI) in attnplan's own DBN sampler, truncated where ``gamma^h max|r| / (1 - gamma)
  < 1e-4``; the sensing cost paid beside it.
- ``field``: instances beyond enumeration (SysAdmin 5 and 10, GameOfLife 7), episodes in **pyRDDLGym's own
  simulator** (its ``RDDLEnv``: it draws the next states and pays the rewards; attnplan only reads the observed
  fluents -- the attended ones while an option runs): the online attention planner at each per-decision time
  budget, the same planner with full observation at no cost (decisions over actions every step), the noop and the
  uniformly random policy.  Episodes last the instance's horizon (40 steps), discounted by ``gamma``; the sensing
  cost paid is our bookkeeping (SPEC §4), pyRDDLGym knows nothing of it.
- ``scaling``: per-decision time and peak traced memory (``tracemalloc``) against the number of variables
  (SysAdmin 1..10: 10..50 computers) at a fixed simulation budget, and the sub-policies' build time.

Run: ``PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_online.py [--part exact|field|scaling|all]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver import Planner  # noqa: E402
from solver.model.presets import preset_spec  # noqa: E402
from solver.model.spec import compile_spec, factored_model  # noqa: E402
from solver.queries.controller import Controller  # noqa: E402
from solver.queries.evaluation import evaluate_policy  # noqa: E402
from solver.queries.online import OnlinePlanner  # noqa: E402
from solver.queries.simulate import simulate  # noqa: E402

Z95 = 1.959963984540054


def _ci(arr: np.ndarray) -> tuple[float, float]:
    m = float(arr.mean())
    se = float(arr.std(ddof=1) / math.sqrt(arr.size))
    return m, Z95 * se


def rddl_source(problem: str, inst: str, gamma: float) -> dict:
    return {"kind": "rddl", "domain": problem, "instance": inst, "gamma": gamma}


# ============================================================================ exact
def part_exact(args: argparse.Namespace, out: list[str]) -> None:
    cases = [("paper-4x4", preset_spec("paper-4x4")),
             ("SysAdmin 1", rddl_source("SysAdmin_MDP_ippc2011", "1", args.gamma)),
             ("GameOfLife 1", rddl_source("GameOfLife_MDP_ippc2011", "1", args.gamma))]
    if args.exact_cases:
        cases = [c for c in cases if c[0] in args.exact_cases]
    out.append(f"## exact: online vs the exact M_T optimum (T = {args.T}, weights {tuple(args.weights)}, "
               f"{args.episodes} episodes, {args.simulations} simulations a decision)\n")
    out.append("Two measures of the online policy: **exactly evaluated** -- the planner deciding at every decision "
               "state with the draws of the state-independent key (a deterministic stationary M_T policy, its G, I, "
               "K evaluated exactly by the offline evaluator) -- and **episodes** (keys (episode, time), attnplan's "
               "sampler, 95% CI).\n")
    out.append("| model | states | exact optimum Vhat(x0) | online, exactly evaluated | ratio | online, episodes "
               "(95% CI) | ratio | optimum G / I / K | online (exact) G / I / K | s / decision |")
    out.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, spec in cases:
        cm = compile_spec(spec)
        fm = factored_model(spec)
        pl = Planner(cm)
        res = pl.solve(args.T, tuple(args.weights), backend="dp")
        exact = res.objectives
        online = OnlinePlanner(fm, T=args.T, weights=tuple(args.weights), simulations=args.simulations, seed=1)
        om = pl.option_model(args.T)
        X = cm.state_matrix().astype(np.int64)
        choice = np.full(cm.n_states, -1, dtype=np.int64)
        t0 = time.perf_counter()
        for s in np.flatnonzero(~cm.terminal):
            choice[s] = online.decide(X[s]).option
        per_decision = (time.perf_counter() - t0) / max(1, int((~cm.terminal).sum()))
        GIK, _ = evaluate_policy(om, choice)
        ev = {k: float(cm.mu0 @ GIK[:, j]) for j, k in enumerate("GIK")}
        ev_w = args.weights[0] * ev["G"] + args.weights[1] * ev["I"]
        if args.episodes > 0:
            sim = simulate(fm, online, weights=online.weights, episodes=args.episodes, seed=2)
            e = sim.estimates
            m, h = e["weighted"].mean, Z95 * e["weighted"].std_err
            episodes = f"{m:.3f} ± {h:.3f} | {m / exact['weighted']:.3f}"
        else:
            episodes = "- | -"
        line = (f"| {name} | {cm.n_states} | {exact['weighted']:.4f} | {ev_w:.4f} | {ev_w / exact['weighted']:.4f} | "
                f"{episodes} | "
                f"{exact['G']:.2f} / {exact['I']:.2f} / {exact['K']:.2f} | "
                f"{ev['G']:.2f} / {ev['I']:.2f} / {ev['K']:.2f} | {per_decision:.4f} |")
        print(line, flush=True)
        out.append(line)
    out.append(("\nEpisodes (attnplan's sampler) truncated where gamma^h max|r| / (1 - gamma) < 1e-4. " if args.episodes
                else "\nNo episodes run (--episodes 0): the exact evaluation is the measure. ")
               + f"gamma {args.gamma} for the RDDL instances, 0.85 for paper-4x4; s / decision is the mean time of "
               "the decisions of the exact evaluation.\n")


# ============================================================================ field (pyRDDLGym)
def _env(problem: str, inst: str):
    from pyRDDLGym.core.env import RDDLEnv
    from rddlrepository.core.manager import RDDLRepoManager

    info = RDDLRepoManager().get_problem(problem)
    return RDDLEnv(info.get_domain(), info.get_instance(inst))


def _attn_name(grounded: str) -> str:
    name, *rest = grounded.split("___")
    return f"{name}({rest[0].replace('__', ',')})" if rest else name


def _action_dict(name: str) -> dict[str, bool]:
    if name == "noop":
        return {}
    out = {}
    for part in name.split("+"):
        f, objs = part[:-1].split("(")
        out[f"{f}___{objs.replace(',', '__')}"] = True
    return out


def _observe(fm, obs) -> dict[str, str]:
    return {_attn_name(k): ("true" if bool(v) else "false") for k, v in obs.items()}


def run_env_episodes(fm, env, policy: str, episodes: int, horizon: int, seed: int, planner=None) -> dict:
    """Episodes in pyRDDLGym: ``policy`` in {"online", "full", "noop", "random"}."""
    g = fm.gamma
    full = fm.full_cost
    sampler = env.sampler
    sampler.seed(seed)
    acts = [sampler.prepare_actions_for_sim(_action_dict(a)) for a in fm.actions]
    rng = np.random.default_rng(seed)
    G = np.zeros(episodes)
    I = np.zeros(episodes)
    K = np.zeros(episodes)
    dec_times: list[float] = []
    ctrl = Controller(fm, planner) if planner is not None else None
    for e in range(episodes):
        obs, _ = sampler.reset()
        values = _observe(fm, obs)
        state = ctrl.start(e) if ctrl is not None else None
        disc = 1.0
        for _ in range(horizon):
            save = 0.0
            if ctrl is not None:
                want = ctrl.expected_variables(state)
                step, state = ctrl.step(state, {v: values[v] for v in want})
                if step.decision and planner.last_decisions:
                    dec_times.append(planner.last_decisions[-1].seconds)
                a = fm.actions.index(step.action)
                if policy == "online" and step.step > 1:
                    k = planner.mode_names.index(step.mode)
                    save = float(planner.saving[k])
            elif policy == "noop":
                a = fm.actions.index("noop")
            else:
                a = int(rng.integers(fm.n_actions))
            obs, rew, _ = sampler.step(acts[a])
            values = _observe(fm, obs)
            G[e] += disc * float(rew)
            if policy != "full":  # the full-observation baseline senses at no cost
                I[e] += disc * save
                K[e] += disc * (full - save)
            disc *= g
    return {"G": _ci(G), "I": _ci(I), "K": _ci(K),
            "s_per_decision": float(np.mean(dec_times)) if dec_times else 0.0, "decisions": len(dec_times)}


def part_field(args: argparse.Namespace, out: list[str]) -> None:
    cases = [("SysAdmin_MDP_ippc2011", "5"), ("SysAdmin_MDP_ippc2011", "10"), ("GameOfLife_MDP_ippc2011", "7")]
    if args.cases:
        cases = [tuple(c.split(":")) for c in args.cases]  # type: ignore[misc]
    out.append(f"## field: pyRDDLGym's simulator, {args.field_episodes} episodes of {args.horizon} steps, gamma "
               f"{args.gamma}, T = {args.T}, weights {tuple(args.weights)}\n")
    out.append("| instance | variables | policy | budget | G (95% CI) | I | K (sensing paid) | weighted "
               "w_G G + w_I I | s / decision |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    w = tuple(args.weights)
    for problem, inst in cases:
        fm = factored_model(rddl_source(problem, inst, args.gamma))
        env = _env(problem, inst)
        label = f"{problem.split('_')[0]} {inst}"
        rows = [("noop", None, None), ("random", None, None)]
        for budget in args.budgets:
            rows.append(("online", budget, OnlinePlanner(fm, T=args.T, weights=w, simulations=10**9,
                                                         time_limit=budget, seed=1)))
        for budget in args.full_budgets:
            rows.append(("full", budget, OnlinePlanner(fm, T=args.T, weights=(1.0, 0.0), simulations=10**9,
                                                       time_limit=budget, seed=1, full_observation=True)))
        for policy, budget, planner in rows:
            t0 = time.perf_counter()
            r = run_env_episodes(fm, env, policy, args.field_episodes, args.horizon, seed=11, planner=planner)
            wv = w[0] * r["G"][0] + w[1] * r["I"][0]
            name = {"online": "online attention", "full": "online, full observation at no cost"}.get(policy, policy)
            line = (f"| {label} | {fm.n_vars} | {name} | {'' if budget is None else f'{budget} s'} | "
                    f"{r['G'][0]:.3f} ± {r['G'][1]:.3f} | {r['I'][0]:.3f} | {r['K'][0]:.3f} | {wv:.3f} | "
                    f"{r['s_per_decision']:.3f} |")
            print(line, f"({time.perf_counter() - t0:.0f} s)", flush=True)
            out.append(line)
    out.append("\nG is pyRDDLGym's reward, discounted; I and K are attnplan's sensing bookkeeping (SPEC §4, "
               "decision-full: c_all on a decision step, the watched cost on each sustaining step); noop and random "
               "are charged full sensing every step (they read nothing, but K is what a policy that senses "
               "everything pays: the number to beat); the full-observation planner pays nothing by definition.\n")


# ============================================================================ scaling
def part_scaling(args: argparse.Namespace, out: list[str]) -> None:
    out.append(f"## scaling: per-decision time and memory vs variables (SysAdmin 1..10, {args.scale_sims} "
               f"simulations a decision, T = {args.T}, 5 decisions)\n")
    out.append("One round always runs: from 20 variables on the budget is below one round (32 particles per "
               "option, 4n options), so a decision is one round of 128 n particles of depth 44 (gamma 0.9): time "
               "and memory then grow as n^2 (particles x variables).\n")
    out.append("| instance | variables | actions | options | sub-policies build s | s / decision | particles / "
               "decision | s per particle-step (us) | peak traced MiB (decisions) |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    for inst in [str(i) for i in range(1, 11)]:
        fm = factored_model(rddl_source("SysAdmin_MDP_ippc2011", inst, args.gamma))
        t0 = time.perf_counter()
        pl = OnlinePlanner(fm, T=args.T, weights=tuple(args.weights), simulations=args.scale_sims, seed=1, race=0)
        build = time.perf_counter() - t0
        x = fm.initial_states[0]
        tracemalloc.start()
        times, sims = [], []
        for j in range(5):
            d = pl.decide(x, key=(j,))
            times.append(d.seconds)
            sims.append(d.simulations)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        per_step = 1e6 * float(np.sum(times)) / (float(np.sum(sims)) * pl.depth)
        line = (f"| SysAdmin {inst} | {fm.n_vars} | {fm.n_actions} | {len(pl.options)} | {build:.3f} | "
                f"{np.mean(times):.4f} | {np.mean(sims):.0f} | {per_step:.2f} | {peak:.1f} |")
        print(line, flush=True)
        out.append(line)
    out.append("")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("exact", "field", "scaling", "all"), default="all")
    ap.add_argument("--T", type=int, default=4)
    ap.add_argument("--weights", type=float, nargs=2, default=(0.7, 0.3))
    ap.add_argument("--gamma", type=float, default=0.9)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--simulations", type=int, default=2048)
    ap.add_argument("--field-episodes", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--budgets", type=float, nargs="*", default=[0.1, 1.0])
    ap.add_argument("--full-budgets", type=float, nargs="*", default=[0.1])
    ap.add_argument("--cases", nargs="*", default=None, help="problem:instance pairs for --part field")
    ap.add_argument("--exact-cases", nargs="*", default=None, help="names of the exact part's cases to run")
    ap.add_argument("--scale-sims", type=int, default=2048)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results-online.md"))
    args = ap.parse_args()
    load = "/".join(f"{x:.1f}" for x in os.getloadavg())
    out = [f"\n# bench_online ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores, load "
           f"average {load} (1/5/15 min) at the start)\n",
           f"Command: `PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_online.py {' '.join(sys.argv[1:])}`\n"]
    parts = ("exact", "scaling", "field") if args.part == "all" else (args.part,)
    for p in parts:
        {"exact": part_exact, "field": part_field, "scaling": part_scaling}[p](args, out)
        out.append(f"Load average at the end of the part: {'/'.join(f'{x:.1f}' for x in os.getloadavg())} "
                   f"({time.strftime('%H:%M UTC', time.gmtime())}).\n")
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write("\n".join(out) + "\n")
        out = []
    print(json.dumps({"written": args.out}))


if __name__ == "__main__":
    main()
