"""Sizing rules the importers apply before they build anything state-sized (one place for both importers; kept
apart from the package ``__init__``, which imports the importers, so that they need not import it)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from ...common.errors import ModelTooLargeError

__all__ = ["check_domains", "check_table"]


def check_domains(where: str, names: list[str], sizes: Iterable[int], limits: Any) -> None:
    """``ModelTooLargeError`` at ``where`` if the declared domains give more variables or states (their product,
    an exact Python int: no overflow, nothing allocated) than ``limits`` allow; the same rule as
    ``compile_spec``'s, applied before an importer enumerates anything."""
    sizes = list(sizes)
    if len(sizes) > limits.max_variables:
        raise ModelTooLargeError(where, f"{len(sizes)} variables > limit {limits.max_variables}")
    n = math.prod(sizes)
    if n > limits.max_states:
        big = sorted(zip(sizes, names, strict=True), reverse=True)[:3]
        raise ModelTooLargeError(where, f"the declared domains give {n:.3g} states > limit {limits.max_states} "
                                        f"(largest domains: {', '.join(f'{k} {v}' for v, k in big)})")


def check_table(where: str, what: str, shape: Iterable[int], limits: Any) -> None:
    """``ModelTooLargeError`` at ``where`` if a table of ``shape`` would hold more entries than
    ``limits.max_transitions`` (checked before it is allocated)."""
    shape = tuple(shape)
    n = math.prod(shape)
    if n > limits.max_transitions:
        raise ModelTooLargeError(where, f"{what} would hold {n:.3g} entries (shape {shape}) > limit "
                                        f"{limits.max_transitions}")
