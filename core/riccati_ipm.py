"""The game's QP in stage-wise form, solved by the Riccati interior point of core/riccati_kernel.py.

The same QP as core/game.py's template (goal-shifted states, the same scaling as core/scaling.py),
written as per-stage matrices straight from GameParameters: the robots' joint state x_k stacks
each robot's [position - goal, velocity], A is block diagonal, the Hessian is diagonal, and each
couple gives one row on x_k per step. The answer is returned in the template's layout and
CasADi's multiplier signs (core/qp_solution.py), so the KKT check and sensitivities treat it like
any other path's.
"""

from __future__ import annotations

import time

import numpy as np

from core.game import GameParameters, GameShape
from core.kkt import hyperplane_normals
from core.qp_solution import QPSolution
from core.riccati_kernel import MAX_ITERATIONS, NUMERICAL_FAILURE, SOLVED, solve_planar, solve_spatial
from core.scaling import problem_scales

# Feasibility and complementarity on the scaled problem (numbers of order one), and stationarity
# relative to its terms. Tight complementarity keeps the active set sharp for the sensitivities
# (a 3-couple learn stopped short of its exact fit with 1e-9); stationarity in the thrusts sits on
# a rounding floor near 1e-9 on the paper, where the goal and thrust curvatures differ by 4e8.
TOLERANCE = 1e-12
DUAL_TOLERANCE = 1e-9
MAX_ITER = 50
_STATUS = {SOLVED: "solved", MAX_ITERATIONS: "max iterations reached", NUMERICAL_FAILURE: "numerical failure"}


def solve_riccati(shape: GameShape, params: GameParameters) -> QPSolution:
    """Solve the game's QP by the structured interior point; same contract as the PIQP path."""
    start = time.perf_counter()
    n, d, steps = shape.n_robots, shape.dims, shape.steps
    nx_robot = shape.state_dim
    scales = problem_scales(shape, params)
    # Per-component scales, read off the template-layout scales (constant over k and per robot).
    state_scale = scales.columns[shape.state_index(1, 0)[0] : shape.state_index(1, n - 1)[-1] + 1]
    control_scale = np.repeat(params.max_thrust, d)
    cost_scale = scales.cost
    row_scale = scales.rows[-1] if shape.n_couples else 1.0  # 1/travel, the hyperplane rows' scale

    goal_states = np.concatenate([params.goals, np.zeros_like(params.goals)], axis=1)  # (N, 2d)
    drift = (goal_states @ params.state_matrix.T - goal_states).ravel()
    x0 = (params.initial_states - goal_states).ravel()

    running = shape.goal_cost == "running"
    averaging = 1.0 / (steps + 1) if running else 1.0
    position_curvature = np.zeros((n, nx_robot))
    position_curvature[:, :d] = 2 * averaging * params.goal_weight[:, None]
    q_diag = np.zeros((steps + 1, n * nx_robot))
    if running:
        q_diag[1:] = position_curvature.ravel()
    else:
        q_diag[steps] = position_curvature.ravel()
    r_diag = np.repeat(2 * averaging * params.control_weight, d)

    # Hyperplane rows n_k.(p_ego - p_obs) >= rho - n_k.(g_ego - g_obs) in shifted coordinates.
    n_c = shape.n_couples
    couples = np.array(shape.couples, dtype=np.int64).reshape(-1, 2)
    normals = np.zeros((steps + 1, n_c, 2))
    offsets = np.zeros((steps + 1, n_c))
    if n_c:
        normals[:] = np.transpose(hyperplane_normals(shape, params), (1, 0, 2))
        goal_offset = params.goals[couples[:, 0], :2] - params.goals[couples[:, 1], :2]  # (C, 2)
        offsets[:] = params.koz_radius[None, :] - np.einsum("kcd,cd->kc", normals, goal_offset)

    # Scaled problem: x = Sx x~, u = Su u~, cost times c, hyperplane rows times 1/travel.
    robot_scale = state_scale[:nx_robot]
    a_s = params.state_matrix * robot_scale[None, :] / robot_scale[:, None]
    b_s = params.input_matrices * params.max_thrust[:, None, None] / robot_scale[None, :, None]
    x, u, y, lam_h, lam_lo, lam_hi, iterations, status = (solve_planar if d == 2 else solve_spatial)(
        a_s, np.linalg.inv(a_s), b_s, drift / state_scale, x0 / state_scale,
        cost_scale * q_diag * state_scale**2, cost_scale * r_diag * control_scale**2,
        couples, row_scale * robot_scale[0] * normals, row_scale * offsets,
        np.ones(n * d), TOLERANCE, DUAL_TOLERANCE, MAX_ITER,
    )
    states = x * state_scale  # shifted, k = 0..K
    controls = u * control_scale
    # Multipliers back to original units: y = R y~ / c with R the dynamics rows' scale (1/Sx),
    # mu = (1/travel) lam~ / c, box multipliers lam~ / (c Su).
    dynamics_multipliers = y[1:] / state_scale / cost_scale
    hyperplane_multipliers = row_scale * lam_h[1:] / cost_scale  # (K, C)
    box_multipliers = (lam_hi - lam_lo) / (cost_scale * control_scale)

    z = np.concatenate([controls, states[1:]], axis=1).ravel()
    lam_x = np.concatenate([box_multipliers, np.zeros((steps, n * nx_robot))], axis=1).ravel()
    lam_a = np.concatenate([dynamics_multipliers.ravel(), -hyperplane_multipliers.T.ravel()])
    objective = 0.5 * float((q_diag * states**2).sum() + (r_diag * controls**2).sum())
    if running:  # the k = 0 goal term is a constant of the QP
        objective += 0.5 * float((position_curvature.ravel() * x0**2).sum())
    return QPSolution(
        z=z, lam_a=lam_a, lam_x=lam_x, objective=objective,
        success=status == SOLVED, solver="riccati-ipm", status_text=_STATUS[status],
        iterations=int(iterations), solve_ms=(time.perf_counter() - start) * 1e3,
    )
