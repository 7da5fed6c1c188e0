"""The argument rules and the certification rule (solver/common/checks.py), case by case."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.common.checks import certify, check_int, check_task_weights, check_tol, normalise_weights, value_scale
from solver.common.errors import InvalidOptionError
from solver.common.results import Status


def test_check_int() -> None:
    assert check_int(3, "/T") == 3 and check_int(np.int64(2), "/T") == 2
    for bad in (0, True, 2.0, "3", None):
        with pytest.raises(InvalidOptionError) as e:
            check_int(bad, "/T")
        assert e.value.field == "/T"
    with pytest.raises(InvalidOptionError, match=r"1\.\.5"):
        check_int(6, "/T", hi=5)


def test_check_tol_relative_and_absolute() -> None:
    assert check_tol(1e-6) == 1e-6
    for bad in (0, 1, 1.5, -1e-3, math.nan, math.inf, True, "1e-6"):
        with pytest.raises(InvalidOptionError):
            check_tol(bad)
    assert check_tol(5.0, relative=False) == 5.0  # absolute: any finite number > 0
    for bad in (0, -1.0, math.inf):
        with pytest.raises(InvalidOptionError):
            check_tol(bad, relative=False)


def test_normalise_weights() -> None:
    assert normalise_weights((3, 1)) == (0.75, 0.25)
    assert normalise_weights(np.array([0.0, 2.0])) == (0.0, 1.0)
    cases = [((1,), "/weights"), ((0, 0), "/weights"), ((1, -1), "/weights/1"), ((math.nan, 1), "/weights/0"),
             ("ab", "/weights")]
    for bad, field in cases:
        with pytest.raises(InvalidOptionError) as e:
            normalise_weights(bad)
        assert e.value.field == field


def test_check_task_weights() -> None:
    assert check_task_weights([0, 0.5, 1]) == [0.0, 0.5, 1.0]
    with pytest.raises(InvalidOptionError) as e:
        check_task_weights([0.5, 1.5])
    assert e.value.field == "/w_G/1"


def test_certify_never_claims_more_than_the_bound() -> None:
    assert value_scale(np.array([-3.0, 2.0])) == 3.0 and value_scale(0.5) == 1.0
    assert certify(Status.OPTIMAL, 1e-9, 1e-8, 1.0) is Status.OPTIMAL
    assert certify(Status.OPTIMAL, 2e-8, 1e-8, 1.0) is Status.INACCURATE
    assert certify(Status.OPTIMAL, 2e-8, 1e-8, 3.0) is Status.OPTIMAL  # relative to the scale
    assert certify(Status.OPTIMAL, math.nan, 1e-8, 1.0) is Status.INACCURATE  # an unproven bound proves nothing
    assert certify(Status.INFEASIBLE, 0.0, 1e-8, 1.0) is Status.INFEASIBLE
