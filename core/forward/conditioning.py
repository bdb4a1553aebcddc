"""How finely double precision can resolve a robot's stationarity: its goal curvature against its thrust's.

Eliminating the states, robot r's cost is a quadratic in its thrusts u with Hessian
2 control_weight I + 2 goal_weight Phi'Phi, where Phi maps u to the positions the goal cost reads
(the last one, or every one for a running cost): Phi's block for the thrust at step j is the position
rows of A^(K-1-j) B. The ratio of its largest curvature to the thrusts' own, 1 + goal_weight
lambda_max(Phi'Phi) / control_weight (its condition number where Phi'Phi is singular, as for a
terminal cost), is bounded above through the Frobenius norm by

    kappa = 1 + goal_weight * sum_j c_j ||P A^j B||_F^2 / control_weight,

with c_j = 1 for a terminal cost and K - j for a running one, by at most the rank of Phi (the
dimension for a terminal cost). Rounding the exact optimum's thrusts to double precision already
moves the goal pull by about kappa * eps / 2 of the thrust terms it must balance, so no
double-precision answer, whichever solver made it, reads a relative stationarity below that: long
time steps, long horizons and large goal_weight / control_weight raise it (the paper's set-up:
kappa 3.6e7; at dt_s 100 s: 3.8e13).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from core.model.game import GameParameters, GameShape

ROUNDING = np.finfo(float).eps / 2
# The check's evaluation is compensated, so its reading of an answer is exact whatever kappa is; the
# floor only says how small a reading an answer can reach. The check alone never loosens past this:
# a robot whose floor is higher is accepted only where a second solver agrees (core/forward/pipeline.py).
MAX_STATIONARITY_FLOOR = 1e-3
# The floor is the rounding of one thrust component; an answer's many components, and its states' own
# rounding, read its stationarity at a small multiple of it (two answers of a single-step game that two
# solver families agreed on to 2e-11 of the plan read 0.08-2.5 times their floor of 1.2e-3). An answer
# within FLOOR_SPREAD times its floor, where the check alone cannot accept it, is left to a second solver.
FLOOR_SPREAD = 4.0


def goal_conditioning(shape: GameShape, params: GameParameters) -> np.ndarray:
    """kappa per robot (N,): the bound above on the condition number of its cost in its own thrusts."""
    kappa = np.ones(shape.n_robots)
    for r in range(shape.n_robots):
        curvature = goal_curvature(params.state_matrix, np.ascontiguousarray(params.input_matrices[r]),
                                    shape.steps, shape.dims, shape.goal_cost == "running")
        kappa[r] = kappa[r] + params.goal_weight[r] * curvature / params.control_weight[r] if params.control_weight[r] > 0.0 else np.inf
    return kappa


def rounding_floors(shape: GameShape, params: GameParameters) -> np.ndarray:
    """Per robot (N,): the relative stationarity no double-precision answer can be expected to beat,
    kappa * eps / 2 (uncapped: above MAX_STATIONARITY_FLOOR the check alone cannot resolve the answer)."""
    return ROUNDING * goal_conditioning(shape, params)


def stationarity_floors(shape: GameShape, params: GameParameters) -> np.ndarray:
    """Per robot (N,): what the KKT check alone accepts of its relative stationarity where that is
    above the tolerance: its rounding floor, capped (capped_floors)."""
    return capped_floors(rounding_floors(shape, params))


def capped_floors(floors: np.ndarray) -> np.ndarray:
    """Rounding floors capped at MAX_STATIONARITY_FLOOR, what the check alone accepts."""
    return np.minimum(floors, MAX_STATIONARITY_FLOOR)


@njit(cache=True, error_model="numpy")
def goal_curvature(a_matrix, b_matrix, steps, positions, running):
    """sum_j c_j ||P A^j B||_F^2, in loops (compiled: K products of a few dozen entries each)."""
    n_x, n_u = b_matrix.shape
    response, following = b_matrix.copy(), np.empty_like(b_matrix)  # A^j B and A^(j+1) B
    curvature = 0.0
    for j in range(steps):
        weight = float(steps - j) if running else 1.0
        for i in range(positions):
            for m in range(n_u):
                curvature += weight * response[i, m] ** 2
        for i in range(n_x):
            for m in range(n_u):
                acc = 0.0
                for q in range(n_x):
                    acc += a_matrix[i, q] * response[q, m]
                following[i, m] = acc
        response, following = following, response
    return curvature
