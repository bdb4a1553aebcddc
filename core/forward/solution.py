"""What every QP path returns: the answer in the sparse QP's layout, original units and CasADi's signs.

``z`` follows core/model/game.py's stage-wise layout. Multiplier signs follow CasADi: the Lagrangian is
``f + lam_x'z + lam_a'(Az)``; a positive entry means the upper bound is active, a negative one the
lower bound, so a hyperplane row (lower bound 0) has multiplier ``mu = -lam_a >= 0``.
core/forward/acceptance.py checks exactly this contract and core/inverse/sensitivity.py
differentiates through it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


class QPStatus(Enum):
    """How a QP path stopped, in one vocabulary for every solver; ``detail`` keeps the solver's own word."""

    SOLVED = "solved"
    MAX_ITERATIONS = "max iterations reached"
    NUMERICAL_FAILURE = "numerical failure"
    PRIMAL_INFEASIBLE = "primal infeasible"
    DUAL_INFEASIBLE = "dual infeasible"
    NOT_READY = "kernels still compiling"
    OTHER = "stopped"


@dataclass
class QPSolution:
    z: np.ndarray
    lam_a: np.ndarray
    lam_x: np.ndarray
    objective: float
    status: QPStatus
    solver: str
    iterations: int | None
    solve_ms: float
    detail: str = ""  # the solver's own status text, when it says more than ``status``

    @property
    def success(self) -> bool:
        return self.status is QPStatus.SOLVED

    @property
    def verdict(self) -> str:
        """The stop in words, for messages: the solver's own text where it has one."""
        return self.detail or self.status.value
