"""Command line: ``attnplan solve | constrained | pareto | simulate | online | sustain | export | validate | serve |
reproduce | import | batch``.

Every query subcommand builds one request body (the JSON the REST service takes, ``service/schemas.py``): run here
it becomes the library call, with ``--url`` it is POSTed to a running service (a ``202`` job is polled to its end).
Either way the answer is one JSON document (the library's ``to_dict()`` or the service's response body), printed
as a table or, with ``--json``, as it is.  On a terminal, long work shows a progress bar on stderr (rich); when
stderr is not a terminal nothing but the answer is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from .common.errors import InvalidModelError, InvalidOptionError, PlannerError
from .common.params import param
from .model.presets import preset_model, preset_spec
from .model.spec import compile_spec, factored_model
from .planner import NO_MODES, Planner


def parse_T(text: str) -> list[int]:
    """``"4"`` -> [4]; ``"1..4"`` -> [1, 2, 3, 4]; ``"1,3,8"`` -> [1, 3, 8]."""
    try:
        if ".." in text:
            lo, hi = (int(x) for x in text.split("..", 1))
            if hi < lo:
                raise argparse.ArgumentTypeError(f"the range {text!r} is empty: write the smaller end first "
                                                 f"({hi}..{lo})")
            values = list(range(lo, hi + 1))
        else:
            values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N, A..B or a comma list of integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"values must be integers >= 1, got {text!r}")
    return values


def parse_weights(text: str) -> tuple[float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers w_G,w_I, got {text!r}") from None
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two numbers w_G,w_I, got {text!r}")
    return parts[0], parts[1]


def cmd_solve(args: argparse.Namespace) -> int:
    """Weighted solves for each ``T``: the library's ``Planner.solve``, or ``POST /v1/solve`` per ``T`` (--url)."""
    t0 = time.perf_counter()
    source = _source(args)
    if args.url:
        if args.convention != "decision-full" or args.include_null:
            raise InvalidOptionError("/convention" if args.convention != "decision-full" else "/include_null",
                                     "a service (--url) plans with the decision-full convention and without the "
                                     "null mode: drop --convention/--include-null, or solve here")
        with ProgressBar(args.progress, "solve") as bar:
            rows = [_service_query(args, "solve", {**source, "T": T, "weights": list(args.weights),
                                                   "backend": args.backend, "tol": args.tol}, bar)
                    for T in args.T]
        head = f"model {rows[0]['model_id'][:16]} at {args.url}" if rows else f"model at {args.url}"
        m0 = {"objectives": rows[0]["m0"]} if rows else {}
        out: dict[str, Any] = {"model_id": rows[0]["model_id"] if rows else None, "m0": m0, "results": rows}
    else:
        model = _local_model(source)
        build = time.perf_counter() - t0
        planner = Planner(model, convention=args.convention, include_null=args.include_null)
        m0 = planner.m0().to_dict()
        rows = []
        attention = bool(model.modes) or args.include_null
        with ProgressBar(args.progress, "solve") as bar:
            for T in args.T if attention else []:
                rows.append(planner.solve(T, weights=args.weights, backend=args.backend, tol=args.tol,
                                          progress=bar.callback).to_dict())
        s = model.summary()
        head = (f"model {s['name'] or '(unnamed)'}: {s['n_states']} states, {s['n_actions']} actions, "
                f"{s['n_transitions']} transitions, modes "
                f"{[m['name'] + '=' + '+'.join(m['attended']) for m in s['modes']]}")
        out = {"model": s, "m0": m0, "results": rows,
               "timings": {"build": build, "total": time.perf_counter() - t0}}
        if not attention:
            out["attention"] = NO_MODES
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    print(head)
    print(f"weights (w_G, w_I) = {tuple(rows[0]['weights']) if rows else args.weights}, convention {args.convention}")
    g0 = (out["m0"].get("objectives") or {}).get("G")
    e0 = (out["m0"].get("bound") or {}).get("value_error")
    print(f"M_0 (full observation) task value G = {g0:.6f}" + (f"  [bound {e0:.1e}]" if e0 is not None else ""))
    if "attention" in out:
        print(f"no T rows: {out['attention']}")
        return 0
    hdr = (f"{'T':>3} {'G':>12} {'I':>12} {'K':>12} {'weighted':>12} {'G/M_0':>8}  {'option at x0':<14} "
           f"{'backend':<7} {'bound':>8} status")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        o = r["objectives"]
        ratio = o["G"] / g0 if g0 else float("nan")
        print(f"{r['T']:>3} {o['G']:>12.6f} {o['I']:>12.6f} {o['K']:>12.6f} {o['weighted']:>12.6f} {ratio:>8.4f}  "
              f"{_opt(r['option_at_x0']):<14} {r['backend']:<7} {r['bound']['value_error']:>8.1e} {r['status']}")
    if not args.url:
        print(f"build {out['timings']['build']:.3f} s, total {out['timings']['total']:.3f} s")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    """The service's own entry point (``python -m service``) in place of this process: the CLI imports no
    module of the service, it only starts it (and talks to it over HTTP, ``--url``)."""
    os.execv(sys.executable, [sys.executable, "-m", "service", "--host", args.host, "--port", str(args.port)])
    return 0  # not reached: execv replaces the process


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    with ProgressBar(args.progress, "reproduce") as bar:
        res = reproduce(args.preset, args.out, progress=bar.callback)
    print(f"{len(res.files)} files in {res.out_dir}: {', '.join(Path(f).name for f in res.files)}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """``attnplan import rddl|prism``: write the ordinary attnplan spec of an RDDL or PRISM model as JSON.

    An RDDL domain is a file, or the name of an rddlrepository problem (``--list`` lists them) whose ``--instance``
    is then an instance id.  Each source field remembers the flag or file it came from, so an error names that."""
    from .model.importers import import_source
    from .model.spec import canonical_spec

    if args.list:
        return _list_rddl(args)
    if not args.file:
        raise CliError(f"attnplan import {args.language}: give the model file"
                       + (" or an rddlrepository problem name (--list shows them)" if args.language == "rddl" else ""))
    src: dict[str, Any] = {"kind": args.language}
    origins: dict[str, str] = {"kind": ""}
    if args.language == "rddl":
        src["domain"] = _model_text(args.file) if _is_file(args.file) or not _is_name(args.file) else args.file
        origins["domain"] = args.file
        if args.instance:
            src["instance"] = _model_text(args.instance) if _is_file(args.instance) or not _is_name(args.instance) \
                else args.instance
            origins["instance"] = "--instance"
    else:
        if args.instance:
            raise InvalidOptionError("/instance", "--instance is for RDDL; a PRISM program sets its constants with "
                                                  "--constants")
        src["program"] = _model_text(args.file)
        origins["program"] = args.file
        if args.constants:
            try:
                consts = json.loads(args.constants)
            except json.JSONDecodeError as exc:
                raise InvalidOptionError("/constants", f"not JSON ({exc.msg} at column {exc.colno}); write e.g. "
                                                       "'{\"p\": 0.8}'") from None
            if not isinstance(consts, dict):
                raise InvalidOptionError("/constants", "must be a JSON object, e.g. '{\"p\": 0.8}'")
            src["constants"] = consts
            origins["constants"] = "--constants"
    if args.sidecar:
        side = _read_json(args.sidecar)
        if not isinstance(side, dict):
            raise CliError(f"{args.sidecar}: must be a JSON object of source fields (sensing_costs, modes, ...)")
        src.update(side)
        origins.update(dict.fromkeys(side, args.sidecar + ":json"))
    for flag, key in (("gamma", "gamma"), ("modes", "modes")):
        if getattr(args, flag) is not None:
            src[key] = getattr(args, flag)
            origins[key] = f"--{flag}"
    args.origins = origins
    spec = canonical_spec(import_source(src))
    compile_spec(spec)  # the written spec is checked before it is written
    out = json.dumps(spec, indent=1)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(out + "\n")
    else:
        print(out)
    return 0


def _list_rddl(args: argparse.Namespace) -> int:
    """``attnplan import rddl --list``: rddlrepository's problems and their instance ids."""
    from .model.importers.rddl import repository_problems

    if args.language != "rddl" or args.file:
        raise CliError("--list lists rddlrepository's problems: attnplan import rddl --list")
    problems = repository_problems()
    print(f"{len(problems)} rddlrepository problems (attnplan import rddl NAME --instance ID; POMDP and continuous "
          "ones are refused with the reason):")
    width = max(map(len, problems))
    for name, ids in problems.items():
        print(f"  {name:<{width}}  instances {_id_list(ids)}")
    return 0


def _id_list(ids: list[str]) -> str:
    """``1..10`` for a run of consecutive integers, else the ids separated by commas."""
    if len(ids) > 2 and all(i.isdigit() for i in ids):
        n = sorted(int(i) for i in ids)
        if n == list(range(n[0], n[-1] + 1)):
            return f"{n[0]}..{n[-1]}"
    return ", ".join(ids)


def _is_file(path: str) -> bool:
    return os.path.isfile(path)


def _is_name(text: str) -> bool:
    """An rddlrepository problem name looks like one (no path separator, no extension): it is looked up."""
    return os.sep not in text and "." not in os.path.basename(text)


def _model_text(path: str) -> str:
    """A model file's text (UTF-8, else Latin-1: ``solver.importers.text``); a missing file is a ``CliError``."""
    from .model.importers.text import read_model_text

    try:
        return read_model_text(path)
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror or exc}") from None


# ================================================================ queries: the library, or a service (--url)
class CliError(PlannerError):
    """A failure to report on stderr (exit status 2): a service's problem document, an unreachable URL."""

    def __init__(self, message: str, problem: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.problem = problem


class NotJSONError(CliError):
    """A file given as JSON is not JSON (``validate`` reports it as that file's error)."""


class ProgressBar:
    """A rich progress bar on stderr, fed by the solver's ``progress(fraction, message)`` callbacks.

    ``mode``: ``"auto"`` shows it only when stderr is a terminal, ``"always"``/``"never"`` force it.
    """

    def __init__(self, mode: str, label: str) -> None:
        self.label = label
        self._bar: Any = None
        if mode == "always" or (mode == "auto" and sys.stderr.isatty()):
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("{task.description:<40}"), BarColumn(),
                                 TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
                                 console=Console(file=sys.stderr, force_terminal=mode == "always"))

    def __enter__(self) -> ProgressBar:
        if self._bar is not None:
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=1.0)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def __call__(self, fraction: float, message: str = "") -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=min(1.0, max(0.0, float(fraction))),
                             description=f"{self.label}: {message}"[:40] if message else self.label)

    @property
    def callback(self) -> Any:
        return self if self._bar is not None else None


def _http(url: str, method: str, path: str, body: Any = None, token: str | None = None) -> tuple[int, Any, str]:
    """(status, JSON body, Location) of one request (``httpx``); a problem document becomes a ``CliError``."""
    import httpx

    headers = {"accept": "application/json"}
    if token:
        headers["authorization"] = f"Bearer {token}"
    try:
        r = httpx.request(method, url.rstrip("/") + path, json=body, headers=headers, timeout=600,
                          follow_redirects=True)
    except (httpx.HTTPError, httpx.InvalidURL) as exc:
        raise CliError(f"cannot reach {url}: {exc}") from None
    if r.is_error:
        try:
            problem = r.json()
        except ValueError:
            raise CliError(f"{r.status_code} {r.reason_phrase} from {url}{path}") from None
        raise CliError(_problem_text(problem), problem if isinstance(problem, dict) else None) from None
    return r.status_code, (r.json() if r.content else None), str(r.headers.get("location") or "")


def _problem_text(problem: Any) -> str:
    if not isinstance(problem, dict):
        return str(problem)
    errs = problem.get("errors") or []
    where = "; ".join(f"{e.get('pointer') or '/'}: {e.get('detail')}" for e in errs) or problem.get("detail", "")
    return f"{problem.get('status')} {problem.get('title')}: {where}"


def _service_query(args: argparse.Namespace, route: str, body: dict[str, Any], bar: ProgressBar) -> dict[str, Any]:
    """POST the query; a ``202`` job is polled (its progress fed to the bar) until it ends."""
    status, answer, location = _http(args.url, "POST", f"/v1/{route}", body, args.token)
    if status != 202:
        return dict(answer)
    while True:
        job = answer
        bar(float(job.get("progress") or 0.0), str(job.get("message") or job.get("status")))
        if job.get("status") == "succeeded":
            return dict(job["result"])
        if job.get("status") in ("failed", "cancelled"):
            raise CliError(f"job {job.get('id')} {job['status']}: {_problem_text(job.get('error'))}")
        time.sleep(0.3)
        _, answer, _ = _http(args.url, "GET", location or f"/v1/jobs/{job['id']}", None, args.token)


def _source(args: argparse.Namespace) -> dict[str, Any]:
    """The request's model source (exactly one of preset, model, model_id)."""
    if args.model_id:
        if not args.url:
            raise InvalidModelError("/model_id", "names a model stored in a service: give --url too")
        return {"model_id": args.model_id}
    if args.model:
        return {"model": _read_json(args.model)}
    return {"preset": args.preset}


def _read_json(path: str) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise NotJSONError(f"{path}: not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise NotJSONError(f"{path}: not JSON (not UTF-8 text: {exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror or exc}") from None


def _local_model(source: dict[str, Any]) -> Any:
    return compile_spec(source["model"]) if "model" in source else preset_model(source["preset"])


def parse_bound(text: str) -> dict[str, Any]:
    """``"K<=68"`` -> ``{"objective": "K", "op": "<=", "value": 68.0}``."""
    for op in ("<=", ">="):
        if op in text:
            obj, _, val = text.partition(op)
            try:
                return {"objective": obj.strip(), "op": op, "value": float(val)}
            except ValueError:
                break
    raise argparse.ArgumentTypeError(f"expected OBJECTIVE<=VALUE or OBJECTIVE>=VALUE, got {text!r}")


def _objectives_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


# One row per query: (service route, request body from the arguments, the library call on a planner).
def _body_constrained(a: argparse.Namespace) -> dict[str, Any]:
    return {"T": a.T, "maximize": a.maximize, "bounds": a.bound, "method": a.method, "tol": a.tol}


def _body_pareto(a: argparse.Namespace) -> dict[str, Any]:
    return {"T": a.T, "objectives": a.objectives, "tol": a.tol}


def _body_simulate(a: argparse.Namespace) -> dict[str, Any]:
    return {"T": a.T, "weights": list(a.weights), "episodes": a.episodes, "seed": a.seed}


def _body_sustain(a: argparse.Namespace) -> dict[str, Any]:
    return {"T_max": a.T_max, "tol": a.tol, "weights": list(a.weights)}


QUERIES: dict[str, tuple[str, Any, Any]] = {
    "constrained": ("constrained", _body_constrained, lambda p, b, cb, ex: p.constrained(
        b["T"], maximize=b["maximize"], bounds=[(x["objective"], x["op"], x["value"]) for x in b["bounds"]],
        method=b["method"], tol=b["tol"], progress=cb)),
    "pareto": ("pareto", _body_pareto, lambda p, b, cb, ex: p.pareto(
        b["T"], objectives=tuple(b["objectives"]), tol=b["tol"], progress=cb, executor=ex)),
    "simulate": ("simulate", _body_simulate, lambda p, b, cb, ex: p.simulate(
        b["T"], weights=tuple(b["weights"]), episodes=b["episodes"], seed=b["seed"], progress=cb)),
    "sustain": ("sustaining-bound", _body_sustain, lambda p, b, cb, ex: p.sustaining_bound(
        T_max=b["T_max"], tol=b["tol"], weights=tuple(b["weights"]), progress=cb)),
}


def cmd_query(args: argparse.Namespace) -> int:
    route, body_of, call = QUERIES[args.command]
    body = {**_source(args), **body_of(args)}
    placed = hasattr(args, "executor") and (args.executor != "local" or args.workers != 1 or args.address)
    if args.url and placed:
        raise InvalidOptionError("/executor", "places a local run (as --address and --workers do); a service "
                                 "(--url) runs its jobs where ATTNPLAN_EXECUTOR says")
    with ProgressBar(args.progress, args.command) as bar:
        if args.url:
            answer = _service_query(args, route, body, bar)
        else:
            planner = Planner(_local_model(body))
            executor = _executor(args) if hasattr(args, "executor") else None
            try:
                answer = call(planner, body, bar.callback, executor).to_dict()
            finally:
                if executor is not None:
                    executor.close()
    if args.json:
        json.dump(answer, sys.stdout, indent=2)
        print()
    else:
        PRINTERS[args.command](answer)
    return 0


def _opt(o: Any) -> str:
    if not isinstance(o, dict):
        return "-"
    if o.get("terminal"):
        return "terminal"
    if "randomized" in o:
        return " | ".join(f"({r['mode']}, {r['t']}) {r['probability']:.4f}" for r in o["randomized"])
    return f"({o.get('mode')}, {o.get('t')})"


def _gik(o: dict[str, Any]) -> str:
    return "  ".join(f"{k} {o[k]:12.6f}" if isinstance(o.get(k), (int, float)) else f"{k} {'-':>12}"
                     for k in ("G", "I", "K"))


def print_constrained(d: dict[str, Any]) -> None:
    bounds = ", ".join(f"{b['objective']} {b['op']} {b['value']:g}" for b in d["bounds"])
    print(f"T = {d['T']}: {d['direction']} {d['maximize']} subject to {bounds or 'nothing'}")
    print(f"status {d['status']}, value {d['value']}, dual bound {d['dual_bound']}, method {d['method']}, "
          f"{d['iterations']} iterations")
    if d["status"] == "infeasible":
        best = d.get("best_achievable") or {}
        items = best.items() if isinstance(best, dict) else ((f"{b['objective']} {b['op']}", b["value"])
                                                              for b in best)
        print("best achievable: " + ", ".join(f"{k} {v:.6f}" for k, v in items))
        return
    print(f"objectives      {_gik(d['objectives'])}")
    print(f"mixture of {len(d['mixture'])} deterministic policies (flip a coin at t = 0):")
    for i, m in enumerate(d["mixture"]):
        x0 = m.get("option_at_x0") or (m.get("policy") or {}).get("option_at_x0")
        print(f"  {i}: p = {m['probability']:.6f}  {_gik(m['objectives'])}  option at x0 {_opt(x0)}")
    print(f"randomized decision states: {d.get('randomized_states', '-')}")


def print_pareto(d: dict[str, Any]) -> None:
    objs = d["objectives"]
    print(f"T = {d['T']}: Pareto front of {tuple(objs)} ({', '.join(d['directions'])}), status {d['status']}, "
          f"{len(d['vertices'])} vertices, certified error {d['error']:.2e} (relative {d['relative_error']:.1e}), "
          f"{d['n_solves']} solves")
    hdr = f"{'#':>4}  {'G':>12}  {'I':>12}  {'K':>12}  {'weight interval':<22} option at x0"
    print(hdr)
    print("-" * len(hdr))
    for i, v in enumerate(d["vertices"]):
        o = v["objectives"]
        wi = v.get("weight_interval")
        w = f"[{wi[0]:.4f}, {wi[1]:.4f}]" if wi else "-"
        x0 = v.get("option_at_x0") or (v.get("policy") or {}).get("option_at_x0")
        print(f"{i:>4}  {o['G']:>12.6f}  {o['I']:>12.6f}  {o['K']:>12.6f}  {w:<22} {_opt(x0)}")


def print_simulate(d: dict[str, Any]) -> None:
    print(f"T = {d['T']}: {d['episodes']} episodes (seed {d['seed']}), horizon {d['horizon']} "
          f"(truncation bound {d['truncation_bound']:.1e}), {d['policy_kind']} policy")
    print(f"{'':>9} {'mean':>12} {'std err':>10} {'95% interval':>27} {'exact':>12}")
    for k in ("G", "I", "K", "weighted"):
        e = d["estimates"][k]
        lo, hi = e["ci95"]
        exact = d["computed"].get(k)
        print(f"{k:>9} {e['mean']:>12.4f} {e['std_err']:>10.4f} [{lo:>12.4f}, {hi:>12.4f}] "
              f"{'-' if exact is None else format(exact, '12.4f'):>12}")
    trace = d.get("trace") or []
    print(f"attention trace of the first episode ({len(trace)} steps, "
          f"{'ends terminal' if d.get('trace_terminal') else 'horizon reached'}):")
    for s in trace[:30]:
        sensed = "all" if s["full_sensing"] else s["mode"]
        state = ", ".join(f"{k}={v}" for k, v in s["state"].items())
        print(f"  {s['time']:>3} ({s['mode']}, {s['t']}) step {s['step']} sense {sensed:<5} {s['action']:<3} {state}")
    if len(trace) > 30:
        print(f"  ... {len(trace) - 30} more steps (--json for all)")


def cmd_online(args: argparse.Namespace) -> int:
    """Episodes of the online attention planner (``solver.queries.online``) in the model's own DBN sampler: the
    model is kept factored (no state is listed), so it may be far beyond what ``solve`` can enumerate."""
    from .batch import simulate_episodes
    from .queries.online import OnlinePlanner

    spec = _read_json(args.model) if args.model else preset_spec(args.preset)
    fm = factored_model(spec)
    planner = OnlinePlanner(fm, T=args.T, weights=args.weights, convention=args.convention,
                            simulations=args.simulations, time_limit=args.time_limit, depth=args.depth,
                            batch=args.batch, race=args.race, seed=args.seed, levels=args.levels, width=args.width,
                            full_observation=args.full_observation)
    executor = _executor(args)  # ranges of episodes as tasks: the same answer on every executor
    try:
        with ProgressBar(args.progress, "online") as bar:
            res = simulate_episodes(fm, planner, episodes=args.episodes, seed=args.seed, horizon=args.horizon,
                                    executor=executor, chunk=args.chunk, progress=bar.callback)
    finally:
        executor.close()
    d = res.to_dict()
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    info = d["info"]
    print(f"online planner on {fm.name or 'the model'} ({fm.n_vars} variables, {float(fm.n_states):.3g} states, "
          f"{fm.n_actions} actions, {len(fm.modes)} modes): {info['decisions']} decisions, "
          f"{info['mean_decision_seconds']:.4f} s and {info['mean_decision_simulations']:.0f} particles each")
    print_simulate(d)
    return 0


def print_sustain(d: dict[str, Any]) -> None:
    if d["converged"]:
        head = f"sustaining bound T = {d['T']} (converged: a larger T raises no value by more than {d['tol']:g})"
    else:
        incs = [v.get("max_increment") for v in d["values"] if v.get("max_increment") is not None]
        head = (f"not converged: no sustaining bound up to T_max = {d['T_max']} (at T = {d['T']} the value still "
                f"rose by up to {incs[-1] if incs else float('nan'):.3e} > tol {d['tol']:g}; raise --T-max)")
    print(f"{head}, weights {tuple(d['weights'])}, sweeps warm {d['sweeps_warm']} vs cold {d['sweeps_cold']}")
    print(f"{'T':>3}  {'G':>12}  {'I':>12}  {'K':>12}  {'max increment':>14}  option at x0")
    for v in d["values"]:
        inc = v.get("max_increment")
        print(f"{v['T']:>3}  {v['objectives']['G']:>12.6f}  {v['objectives']['I']:>12.6f}  "
              f"{v['objectives']['K']:>12.6f}  {'-' if inc is None else format(inc, '14.3e'):>14}  "
              f"{_opt(v.get('option_at_x0'))}")


PRINTERS: dict[str, Any] = {"constrained": print_constrained, "pareto": print_pareto, "simulate": print_simulate,
                            "sustain": print_sustain}


# ================================================================ export and validate
def cmd_export(args: argparse.Namespace) -> int:
    """``M_0``, ``M_T`` (its countdown MDP) or ``M_k`` as Storm/PRISM explicit files (``solver.export``)."""
    from .attention.abstraction import attentional_mdp
    from .export import to_prism_explicit

    source = _source(args)
    if args.url:  # the service's own model: its spec, then the same export here
        path = f"/v1/models/{source['model_id']}" if "model_id" in source else \
            f"/v1/presets/{source['preset']}" if "preset" in source else None
        if path is None:
            raise InvalidModelError("/model", "with --url, name the service's model by --preset or --model-id")
        _, doc, _ = _http(args.url, "GET", path, None, args.token)
        source = {"model": doc["spec"]}
    model = _local_model(source)
    name = args.name or (model.name or "model").replace("/", "_")
    with ProgressBar(args.progress, "export") as bar:
        if args.what == "m0":
            obj: Any = model
        elif args.what == "mt":
            obj = Planner(model).option_model(args.T, bar.callback)
        else:
            names = [m.name for m in model.modes]
            if args.mode not in names:
                raise InvalidModelError("/mode", f"unknown mode {args.mode!r}; one of {names}")
            obj = attentional_mdp(model, names.index(args.mode))
        out = to_prism_explicit(obj, args.out, name, gamma=model.gamma if args.sink else None, dialect=args.dialect)
    out = {"what": args.what, "directory": str(args.out), "name": name, "dialect": args.dialect,
           **_plain(dict(out))}
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


def _plain(x: Any) -> Any:
    """Paths as strings, containers recursively (what ``to_prism_explicit`` answers, printable as JSON)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x if isinstance(x, (int, float, str, bool)) or x is None else str(x)


def _validate_local(path: str) -> dict[str, Any]:
    try:
        spec = _read_json(path)
    except NotJSONError as exc:
        return {"file": path, "ok": False, "errors": [{"pointer": "", "detail": str(exc).split(": ", 1)[1]}]}
    try:
        model = compile_spec(spec)
    except InvalidModelError as exc:
        return {"file": path, "ok": False, "errors": [{"pointer": exc.field or "/", "detail": exc.reason}]}
    s = model.summary()
    return {"file": path, "ok": True, "errors": [], "summary": {k: s[k] for k in ("n_states", "n_actions",
                                                                                   "variables", "modes")}}


def _validate_url(args: argparse.Namespace, path: str) -> dict[str, Any]:
    """POST /v1/models: the service validates (and stores) the model; its 422 lists the errors' pointers."""
    try:
        spec = _read_json(path)
    except NotJSONError as exc:
        return {"file": path, "ok": False, "errors": [{"pointer": "", "detail": str(exc).split(": ", 1)[1]}]}
    try:
        _, doc, _ = _http(args.url, "POST", "/v1/models", {"model": spec}, args.token)
    except CliError as exc:
        if exc.problem is None or exc.problem.get("status") != 422:
            raise
        # the request wraps the spec in {"model": ...}: pointers into it start with /model
        errors = [{"pointer": str(e.get("pointer", ""))[len("/model"):] if str(e.get("pointer", "")).startswith(
            "/model") else str(e.get("pointer", "")), "detail": e.get("detail", "")}
                  for e in exc.problem.get("errors") or []]
        return {"file": path, "ok": False, "errors": errors or [{"pointer": "/", "detail": str(exc)}]}
    s = doc.get("summary", {})
    return {"file": path, "ok": True, "errors": [], "id": doc.get("id"),
            "summary": {k: s.get(k) for k in ("n_states", "n_actions", "variables", "modes")}}


def cmd_validate(args: argparse.Namespace) -> int:
    """Each file: valid (with its size), or its error at a JSON pointer (the compiler stops at a file's first)."""
    results = []
    for path in args.files:
        results.append(_validate_url(args, path) if args.url else _validate_local(path))
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        print()
    else:
        for r in results:
            if r["ok"]:
                s = r["summary"]
                print(f"{r['file']}: ok ({s['n_states']} states, {s['n_actions']} actions, variables "
                      f"{s['variables']}, modes {[m['name'] for m in s['modes']]})" +
                      (f", stored as {r['id']}" if r.get("id") else ""))
            for e in r["errors"]:
                print(f"{r['file']}: " + (f"{e['pointer']}: " if e["pointer"] else "") + e["detail"])
    return 0 if all(r["ok"] for r in results) else 1


def _add_source(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default="paper-4x4", help="built-in model (default paper-4x4)")
    src.add_argument("--model", help="model spec JSON file (docs/model-format.md)")
    src.add_argument("--model-id", help="a model stored in the service (POST /v1/models); needs --url")
    _add_service(p)


def _add_service(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", help="ask a running service instead, e.g. http://127.0.0.1:8000")
    p.add_argument("--token", help="bearer token for --url (when the service sets ATTNPLAN_API_TOKEN)")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    p.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                   help="progress bar on stderr (auto: only on a terminal)")


def _param(p: argparse.ArgumentParser, query: str, name: str, flag: str | None = None, seq: Any = None,
           **kw: Any) -> None:
    """An option whose default, choices and help come from the one parameter table (``solver.common.params``);
    ``seq`` turns a sequence default into what the option's ``type`` returns (a list or a tuple)."""
    e = param(query, name)
    p.add_argument(flag or f"--{name}", default=seq(e.default) if seq is not None else e.default,
                   choices=list(e.choices) if e.choices else None, help=e.meaning.replace("%", "%%"), **kw)


def _add_queries(sub: Any) -> None:
    c = sub.add_parser("constrained", help="budget query: maximise one objective subject to bounds")
    _add_source(c)
    _param(c, "constrained", "T", type=int)
    _param(c, "constrained", "maximize")
    c.add_argument("--bound", type=parse_bound, action="append", default=[], help="e.g. 'K<=68' (repeatable)")
    _param(c, "constrained", "method")
    _param(c, "constrained", "tol", type=float)
    c.set_defaults(func=cmd_query)
    pa = sub.add_parser("pareto", help="every vertex of the exact Pareto front")
    _add_source(pa)
    _param(pa, "pareto", "T", type=int)
    _param(pa, "pareto", "objectives", type=_objectives_list, seq=list)
    _param(pa, "pareto", "tol", type=float)
    _add_executor(pa)  # where each round's weighted solves run (the front is the same on every executor)
    pa.set_defaults(func=cmd_query)
    si = sub.add_parser("simulate", help="Monte-Carlo run of the weighted policy, with its attention trace")
    _add_source(si)
    _param(si, "simulate", "T", type=int)
    _param(si, "simulate", "weights", type=parse_weights, seq=tuple)
    _param(si, "simulate", "episodes", type=int)
    _param(si, "simulate", "seed", type=int)
    si.set_defaults(func=cmd_query)
    on = sub.add_parser("online", help="online attention planning (rollouts over options) for large factored models")
    src = on.add_mutually_exclusive_group()
    src.add_argument("--preset", default="paper-4x4", help="built-in model (default paper-4x4)")
    src.add_argument("--model", help="model spec JSON file: factored, capture or rddl (docs/model-format.md)")
    _param(on, "online", "T", type=int)
    _param(on, "online", "weights", type=parse_weights, seq=tuple)
    _param(on, "online", "convention")
    _param(on, "online", "simulations", type=int)
    _param(on, "online", "time_limit", flag="--time-limit", type=float)
    _param(on, "online", "depth", type=int)
    _param(on, "online", "batch", type=int)
    _param(on, "online", "race", type=float)
    _param(on, "online", "levels", type=int)
    _param(on, "online", "width", type=int)
    _param(on, "online", "seed", type=int)
    _param(on, "online", "episodes", type=int)
    _param(on, "online", "chunk", type=int)
    _add_executor(on)  # where the ranges of episodes run
    on.add_argument("--horizon", type=int, default=None, help="steps per episode (default: the truncation rule)")
    on.add_argument("--full-observation", action="store_true",
                    help="plan over actions at every step, every variable sensed at no cost (the baseline)")
    on.add_argument("--json", action="store_true", help="print the answer as JSON")
    on.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                    help="progress bar on stderr (auto: only on a terminal)")
    on.set_defaults(func=cmd_online)
    su = sub.add_parser("sustain", help="sustaining bound: increase T until the value stops improving")
    _add_source(su)
    _param(su, "sustaining_bound", "T_max", "--T-max", dest="T_max", type=int)
    _param(su, "sustaining_bound", "tol", type=float)
    _param(su, "sustaining_bound", "weights", type=parse_weights, seq=tuple)
    su.set_defaults(func=cmd_query)
    ex = sub.add_parser("export", help="M_0, M_T or M_k as Storm/PRISM explicit files")
    _add_source(ex)
    ex.add_argument("--what", choices=["m0", "mt", "mk"], default="m0")
    ex.add_argument("--T", type=int, default=4, help="for --what mt")
    ex.add_argument("--mode", help="for --what mk: the attention mode's name")
    ex.add_argument("--out", required=True, help="directory of the files")
    ex.add_argument("--name", help="file stem (default: the model's name)")
    ex.add_argument("--dialect", choices=["storm", "prism"], default="storm")
    ex.add_argument("--sink", action="store_true", help="apply the discount-sink transform (for [ C ] queries)")
    ex.set_defaults(func=cmd_export)
    va = sub.add_parser("validate", help="check model files: each error with its JSON pointer")
    va.add_argument("files", nargs="+", help="model spec JSON files")
    _add_service(va)
    va.set_defaults(func=cmd_validate)


def _add_task(sub: Any) -> None:
    t = sub.add_parser("task", help="a temporal task (kind 'temporal'): undiscounted M_0 / M_T queries (SPEC §9)")
    src = t.add_mutually_exclusive_group()
    src.add_argument("--preset", default="paper-4x4-task", help="built-in model (default paper-4x4-task)")
    src.add_argument("--model", help="temporal model spec JSON file (docs/SPEC.md §8)")
    t.add_argument("--json", action="store_true", help="print the answer as JSON")
    _param(t, "task", "query")
    _param(t, "task", "objective")
    _param(t, "task", "T", type=int)
    _param(t, "task", "weights", type=parse_weights, seq=tuple)
    _param(t, "task", "budget", type=float)
    _param(t, "task", "T_max", "--T-max", dest="T_max", type=int)
    _param(t, "task", "increment", type=float)
    _param(t, "task", "tol", type=float)
    _param(t, "task", "episodes", type=int)
    _param(t, "task", "seed", type=int)
    _param(t, "task", "horizon", type=int)
    t.add_argument("--convention", default="decision-full", choices=["decision-full", "paper-formula"])
    t.set_defaults(func=cmd_task)


# The options each task query reads (the REST routes have one request model per query; here one subcommand):
# any other task option set away from its default is an error naming it, never silently ignored.
TASK_READS: dict[str, tuple[str, ...]] = {
    "m0": ("objective", "tol"),
    "weighted": ("T", "weights", "tol", "convention"),
    "pareto": ("T", "tol", "convention"),
    "budget": ("T", "budget", "tol", "convention"),
    "sustain": ("T", "weights", "T_max", "increment", "convention"),
    "simulate": ("T", "weights", "tol", "episodes", "seed", "horizon", "convention"),
}


def _task_options_read(args: argparse.Namespace) -> None:
    reads = TASK_READS[args.query]
    for name in ("objective", "T", "weights", "budget", "T_max", "increment", "tol", "episodes", "seed", "horizon",
                 "convention"):
        default: Any = "decision-full" if name == "convention" else param("task", name).default
        value = getattr(args, name)
        if name not in reads and (tuple(value) if name == "weights" else value) != (
                tuple(default) if name == "weights" else default):
            raise InvalidOptionError(f"/{name}", f"not read by the {args.query} query, which reads "
                                                 + ", ".join("--T-max" if r == "T_max" else f"--{r}" for r in reads))


def cmd_task(args: argparse.Namespace) -> int:
    """The undiscounted queries of ``solver.queries.temporal`` on a temporal model, locally."""
    from .queries import temporal as tq

    _task_options_read(args)
    model = compile_spec(_read_json(args.model)) if args.model else preset_model(args.preset)
    tq.accepting_states(model)  # a temporal product, or an error at /kind
    if args.query == "m0":
        res: Any = tq.task_m0(model, args.objective, tol=args.tol)
    else:
        om = tq.undiscounted_options(model, Planner(model, convention=args.convention).subpolicies(), args.T,
                                     args.convention)
        if args.query == "weighted":
            res = tq.task_weighted(model, om, args.weights, tol=args.tol)
        elif args.query == "pareto":
            res = tq.task_pareto(model, om, tol=args.tol)
        elif args.query == "budget":
            if args.budget is None:
                raise InvalidOptionError("/budget", "the budget query needs --budget B (the largest K allowed)")
            res = tq.task_budget(model, om, args.budget, tol=args.tol)
        elif args.query == "sustain":
            res = tq.task_sustain(model, om, args.weights, T_max=args.T_max, increment=args.increment)
        else:
            policy = tq.task_weighted(model, om, args.weights, tol=args.tol).policy
            assert isinstance(policy, tq.OptionPolicy)  # an M_T answer's policy
            res = tq.simulate_task(model, om, policy, episodes=args.episodes, seed=args.seed, horizon=args.horizon)
    d = res.to_dict()
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"{model.name}: {model.n_states} product states, {len(model.domains[-1])} automaton states")
    if args.query in ("m0", "weighted"):
        print(f"{d['where']} {d['status']}: value {d['value']:.9g} (optimum <= {d['upper']:.9g}), "
              + ", ".join(f"{k} = {v:.9g}" for k, v in d["objectives"].items()))
    elif args.query == "pareto":
        print(f"front {d['status']} (error {d['error']:.3g}, {d['solves']} solves): {len(d['vertices'])} vertices")
        for v in d["vertices"]:
            print(f"  P = {v['P']:.9f}  K = {v['K']:.6f}")
    elif args.query == "budget":
        print(f"budget K <= {d['budget']:g}: {d['status']}, P = {d['P']}, K = {d['K']}")
    elif args.query == "sustain":
        print(f"sustaining bound {d['status']}: T = {d['T']} ({'converged' if d['converged'] else 'not converged'})")
        for c in d["curve"]:
            o = c["objectives"]
            print(f"  T = {c['T']}: value {c['value']:.9g}  P = {o['P']:.9f}  K = {o['K']:.6f}")
    else:
        print(f"{d['episodes']} episodes: P = {d['P'][0]:.4f} [{d['P'][1]:.4f}, {d['P'][2]:.4f}], "
              f"K = {d['K'][0]:.3f} [{d['K'][1]:.3f}, {d['K'][2]:.3f}], steps = {d['steps'][0]:.2f}")
    return 0


def _add_executor(p: argparse.ArgumentParser) -> None:
    """Where a local run's parallel work goes (``solver.run.executor.make_executor``): batch items, Pareto rounds."""
    p.add_argument("--executor", default="local", choices=["local", "ray"])
    p.add_argument("--address", help="Ray cluster address host:port (default: RAY_ADDRESS)")
    p.add_argument("--workers", type=int, default=1, help="local executor threads (default 1)")


def _executor(args: argparse.Namespace) -> Any:
    from .run.executor import make_executor

    if args.executor == "local" and args.address:
        raise InvalidOptionError("/address", "the Ray cluster of --executor ray (not of the local executor)")
    if args.executor == "ray" and args.workers != 1:
        raise InvalidOptionError("/workers", "the local executor's threads; a Ray cluster has its own CPUs")
    return make_executor(args.executor, address=args.address, workers=args.workers)


def cmd_batch(args: argparse.Namespace) -> int:
    """One JSON object per line in (``solver.batch.parse_item``), one outcome per line out, in the same order."""
    from .batch import run_batch

    items = []
    with open(args.file, encoding="utf-8") as fh:
        for number, line in enumerate(fh, start=1):
            if line.strip():
                try:
                    items.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    print(f"attnplan: error: {args.file}:{number}:{exc.colno}: {exc.msg}", file=sys.stderr)
                    return 2
    executor = _executor(args)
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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``attnplan solve: error: argument --T: ... (attnplan solve --help)``,
    exit status 2 (argparse's own prints the whole usage first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="attnplan", description="Attention-based probabilistic planning.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="weighted attention-shift solve for one or more T")
    _add_source(s)
    _param(s, "sweep", "T", type=parse_T, seq=list)
    _param(s, "sweep", "weights", type=parse_weights, seq=tuple)
    _param(s, "sweep", "backend")
    s.add_argument("--convention", default="decision-full", choices=["decision-full", "paper-formula"])
    s.add_argument("--include-null", action="store_true", help="also offer the null mode (sense everything)")
    _param(s, "sweep", "tol", type=float)
    s.set_defaults(func=cmd_solve)
    v = sub.add_parser("serve", help="start the REST service")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)
    v.set_defaults(func=cmd_serve)
    r = sub.add_parser("reproduce", help="the paper's figures and tables on a preset (a task preset: the task's)")
    r.add_argument("preset", nargs="?", default="paper-4x4")
    r.add_argument("--out", help="output directory (default out/PRESET)")
    r.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                   help="progress bar on stderr (auto: only on a terminal)")
    r.set_defaults(func=cmd_reproduce)
    im = sub.add_parser("import", help="an RDDL or PRISM model as an attnplan spec (JSON)")
    im.add_argument("language", choices=["rddl", "prism"])
    im.add_argument("file", nargs="?", help="RDDL domain file (may hold the instance too) or rddlrepository "
                                            "problem name; PRISM program file")
    im.add_argument("--instance", help="RDDL instance file, or the instance id of an rddlrepository problem")
    im.add_argument("--list", action="store_true", help="list rddlrepository's problems and their instances")
    im.add_argument("--modes", help="attention modes: RDDL by-object (default), by-fluent, none; PRISM by-module "
                                    "(default), by-variable, none")
    im.add_argument("--constants", help='PRISM constants as JSON, e.g. \'{"p": 0.8}\'')
    im.add_argument("--gamma", type=float, help="discount (required for PRISM, and for RDDL discount 1)")
    im.add_argument("--sidecar", help="JSON object of further source fields (sensing_costs, modes, int_ranges)")
    im.add_argument("--out", help="write here instead of stdout")
    im.set_defaults(func=cmd_import)
    _add_queries(sub)
    _add_task(sub)
    b = sub.add_parser("batch", help="run a JSONL file of (model, query) items (docs/scale-out.md)")
    b.add_argument("file", help='one item per line: {"query": "solve", "preset": "paper-4x4", "T": 4, ...}')
    _add_executor(b)
    b.add_argument("--out", help="write the outcomes (JSONL) here instead of stdout")
    b.set_defaults(func=cmd_batch)
    for name, parser in sub.choices.items():  # what each request field was typed as (an error names the flag)
        parser.set_defaults(flags={a.dest: a.option_strings[-1] for a in parser._actions if a.option_strings},
                            command=name, parser=parser)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args, extra = build_parser().parse_known_args(argv)
    if extra:  # said by the subcommand's parser, so that its --help is the one named
        args.parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args))
    except PlannerError as exc:
        print(f"attnplan: error: {_message(exc, args)}", file=sys.stderr)
    except BrokenPipeError:  # the reader went away (``| head``): nothing more to say (Python's documented recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as exc:  # an output file or directory that cannot be written
        print(f"attnplan: error: {exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("attnplan: interrupted", file=sys.stderr)
        return 130
    return 2


# A request field whose flag has another name (the body's "bounds" are the repeated --bound).
_FIELD_DEST = {"bounds": "bound"}


def _where(pointer: str, args: argparse.Namespace) -> str:
    """What the user typed that a JSON pointer into the request (or an import source) addresses: the flag
    (``--T: ``), the file and the pointer into it when the user wrote that JSON (``m.json: /gamma: ``), else
    nothing (no pointer where no JSON was given)."""
    parts = pointer.split("/")
    top = parts[1] if len(parts) > 1 else ""
    if top == "model" and getattr(args, "model", None):  # a service addresses the spec inside the request
        return f"{args.model}: {'/' + '/'.join(parts[2:]) if len(parts) > 2 else '/'}: "
    origins: dict[str, str] = getattr(args, "origins", {})
    if top in origins:
        origin = origins[top]
        if origin.endswith(":json"):
            return f"{origin[:-5]}: {pointer}: "
        return f"{origin}: " if origin else ""
    flags: dict[str, str] = getattr(args, "flags", {})
    dest = _FIELD_DEST.get(top, top)
    if dest in flags:
        return f"{flags[dest]}: "
    if getattr(args, "model", None) and pointer:
        return f"{args.model}: {pointer}: "
    return ""


def _message(exc: PlannerError, args: argparse.Namespace) -> str:
    """One line for an error, in the words of the command line (``_where``)."""
    if isinstance(exc, InvalidModelError):
        return _where(exc.field, args) + exc.reason
    if isinstance(exc, CliError) and exc.problem is not None:
        errs = exc.problem.get("errors") or []
        if errs:
            return "; ".join(_where(str(e.get("pointer") or ""), args) + str(e.get("detail")) for e in errs)
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
