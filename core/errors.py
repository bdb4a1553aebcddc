"""Keepout's own exceptions, each raised by core where its cause is found. The service maps each
to one HTTP problem type, in one place (service/problems.py)."""

from __future__ import annotations

from collections.abc import Sequence


class KeepoutError(Exception):
    """Base class for every error core raises on purpose."""


class InvalidModelError(KeepoutError, ValueError):
    """The request is well-formed but describes something that cannot be solved: the request's fault.

    Raised by core.learn when the game at the request's own initial guess has no solved equilibrium.
    """


class SolverFaultError(KeepoutError, RuntimeError):
    """Every solver path failed on a game that is not certified infeasible: a defect, not an answer.

    Raised by the forward pipeline (core/forward/pipeline.py); core.solve turns it into a 'failed'
    result. ``notes`` says what each path answered, in order.
    """

    def __init__(self, message: str, notes: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.notes = list(notes)


class ForwardSolveError(KeepoutError, RuntimeError):
    """A forward solve inside learning did not return a solved equilibrium, so no gradient exists there."""
