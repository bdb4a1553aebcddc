"""Keepout's own exceptions. The service maps each to one HTTP problem type, in one place."""


class KeepoutError(Exception):
    """Base class for every error core raises on purpose."""


class InvalidModelError(KeepoutError, ValueError):
    """The scenario or request is well-formed JSON but describes something we cannot solve."""


class SolverFaultError(KeepoutError, RuntimeError):
    """Every solver path failed on a problem that is not certified infeasible: a defect, not an answer."""


class ForwardSolveError(KeepoutError, RuntimeError):
    """A forward solve inside learning did not return a solved equilibrium, so no gradient exists there."""
