"""Transposing copies of many-axis arrays at memory speed: ``permuted(A, perm)``.

A step of a planned contraction (``solver.model.contraction``) views its operand as a batched matrix; where no
view exists its operand is copied into that layout first.  On a DBN of many small variables (SysAdmin's 20
binary computers: 20 axes of length 2) numpy does such a copy in its destination's order with an inner loop over
the destination's last axis alone, two elements long: measured here on a ``(2,) * 20`` array, 5-20 ms a copy
against 0.6 ms for a contiguous copy of the same 8 MB, and these copies were more than half the time of the
SysAdmin 3 sub-policy chains.

Here the copy is planned once per (shape, permutation): the destination's axes are coalesced where the source is
contiguous along them too, then the innermost destination axes and the innermost source axes (each run at
least ``BLOCK`` elements long) form a *block* whose offsets in both arrays are tabulated; a compiled loop
(numba) walks the remaining axes in the destination's order and moves one block at each position, so reads and
writes both come in runs.  The outer positions are split over the engine's threads (the loop releases the GIL).
Where the destination's last coalesced axis is ``BLOCK`` elements or longer, numpy's own loop is as fast or
faster, and does the copy (split over the threads when large).  The result is the array
``np.ascontiguousarray(A.transpose(perm))`` gives, element for element.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from ..common.threads import cuts, engine_threads, parallel_map

__all__ = ["BLOCK", "MIN_ELEMENTS", "permuted"]

# A block holds at least this many elements of consecutive destination and of consecutive source addresses each
# (measured on random permutations of a (2,) * 20 array: 8 -> 1.5-2.3 ms, 16 -> 2.2-3.1 ms, 64 -> 1.4-3.2 ms a
# copy, numpy 5.5-20 ms).
BLOCK = 8
# Below this many elements numpy's own copy is used: what the compiled loop saves there does not pay for starting
# numba in a process (about 0.5 s: its import and the cached loop's loading), which the ring DBN of 1e5 states would
# pay for two copies of 20,000 elements a product.
MIN_ELEMENTS = 1 << 16
# Elements a thread copies at least (smaller copies run in the calling thread).
SPLIT_MIN_ELEMENTS = 1 << 18


@functools.cache
def _kernel() -> Callable[..., None]:
    """The compiled block loop (numba, compiled on first use; cached on disk where numba finds a place)."""
    import numba

    def blocks(src: np.ndarray, dst: np.ndarray, shape: np.ndarray, sstride: np.ndarray, dstride: np.ndarray,
               offs: np.ndarray, offd: np.ndarray, lo: int, hi: int) -> None:  # pragma: no cover (compiled)
        n = shape.shape[0]
        idx = np.zeros(n, np.int64)
        bs = 0
        bd = 0
        rem = lo
        for k in range(n - 1, -1, -1):  # the position ``lo`` in the outer axes (destination order)
            q = rem % shape[k]
            rem //= shape[k]
            idx[k] = q
            bs += q * sstride[k]
            bd += q * dstride[k]
        nb = offs.shape[0]
        for _ in range(lo, hi):
            for j in range(nb):
                dst[bd + offd[j]] = src[bs + offs[j]]
            k = n - 1
            while k >= 0:  # the next outer position
                idx[k] += 1
                bs += sstride[k]
                bd += dstride[k]
                if idx[k] < shape[k]:
                    break
                bs -= sstride[k] * shape[k]
                bd -= dstride[k] * shape[k]
                idx[k] = 0
                k -= 1

    try:
        return numba.njit(nogil=True, cache=True)(blocks)
    except RuntimeError:  # numba finds no writable cache directory: compile in every process instead
        return numba.njit(nogil=True)(blocks)


class _Plan:
    """The block tables of one transposing copy (see the module docstring)."""

    def __init__(self, shape: tuple[int, ...], perm: tuple[int, ...]) -> None:
        n = len(shape)
        cstride = [1] * n
        for k in range(n - 2, -1, -1):
            cstride[k] = cstride[k + 1] * shape[k + 1]
        self.out_shape = tuple(shape[p] for p in perm)
        dstride = [1] * n
        for k in range(n - 2, -1, -1):
            dstride[k] = dstride[k + 1] * self.out_shape[k + 1]
        axes: list[tuple[int, int, int]] = []  # (length, source stride, destination stride), destination order
        for k in range(n):
            d, s, t = self.out_shape[k], cstride[perm[k]], dstride[k]
            if d == 1:
                continue
            if axes and axes[-1][1] == d * s and axes[-1][2] == d * t:  # contiguous in both: one axis
                axes[-1] = (axes[-1][0] * d, s, t)
            else:
                axes.append((d, s, t))
        inner: set[int] = set()
        for key in (lambda k: -k, lambda k: axes[k][1]):  # destination innermost, then source innermost
            run = 1
            for k in sorted(range(len(axes)), key=key):
                if run >= BLOCK:
                    break
                run *= axes[k][0]
                inner.add(k)
        offs = np.zeros(1, np.int64)
        offd = np.zeros(1, np.int64)
        for k in sorted(inner):
            d, s, t = axes[k]
            offs = (offs[:, None] + s * np.arange(d, dtype=np.int64)[None]).ravel()
            offd = (offd[:, None] + t * np.arange(d, dtype=np.int64)[None]).ravel()
        # numpy's copy loops along the destination's last (coalesced) axis: from ``BLOCK`` elements there it is as
        # fast or faster (measured on the copies of the SysAdmin 3, Wildfire 1 and ring 1e6 plans)
        self.by_numpy = bool(axes) and axes[-1][0] >= BLOCK
        outer = [axes[k] for k in range(len(axes)) if k not in inner] or [(1, 0, 0)]
        self.shape = np.array([a[0] for a in outer], dtype=np.int64)
        self.sstride = np.array([a[1] for a in outer], dtype=np.int64)
        self.dstride = np.array([a[2] for a in outer], dtype=np.int64)
        self.offs, self.offd = offs, offd
        self.n_outer = int(np.prod(self.shape))

    def run(self, A: np.ndarray, perm: tuple[int, ...]) -> np.ndarray:
        out = np.empty(self.out_shape)
        n = engine_threads()
        if self.by_numpy:
            _numpy_copy(A.transpose(perm), out, n if A.size >= SPLIT_MIN_ELEMENTS else 1)
            return out
        src, dst = A.reshape(-1), out.reshape(-1)
        kernel = _kernel()
        args: tuple[Any, ...] = (src, dst, self.shape, self.sstride, self.dstride, self.offs, self.offd)
        if n == 1 or A.size < SPLIT_MIN_ELEMENTS or self.n_outer < n:
            kernel(*args, 0, self.n_outer)
        else:
            parallel_map(lambda cut: kernel(*args, *cut), cuts(self.n_outer, n))
        return out


@functools.lru_cache(maxsize=4096)
def _plan(shape: tuple[int, ...], perm: tuple[int, ...]) -> _Plan:
    return _Plan(shape, perm)


def permuted(A: np.ndarray, perm: tuple[int, ...]) -> np.ndarray:
    """``np.ascontiguousarray(A.transpose(perm))``, the same array, by the planned block copy where ``A`` is a large
    C-contiguous float64 array and the destination's last axis is short (else by numpy, split over the engine's
    threads when large)."""
    if A.size < MIN_ELEMENTS or A.dtype != np.float64 or not A.flags.c_contiguous:
        return np.ascontiguousarray(A.transpose(perm))
    perm = tuple(int(p) for p in perm)
    return _plan(tuple(A.shape), perm).run(A, perm)


def _numpy_copy(view: np.ndarray, out: np.ndarray, n: int) -> None:
    """``out[...] = view``, its pieces along the first axis longer than one copied at once on ``n`` threads (a
    transposing copy is bound by memory, which one core does not saturate)."""
    axis = next((k for k, d in enumerate(view.shape) if d >= n), None)
    if n == 1 or axis is None:
        out[...] = view
        return
    lead = (slice(None),) * axis

    def one(cut: tuple[int, int]) -> None:
        piece = lead + (slice(*cut),)
        out[piece] = view[piece]
    parallel_map(one, cuts(view.shape[axis], n))
