"""Command line: ``attnplan solve | serve | reproduce | import | batch``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from .errors import PlannerError
from .planner import Planner
from .presets import preset_model
from .spec import compile_spec


def parse_T(text: str) -> list[int]:
    """``"4"`` -> [4]; ``"1..4"`` -> [1, 2, 3, 4]; ``"1,3,8"`` -> [1, 3, 8]."""
    try:
        if ".." in text:
            lo, hi = text.split("..", 1)
            values = list(range(int(lo), int(hi) + 1))
        else:
            values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--T: expected N, A..B or a comma list, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"--T: values must be integers >= 1, got {text!r}")
    return values


def parse_weights(text: str) -> tuple[float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--weights: expected w_G,w_I, got {text!r}") from None
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"--weights: expected two numbers w_G,w_I, got {text!r}")
    return parts[0], parts[1]


def _load(args: argparse.Namespace) -> Any:
    if args.model:
        with open(args.model, encoding="utf-8") as fh:
            return compile_spec(json.load(fh))
    return preset_model(args.preset)


def cmd_solve(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    model = _load(args)
    build = time.perf_counter() - t0
    planner = Planner(model, convention=args.convention, include_null=args.include_null)
    m0 = planner.m0()
    rows = []
    for T in args.T:
        r = planner.solve(T, weights=args.weights, backend=args.backend, tol=args.tol)
        rows.append(r)
    total = time.perf_counter() - t0
    if args.json:
        out = {"model": model.summary(), "m0": m0.to_dict(), "results": [r.to_dict() for r in rows],
               "timings": {"build": build, "total": total}}
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    s = model.summary()
    print(f"model {s['name'] or '(unnamed)'}: {s['n_states']} states, {s['n_actions']} actions, "
          f"{s['n_transitions']} transitions, modes {[m['name'] + '=' + '+'.join(m['attended']) for m in s['modes']]}")
    print(f"weights (w_G, w_I) = {rows[0].weights if rows else args.weights}, convention {args.convention}")
    print(f"M_0 (full observation) task value G = {m0.objectives['G']:.6f}  [bound {m0.bound.value_error:.1e}]")
    hdr = (f"{'T':>3} {'G':>12} {'I':>12} {'K':>12} {'weighted':>12} {'G/M_0':>8}  {'option at x0':<14} "
           f"{'backend':<7} {'bound':>8} status")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        o = r.objectives
        x0 = r.option_at_x0
        opt = "terminal" if x0.get("terminal") else f"({x0['mode']}, {x0['t']})"
        ratio = o["G"] / m0.objectives["G"] if m0.objectives["G"] else float("nan")
        print(f"{r.T:>3} {o['G']:>12.6f} {o['I']:>12.6f} {o['K']:>12.6f} {o['weighted']:>12.6f} {ratio:>8.4f}  "
              f"{opt:<14} {r.backend:<7} {r.bound.value_error:>8.1e} {r.status.value}")
    print(f"build {build:.3f} s, total {total:.3f} s")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from service.main import serve

    serve(host=args.host, port=args.port)
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    reproduce(args.preset, args.out)
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """``attnplan import rddl|prism``: write the ordinary attnplan spec of an RDDL or PRISM model as JSON."""
    from .importers import import_source
    from .spec import canonical_spec

    with open(args.file, encoding="utf-8") as fh:
        text = fh.read()
    src: dict[str, Any] = {"kind": args.language}
    if args.language == "rddl":
        src["domain"] = text
        if args.instance:
            with open(args.instance, encoding="utf-8") as fh:
                src["instance"] = fh.read()
    else:
        src["program"] = text
        src["constants"] = dict(json.loads(args.constants)) if args.constants else {}
    if args.gamma is not None:
        src["gamma"] = args.gamma
    if args.sidecar:
        with open(args.sidecar, encoding="utf-8") as fh:
            src.update(json.load(fh))
    spec = canonical_spec(import_source(src))
    compile_spec(spec)  # the written spec is checked before it is written
    out = json.dumps(spec, indent=1)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(out + "\n")
    else:
        print(out)
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    """One JSON object per line in (``solver.batch.parse_item``), one outcome per line out, in the same order."""
    from .batch import run_batch
    from .executor import make_executor

    items = []
    with open(args.file, encoding="utf-8") as fh:
        for number, line in enumerate(fh, start=1):
            if line.strip():
                try:
                    items.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    print(f"attnplan: error: {args.file}:{number}:{exc.colno}: {exc.msg}", file=sys.stderr)
                    return 2
    executor = make_executor(args.executor, address=args.address, workers=args.workers)
    try:
        res = run_batch(items, executor)
    finally:
        executor.close()
    out = open(args.out, "w", encoding="utf-8") if args.out else sys.stdout  # noqa: SIM115
    for outcome in res.items:
        out.write(json.dumps(outcome.to_dict()) + "\n")
    if args.out:
        out.close()
    print(f"{len(res.items)} items on {res.executor}: {res.counts} in {res.solve_time:.2f} s", file=sys.stderr)
    return 0 if res.counts["succeeded"] == len(res.items) else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="attnplan", description="Attention-based probabilistic planning.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="weighted attention-shift solve for one or more T")
    src = s.add_mutually_exclusive_group()
    src.add_argument("--preset", default="paper-4x4", help="built-in model (default paper-4x4)")
    src.add_argument("--model", help="model spec JSON file (docs/model-format.md)")
    s.add_argument("--T", type=parse_T, default=[1, 2, 3, 4], help="N, A..B or list (default 1..4)")
    s.add_argument("--weights", type=parse_weights, default=(0.7, 0.3), help="w_G,w_I (default 0.7,0.3)")
    s.add_argument("--backend", default="dp", choices=["auto", "dp", "lp"])
    s.add_argument("--convention", default="decision-full", choices=["decision-full", "paper-formula"])
    s.add_argument("--include-null", action="store_true", help="also offer the null mode (sense everything)")
    s.add_argument("--tol", type=float, default=1e-8)
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=cmd_solve)
    v = sub.add_parser("serve", help="start the REST service")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)
    v.set_defaults(func=cmd_serve)
    r = sub.add_parser("reproduce", help="the paper's figures and tables on a preset")
    r.add_argument("preset", nargs="?", default="paper-4x4")
    r.add_argument("--out", default="out/paper-4x4")
    r.set_defaults(func=cmd_reproduce)
    im = sub.add_parser("import", help="an RDDL or PRISM model as an attnplan spec (JSON)")
    im.add_argument("language", choices=["rddl", "prism"])
    im.add_argument("file", help="RDDL domain (may hold the instance too) or PRISM program")
    im.add_argument("--instance", help="RDDL instance file")
    im.add_argument("--constants", help='PRISM constants as JSON, e.g. \'{"p": 0.8}\'')
    im.add_argument("--gamma", type=float, help="discount (required for PRISM, and for RDDL discount 1)")
    im.add_argument("--sidecar", help="JSON object of further source fields (sensing_costs, modes, int_ranges)")
    im.add_argument("--out", help="write here instead of stdout")
    im.set_defaults(func=cmd_import)
    b = sub.add_parser("batch", help="run a JSONL file of (model, query) items (docs/scale-out.md)")
    b.add_argument("file", help='one item per line: {"query": "solve", "preset": "paper-4x4", "T": 4, ...}')
    b.add_argument("--executor", default="local", choices=["local", "ray"])
    b.add_argument("--address", help="Ray cluster address host:port (default: RAY_ADDRESS)")
    b.add_argument("--workers", type=int, default=1, help="local executor threads (default 1)")
    b.add_argument("--out", help="write the outcomes (JSONL) here instead of stdout")
    b.set_defaults(func=cmd_batch)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except PlannerError as exc:
        print(f"attnplan: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
