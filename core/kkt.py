"""Per-robot KKT residual of MODEL.md, computed from a trajectory and multipliers in plain numpy.

It deliberately shares no code with the CasADi formulation, so it is an independent check of
whatever a solver returned. Robot r's Lagrangian, with the shared hyperplane multipliers mu >= 0
and signed thrust-box multipliers nu (positive = upper bound active):

    L^r = J^r - sum_{c ∋ r} sum_k mu_{c,k} H_{c,k} + sum_k lam_{k+1}'(x_{k+1} - A x_k - B u_k) + sum_k nu_k' u_k

Stationarity in x^r_k (k=1..K) is solved backwards for the costates lam (it fixes them uniquely),
so the test lies in stationarity in u^r_k:  grad_u J^r - B' lam_{k+1} + nu_k = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.game import GameParameters, GameShape


@dataclass
class KKTReport:
    stationarity: float  # relative to the size of the terms that must cancel
    primal_infeasibility_m: float  # dynamics (m or m/s), thrust box (N), hyperplanes (m)
    dual_infeasibility: float  # most negative hyperplane multiplier
    complementarity: float  # max |mu * H| and |nu * slack|, relative like stationarity

    @property
    def residual(self) -> float:
        return max(self.stationarity, self.primal_infeasibility_m, self.dual_infeasibility, self.complementarity)

    def is_optimal(self, tolerance: float) -> bool:
        return self.residual <= tolerance


def hyperplane_normals(shape: GameShape, params: GameParameters) -> np.ndarray:
    """(C, K+1, 2) unit normals n_k = [cos(alpha + omega k dt), sin(...)]; row k=0 is alpha itself."""
    alphas = params.initial_angles(shape)
    steps = np.arange(shape.steps + 1)
    angles = alphas[:, None] + params.rotation_rate[:, None] * steps[None, :] * params.dt_s
    return np.stack([np.cos(angles), np.sin(angles)], axis=-1)


def hyperplane_margins(shape: GameShape, params: GameParameters, states: np.ndarray) -> np.ndarray:
    """(C, K) values H_{c,k} for k=1..K, from states (N, K+1, 2*dims)."""
    normals = hyperplane_normals(shape, params)
    margins = np.empty((shape.n_couples, shape.steps))
    for c, (ego, obstacle) in enumerate(shape.couples):
        relative = states[ego, 1:, :2] - states[obstacle, 1:, :2]
        margins[c] = np.einsum("kd,kd->k", normals[c, 1:], relative) - params.koz_radius[c]
    return margins


def kkt_report(
    shape: GameShape,
    params: GameParameters,
    states: np.ndarray,  # (N, K+1, 2*dims)
    controls: np.ndarray,  # (N, K, dims)
    hyperplane_multipliers: np.ndarray,  # (C, K), >= 0
    thrust_multipliers: np.ndarray,  # (N, K, dims), signed
) -> KKTReport:
    n, d, steps = shape.n_robots, shape.dims, shape.steps
    a_matrix = params.state_matrix
    normals = hyperplane_normals(shape, params)
    running = shape.goal_cost == "running"
    scale = 1.0 / (steps + 1) if running else 1.0

    # Gradients of each J^r in its own positions (k=1..K) and thrusts, all robots at once.
    grad_x = np.zeros((n, steps + 1, shape.state_dim))
    position_error = states[:, :, :d] - params.goals[:, None, :]
    weights = params.goal_weight[:, None, None]
    if running:
        grad_x[:, 1:, :d] = 2 * weights * position_error[:, 1:] * scale
    else:
        grad_x[:, steps, :d] = 2 * weights[:, 0] * position_error[:, steps]
    grad_u = 2 * params.control_weight[:, None, None] * controls * scale
    # Shared hyperplane terms: dH/dp_ego = n_k, dH/dp_obstacle = -n_k.
    hyper_force = np.zeros_like(grad_x)
    for c, (ego, obstacle) in enumerate(shape.couples):
        force = hyperplane_multipliers[c][:, None] * normals[c, 1:]
        hyper_force[ego, 1:, :2] += force
        hyper_force[obstacle, 1:, :2] -= force
    costate = np.zeros_like(grad_x)  # lam_k for k=1..K, backwards from x-stationarity
    costate[:, steps] = -(grad_x[:, steps] - hyper_force[:, steps])
    for k in range(steps - 1, 0, -1):
        costate[:, k] = costate[:, k + 1] @ a_matrix - (grad_x[:, k] - hyper_force[:, k])
    pushed = np.einsum("nkx,nxd->nkd", costate[:, 1:], params.input_matrices)  # B' lam_{k+1}
    residual_u = grad_u - pushed + thrust_multipliers
    term_size = np.maximum(
        np.maximum(np.abs(grad_u).max(axis=(1, 2)), np.abs(pushed).max(axis=(1, 2))),
        np.maximum(np.abs(thrust_multipliers).max(axis=(1, 2)), 1e-12),
    )[:, None, None]
    stationarity = float((np.abs(residual_u) / term_size).max())
    limit = params.max_thrust[:, None, None]
    box_complementarity = np.maximum(thrust_multipliers, 0) * (limit - controls) + np.maximum(-thrust_multipliers, 0) * (limit + controls)
    complementarity = float((np.abs(box_complementarity) / term_size).max())

    dynamics_error = 0.0
    for r in range(n):
        predicted = states[r, :-1] @ a_matrix.T + controls[r] @ params.input_matrices[r].T
        dynamics_error = max(dynamics_error, float(np.abs(states[r, 1:] - predicted).max()))
        dynamics_error = max(dynamics_error, float(np.abs(states[r, 0] - params.initial_states[r]).max()))
    box_violation = float(np.max(np.abs(controls) - params.max_thrust[:, None, None], initial=0.0))
    margins = hyperplane_margins(shape, params, states)
    hyper_violation = float(np.max(-margins, initial=0.0))
    dual = float(np.max(-hyperplane_multipliers, initial=0.0))
    if shape.n_couples:
        # mu is in units of cost per metre: compare mu*H with the cost gradients it balances.
        mu_scale = max(float(np.abs(hyperplane_multipliers).max()), 1e-12)
        complementarity = max(complementarity, float(np.abs(hyperplane_multipliers * margins).max() / max(mu_scale, 1.0)))
    return KKTReport(
        stationarity=stationarity,
        primal_infeasibility_m=max(dynamics_error, max(box_violation, 0.0), hyper_violation),
        dual_infeasibility=dual,
        complementarity=complementarity,
    )
