"""Where the KKT check alone cannot judge an answer, a second solver's agreement can.

A robot whose goal curvature in its thrusts is kappa times the thrusts' own has a rounding floor of
kappa * eps / 2 on its relative stationarity (core/forward/conditioning.py). Above
MAX_STATIONARITY_FLOOR the check no longer tells an optimum from a plan near it, although it still
holds the dynamics, the bounds, the hyperplanes and complementarity to the tolerance. There an
answer is accepted only when a solver of another family, started on its own, reaches the same plan:
the Riccati interior point and the CasADi template's solvers (PIQP, IPOPT) share no formulation, so
an error in either would not be repeated by the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from schemas import SolverPath

# Two plans agree when no state differs by more than this (m, m/s) and no thrust by more than this
# fraction of the largest thrust.
AGREEMENT_TOLERANCE = ACCEPTANCE_TOLERANCE


def solver_family(path: SolverPath) -> str:
    """'riccati', 'piqp' or 'ipopt': paths of one family (PIQP scaled and raw) are not independent."""
    return path.split("-")[0]


@dataclass(frozen=True)
class Agreement:
    state_difference: float  # max |x_a - x_b|, m or m/s
    thrust_difference: float  # max |u_a - u_b| over the largest |u|

    @property
    def holds(self) -> bool:
        return self.state_difference <= AGREEMENT_TOLERANCE and self.thrust_difference <= AGREEMENT_TOLERANCE


def agreement(states: np.ndarray, controls: np.ndarray, other_states: np.ndarray, other_controls: np.ndarray) -> Agreement:
    """How far two plans (states (N, K+1, n_x), thrusts (N, K, d)) are apart."""
    largest = max(float(np.abs(controls).max(initial=0.0)), float(np.abs(other_controls).max(initial=0.0)))
    thrust = float(np.abs(controls - other_controls).max(initial=0.0))
    return Agreement(state_difference=float(np.abs(states - other_states).max(initial=0.0)),
                     thrust_difference=thrust / largest if largest > 0.0 else 0.0)
