"""Where whole solves run: in this process (``LocalExecutor``, the default) or on a Ray cluster (``RayExecutor``).

Queries that are parallel at the level of whole solves (a batch of (model, query) items, a weight grid, a sweep
over ``T``, the open intervals of a Pareto search) are written once against the small ``Executor`` protocol:

- ``share(obj)`` puts a large read-only object (an option model with its arrays) where every task can read it,
  once (``ray.put``; locally the object itself), and returns a handle to pass to ``map``/``submit``;
- ``submit(fn, *args)`` runs ``fn(*args)`` as an idempotent task (Ray retries it when its worker or node dies:
  every query is deterministic, so a retry computes the same answer); shared handles among ``args`` arrive as
  the objects they stand for;
- ``submit_keyed(key, init, fn, *args)`` runs ``fn(state, *args)`` where ``state = init()`` is built once per
  ``key`` and kept warm, calls of one key in submission order (a planner per model id: on Ray it lives in one
  long-lived planner actor, one per CPU of the cluster, restarted on another node with its calls retried when
  its node dies); ``release(key)`` drops it;
- ``map(fn, items, *shared)`` is ``[fn(*shared, item) for item in items]`` as tasks, answers in order;
- ``wait(tasks, timeout)`` splits tasks into done and pending, ``cancel(task)`` cancels one (``ray.cancel``),
  ``close()`` cancels what is left and frees the workers.

``Task.result()`` returns the function's value or raises its exception (``TaskFailed`` for a task the executor
lost: its worker died more often than the retry budget allows, or it was cancelled).  The functions and their
arguments must be picklable (module-level functions, ``functools.partial`` of them); the same function on the
same input gives the same answer on every executor, which the tests check to the last bit.

``price_weights`` (the last section) is the step of a Pareto search that parallelises: weighted DP solves of one
``M_T`` for many weights at once, in blocks, each new policy's objectives evaluated exactly (``price``: what
``solver.queries.multi._Pricer`` does for every weight it prices).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, field
from functools import partial
from typing import Any, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

from ..attention.options import OptionModel
from ..backends.dp import below_ceilings, solve_options_many
from ..common.errors import InvalidOptionError, PlannerError
from ..common.results import Status
from ..queries.evaluation import OCCUPANCY_TOL, gif_weights, occupancy_objectives

_R = TypeVar("_R")

EXECUTORS = ("local", "ray")
DEFAULT_RETRIES = 3  # Ray re-runs a task (or restarts an actor) this often after losing its worker or node
RESUBMIT_WAIT_S = 2.0  # before sending a call again to a planner actor that is being restarted
KEYED_STATE_CACHE = 8  # warm states (planners) kept per executor (local) or per planner actor (Ray), LRU


class TaskFailed(PlannerError):
    """The executor lost a task (its worker or node died past the retry budget) or it was cancelled."""

    def __init__(self, reason: str, cancelled: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.cancelled = cancelled


@runtime_checkable
class Task(Protocol):
    """A submitted unit of work."""

    def result(self, timeout: float | None = None) -> Any: ...

    def done(self) -> bool: ...


@runtime_checkable
class Executor(Protocol):
    """What parallel queries need from a place to run whole solves (see the module docstring)."""

    name: str

    @property
    def parallelism(self) -> int:
        """How many tasks run at once (CPUs of the cluster, workers of the local pool)."""
        ...

    def share(self, obj: Any) -> Any: ...

    def submit(self, fn: Callable[..., Any], *args: Any) -> Task: ...

    def submit_keyed(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], *args: Any) -> Task: ...

    def release(self, key: str) -> None: ...

    def map(self, fn: Callable[..., _R], items: Iterable[Any], *shared: Any) -> list[_R]: ...

    def wait(self, tasks: Sequence[Task], timeout: float | None = None) -> tuple[list[Task], list[Task]]: ...

    def cancel(self, task: Task) -> None: ...

    def close(self) -> None: ...


# ============================================================================================ local
@dataclass(eq=False)
class _LocalTask:
    future: Future[Any]

    def result(self, timeout: float | None = None) -> Any:
        from concurrent.futures import CancelledError as FutureCancelled

        try:
            return self.future.result(timeout)
        except FutureCancelled:
            raise TaskFailed("cancelled", cancelled=True) from None

    def done(self) -> bool:
        return self.future.done()


class LocalExecutor:
    """Tasks on a pool of threads in this process (``workers=1``, the default, runs them one after another,
    exactly as the queries ran before executors existed).  ``share`` is the identity; keyed states live in an LRU
    dictionary (one warm planner per model id)."""

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise InvalidOptionError("/workers", f"must be an integer >= 1, got {workers!r}")
        self.workers = workers
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="attnplan-local")
        self._states: OrderedDict[str, Any] = OrderedDict()
        self._last_of_key: dict[str, Future[Any]] = {}
        self._lock = threading.Lock()
        self._tasks_lock = threading.Lock()
        self._tasks: set[_LocalTask] = set()

    @property
    def parallelism(self) -> int:
        return self.workers

    def share(self, obj: Any) -> Any:
        return obj

    def submit(self, fn: Callable[..., Any], *args: Any) -> _LocalTask:
        task = _LocalTask(self._pool.submit(fn, *args))
        with self._tasks_lock:
            self._tasks.add(task)
        task.future.add_done_callback(partial(self._forget, task))
        return task

    def _forget(self, task: _LocalTask, _future: Future[Any] | None = None) -> None:
        with self._tasks_lock:
            self._tasks.discard(task)

    def submit_keyed(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], *args: Any) -> _LocalTask:
        with self._lock:  # calls of one key run in submission order, one at a time (like an actor's)
            previous = self._last_of_key.get(key)
            task = self.submit(self._keyed_call, key, init, fn, args, previous)
            self._last_of_key[key] = task.future
        return task

    def _keyed_call(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], args: tuple[Any, ...],
                    previous: Future[Any] | None) -> Any:
        if previous is not None:  # submitted earlier, so already running or done (the pool is FIFO): no deadlock
            futures_wait([previous])
        with self._lock:
            state = self._states.get(key)
            if state is not None:
                self._states.move_to_end(key)
        if state is None:
            state = init()
            with self._lock:
                self._states[key] = state
                while len(self._states) > KEYED_STATE_CACHE:
                    self._states.popitem(last=False)
        return fn(state, *args)

    def release(self, key: str) -> None:
        with self._lock:
            self._states.pop(key, None)
            self._last_of_key.pop(key, None)

    def map(self, fn: Callable[..., _R], items: Iterable[Any], *shared: Any) -> list[_R]:
        tasks = [self.submit(fn, *shared, item) for item in items]
        try:
            return [t.result() for t in tasks]
        finally:
            for t in tasks:
                self.cancel(t)

    def wait(self, tasks: Sequence[Task], timeout: float | None = None) -> tuple[list[Task], list[Task]]:
        futures = {t.future: t for t in tasks if isinstance(t, _LocalTask)}
        futures_wait(list(futures), timeout=timeout, return_when=FIRST_COMPLETED)
        done = [t for t in tasks if t.done()]
        return done, [t for t in tasks if not t.done()]

    def cancel(self, task: Task) -> None:
        if isinstance(task, _LocalTask):
            task.future.cancel()  # a task already running in a thread finishes (Python threads cannot be stopped)

    def close(self) -> None:
        with self._tasks_lock:
            pending = list(self._tasks)
        for t in pending:
            t.future.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._states.clear()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ============================================================================================== Ray
def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:  # the optional extra
        raise InvalidOptionError("/executor", "the Ray executor needs Ray: pip install 'attnplan[ray]'") from exc
    return ray


@dataclass(eq=False)
class _RayTask:
    ref: Any  # ray.ObjectRef
    key: str | None = None
    cancelled: bool = field(default=False)
    # A planner actor's call answered "temporarily unavailable" (its node died and Ray restarts it elsewhere)
    # is not retried by Ray itself ("may or may not have been executed"); ours are idempotent, so it is sent
    # again, to the same (restarting) actor, up to ``attempts_left`` times.
    resubmit: Callable[[], Any] | None = None
    attempts_left: int = 0

    def result(self, timeout: float | None = None) -> Any:
        from ray import exceptions as rex

        while True:
            try:
                return self._get(timeout)
            except rex.ActorUnavailableError:
                if self.cancelled or self.resubmit is None or self.attempts_left <= 0:
                    raise TaskFailed("the planner actor stayed unavailable after "
                                     f"{DEFAULT_RETRIES} retries") from None
                self.attempts_left -= 1
                time.sleep(RESUBMIT_WAIT_S)
                self.ref = self.resubmit()

    def _get(self, timeout: float | None) -> Any:
        ray = _ray()
        from ray import exceptions as rex

        try:
            return ray.get(self.ref, timeout=timeout)
        except rex.GetTimeoutError:
            raise TimeoutError(f"task not done within {timeout} s") from None
        except rex.TaskCancelledError:
            raise TaskFailed("cancelled", cancelled=True) from None
        except rex.RayTaskError as exc:  # the function raised: re-raise its own exception
            cause = exc.as_instanceof_cause()
            if isinstance(cause, rex.TaskCancelledError) or self.cancelled:
                raise TaskFailed("cancelled", cancelled=True) from None
            raise cause from None
        except rex.ActorUnavailableError:
            raise
        except (rex.WorkerCrashedError, rex.NodeDiedError, rex.ActorDiedError, rex.ObjectLostError,
                rex.OwnerDiedError) as exc:
            if self.cancelled:
                raise TaskFailed("cancelled", cancelled=True) from None
            raise TaskFailed(f"lost by the cluster after {DEFAULT_RETRIES} retries: {type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''}") from None

    def done(self) -> bool:
        ray = _ray()
        ready, _ = ray.wait([self.ref], timeout=0, fetch_local=False)
        return bool(ready)


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """The body of every Ray task: ``fn(*args)`` (top-level ``ObjectRef`` arguments arrive resolved)."""
    return fn(*args)


class _PlannerHost:
    """A long-lived actor holding warm states (planners) by key, least recently used dropped first.

    ``init`` comes with every call (a small picklable builder, e.g. a model spec): a host restarted on another
    node after its node died has lost its states, and the retried calls rebuild them."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.states: OrderedDict[str, Any] = OrderedDict()

    def call(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], *args: Any) -> Any:
        state = self.states.get(key)
        if state is None:
            state = self.states[key] = init()
            while len(self.states) > self.capacity:
                self.states.popitem(last=False)
        else:
            self.states.move_to_end(key)
        return fn(state, *args)

    def drop(self, key: str) -> None:
        self.states.pop(key, None)


class RayExecutor:
    """Tasks on a Ray cluster (``ray.init(address=...)``).

    Parameters
    ----------
    address
        ``"host:port"`` of the cluster's head (GCS), ``"auto"`` for the cluster this machine belongs to, or
        ``None`` for a private single-machine cluster started by Ray itself.  With Ray's token authentication
        on (the default of recent Ray) the driver reads the token from ``RAY_AUTH_TOKEN`` or
        ``RAY_AUTH_TOKEN_PATH`` as every other Ray process does.
    retries
        Re-executions of a task (restarts of an actor, with its pending calls retried) after its worker or node
        died.  Tasks are deterministic solves, hence idempotent.
    cpus_per_task
        Ray's ``num_cpus`` of each task and actor (a solve keeps one core busy).
    namespace
        Ray namespace of this executor's actors.
    """

    name = "ray"

    def __init__(self, address: str | None = None, retries: int = DEFAULT_RETRIES, cpus_per_task: float = 1.0,
                 namespace: str = "attnplan", init_kwargs: dict[str, Any] | None = None) -> None:
        ray = _ray()
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise InvalidOptionError("/retries", f"must be an integer >= 0, got {retries!r}")
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"namespace": namespace, "log_to_driver": False}
            if address is None:
                kwargs["include_dashboard"] = False
            else:
                kwargs["address"] = address
            kwargs.update(init_kwargs or {})
            ray.init(**kwargs)
            self._owns_init = True
        else:
            self._owns_init = False
        self.address = address
        self.retries = retries
        self.cpus_per_task = cpus_per_task
        self._remote = ray.remote(_call).options(num_cpus=cpus_per_task, max_retries=retries,
                                                 retry_exceptions=False)
        # Planner hosts: one per CPU of the cluster, spread over the nodes; a model id is served by one host for
        # as long as it is in use (its planner stays warm there).  They reserve no CPU so that a host restarted
        # after its node died finds room on the nodes left (it then shares their CPUs).
        # A host is restarted as often as it takes: until Ray has noticed that a killed node is gone, a restart
        # may be tried there and fail (the host's state is only a cache, so a restart costs rebuilding it).
        self._host_cls = ray.remote(_PlannerHost).options(num_cpus=0, max_restarts=-1, max_task_retries=retries,
                                                          scheduling_strategy="SPREAD")
        self._hosts: list[Any] = []
        self._keys_on: list[int] = []  # keys in use per host (a new key goes to the least used host)
        self._host_of: dict[str, int] = {}
        self._tasks: set[_RayTask] = set()
        self._lock = threading.Lock()

    @property
    def parallelism(self) -> int:
        ray = _ray()
        return max(1, int(ray.cluster_resources().get("CPU", 1) // max(self.cpus_per_task, 1e-9)))

    def share(self, obj: Any) -> Any:
        return _ray().put(obj)

    def _track(self, task: _RayTask) -> _RayTask:
        with self._lock:
            self._tasks.add(task)
            if len(self._tasks) > 4096:  # forget finished tasks now and then
                self._tasks = {t for t in self._tasks if not t.done()}
        return task

    def submit(self, fn: Callable[..., Any], *args: Any) -> _RayTask:
        return self._track(_RayTask(self._remote.remote(fn, *args)))

    def submit_keyed(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], *args: Any) -> _RayTask:
        with self._lock:
            index = self._host_of.get(key)
            if index is None:
                while len(self._hosts) < self.parallelism:  # nodes may have joined since the last new key
                    self._hosts.append(self._host_cls.remote(KEYED_STATE_CACHE))
                    self._keys_on.append(0)
                index = self._host_of[key] = min(range(len(self._hosts)), key=self._keys_on.__getitem__)
                self._keys_on[index] += 1
            host = self._hosts[index]
        def send() -> Any:
            return host.call.remote(key, init, fn, *args)

        return self._track(_RayTask(send(), key=key, resubmit=send, attempts_left=self.retries))

    def release(self, key: str) -> None:
        with self._lock:
            index = self._host_of.pop(key, None)
            if index is None:
                return
            self._keys_on[index] -= 1
            host = self._hosts[index]
        host.drop.remote(key)

    def map(self, fn: Callable[..., _R], items: Iterable[Any], *shared: Any) -> list[_R]:
        tasks = [self.submit(fn, *shared, item) for item in items]
        try:
            return [t.result() for t in tasks]
        finally:
            for t in tasks:
                if not t.done():
                    self.cancel(t)

    def wait(self, tasks: Sequence[Task], timeout: float | None = None) -> tuple[list[Task], list[Task]]:
        ray = _ray()
        by_ref = {t.ref: t for t in tasks if isinstance(t, _RayTask)}
        if not by_ref:
            return [], list(tasks)
        ready, _ = ray.wait(list(by_ref), num_returns=1, timeout=timeout, fetch_local=False)
        ready_all, _ = ray.wait(list(by_ref), num_returns=len(by_ref), timeout=0, fetch_local=False)
        done_refs = set(ready) | set(ready_all)
        return [by_ref[r] for r in by_ref if r in done_refs], [by_ref[r] for r in by_ref if r not in done_refs]

    def cancel(self, task: Task) -> None:
        if isinstance(task, _RayTask) and not task.cancelled:
            task.cancelled = True
            try:
                # A plain task is interrupted (or removed from the queue); a host's call is removed from its queue
                # (one already running on a host finishes, or stops when ``close`` kills the hosts).
                _ray().cancel(task.ref, force=False)
            except Exception:  # noqa: BLE001 - the task may be finished or its owner gone: nothing to cancel
                pass

    def close(self) -> None:
        with self._lock:
            pending = [t for t in self._tasks if not t.done()]
            hosts, self._hosts, self._keys_on, self._host_of = self._hosts, [], [], {}
        for t in pending:
            self.cancel(t)
        for h in hosts:
            _ray().kill(h, no_restart=True)  # a call still running on a host stops with it
        if self._owns_init:
            _ray().shutdown()

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(kind: str = "local", address: str | None = None, workers: int = 1) -> Executor:
    """An executor by name: ``"local"`` (``workers`` threads) or ``"ray"`` (the cluster at ``address``;
    ``None`` reads ``RAY_ADDRESS`` as Ray does)."""
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(address if address is not None else os.environ.get("RAY_ADDRESS"))
    raise InvalidOptionError("/executor", f"unknown executor {kind!r}; choose one of {list(EXECUTORS)}")


# ============================================================================ the Pareto search's step
PRICE_BLOCK = 16  # weights priced as one block at most (16 columns of paper-4x4: 1.4-1.9x less CPU than one by one)
PRICE_BLOCK_ENTRIES = 4_000_000  # and at most this many option values (n_options x S x columns) in a block


@dataclass(frozen=True, eq=False)
class PricedColumn:
    """One weighted DP solve of ``M_T`` for ``c . (G, I, K)``, with its policy's objectives evaluated exactly:
    what ``solver.queries.multi._Pricer.solve`` computes for one weight (``ub`` certified: ``max c . z <= ub``).

    ``V`` is the DP's value per state (``V*(c)`` to ``dp_bound``): the start of later solves and the ties of a
    lexicographic step.  ``known >= 0`` when the policy is the ``known``-th of the job's known choices (the search
    has it already): then it is not evaluated again (``z`` is NaN) and ``ub`` is the DP's bound alone."""

    status: Status
    choice: np.ndarray
    ub: float
    iterations: int
    z: np.ndarray  # (3,) G, I, K at mu0
    eval_bound: float  # error bound of each of G, I, F at mu0 (evaluation.occupancy_objectives)
    V: np.ndarray
    dp_bound: float
    known: int = -1
    bounded: bool = False  # answered by its ceiling's proof alone: ub <= ceiling, no policy (empty choice)
    dp_s: float = 0.0
    eval_s: float = 0.0


class PriceJob(NamedTuple):
    """One weight to price (``price``)."""

    c: np.ndarray  # the weight over (G, I, K)
    V0: np.ndarray | None = None  # start of value iteration (an upper bound of V*(c) when there is a ceiling)
    known: tuple[np.ndarray, ...] = ()  # choice vectors of policies already evaluated (not evaluated again)
    ceiling: float | None = None  # the caller only needs to know whether max c . z exceeds this


def price_block_size(om: OptionModel, n: int, parallelism: int = 1) -> int:
    """How many of ``n`` weights one pricing task solves as a block (the one rule): ``PRICE_BLOCK``, fewer when the
    block's option values would pass ``PRICE_BLOCK_ENTRIES``; and where a block's columns are bit for bit their
    lone solves (``OptionModel.exact_block_columns``), small enough that the weights make at least
    ``parallelism`` tasks.  Elsewhere the blocks do not depend on the executor, so neither do the answers."""
    b = max(1, min(PRICE_BLOCK, n, PRICE_BLOCK_ENTRIES // max(1, om.n_options * om.model.n_states)))
    if om.exact_block_columns:
        b = min(b, max(1, math.ceil(n / max(1, parallelism))))
    return b


def price(om: OptionModel, dp_tol: float, jobs: Sequence[PriceJob], allowed: np.ndarray | None = None,
          occ_tol: float | None = None) -> list[PricedColumn]:
    """Maximise ``c . z`` over deterministic policies of ``M_T`` for every job (``PriceJob``), as one block: the DP
    solves them as the columns of one block (``solve_options_many``) and the new policies' objectives come from
    their occupancies, again as one block.  ``allowed`` restricts the options (a lexicographic step,
    ``solve_options_many``).

    A job with a ceiling promises that its ``V0`` is an upper bound of ``V*(c)``; when a few Bellman sweeps from it
    prove ``max c . z <= ceiling`` (``dp.below_ceilings``) the job is answered by that bound alone
    (``bounded``: no policy, no evaluation).  The others go on to the DP from the swept values.

    ``occ_tol``: the l1 accuracy of the new policies' occupancies (``price_occupancy_tol(dp_tol)`` if ``None``),
    so each ``eval_bound`` is at most ``occ_tol`` times the largest option reward."""
    t0 = time.perf_counter()
    jobs = [PriceJob(*j) for j in jobs]
    ws = [gif_weights(np.asarray(j.c, dtype=float)) for j in jobs]
    starts = [j.V0 for j in jobs]
    capped = [i for i, j in enumerate(jobs) if j.ceiling is not None and j.V0 is not None]
    bounded: dict[int, float] = {}
    sweeps = np.zeros(len(jobs), dtype=int)
    if capped and allowed is None:
        U = np.stack([np.asarray(jobs[i].V0, dtype=float) for i in capped], axis=1)
        V, cap_ub, met, count = below_ceilings(om, [ws[i] for i in capped], U,
                                               np.array([jobs[i].ceiling for i in capped], dtype=float))
        for n, i in enumerate(capped):
            if met[n]:
                bounded[i] = float(cap_ub[n])
            else:
                starts[i] = V[:, n]
            sweeps[i] = count[n]
    rest = [i for i in range(len(jobs)) if i not in bounded]
    sols: dict[int, Any] = {}
    if rest:
        solved = solve_options_many(om, [ws[i] for i in rest], tol=dp_tol, V0=[starts[i] for i in rest],
                                    allowed=allowed)
        sols = dict(zip(rest, solved, strict=True))
    dp_s = (time.perf_counter() - t0) / max(1, len(jobs))
    known = {i: next((k for k, ch in enumerate(jobs[i].known) if np.array_equal(sol.choice, ch)), -1)
             for i, sol in sols.items()}
    new = [i for i, sol in sols.items() if sol.status.ok and known[i] < 0]
    t1 = time.perf_counter()
    Z = np.full((len(jobs), 3), np.nan)
    err = np.full(len(jobs), math.nan)
    if new:
        Z[new], err[new] = occupancy_objectives(om, np.stack([sols[i].choice for i in new], axis=1),
                                                tol=price_occupancy_tol(dp_tol) if occ_tol is None else occ_tol)
    eval_s = (time.perf_counter() - t1) / max(1, len(new))
    out = []
    for i, job in enumerate(jobs):
        if i in bounded:
            out.append(PricedColumn(Status.OPTIMAL, np.zeros(0, dtype=int), bounded[i], int(sweeps[i]), Z[i], math.nan,
                                    np.zeros(0), math.nan, bounded=True, dp_s=dp_s))
            continue
        sol = sols[i]
        ub = float(om.model.mu0 @ sol.V) + float(sol.bound)
        if i in new:
            ub = max(ub, float(np.asarray(job.c, dtype=float) @ Z[i]))
        out.append(PricedColumn(sol.status, sol.choice, ub, int(sol.iterations) + int(sweeps[i]), Z[i],
                                float(err[i]), sol.V, float(sol.bound), known[i], dp_s=dp_s,
                                eval_s=eval_s if i in new else 0.0))
    return out


def price_occupancy_tol(dp_tol: float) -> float:
    """The default l1 accuracy of a priced policy's occupancy: as accurate as the DP, never finer than
    ``OCCUPANCY_TOL`` (past it the fixed point only meets rounding)."""
    return max(OCCUPANCY_TOL, dp_tol)


def price_weights(executor: Executor, om_handle: Any, C: Sequence[np.ndarray], dp_tol: float,
                  starts: Sequence[np.ndarray | None] | None = None,
                  known: Sequence[Sequence[np.ndarray]] | None = None, block: int = 1,
                  progress: Callable[[int, int], None] | None = None,
                  ceilings: Sequence[float | None] | None = None, occ_tol: float | None = None
                  ) -> list[PricedColumn]:
    """Price every weight of ``C`` at once: the parallel expansion of a Pareto search's open intervals
    (dichotomic) or corner weights (OLS).

    ``om_handle`` is ``executor.share(om)``, made once per search; ``starts[i]`` is the start of weight ``i``
    (``None`` for cold), ``known[i]`` choice vectors not to evaluate again and ``ceilings[i]`` a ceiling
    (``price``; its start must then be an upper bound).  The weights go to the executor in consecutive blocks of
    ``block`` (``price_block_size``), one task each; ``occ_tol`` as in ``price``.  ``progress(done, total)`` is
    called while the tasks run (every ``POLL_S``); an exception it raises (a cancel) cancels the tasks left and
    propagates.  Answers come back in the order of ``C``, whatever order the tasks finish in.
    """
    jobs = [PriceJob(np.asarray(c, dtype=float), starts[i] if starts is not None else None,
                     tuple(known[i]) if known is not None else (), ceilings[i] if ceilings is not None else None)
            for i, c in enumerate(C)]
    b = max(1, int(block))
    chunks = [jobs[i:i + b] for i in range(0, len(jobs), b)]
    if progress is None:
        return [p for ps in executor.map(_price_task, [(dp_tol, ch, occ_tol) for ch in chunks], om_handle)
                for p in ps]
    tasks = [executor.submit(_price_task, om_handle, (dp_tol, ch, occ_tol)) for ch in chunks]
    size = {id(t): len(ch) for t, ch in zip(tasks, chunks, strict=True)}
    pending: list[Task] = list(tasks)
    try:
        while pending:
            _, pending = executor.wait(pending, timeout=POLL_S)
            progress(len(jobs) - sum(size[id(t)] for t in pending), len(jobs))
        return [p for t in tasks for p in t.result()]
    finally:
        for t in pending:
            executor.cancel(t)


POLL_S = 0.2  # how often a waiting search reports progress (and sees a cancel request)


def _price_task(om: OptionModel, args: tuple[float, Sequence[PriceJob], float | None]) -> list[PricedColumn]:
    dp_tol, jobs, occ_tol = args
    return price(om, dp_tol, jobs, occ_tol=occ_tol)


__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "PricedColumn", "RayExecutor", "Task", "TaskFailed",
           "PriceJob", "make_executor", "price", "price_block_size", "price_occupancy_tol", "price_weights"]
