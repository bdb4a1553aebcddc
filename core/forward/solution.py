"""What every QP path returns: the answer in the sparse QP's layout, original units and CasADi's signs.

``z`` follows core/game.py's stage-wise layout. Multiplier signs follow CasADi: the Lagrangian is
``f + lam_x'z + lam_a'(Az)``; a positive entry means the upper bound is active, a negative one the
lower bound. core/sensitivity.py differentiates through exactly this contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class QPSolution:
    z: np.ndarray
    lam_a: np.ndarray
    lam_x: np.ndarray
    objective: float
    success: bool
    solver: str
    status_text: str
    iterations: int | None
    solve_ms: float
