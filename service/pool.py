"""A pool of solver processes with a bounded queue, a time limit per task, cancellation, and replacement.

Each *slot* is a thread that owns one solver process (``multiprocessing`` spawn context) and feeds it one task at
a time over a pipe.  The thread, not the event loop, waits on the pipe: it forwards progress, enforces the time
limit (killing and replacing the process when it is exceeded), and passes a cancel request to the process through
the pipe (a ``("cancel", id)`` message that the solver's progress callback polls for); a process that does not
stop within a grace period is killed and replaced too.  Results are handed back to the event loop through
``call_soon_threadsafe``.

**Batches.** Work items whose tasks have the same ``service.tasks.coalesce_key`` (weighted solves on one option
model) that are waiting when a slot takes one are taken with it, up to ``max_batch``, and sent as one ``("tasks",
...)`` message: the process solves them as one block where that answers each as alone (``worker.run_tasks``) and
sends each answer as soon as it is ready.  Nothing waits for a batch to fill: a batch is what queued up while every
process was busy.  Time limits and cancellation stay per item: an item that times out or is cancelled is answered
at once and detached from its batch, which runs on for the others; only when it was the last item still waiting is
the process's work stopped (cancel, or kill on a time limit) as for a lone task.  A crash fails every item of the
batch (each is retried or re-queued by its caller, as for a lone task).

**Affinity.**  Each slot remembers which named models its process holds a planner for (``model_key``).  A slot
takes the oldest item whose model its process holds; failing that, it passes over an item whose model another live
process holds while that item has waited less than a cold build is measured to cost on top of a warm answer for
that model; after that, any slot takes it.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import multiprocessing as mp
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cachetools import LRUCache

from . import metrics
from .answers import Answer, with_meta
from .tasks import Task, coalesce_key, model_key
from .worker import worker_main

log = logging.getLogger("attnplan.service.pool")

CANCEL_GRACE_S = 1.0
POLL_S = 0.05
CANCEL_POLL_S = 0.25
READY_TIMEOUT_S = 180.0


class QueueFull(Exception):
    """No solver process is free and the queue is full."""


class WorkTimeout(Exception):
    """The task exceeded its time limit (its process was replaced unless batch-mates still wait for it)."""


class WorkCancelled(Exception):
    """The task was cancelled before or while it ran."""


class WorkerCrashed(Exception):
    """The solver process died while running the task; it was replaced."""


class PoolClosed(Exception):
    """The pool is shutting down."""


@dataclass(eq=False)
class WorkItem:
    task: Task
    timeout: float
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[Answer]
    on_start: Callable[[], bool] | None = None
    on_progress: Callable[[float, str], None] | None = None
    should_cancel: Callable[[], bool] | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    enqueued: float = field(default_factory=time.monotonic)
    started: float | None = None
    id: str = field(default_factory=lambda: uuid.uuid4().hex)
    key: str | None = None  # coalesce_key of the task: equal keys may run as one batch
    model: str | None = None  # model_key of the task (affinity)

    def cancelled(self) -> bool:
        return self.cancel.is_set() or (self.should_cancel is not None and self.should_cancel())


class _Slot:
    """One solver process and the thread that drives it."""

    def __init__(self, pool: SolverPool, index: int) -> None:
        self.pool, self.index = pool, index
        self.proc: Any = None
        self.conn: Any = None
        self.ready = False
        self.threads: int | None = None  # solver threads the process reported when ready
        self.busy = False
        self.warm: LRUCache[str, None] = LRUCache(int(pool.config.get("cache_size", 8)))  # model_key -> planner held
        self.thread = threading.Thread(target=self._loop, name=f"solver-slot-{index}", daemon=True)

    # ------------------------------------------------------------ process life
    def _spawn(self) -> bool:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=worker_main, args=(child, self.pool.config),
                                name=f"attnplan-solver-{self.index}", daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline and not self.pool.closing:
            try:
                if self.conn.poll(0.1):
                    msg = self.conn.recv()
                    if msg[0] == "ready":
                        self.threads = int(msg[1]["threads"])
                        self.warm = LRUCache(int(self.pool.config.get("cache_size", 8)))
                        for name in self.pool.config.get("warm_presets", []):
                            self.warm[f"preset:{name}"] = None
                        self.ready = True
                        return True
            except (EOFError, OSError):
                break
            if not self.proc.is_alive():
                break
        log.error("solver process %d did not start", self.index)
        self._kill()
        return False

    def _kill(self) -> None:
        self.ready = False
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(5)
        if self.conn is not None:
            self.conn.close()
        self.proc = self.conn = None

    def _replace(self, reason: str) -> None:
        metrics.WORKER_RESTARTS.labels(reason=reason).inc()
        self._kill()

    def stop(self) -> None:
        if self.conn is not None:
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
        if self.proc is not None:
            self.proc.join(2)
        self._kill()

    # -------------------------------------------------------------- the loop
    def _loop(self) -> None:
        backoff = 0.5
        while not self.pool.closing:
            if self.proc is None or not self.proc.is_alive():
                if not self._spawn():
                    time.sleep(backoff)
                    backoff = min(10.0, backoff * 2)
                    continue
                backoff = 0.5
            items = self.pool._take(self)
            if items is None:
                break
            self.busy = True
            try:
                self._run(items)
            except Exception as exc:  # noqa: BLE001 - a slot must survive anything
                log.exception("solver slot %d failed", self.index)
                for item in items:
                    self.pool._resolve(item, exc=exc)
                self._replace("error")
            finally:
                self.busy = False
                self.pool._done_one()
        self.stop()

    def _run(self, items: list[WorkItem]) -> None:
        """Run a batch (one item, or several of one ``coalesce_key``); every item is answered exactly once."""
        live = []
        for item in items:
            if item.cancelled() or (item.on_start is not None and not item.on_start()):
                self.pool._resolve(item, exc=WorkCancelled())
            else:
                live.append(item)
        if not live:
            return
        sent = list(live)  # answer i of the process is sent[i]'s
        started = time.monotonic()
        for item in sent:
            item.started = started
        task_id = sent[0].id
        if len(sent) == 1:
            self.conn.send(("task", task_id, sent[0].task))
        else:
            self.conn.send(("tasks", task_id, [item.task for item in sent]))
            metrics.BATCHED.inc(len(sent))
        metrics.BATCH_SIZE.observe(len(sent))
        cancel_sent: float | None = None
        next_cancel_check = 0.0
        while True:
            try:
                if self.conn.poll(POLL_S):
                    kind, payload = self.conn.recv()
                    if kind == "progress":
                        for item in live:
                            if item.on_progress is not None:
                                try:
                                    item.on_progress(payload[1], payload[2])
                                except Exception:  # noqa: BLE001 - progress reporting must not kill the task
                                    log.exception("progress callback failed")
                    elif kind == "part":  # one answer of a batch, sent as soon as it was ready
                        item, answer = sent[payload[1]], payload[2]
                        self._learn([item], [answer])
                        if answer.meta.block_size:
                            metrics.BLOCK_SOLVED.inc()
                        if item in live:  # else answered already (timed out or cancelled, detached)
                            live.remove(item)
                            if cancel_sent is not None:
                                self.pool._resolve(item, exc=WorkCancelled())
                            else:
                                self.pool._resolve(item, value=answer)
                    elif kind == "done":
                        if len(sent) == 1:
                            self._learn(sent, [payload[1]])
                            if cancel_sent is not None:
                                self.pool._resolve(sent[0], exc=WorkCancelled())
                            else:
                                self.pool._resolve(sent[0], value=payload[1])
                        else:  # every answer came as a part; one still waiting was cancelled, or is a bug
                            for item in live:
                                self.pool._resolve(item, exc=WorkCancelled() if cancel_sent is not None else
                                                   WorkerCrashed("the solver process sent no answer"))
                        return
                    continue
            except (EOFError, OSError):
                pass
            now = time.monotonic()
            if self.proc is None or not self.proc.is_alive():
                for item in live:
                    self.pool._resolve(item, exc=WorkerCrashed("the solver process died"))
                self._replace("crash")
                return
            expired = [item for item in live if now > item.started + item.timeout]  # type: ignore[operator]
            for item in expired:
                live.remove(item)
                fate = ("the solver process was replaced" if not live else
                        f"it left its batch, which runs on for {len(live)} other request(s)")
                self.pool._resolve(item, exc=WorkTimeout(f"time limit of {item.timeout:g} s exceeded; {fate}"))
            if expired and not live:  # nobody waits for this work any more: stop it the sure way
                self._replace("timeout")
                return
            if cancel_sent is None and now >= next_cancel_check:
                next_cancel_check = now + CANCEL_POLL_S
                gone = [item for item in live if self.pool.closing or item.cancelled()]
                if gone and len(gone) == len(live):  # the last ones waiting: stop the process's work
                    try:
                        self.conn.send(("cancel", task_id))
                    except (OSError, ValueError):
                        pass
                    cancel_sent = now
                else:  # detach them; the batch runs on for the others
                    for item in gone:
                        self.pool._resolve(item, exc=WorkCancelled())
                        live.remove(item)
            if cancel_sent is not None and now - cancel_sent > CANCEL_GRACE_S:
                for item in live:
                    self.pool._resolve(item, exc=WorkCancelled())
                self._replace("cancel")
                return

    def _learn(self, items: list[WorkItem], answers: list[Answer | None]) -> None:
        """Which models this process now holds, and what a cold and a warm answer cost on each (affinity)."""
        for item, answer in zip(items, answers):
            meta = answer.meta if answer is not None else None
            if item.model is None or meta is None or not meta.model_id:
                continue  # not a named model, or its planner was not built
            self.warm[item.model] = None
            if meta.solve_s is not None:
                self.pool._observe(item.model, meta.cache_hit, float(meta.model_s or 0.0) + float(meta.solve_s))


class SolverPool:
    """Solver processes behind a bounded queue."""

    def __init__(self, workers: int, queue_size: int, config: dict[str, Any], max_batch: int = 1,
                 affinity: bool = True) -> None:
        self.queue_size = queue_size
        self.config = config
        self.max_batch = max_batch
        self.affinity = affinity
        self._cost: dict[str, tuple[float | None, float | None]] = {}  # model_key -> (cold s, warm s) per answer
        self.closing = False
        self._pending: collections.deque[WorkItem] = collections.deque()
        self._cv = threading.Condition()
        self._running = 0
        self.slots = [_Slot(self, i) for i in range(workers)]

    def start(self) -> None:
        for s in self.slots:
            s.thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop taking work, fail what is waiting, and stop every process."""
        with self._cv:
            self.closing = True
            pending = list(self._pending)
            self._pending.clear()
            self._cv.notify_all()
        for item in pending:
            self._resolve(item, exc=PoolClosed("the server is shutting down"))
        for s in self.slots:
            s.thread.join(timeout)
            s._kill()

    # ------------------------------------------------------------------- state
    @property
    def ready(self) -> bool:
        return any(s.ready for s in self.slots)

    def depth(self) -> int:
        """Tasks waiting for a solver process."""
        return len(self._pending)

    def running(self) -> int:
        return self._running

    # ----------------------------------------------------------------- submit
    def submit(self, task: Task, timeout: float, *, on_start: Callable[[], bool] | None = None,
               on_progress: Callable[[float, str], None] | None = None,
               should_cancel: Callable[[], bool] | None = None) -> WorkItem:
        """Queue a task; raise ``QueueFull`` if no process is free and the queue is full."""
        loop = asyncio.get_running_loop()
        item = WorkItem(task=task, timeout=timeout, loop=loop, future=loop.create_future(), on_start=on_start,
                        on_progress=on_progress, should_cancel=should_cancel,
                        key=coalesce_key(task) if self.max_batch > 1 else None, model=model_key(task))
        with self._cv:
            if self.closing:
                raise PoolClosed("the server is shutting down")
            idle = len(self.slots) - self._running
            if len(self._pending) >= max(0, idle) + self.queue_size:
                raise QueueFull(f"{len(self._pending)} tasks waiting, {self._running} running")
            self._pending.append(item)
            self._cv.notify_all()  # every idle slot looks: the item may be meant for a warm one
        metrics.QUEUE_DEPTH.set(len(self._pending))
        return item

    async def run(self, task: Task, timeout: float) -> Answer:
        """Run a task and wait for its answer: at most ``timeout`` in the queue and ``timeout`` running.

        The caller's cancellation, or a wait that exceeds the bound, cancels the task.
        """
        item = self.submit(task, timeout)
        try:
            return await asyncio.wait_for(asyncio.shield(item.future), 2 * timeout + CANCEL_GRACE_S)
        except TimeoutError:
            item.cancel.set()
            raise WorkTimeout(f"no solver process became free within {timeout:g} s") from None
        except asyncio.CancelledError:
            item.cancel.set()
            raise

    # ------------------------------------------------------------ slot side
    def _take(self, slot: _Slot) -> list[WorkItem] | None:
        """The next batch for ``slot``: the oldest item it should take (``_pick``) and, if its task has a
        ``coalesce_key``, the other waiting items of that key, oldest first, up to ``max_batch`` in all and at most
        this slot's share of them (the other processes must keep work too)."""
        with self._cv:
            while True:
                if self.closing:
                    return None
                item, wait = self._pick(slot)
                if item is not None:
                    break
                self._cv.wait(wait)
            self._pending.remove(item)
            batch = [item]
            if item.key is not None and self.max_batch > 1:
                mates = [other for other in self._pending if other.key == item.key]
                share = -(-(len(mates) + 1) // len(self.slots))  # ceil over the processes
                for other in mates[:min(self.max_batch, share) - 1]:
                    self._pending.remove(other)
                    batch.append(other)
            self._running += 1
        metrics.QUEUE_DEPTH.set(len(self._pending))
        return batch

    def _pick(self, slot: _Slot) -> tuple[WorkItem | None, float]:
        """The item ``slot`` should take, else (None, how long to wait before looking again): the oldest whose model
        its process holds warm; else the oldest that no other live process holds warm, or that has waited longer
        than a warm answer on its model is measured to save (``_patience``)."""
        wait = 0.5
        if not self._pending:
            return None, wait
        if not self.affinity:
            return self._pending[0], 0.0
        for item in self._pending:
            if item.model is not None and item.model in slot.warm:
                return item, 0.0
        now = time.monotonic()
        for item in self._pending:
            if item.model is None or not any(s is not slot and s.ready and item.model in s.warm
                                             for s in self.slots):
                return item, 0.0
            left = item.enqueued + self._patience(item.model) - now
            if left <= 0:
                return item, 0.0
            wait = min(wait, left)
        return None, wait

    def _patience(self, model: str) -> float:
        """How long an item may wait for a process holding its model: what a cold answer cost beyond a warm one
        (0 until both were measured)."""
        cold, warm = self._cost.get(model, (None, None))
        return 0.0 if cold is None or warm is None else max(0.0, cold - warm)

    def _observe(self, model: str, hit: bool, seconds: float) -> None:
        """Record an answer's time in the solver process: the last cold one, and a running mean of warm ones."""
        with self._cv:
            cold, warm = self._cost.get(model, (None, None))
            if hit:
                warm = seconds if warm is None else 0.8 * warm + 0.2 * seconds
            else:
                cold = seconds
            self._cost[model] = (cold, warm)

    def _done_one(self) -> None:
        with self._cv:
            self._running -= 1

    @staticmethod
    def _resolve(item: WorkItem, value: Answer | None = None, exc: BaseException | None = None) -> None:
        now = time.monotonic()
        answer = None if value is None else with_meta(value, queue_s=(item.started or now) - item.enqueued,
                                                      run_s=now - (item.started or now))
        if answer is None and exc is None:
            exc = WorkerCrashed("the solver process sent no answer")

        def settle() -> None:
            if item.future.done():
                return
            if exc is not None:
                item.future.set_exception(exc)
            elif answer is not None:
                item.future.set_result(answer)

        try:
            item.loop.call_soon_threadsafe(settle)
        except RuntimeError:  # the loop is closed (shutdown)
            pass
