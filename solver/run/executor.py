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

Nothing here knows a query: the Pareto search's parallel step, ``solver.queries.pricing.price_weights``, is written
on this protocol.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol, TypeVar, runtime_checkable

from cachetools import LRUCache

from ..common.errors import InvalidOptionError, PlannerError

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
        self._states: LRUCache[str, Any] = LRUCache(KEYED_STATE_CACHE)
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
        if state is None:
            state = init()
            with self._lock:
                self._states[key] = state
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
        self.states: LRUCache[str, Any] = LRUCache(capacity)

    def call(self, key: str, init: Callable[[], Any], fn: Callable[..., Any], *args: Any) -> Any:
        state = self.states.get(key)
        if state is None:
            state = self.states[key] = init()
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


__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "RayExecutor", "Task", "TaskFailed", "make_executor"]
