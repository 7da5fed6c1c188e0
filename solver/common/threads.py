"""The engine's threads: its own pool, and how many threads the BLAS library may use while it computes.

OpenBLAS's worker threads wait for work by spinning.  When another process holds one of the cores (a second solve,
the service's other workers, anything on a shared machine), a BLAS call split over two threads waits for the one that
was descheduled, and the engine's many mid-sized products (batched ``matmul`` steps of a DBN contraction, the
``dot`` products of a Krylov solve) slow down by 3-10x instead of 2x faster: measured here, the ring-shaped DBN of
``benchmarks/bench_factored.py`` (1e5 states, ``M_0`` + T = 1..2) took a median 40.6 s wall with OpenBLAS's default
two threads against 8.1 s with one, alternated, while other work used about one core.  The engine therefore runs
its numerics with ``BLAS_THREADS`` BLAS threads (one by default) and uses the cores by its own threads instead (the
modes' chains, ``solver.attention.options.set_threads``), which block when they wait.

The pool (``parallel_map``, ``set_threads``: one thread per core by default) runs independent pieces of one product
at once: the modes' chains of a sweep (``solver.attention.options.per_mode``) and the halves of a large contraction
step (``solver.model.contraction``).  numpy's ``matmul`` and scipy's sparse products release the GIL.  Work handed
to the pool from inside one of its threads runs in that thread (no nested parallelism).

``blas_limited`` (and ``ensure_blas``) apply the limit: the first computation sets the process's BLAS threads to
``BLAS_THREADS`` (``threadpoolctl``), once; later entries cost a flag test.  It is a process-wide setting, not a
scope, because OpenBLAS (0.3.31 here) ignores a change of its thread count made from any thread other than the
main one once the main thread has set it, so a limit set and restored around each computation would not hold in
the threads that compute (the modes' pool, a service's worker threads).  ``set_blas_threads(0)`` before the first
computation leaves the process's setting alone.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from .errors import InvalidOptionError

__all__ = ["BLAS_THREADS", "blas_limited", "blas_threads", "cuts", "ensure_blas", "engine_threads", "parallel_map",
           "set_blas_threads", "set_threads"]

BLAS_THREADS = 1  # BLAS threads while the engine computes (``set_blas_threads``; 0: leave the library's own setting)

_F = TypeVar("_F", bound=Callable[..., Any])
_R = TypeVar("_R")
_A = TypeVar("_A")
_PREFIX = "attnplan-engine"


class _Pool:
    """The engine's thread pool (made on first use; ``set_threads(1)`` turns it off)."""

    def __init__(self) -> None:
        self.n = max(1, os.cpu_count() or 1)
        self.pool: ThreadPoolExecutor | None = None
        self.lock = threading.Lock()

    def set(self, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise InvalidOptionError("/threads", f"must be an integer >= 1, got {n!r}")
        with self.lock:
            if n != self.n and self.pool is not None:
                self.pool.shutdown(wait=True)
                self.pool = None
            self.n = n

    def map(self, fn: Callable[[_A], _R], items: Iterable[_A]) -> list[_R]:
        xs = list(items)
        if self.n == 1 or len(xs) < 2 or threading.current_thread().name.startswith(_PREFIX):
            return [fn(x) for x in xs]
        with self.lock:
            if self.pool is None:
                self.pool = ThreadPoolExecutor(max_workers=self.n, thread_name_prefix=_PREFIX)
            pool = self.pool
        return list(pool.map(fn, xs))


_POOL = _Pool()


def set_threads(n: int) -> None:
    """How many threads the engine computes with (default: one per core; 1 turns its threading off)."""
    _POOL.set(n)


def engine_threads() -> int:
    """How many threads the engine computes with (``set_threads``)."""
    return _POOL.n


def cuts(n: int, parts: int) -> list[tuple[int, int]]:
    """``range(n)`` in ``parts`` consecutive pieces ``(lo, hi)`` of near-equal length (one per thread)."""
    return [(n * i // parts, n * (i + 1) // parts) for i in range(parts)]


def parallel_map(fn: Callable[[_A], _R], items: Iterable[_A]) -> list[_R]:
    """``[fn(x) for x in items]`` on the engine's pool (in the calling thread when the pool is off, for one item,
    or when called from one of the pool's own threads)."""
    return _POOL.map(fn, items)


class _Limit:
    def __init__(self) -> None:
        self.n = BLAS_THREADS
        self.lock = threading.Lock()
        self.applied = False  # the process's BLAS threads are set (once, at the first computation)

    def ensure(self) -> None:
        if self.applied:
            return
        with self.lock:
            if not self.applied:
                self._apply()

    def _apply(self) -> None:
        if self.n > 0:
            from threadpoolctl import ThreadpoolController  # here: it sees the BLAS libraries loaded by now

            ThreadpoolController().limit(limits=self.n, user_api="blas")  # kept: never restored
        self.applied = True


_LIMIT = _Limit()


def set_blas_threads(n: int) -> None:
    """BLAS threads while the engine computes (default 1; 0 leaves the process's own setting alone).  Applied at
    the next computation (at once when one has run already)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise InvalidOptionError("/blas_threads", f"must be an integer >= 0, got {n!r}")
    with _LIMIT.lock:
        _LIMIT.n = n
        if _LIMIT.applied:
            _LIMIT._apply()


def blas_threads() -> int:
    """BLAS threads while the engine computes (``set_blas_threads``)."""
    return _LIMIT.n


def ensure_blas() -> None:
    """Set the process's BLAS threads to the engine's, if no computation has yet (a flag test afterwards)."""
    _LIMIT.ensure()


def blas_limited(fn: _F) -> _F:
    """``fn`` run with the engine's BLAS threads (``ensure_blas``)."""
    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        _LIMIT.ensure()
        return fn(*args, **kwargs)
    return wrapped  # type: ignore[return-value]
