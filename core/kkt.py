"""Per-robot KKT residual of MODEL.md, computed from a trajectory and multipliers in plain numpy.

It deliberately shares no code with the CasADi formulation, so it is an independent check of
whatever a solver returned. Robot r's Lagrangian, with the shared hyperplane multipliers mu >= 0
and signed thrust-box multipliers nu (positive = upper bound active):

    L^r = J^r - sum_{c ∋ r} sum_k mu_{c,k} H_{c,k} + sum_k lam_{k+1}'(x_{k+1} - A x_k - B u_k) + sum_k nu_k' u_k

Stationarity in x^r_k (k=1..K) is solved backwards for the costates lam (it fixes them uniquely),
so the test lies in stationarity in u^r_k:  grad_u J^r - B' lam_{k+1} + nu_k = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.game import GameParameters, GameShape
from core.indices import indices_for


@dataclass
class KKTReport:
    stationarity: float  # relative to the size of the terms that must cancel
    primal_infeasibility_m: float  # dynamics (m or m/s), thrust box (N), hyperplanes (m)
    dual_infeasibility: float  # most negative hyperplane multiplier, relative to the multipliers' scale
    complementarity: float  # max |mu * H| and |nu * slack|, relative like stationarity
    margins: np.ndarray | None = field(default=None, repr=False)  # (C, K) H_{c,k}, as checked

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


def hyperplane_margins(shape: GameShape, params: GameParameters, states: np.ndarray,
                       normals: np.ndarray | None = None) -> np.ndarray:
    """(C, K) values H_{c,k} for k=1..K, from states (N, K+1, 2*dims)."""
    if normals is None:
        normals = hyperplane_normals(shape, params)
    ego, obstacle = indices_for(shape).ego, indices_for(shape).obstacle
    relative = states[ego, 1:, :2] - states[obstacle, 1:, :2]
    return np.einsum("ckd,ckd->ck", normals[:, 1:], relative) - params.koz_radius[:, None]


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
    if shape.n_couples:
        ego, obstacle = indices_for(shape).ego, indices_for(shape).obstacle
        force = hyperplane_multipliers[:, :, None] * normals[:, 1:]
        np.add.at(hyper_force[:, 1:, :2], ego, force)
        np.add.at(hyper_force[:, 1:, :2], obstacle, -force)
    # Costates lam_k for k=1..K, backwards from x-stationarity: lam_K = -r_K, lam_k = lam_{k+1} A - r_k.
    drive = grad_x - hyper_force
    costate = np.zeros_like(grad_x)
    costate[:, steps] = -drive[:, steps]
    for k in range(steps - 1, 0, -1):
        costate[:, k] = costate[:, k + 1] @ a_matrix - drive[:, k]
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

    predicted = states[:, :-1] @ a_matrix.T + np.einsum("nkd,nxd->nkx", controls, params.input_matrices)
    dynamics_error = max(float(np.abs(states[:, 1:] - predicted).max()),
                         float(np.abs(states[:, 0] - params.initial_states).max()))
    box_violation = float(np.max(np.abs(controls) - params.max_thrust[:, None, None], initial=0.0))
    margins = hyperplane_margins(shape, params, states, normals)
    hyper_violation = float(np.max(-margins, initial=0.0))
    # mu is in cost per metre, like the costates' position part: judge its sign and mu*H against
    # that scale (never below the largest mu itself) and the problem's length scale, so neither
    # check turns absolute when the weights are small.
    mu_scale = max(float(np.abs(hyperplane_multipliers).max(initial=0.0)), float(np.abs(costate[:, 1:, :d]).max()), 1e-300)
    dual = float(np.max(-hyperplane_multipliers, initial=0.0)) / mu_scale
    if shape.n_couples:
        travel_m = float(np.abs(params.initial_states[:, :d] - params.goals).max(initial=0.0))
        length_m = max(travel_m, float(params.koz_radius.max()), 1.0)
        complementarity = max(complementarity, float(np.abs(hyperplane_multipliers * margins).max()) / (mu_scale * length_m))
    return KKTReport(
        stationarity=stationarity,
        primal_infeasibility_m=max(dynamics_error, max(box_violation, 0.0), hyper_violation),
        dual_infeasibility=dual,
        complementarity=complementarity,
        margins=margins,
    )
