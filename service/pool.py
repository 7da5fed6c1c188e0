"""A pool of solver processes with a bounded queue, a time limit per task, cancellation, and replacement.

Each *slot* is a thread that owns one solver process (``multiprocessing`` spawn context) and feeds it one task at
a time over a pipe.  The thread, not the event loop, waits on the pipe: it forwards progress, enforces the time
limit (killing and replacing the process when it is exceeded), and passes a cancel request to the process through
the pipe (a ``("cancel", id)`` message that the solver's progress callback polls for); a process that does not
stop within a grace period is killed and replaced too.  Results are handed back to the event loop through
``call_soon_threadsafe``.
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

from . import metrics
from .worker import worker_main

log = logging.getLogger("attnplan.service.pool")

CANCEL_GRACE_S = 1.0
POLL_S = 0.05
CANCEL_POLL_S = 0.25
READY_TIMEOUT_S = 180.0


class QueueFull(Exception):
    """No solver process is free and the queue is full."""


class WorkTimeout(Exception):
    """The task exceeded its time limit; its process was replaced."""


class WorkCancelled(Exception):
    """The task was cancelled before or while it ran."""


class WorkerCrashed(Exception):
    """The solver process died while running the task; it was replaced."""


class PoolClosed(Exception):
    """The pool is shutting down."""


@dataclass
class WorkItem:
    task: dict[str, Any]
    timeout: float
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[dict[str, Any]]
    on_start: Callable[[], bool] | None = None
    on_progress: Callable[[float, str], None] | None = None
    should_cancel: Callable[[], bool] | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    enqueued: float = field(default_factory=time.monotonic)
    started: float | None = None
    id: str = field(default_factory=lambda: uuid.uuid4().hex)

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
            item = self.pool._take()
            if item is None:
                break
            self.busy = True
            try:
                self._run(item)
            except Exception as exc:  # noqa: BLE001 - a slot must survive anything
                log.exception("solver slot %d failed", self.index)
                self.pool._resolve(item, exc=exc)
                self._replace("error")
            finally:
                self.busy = False
                self.pool._done_one()
        self.stop()

    def _run(self, item: WorkItem) -> None:
        if item.cancelled() or (item.on_start is not None and not item.on_start()):
            self.pool._resolve(item, exc=WorkCancelled())
            return
        item.started = time.monotonic()
        self.conn.send(("task", item.id, item.task))
        deadline = item.started + item.timeout
        cancel_sent: float | None = None
        next_cancel_check = 0.0
        while True:
            try:
                if self.conn.poll(POLL_S):
                    kind, payload = self.conn.recv()
                    if kind == "progress" and item.on_progress is not None:
                        try:
                            item.on_progress(payload[1], payload[2])
                        except Exception:  # noqa: BLE001 - progress reporting must not kill the task
                            log.exception("progress callback failed")
                    elif kind == "done":
                        if cancel_sent is not None:
                            self.pool._resolve(item, exc=WorkCancelled())
                        else:
                            self.pool._resolve(item, value=payload[1])
                        return
                    continue
            except (EOFError, OSError):
                pass
            now = time.monotonic()
            if self.proc is None or not self.proc.is_alive():
                self.pool._resolve(item, exc=WorkerCrashed("the solver process died"))
                self._replace("crash")
                return
            if now > deadline:
                self.pool._resolve(item, exc=WorkTimeout(f"time limit of {item.timeout:g} s exceeded"))
                self._replace("timeout")
                return
            if cancel_sent is None and now >= next_cancel_check:
                next_cancel_check = now + CANCEL_POLL_S
                if item.cancelled() or self.pool.closing:
                    try:
                        self.conn.send(("cancel", item.id))
                    except (OSError, ValueError):
                        pass
                    cancel_sent = now
            if cancel_sent is not None and now - cancel_sent > CANCEL_GRACE_S:
                self.pool._resolve(item, exc=WorkCancelled())
                self._replace("cancel")
                return


class SolverPool:
    """Solver processes behind a bounded queue."""

    def __init__(self, workers: int, queue_size: int, config: dict[str, Any]) -> None:
        self.queue_size = queue_size
        self.config = config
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
    def submit(self, task: dict[str, Any], timeout: float, *, on_start: Callable[[], bool] | None = None,
               on_progress: Callable[[float, str], None] | None = None,
               should_cancel: Callable[[], bool] | None = None) -> WorkItem:
        """Queue a task; raise ``QueueFull`` if no process is free and the queue is full."""
        loop = asyncio.get_running_loop()
        item = WorkItem(task=task, timeout=timeout, loop=loop, future=loop.create_future(), on_start=on_start,
                        on_progress=on_progress, should_cancel=should_cancel)
        with self._cv:
            if self.closing:
                raise PoolClosed("the server is shutting down")
            idle = len(self.slots) - self._running
            if len(self._pending) >= max(0, idle) + self.queue_size:
                raise QueueFull(f"{len(self._pending)} tasks waiting, {self._running} running")
            self._pending.append(item)
            self._cv.notify()
        metrics.QUEUE_DEPTH.set(len(self._pending))
        return item

    async def run(self, task: dict[str, Any], timeout: float) -> dict[str, Any]:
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
    def _take(self) -> WorkItem | None:
        with self._cv:
            while not self._pending and not self.closing:
                self._cv.wait(0.5)
            if self.closing:
                return None
            self._running += 1
            item = self._pending.popleft()
        metrics.QUEUE_DEPTH.set(len(self._pending))
        return item

    def _done_one(self) -> None:
        with self._cv:
            self._running -= 1

    @staticmethod
    def _resolve(item: WorkItem, value: dict[str, Any] | None = None, exc: BaseException | None = None) -> None:
        now = time.monotonic()
        if value is not None:
            meta = value.setdefault("meta", {})
            meta["queue_s"] = (item.started or now) - item.enqueued
            meta["run_s"] = now - (item.started or now)

        def settle() -> None:
            if item.future.done():
                return
            if exc is not None:
                item.future.set_exception(exc)
            else:
                item.future.set_result(value if value is not None else {})

        try:
            item.loop.call_soon_threadsafe(settle)
        except RuntimeError:  # the loop is closed (shutdown)
            pass
