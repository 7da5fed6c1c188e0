"""The planned transposing copy (``solver.model.permute.permuted``) against numpy's own copy of the same view.

A copy moves values, so the two must be equal element for element, on any shape and permutation: many short axes
(the binary variables of SysAdmin), a few long ones, axes of length 1, with one and with two engine threads (the
outer positions split at arbitrary points), and below the size where numpy's copy is used.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import solver.model.permute as P
from solver.common.threads import engine_threads, set_threads

MAX_ELEMENTS = 1 << 16  # arrays of at most 512 KB, whatever the draw


@st.composite
def _case(draw: st.DrawFn) -> tuple[tuple[int, ...], tuple[int, ...]]:
    n = draw(st.integers(1, 16))
    shape: list[int] = []
    for _ in range(n):  # each length drawn among those that keep the array within MAX_ELEMENTS
        room = MAX_ELEMENTS // max(1, int(np.prod(shape, dtype=np.int64)))
        shape.append(draw(st.sampled_from([d for d in (1, 2, 2, 2, 3, 4, 5, 10) if d <= room])))
    perm = tuple(draw(st.permutations(range(n))))
    return tuple(shape), perm


@pytest.mark.parametrize("threads", [1, 2])
@settings(max_examples=60, deadline=None)
@given(case=_case(), block=st.sampled_from([1, 2, 8, 64]))
def test_permuted_equals_numpy(threads: int, case: tuple[tuple[int, ...], tuple[int, ...]], block: int) -> None:
    shape, perm = case
    A = np.random.default_rng(len(shape)).random(shape)
    before, old_block, old_min, old_split = engine_threads(), P.BLOCK, P.MIN_ELEMENTS, P.SPLIT_MIN_ELEMENTS
    set_threads(threads)
    P.BLOCK, P.MIN_ELEMENTS, P.SPLIT_MIN_ELEMENTS = block, 0, 0  # the compiled path and the split, at every size
    P._plan.cache_clear()
    try:
        out = P.permuted(A, perm)
    finally:
        set_threads(before)
        P.BLOCK, P.MIN_ELEMENTS, P.SPLIT_MIN_ELEMENTS = old_block, old_min, old_split
        P._plan.cache_clear()
    ref = np.ascontiguousarray(A.transpose(perm))
    assert out.shape == ref.shape and out.flags.c_contiguous
    assert np.array_equal(out, ref)


def test_binary_axes_at_default_settings() -> None:
    """The case it is made for: 18 binary axes, several permutations, the default block and thread split."""
    A = np.random.default_rng(0).random((2,) * 18)
    for seed in range(4):
        perm = tuple(int(p) for p in np.random.default_rng(seed).permutation(18))
        assert np.array_equal(P.permuted(A, perm), np.ascontiguousarray(A.transpose(perm)))


def test_other_inputs_fall_back_to_numpy() -> None:
    """A non-contiguous or non-float64 input is copied by numpy (the compiled loop reads C-ordered float64)."""
    A = np.random.default_rng(1).random((2,) * 14)
    strided = A[..., ::-1]
    ints = np.arange(2 ** 14).reshape((2,) * 14)
    perm = tuple(range(13, -1, -1))
    assert np.array_equal(P.permuted(strided, perm), np.ascontiguousarray(strided.transpose(perm)))
    out = P.permuted(ints, perm)
    assert out.dtype == ints.dtype and np.array_equal(out, np.ascontiguousarray(ints.transpose(perm)))
