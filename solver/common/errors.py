"""Exception hierarchy.  Infeasible or unbounded problems are *statuses*, never exceptions."""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every error raised by attnplan."""


class InvalidModelError(PlannerError, ValueError):
    """A model specification or a query is malformed.

    Parameters
    ----------
    field
        JSON-pointer-like path of the offending field, e.g. ``/transitions/3/probability``.
    reason
        Human-readable reason.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field if field.startswith("/") or field == "" else "/" + field
        self.reason = reason
        super().__init__(f"{self.field}: {reason}")


class InvalidOptionError(InvalidModelError):
    """An unknown or out-of-range solver option (the option is named in ``field``)."""


class ModelTooLargeError(InvalidModelError):
    """A model exceeds a configured size limit."""


class SolverError(PlannerError):
    """A backend failed (not a property of the problem)."""


class CancelledError(PlannerError):
    """The caller asked to stop (a progress callback returned False)."""
