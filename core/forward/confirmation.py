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

from schemas import SolverPath

# Two plans agree when their positions' motion, velocities and thrusts each differ by at most this
# fraction of the largest of their kind in either plan (positions measured from where each robot
# starts, so that a plan far from the origin gets no looser a tolerance). Measured on the paper at
# dt 10-1000 s (with and without its plane): Riccati and IPOPT plans agreed within 3e-6, while the
# plans the check could not judge and another family refused were 0.18-0.5 of the thrust (160-950 m) apart.
AGREEMENT_TOLERANCE = 1e-4


def solver_family(path: SolverPath) -> str:
    """'riccati', 'piqp' or 'ipopt': paths of one family (PIQP scaled and raw) are not independent."""
    return path.split("-")[0]


@dataclass(frozen=True)
class Agreement:
    """How far two plans are apart, each kind relative to the largest of its kind in either plan (NaN
    anywhere: not within anything)."""

    position_difference: float
    velocity_difference: float
    thrust_difference: float

    @property
    def holds(self) -> bool:
        return all(value <= AGREEMENT_TOLERANCE for value in (self.position_difference, self.velocity_difference,
                                                              self.thrust_difference))


def agreement(states: np.ndarray, controls: np.ndarray, other_states: np.ndarray, other_controls: np.ndarray) -> Agreement:
    """Two plans: states (N, K+1, 2 d), positions then velocities, and thrusts (N, K, d)."""
    d = controls.shape[-1]
    motion, other_motion = states[..., :d] - states[:, :1, :d], other_states[..., :d] - other_states[:, :1, :d]
    return Agreement(position_difference=_relative(motion, other_motion),
                     velocity_difference=_relative(states[..., d:], other_states[..., d:]),
                     thrust_difference=_relative(controls, other_controls))


def _relative(values: np.ndarray, others: np.ndarray) -> float:
    largest = max(float(np.abs(values).max(initial=0.0)), float(np.abs(others).max(initial=0.0)))
    difference = float(np.abs(values - others).max(initial=0.0))
    if largest > 0.0:
        return difference / largest
    return 0.0 if difference == 0.0 else np.inf
