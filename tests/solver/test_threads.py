"""The engine's threads (solver/common/threads.py): the BLAS limit's scope, the pool, and the split products.

The split products are checked against numpy's own unsplit ``matmul`` / copy / sparse product on the same inputs,
and a DBN operator's products with the pool on against the pool off (independent code paths of the same sums).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from solver.common import threads
from solver.common.errors import InvalidOptionError
from solver.model import contraction, permute

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def two_threads():
    before = threads.engine_threads()
    threads.set_threads(2)
    yield
    threads.set_threads(before)


def _run(code: str) -> list[str]:
    """``code`` in a fresh interpreter (the BLAS setting is once per process): its printed lines."""
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120,
                         cwd=ROOT, env={**os.environ, "OPENBLAS_NUM_THREADS": "2", "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


BLAS = """
    import threading
    import numpy as np
    from threadpoolctl import ThreadpoolController
    from solver.common import threads
    def blas():
        return ",".join(str(i["num_threads"]) for i in ThreadpoolController().info() if i["user_api"] == "blas")
"""


def test_the_first_computation_sets_the_process_blas_threads():
    lines = _run(BLAS + """
    print(blas())
    threads.blas_limited(lambda: None)()
    print(blas())
    """)
    assert lines[0].split(",") == ["2"] * len(lines[0].split(","))  # the process's own setting before
    assert set(lines[1].split(",")) == {str(threads.BLAS_THREADS)}


def test_the_setting_holds_when_the_first_computation_is_in_a_worker_thread():
    # the service's workers and the modes' pool compute outside the main thread
    lines = _run(BLAS + """
    t = threading.Thread(target=threads.ensure_blas)
    t.start(); t.join()
    print(blas())
    seen = []
    t = threading.Thread(target=lambda: seen.append(blas()))
    t.start(); t.join()
    print(seen[0])
    """)
    assert set(lines[0].split(",")) == {str(threads.BLAS_THREADS)} == set(lines[1].split(","))


def test_zero_leaves_the_process_setting_alone():
    lines = _run(BLAS + """
    threads.set_blas_threads(0)
    threads.ensure_blas()
    print(blas())
    """)
    assert set(lines[0].split(",")) == {"2"}


def test_a_dbn_product_applies_the_setting():
    lines = _run(BLAS + """
    from solver.model.dbn import DBNTransitions
    from tests.random_models import structured_dbn
    rng = np.random.default_rng(0)
    tr = DBNTransitions(structured_dbn(rng, structure="ring", shape=(3, 3, 3), n_actions=2).dbn())
    print(blas())
    tr.apply_actions(np.ones(tr.n_states))
    print(blas())
    """)
    assert set(lines[0].split(",")) == {"2"}
    assert set(lines[1].split(",")) == {str(threads.BLAS_THREADS)}


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_set_threads_names_the_field(bad):
    with pytest.raises(InvalidOptionError) as e:
        threads.set_threads(bad)
    assert e.value.field == "/threads"


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_set_blas_threads_names_the_field(bad):
    with pytest.raises(InvalidOptionError) as e:
        threads.set_blas_threads(bad)
    assert e.value.field == "/blas_threads"


def test_parallel_map_inside_the_pool_runs_in_that_thread(two_threads):
    def inner(x: int) -> str:
        return threading.current_thread().name

    def outer(x: int) -> list[str]:
        return threads.parallel_map(inner, range(3))

    names = threads.parallel_map(outer, range(2))
    for group in names:
        assert len(set(group)) == 1  # every inner item ran in the outer item's own thread
    assert threads.parallel_map(lambda x: x * x, range(5)) == [0, 1, 4, 9, 16]


@pytest.mark.parametrize("a_shape,b_shape", [
    ((4, 300, 10), (4, 10, 300)),    # split by batch
    ((1, 9000, 10), (1, 10, 30)),    # one batch, split by rows
    ((3, 9000, 10), (1, 10, 30)),    # broadcast constant
    ((1, 1, 10), (1, 10, 300_000)),  # one row: split by columns
])
def test_split_matmul_is_numpys_matmul(two_threads, a_shape, b_shape):
    rng = np.random.default_rng(0)
    A, B = rng.random(a_shape), rng.random(b_shape)
    assert np.prod(np.broadcast_shapes(A.shape[:1], B.shape[:1])) * A.shape[1] * B.shape[2] \
        >= contraction.SPLIT_MIN_ELEMENTS  # (large enough to be split)
    got = contraction._matmul(A, B)
    want = np.matmul(A, B)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


def test_parallel_copy_is_the_transposed_array(two_threads):
    """numpy's copy split over the threads (a long last axis) and the compiled block copy split over them (short
    axes), both the transposed array."""
    rng = np.random.default_rng(1)
    for X, perm in ((rng.random((7, 80, 500)), (2, 0, 1)), (rng.random((2,) * 19), tuple(range(18, -1, -1)))):
        plan = permute._plan(X.shape, perm)
        assert plan.by_numpy == (X.ndim == 3)
        got = permute.permuted(X, perm)
        assert got.flags.c_contiguous
        np.testing.assert_array_equal(got, np.ascontiguousarray(X.transpose(perm)))


def test_sparse_row_blocks_product_is_the_whole_product(two_threads):
    rng = np.random.default_rng(2)
    M = sp.random(90_000, 500, density=0.002, random_state=3, format="csr")
    X = rng.random((500, 3))
    blocks = contraction._row_blocks(M, float(M.shape[0] * X.shape[1]))
    assert isinstance(blocks, list) and len(blocks) == 2
    np.testing.assert_allclose(contraction._sparse_product(blocks, X), M @ X, rtol=1e-14, atol=0)


@pytest.mark.parametrize("structure,shape,sharing", [
    ("ring", (6, 6, 6, 6, 6), "mixed"),      # one contraction over the action axis
    ("grid", (2,) * 16, "ippc"),             # the action-sharing tree (binary cells, set-actions)
    ("dag", (5, 4, 6, 5, 4, 3), "independent"),
])
def test_dbn_products_agree_with_the_pool_on_and_off(structure, shape, sharing):
    from solver.model.dbn import DBNTransitions
    from tests.random_models import structured_dbn

    rng = np.random.default_rng(4)
    dbn = structured_dbn(rng, structure=structure, shape=shape, n_actions=3, sharing=sharing).dbn()
    tr = DBNTransitions(dbn)
    V = rng.random(tr.n_states)
    W = rng.random((tr.n_states, 2))
    pi = rng.integers(0, tr.n_actions, tr.n_states)
    before = threads.engine_threads()
    try:
        results = []
        for n in (1, 2):
            threads.set_threads(n)
            results.append((tr.apply_actions(V), tr.chain(pi) @ V, tr.chain(pi).T @ V, tr.chain(pi) @ W))
    finally:
        threads.set_threads(before)
    for a, b in zip(*results, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
